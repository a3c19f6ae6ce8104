/// The precision the CPU's GEMMs and fused gated MLPs multiply in; they accumulate in f32
/// either way. Attention, norms and activations always compute in f32.
///
/// `Bf16` rounds the activations (X) and the weights to bf16 (round to nearest even) and
/// multiplies pairs of depths with AVX-512-BF16's `vdpbf16ps`: twice the multiply-adds
/// of an f32 FMA per instruction and half the packed weight bytes. It needs a CPU that
/// reports `avx512f` and `avx512bf16` (Zen 4 and later, Cooper Lake, Sapphire Rapids and
/// later); elsewhere asking for it is an error, never a silent fallback to f32.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash)]
pub enum Compute {
    #[default]
    F32,
    Bf16,
}

impl Compute {
    pub const fn name(self) -> &'static str {
        match self {
            Compute::F32 => "f32",
            Compute::Bf16 => "bf16",
        }
    }

    /// The CPU features it needs that this CPU does not report (empty: it can run).
    pub fn missing_features(self) -> Vec<&'static str> {
        match self {
            Compute::F32 => Vec::new(),
            Compute::Bf16 => {
                let mut missing = Vec::new();
                #[cfg(target_arch = "x86_64")]
                for (name, present) in [
                    ("avx512f", std::arch::is_x86_feature_detected!("avx512f")),
                    (
                        "avx512bf16",
                        std::arch::is_x86_feature_detected!("avx512bf16"),
                    ),
                ] {
                    if !present {
                        missing.push(name);
                    }
                }
                #[cfg(not(target_arch = "x86_64"))]
                missing.extend(["avx512f", "avx512bf16"]);
                missing
            }
        }
    }

    /// Whether this CPU can run it.
    pub fn is_supported(self) -> bool {
        self.missing_features().is_empty()
    }

    /// Every precision this CPU can run, f32 first.
    pub fn available() -> Vec<Compute> {
        [Compute::F32, Compute::Bf16]
            .into_iter()
            .filter(|c| c.is_supported())
            .collect()
    }
}

impl std::fmt::Display for Compute {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}
