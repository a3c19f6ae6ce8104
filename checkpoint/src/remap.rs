//! Tensor name remapping: from the names stored in a file to the names the model asks for.
//!
//! Rules are applied to every stored name in one fixed order, so the same stored name
//! always maps to the same final name:
//! 1. prefix stripping: each strip rule, in the order given, removes its prefix once if
//!    the name (as left by the earlier rules) starts with it; names without the prefix are
//!    kept as they are (so an *optional* `model.` is handled by the same rule);
//! 2. renames: the first rename rule whose `from` prefix matches replaces that prefix with
//!    `to`; later rename rules are not tried.
//!
//! Two stored names that end up with the same final name are an error at load time
//! ([`super::CheckpointError::DuplicateTensor`]), never a silent overwrite.

/// An ordered set of name rules. The default maps every name to itself.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct NameRemap {
    strip_prefixes: Vec<String>,
    renames: Vec<(String, String)>,
}

impl NameRemap {
    pub fn new() -> Self {
        Self::default()
    }

    /// Adds a prefix to strip where present (e.g. `"module."` from DDP state dicts).
    pub fn strip_prefix(mut self, prefix: impl Into<String>) -> Self {
        self.strip_prefixes.push(prefix.into());
        self
    }

    /// Adds a prefix rename, e.g. `("projector.0.", "projector.fc1.")`.
    pub fn rename_prefix(mut self, from: impl Into<String>, to: impl Into<String>) -> Self {
        self.renames.push((from.into(), to.into()));
        self
    }

    /// Whether this remap leaves every name unchanged.
    pub fn is_identity(&self) -> bool {
        self.strip_prefixes.is_empty() && self.renames.is_empty()
    }

    /// The final name of a stored name.
    pub fn apply(&self, stored: &str) -> String {
        let mut name = stored;
        for prefix in &self.strip_prefixes {
            if let Some(rest) = name.strip_prefix(prefix.as_str()) {
                name = rest;
            }
        }
        for (from, to) in &self.renames {
            if let Some(rest) = name.strip_prefix(from.as_str()) {
                return format!("{to}{rest}");
            }
        }
        name.to_string()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn identity_by_default() {
        assert!(NameRemap::new().is_identity());
        assert_eq!(
            NameRemap::new().apply("module.fc1.weight"),
            "module.fc1.weight"
        );
    }

    #[test]
    fn strips_in_order_and_only_where_present() {
        let r = NameRemap::new()
            .strip_prefix("module.")
            .strip_prefix("model.");
        assert_eq!(r.apply("module.model.fc1.weight"), "fc1.weight");
        assert_eq!(r.apply("model.fc1.weight"), "fc1.weight");
        assert_eq!(r.apply("fc1.weight"), "fc1.weight");
        // Order matters: `model.` first does not then strip a following `module.`.
        let r = NameRemap::new()
            .strip_prefix("model.")
            .strip_prefix("module.");
        assert_eq!(r.apply("module.model.x"), "model.x");
    }

    #[test]
    fn first_rename_wins_after_stripping() {
        let r = NameRemap::new()
            .strip_prefix("module.")
            .rename_prefix("projector.0.", "projector.fc1.")
            .rename_prefix("projector.", "proj.");
        assert_eq!(r.apply("module.projector.0.weight"), "projector.fc1.weight");
        assert_eq!(r.apply("projector.2.bias"), "proj.2.bias");
        assert_eq!(r.apply("other"), "other");
    }
}
