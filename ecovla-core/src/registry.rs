//! The adapter registry: which model architectures this build of ecovla can run.
//!
//! Adapter crates register themselves by name (`openvla-oft`, `pi05`, `cogact`, …) with a
//! description, a constructor ([`PolicyFactory`]) and an [`AdapterInfo`] (config defaults,
//! what it can load); `[model] adapter = "…"` picks one. Entries come from two places
//! ([`AdapterOrigin`]): compiled in (static) or loaded from a shared library
//! (the `ecovla-plugin` crate). Names are unique across both; an unknown name is an error listing
//! the known ones.

use std::path::PathBuf;

use thiserror::Error;

/// Where an adapter comes from.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum AdapterOrigin {
    /// Compiled into this binary.
    Static,
    /// Loaded from a shared library.
    Plugin { path: PathBuf },
}

impl std::fmt::Display for AdapterOrigin {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            AdapterOrigin::Static => f.write_str("static"),
            AdapterOrigin::Plugin { path } => write!(f, "plugin {}", path.display()),
        }
    }
}

/// Builds a policy from a validated config on a device.
pub type PolicyFactory = fn(
    &crate::config::Config,
    ecovla_kernels::Device,
) -> Result<Box<dyn crate::model::Policy>, crate::error::EngineError>;

/// What an adapter tells users before they write a config for it.
#[derive(Debug, Clone, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct AdapterInfo {
    /// The config this adapter starts from, as TOML (what an absent key means for it).
    pub config_defaults: String,
    /// What it can load, one line each (checkpoint layouts, file kinds, the built-in demo).
    pub loads: Vec<String>,
}

/// One registered adapter.
#[derive(Clone)]
pub struct AdapterDescriptor {
    pub name: String,
    pub description: String,
    pub origin: AdapterOrigin,
    /// `None` for an entry that is only listed (a plugin not yet loaded).
    pub build: Option<PolicyFactory>,
}

impl std::fmt::Debug for AdapterDescriptor {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("AdapterDescriptor")
            .field("name", &self.name)
            .field("description", &self.description)
            .field("origin", &self.origin)
            .finish()
    }
}

impl PartialEq for AdapterDescriptor {
    fn eq(&self, other: &Self) -> bool {
        self.name == other.name
            && self.description == other.description
            && self.origin == other.origin
    }
}

#[derive(Debug, Error, PartialEq, Eq)]
pub enum RegistryError {
    #[error("unknown adapter `{name}`; known adapters: {}", known_list(.known))]
    Unknown { name: String, known: Vec<String> },
    #[error("adapter `{name}` is registered twice ({first} and {second})")]
    Duplicate {
        name: String,
        first: AdapterOrigin,
        second: AdapterOrigin,
    },
}

fn known_list(known: &[String]) -> String {
    if known.is_empty() {
        "none (this build has no adapters registered)".to_string()
    } else {
        known.join(", ")
    }
}

/// A descriptor with its [`AdapterInfo`]: what an adapter crate registers.
#[derive(Debug, Clone, PartialEq)]
pub struct AdapterEntry {
    pub descriptor: AdapterDescriptor,
    pub info: AdapterInfo,
}

impl From<AdapterDescriptor> for AdapterEntry {
    /// An entry without config defaults or load notes.
    fn from(descriptor: AdapterDescriptor) -> Self {
        Self {
            descriptor,
            info: AdapterInfo::default(),
        }
    }
}

/// Registered adapters, in registration order.
#[derive(Debug, Default)]
pub struct AdapterRegistry {
    adapters: Vec<AdapterEntry>,
}

impl AdapterRegistry {
    pub fn new() -> Self {
        Self::default()
    }

    /// Adds an adapter; names are unique across static adapters and plugins.
    /// A descriptor alone, or an [`AdapterEntry`] with its info.
    pub fn register(&mut self, adapter: impl Into<AdapterEntry>) -> Result<(), RegistryError> {
        let adapter = adapter.into();
        let d = &adapter.descriptor;
        if let Some(existing) = self.adapters.iter().find(|a| a.descriptor.name == d.name) {
            return Err(RegistryError::Duplicate {
                name: d.name.clone(),
                first: existing.descriptor.origin.clone(),
                second: d.origin.clone(),
            });
        }
        self.adapters.push(adapter);
        Ok(())
    }

