/// The SIMD instruction set a kernel runs with. Detected at run time; tests may force a
/// lower one to cover every path the machine has.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Isa {
    /// Plain Rust, auto-vectorized at the crate's baseline target features.
    Portable,
    /// x86-64 AVX2 with FMA (and F16C for f16 conversion).
    Avx2Fma,
    /// x86-64 AVX-512F.
    Avx512F,
}

impl Isa {
    /// The best instruction set this CPU supports: the highest of [`Isa::ALL`] none of whose
    /// [`features`](Self::features) is missing.
    pub fn detect() -> Isa {
        Isa::ALL
            .into_iter()
            .rev()
            .find(|isa| isa.features().iter().all(|f| feature_detected(f)))
            .unwrap_or(Isa::Portable)
    }

    /// Whether this CPU can run `self`.
    pub fn is_supported(self) -> bool {
        self <= Isa::detect()
    }

    /// The CPU features the kernels of `self` use; [`Isa::detect`] checks these.
    pub const fn features(self) -> &'static [&'static str] {
        match self {
            Isa::Portable => &[],
            Isa::Avx2Fma => &["avx2", "fma", "f16c"],
            Isa::Avx512F => &["avx512f"],
        }
    }

    /// The features of `self` this CPU does not report (empty where it runs). A CPU that
    /// is not x86-64 reports none of them.
    pub fn missing_features(self) -> Vec<&'static str> {
        self.features()
            .iter()
            .copied()
            .filter(|f| !feature_detected(f))
            .collect()
    }

    /// Every instruction set, lowest first.
    pub const ALL: [Isa; 3] = [Isa::Portable, Isa::Avx2Fma, Isa::Avx512F];

    /// The instruction set a setting names: its [`name`](Self::name), or the short forms
    /// `avx2` and `avx512`.
    pub fn from_name(name: &str) -> Option<Isa> {
        match name {
            "avx2" => Some(Isa::Avx2Fma),
            "avx512" => Some(Isa::Avx512F),
            _ => Isa::ALL.into_iter().find(|i| i.name() == name),
        }
    }

    /// Every instruction set this CPU can run, lowest first (for tests that force each).
    pub fn available() -> Vec<Isa> {
        Isa::ALL.into_iter().filter(|i| i.is_supported()).collect()
    }

    pub const fn name(self) -> &'static str {
        match self {
            Isa::Portable => "portable",
            Isa::Avx2Fma => "avx2+fma",
            Isa::Avx512F => "avx512f",
        }
    }
}

impl std::fmt::Display for Isa {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// Whether this CPU reports the x86 feature `name` (one of those [`Isa::features`] lists).
fn feature_detected(name: &str) -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        match name {
            "avx2" => std::arch::is_x86_feature_detected!("avx2"),
            "fma" => std::arch::is_x86_feature_detected!("fma"),
            "f16c" => std::arch::is_x86_feature_detected!("f16c"),
            "avx512f" => std::arch::is_x86_feature_detected!("avx512f"),
            _ => false,
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = name;
        false
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_and_short_forms_parse_back() {
        for isa in Isa::ALL {
            assert_eq!(Isa::from_name(isa.name()), Some(isa));
        }
        assert_eq!(Isa::from_name("avx2"), Some(Isa::Avx2Fma));
        assert_eq!(Isa::from_name("avx512"), Some(Isa::Avx512F));
        assert_eq!(Isa::from_name("sse4"), None);
        assert_eq!(Isa::from_name("AVX2"), None);
    }

    #[test]
    fn an_isa_runs_exactly_where_none_of_its_features_is_missing() {
        for isa in Isa::ALL {
            assert_eq!(
                isa.is_supported(),
                isa.missing_features().is_empty(),
                "{isa}: missing {:?}",
                isa.missing_features()
            );
        }
        assert!(Isa::Portable.missing_features().is_empty());
    }
}