    /// The adapter called `name`, or an error listing every known name.
    pub fn get(&self, name: &str) -> Result<&AdapterDescriptor, RegistryError> {
        self.entry(name).map(|e| &e.descriptor)
    }

    /// The entry (descriptor and info) called `name`, or an error listing every known name.
    pub fn entry(&self, name: &str) -> Result<&AdapterEntry, RegistryError> {
        self.adapters
            .iter()
            .find(|a| a.descriptor.name == name)
            .ok_or_else(|| RegistryError::Unknown {
                name: name.to_string(),
                known: self
                    .adapters
                    .iter()
                    .map(|a| a.descriptor.name.clone())
                    .collect(),
            })
    }

    pub fn iter(&self) -> impl Iterator<Item = &AdapterDescriptor> {
        self.adapters.iter().map(|a| &a.descriptor)
    }

    /// Every entry with its info, in registration order.
    pub fn entries(&self) -> impl Iterator<Item = &AdapterEntry> {
        self.adapters.iter()
    }

    pub fn len(&self) -> usize {
        self.adapters.len()
    }

    pub fn is_empty(&self) -> bool {
        self.adapters.is_empty()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn adapter(name: &str, origin: AdapterOrigin) -> AdapterDescriptor {
        AdapterDescriptor {
            name: name.into(),
            description: format!("{name} test adapter"),
            origin,
            build: None,
        }
    }

    #[test]
    fn lookup_finds_registered_adapters_in_order() {
        let mut r = AdapterRegistry::new();
        r.register(adapter("openvla-oft", AdapterOrigin::Static))
            .unwrap();
        r.register(adapter(
            "mine",
            AdapterOrigin::Plugin {
                path: "libmine.so".into(),
            },
        ))
        .unwrap();
        assert_eq!(r.len(), 2);
        assert_eq!(r.get("mine").unwrap().description, "mine test adapter");
        let names: Vec<_> = r.iter().map(|a| a.name.as_str()).collect();
        assert_eq!(names, ["openvla-oft", "mine"]);
    }

    #[test]
    fn unknown_name_lists_the_known_ones() {
        let mut r = AdapterRegistry::new();
        let err = r.get("pi05").unwrap_err();
        assert!(err.to_string().contains("none"), "{err}");
        r.register(adapter("openvla-oft", AdapterOrigin::Static))
            .unwrap();
        r.register(adapter("cogact", AdapterOrigin::Static))
            .unwrap();
        let err = r.get("pi0").unwrap_err();
        assert_eq!(
            err.to_string(),
            "unknown adapter `pi0`; known adapters: openvla-oft, cogact"
        );
    }

    #[test]
    fn duplicate_names_are_refused_naming_both_origins() {
        let mut r = AdapterRegistry::new();
        r.register(adapter("x", AdapterOrigin::Static)).unwrap();
        let err = r
            .register(adapter(
                "x",
                AdapterOrigin::Plugin {
                    path: "libx.so".into(),
                },
            ))
            .unwrap_err();
        assert_eq!(
            err.to_string(),
            "adapter `x` is registered twice (static and plugin libx.so)"
        );
        assert_eq!(r.len(), 1);
    }

    #[test]
    fn entries_carry_their_info_and_a_bare_descriptor_gets_none() {
        let mut r = AdapterRegistry::new();
        r.register(adapter("plain", AdapterOrigin::Static)).unwrap();
        r.register(AdapterEntry {
            descriptor: adapter("rich", AdapterOrigin::Static),
            info: AdapterInfo {
                config_defaults: "[model]\nadapter = \"rich\"\n".into(),
                loads: vec!["model.safetensors".into()],
            },
        })
        .unwrap();
        assert_eq!(r.entry("plain").unwrap().info, AdapterInfo::default());
        assert_eq!(r.entry("rich").unwrap().info.loads, ["model.safetensors"]);
        assert_eq!(r.entries().count(), 2);
        let err = r.entry("nope").unwrap_err().to_string();
        assert!(err.ends_with("plain, rich"), "{err}");
    }
}
