//! The TOML configuration as serde types (the README's Config section shows a whole file).
//!
//! One file picks the model and everything that changes its behaviour. Unknown keys and
//! out-of-range values are errors naming the key and the line ([`ConfigError`]). Relative
//! paths (`model.path`, `pruning.eap.calibration`, `pruning.wanda.calibration`,
//! `plugin.path`) are resolved against the directory of the config file, so a config works
//! from any working directory.

mod bounded;

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use thiserror::Error;

/// A whole config file.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct Config {
    pub model: ModelConfig,
    #[serde(default)]
    pub pruning: PruningConfig,
    #[serde(default)]
    pub orchestration: OrchestrationConfig,
    /// Visual-token reduction, composed with the channel pruning.
    #[serde(default, skip_serializing_if = "TokensConfig::is_default")]
    pub tokens: TokensConfig,
    /// Load the adapter from a shared library instead of the static registry.
    #[serde(default)]
    pub plugin: Option<PluginConfig>,
    /// `ecovla serve`: how requests map to observations, and the server's limits.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub serve: Option<ServeConfig>,
}

/// `[model]`: which adapter, which checkpoint, where it runs.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct ModelConfig {
    /// A registered adapter (`openvla-oft`, `pi05`, `cogact`) or a plugin's name.
    pub adapter: String,
    /// Checkpoint directory; absent: the adapter's built-in tiny demo model.
    #[serde(default)]
    pub path: Option<PathBuf>,
    /// Dataset-statistics key used to un-normalize actions (OpenVLA-OFT, π0.5 norm stats).
    #[serde(default)]
    pub unnorm_key: Option<String>,
    #[serde(default)]
    pub device: DeviceKind,
    /// The precision the CPU's GEMMs and gated MLPs multiply in (attention, norms and
    /// activations stay f32): `f32`, or `bf16` where the CPU has AVX-512-BF16 (an error
    /// elsewhere, and with `device = "wgpu"`).
    #[serde(default, skip_serializing_if = "ComputeKind::is_default")]
    pub compute: ComputeKind,
    /// The instruction set of the CPU kernels: `auto` (the best this CPU has), or one
    /// forced lower — `avx2` on an AVX-512 machine measures the AVX2 kernels, or avoids
    /// the AVX-512 clock drop of older Intel parts. A set the CPU lacks is an error naming
    /// the missing features.
    #[serde(default, skip_serializing_if = "IsaKind::is_default")]
    pub isa: IsaKind,
    /// `[model.wgpu]`: which GPU `device = "wgpu"` opens (ignored on the CPU).
    #[serde(default, skip_serializing_if = "WgpuConfig::is_default")]
    pub wgpu: WgpuConfig,
    /// Seeds every random number generator of the run (iterative experts, demo weights).
    #[serde(default, deserialize_with = "bounded::seed")]
    pub seed: u64,
    /// Kernel worker threads; 0 (the default) is one per logical CPU.
    #[serde(default, deserialize_with = "bounded::threads")]
    pub threads: usize,
    /// Sizes of the built-in random-weight model (used only without `path`); absent: the
    /// adapter's tiny demo sizes.
    #[serde(default)]
    pub demo: Option<DemoConfig>,
    /// A `tokenizer.json` for checkpoints that ship none (CogACT: the Llama-2 tokenizer).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tokenizer: Option<PathBuf>,
    /// Vision-tower weights for checkpoints saved without them (CogACT runs with a frozen
    /// vision backbone): a checkpoint file or directory holding `vision_backbone.*`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub vision_checkpoint: Option<PathBuf>,
    /// Classifier-free guidance scale of a diffusion expert (CogACT: default 1.5; 1 turns
    /// guidance off).
    #[serde(
        default,
        deserialize_with = "bounded::cfg_scale",
        skip_serializing_if = "Option::is_none"
    )]
    pub cfg_scale: Option<f64>,
    /// DDIM sampling steps of a diffusion expert (CogACT: default 10, at most 100).
    #[serde(
        default,
        deserialize_with = "bounded::ddim_steps",
        skip_serializing_if = "Option::is_none"
    )]
    pub ddim_steps: Option<usize>,
    /// `[model.ensemble]`: the adaptive action ensemble (CogACT).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ensemble: Option<EnsembleConfig>,
}

impl ModelConfig {
    /// The adapter-specific `[model]` keys that are set, by name.
    fn adapter_keys(&self) -> Vec<&'static str> {
        let set = [
            ("model.tokenizer", self.tokenizer.is_some()),
            ("model.vision_checkpoint", self.vision_checkpoint.is_some()),
            ("model.cfg_scale", self.cfg_scale.is_some()),
            ("model.ddim_steps", self.ddim_steps.is_some()),
            ("model.ensemble", self.ensemble.is_some()),
        ];
        set.into_iter()
            .filter(|(_, on)| *on)
            .map(|(k, _)| k)
            .collect()
    }

    /// Refuses an adapter-specific key that `adapter` does not read (`used`), so that a
    /// setting is never silently ignored.
    pub fn refuse_unused_keys(&self, adapter: &str, used: &[&str]) -> Result<(), ConfigError> {
        match self.adapter_keys().into_iter().find(|k| !used.contains(k)) {
            None => Ok(()),
            Some(key) => Err(ConfigError::UnusedKey {
                key: key.to_string(),
                adapter: adapter.to_string(),
            }),
        }
    }
}

/// `[model.ensemble]`: CogACT's adaptive action ensemble (`sim_cogact/adaptive_ensemble.py`):
/// the executed action is a cosine-weighted mean over the last `horizon` chunks' predictions
/// for the current step.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct EnsembleConfig {
    /// Off: every step returns the whole predicted chunk.
    #[serde(default = "defaults::enabled")]
    pub enabled: bool,
    /// Chunks kept (upstream: 7 for WidowX/Bridge, 2 for the Google robot); absent: chosen
    /// by the `unnorm_key` as the deploy scripts do.
    #[serde(default, deserialize_with = "bounded::positive_opt")]
    pub horizon: Option<usize>,
    /// α of the weights `exp(α · cos)` (upstream 0.1).
    #[serde(
        default = "defaults::ensemble_alpha",
        deserialize_with = "bounded::ensemble_alpha"
    )]
    pub alpha: f64,
}

/// `[model.demo]`: the sizes of a built-in random-weight model, per transformer stack.
/// Which stacks an adapter has (and whether it reads `vision` for each of its towers) is
/// the adapter's to document.
#[derive(Debug, Clone, PartialEq, Eq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct DemoConfig {
    /// The LLM backbone.
    pub llm: Option<TransformerSize>,
    /// The vision tower(s).
    pub vision: Option<TransformerSize>,
    /// An iterative action expert's transformer (π0.5's Gemma expert, CogACT's DiT).
    pub expert: Option<TransformerSize>,
    /// The robot's state dimension (e.g. 14 for ALOHA), where the model reads a state.
    #[serde(default, deserialize_with = "bounded::positive_opt")]
    pub state_dim: Option<usize>,
    /// The robot's action dimension (e.g. 14 for ALOHA).
    #[serde(default, deserialize_with = "bounded::positive_opt")]
    pub action_dim: Option<usize>,
    /// Actions per chunk.
    #[serde(default, deserialize_with = "bounded::positive_opt")]
    pub chunk: Option<usize>,
}

/// The dimensions of one transformer stack.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct TransformerSize {
    #[serde(deserialize_with = "bounded::positive")]
    pub hidden: usize,
    #[serde(deserialize_with = "bounded::positive")]
    pub layers: usize,
    #[serde(deserialize_with = "bounded::positive")]
    pub heads: usize,
    /// Key/value heads (default: `heads`, MHA).
    #[serde(default, deserialize_with = "bounded::positive_opt")]
    pub kv_heads: Option<usize>,
    /// Per-head width (default: `hidden / heads`).
    #[serde(default, deserialize_with = "bounded::positive_opt")]
    pub head_dim: Option<usize>,
    /// The MLP's inner width.
    #[serde(deserialize_with = "bounded::positive")]
    pub intermediate: usize,
}

impl TransformerSize {
    pub fn kv_heads(&self) -> usize {
        self.kv_heads.unwrap_or(self.heads)
    }

    pub fn head_dim(&self) -> usize {
        self.head_dim.unwrap_or(self.hidden / self.heads)
    }
}

/// Where the kernels run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum DeviceKind {
    /// The CPU: SIMD kernels on `threads` workers.
    #[default]
    Cpu,
    /// A GPU through wgpu (Vulkan, Metal, DX12), chosen by `[model.wgpu]`.
    Wgpu,
}

/// `[model] compute`: see [`ecovla_kernels::Compute`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum ComputeKind {
    #[default]
    F32,
    /// bf16 operands, f32 accumulation (`vdpbf16ps`).
    Bf16,
}

impl ComputeKind {
    fn is_default(&self) -> bool {
        *self == ComputeKind::default()
    }

    pub fn kernels(self) -> ecovla_kernels::Compute {
        match self {
            ComputeKind::F32 => ecovla_kernels::Compute::F32,
            ComputeKind::Bf16 => ecovla_kernels::Compute::Bf16,
        }
    }
}

/// `[model] isa`: see [`ecovla_kernels::Isa`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum IsaKind {
    /// The best instruction set this CPU has.
    #[default]
    Auto,
    Avx512f,
    /// AVX2 with FMA and F16C.
    Avx2,
    /// Plain Rust at the build's baseline target features.
    Portable,
}

impl IsaKind {
    fn is_default(&self) -> bool {
        *self == IsaKind::default()
    }

    /// The setting that forces `isa`.
    pub fn forcing(isa: ecovla_kernels::Isa) -> IsaKind {
        match isa {
            ecovla_kernels::Isa::Avx512F => IsaKind::Avx512f,
            ecovla_kernels::Isa::Avx2Fma => IsaKind::Avx2,
            ecovla_kernels::Isa::Portable => IsaKind::Portable,
        }
    }

    /// Its value in the TOML.
    pub fn name(self) -> &'static str {
        match self {
            IsaKind::Auto => "auto",
            IsaKind::Avx512f => "avx512f",
            IsaKind::Avx2 => "avx2",
            IsaKind::Portable => "portable",
        }
    }

    /// The forced instruction set (`None`: detect it).
    pub fn kernels(self) -> Option<ecovla_kernels::Isa> {
        match self {
            IsaKind::Auto => None,
            IsaKind::Avx512f => Some(ecovla_kernels::Isa::Avx512F),
            IsaKind::Avx2 => Some(ecovla_kernels::Isa::Avx2Fma),
            IsaKind::Portable => Some(ecovla_kernels::Isa::Portable),
        }
    }
}

/// `[model.wgpu]`: which adapter `device = "wgpu"` opens. (`[model] adapter` already names
/// the model's architecture adapter, hence the table.)
#[derive(Debug, Clone, PartialEq, Eq, Default, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct WgpuConfig {
    /// Only adapters whose name contains this (case-insensitive), e.g. `"RTX 4090"`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub adapter: Option<String>,
    /// Which power class to prefer among the matches.
    #[serde(default)]
    pub power: GpuPower,
}

impl WgpuConfig {
    fn is_default(&self) -> bool {
        *self == WgpuConfig::default()
    }
}

/// `[model.wgpu] power`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum GpuPower {
    /// A discrete GPU first.
    #[default]
    High,
    /// An integrated GPU first.
    Low,
}

impl ModelConfig {
    /// Opens the device `[model]` asks for: the CPU with `threads` workers on the kernels
    /// of `isa`, computing in `compute`, or the GPU `[model.wgpu]` selects (an error that
    /// lists the adapters found when none matches). An instruction set or compute the
    /// device cannot run is an error naming what is missing.
    pub fn open_device(&self) -> Result<ecovla_kernels::Device, ecovla_kernels::KernelError> {
        use ecovla_kernels::cpu::Cpu;
        use ecovla_kernels::KernelError;
        let compute = self.compute.kernels();
        match self.device {
            DeviceKind::Cpu => {
                let threads = (self.threads > 0).then_some(self.threads);
                let cpu = Cpu::open(self.isa.kernels(), threads)?;
                Ok(ecovla_kernels::Device::from_cpu(cpu.with_compute(compute)?))
            }
            DeviceKind::Wgpu if self.isa != IsaKind::Auto => Err(KernelError::UnsupportedIsa {
                isa: self.isa.kernels().expect("not auto"),
                reason: "is a CPU setting; the wgpu kernels run on the GPU".into(),
            }),
            DeviceKind::Wgpu if compute != ecovla_kernels::Compute::F32 => {
                Err(KernelError::UnsupportedCompute {
                    compute,
                    reason: "is a CPU setting (AVX-512-BF16); the wgpu kernels multiply in f32"
                        .into(),
                })
            }
            DeviceKind::Wgpu => {
                use ecovla_kernels::wgpu::{AdapterRequest, PowerPreference};
                ecovla_kernels::Device::wgpu(&AdapterRequest {
                    name_contains: self.wgpu.adapter.clone(),
                    power: match self.wgpu.power {
                        GpuPower::High => PowerPreference::High,
                        GpuPower::Low => PowerPreference::Low,
                    },
                })
            }
        }
    }
}

/// `[pruning]`: the method and the amount.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct PruningConfig {
    #[serde(default)]
    pub method: PruningMethod,
    /// Fraction r of MLP channels and of query heads removed in each pruned layer, [0, 1).
    #[serde(default = "defaults::ratio", deserialize_with = "bounded::ratio")]
    pub ratio: f64,
    /// Layers that are never pruned (sorted, distinct).
    #[serde(default, deserialize_with = "bounded::skip_layers")]
    pub skip_layers: Vec<usize>,
    /// The kept MLP channel count is rounded up to a multiple of this (≥ 1).
    #[serde(
        default = "defaults::channel_multiple",
        deserialize_with = "bounded::channel_multiple"
    )]
    pub channel_multiple: usize,
    #[serde(default)]
    pub eap: EapConfig,
    #[serde(default)]
    pub wanda: WandaConfig,
}

impl Default for PruningConfig {
    fn default() -> Self {
        Self {
            method: PruningMethod::default(),
            ratio: defaults::ratio(),
            skip_layers: Vec::new(),
            channel_multiple: defaults::channel_multiple(),
            eap: EapConfig::default(),
            wanda: WandaConfig::default(),
        }
    }
}

/// Which pruning runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum PruningMethod {
    /// Dense every step.
    #[default]
    None,
    /// Environment-aware Adaptive Pruning (`docs/pruning.md`).
    Eap,
    /// Wanda-sp structured scores from calibration, one fixed pattern.
    Wanda,
}

impl PruningMethod {
    pub const fn name(self) -> &'static str {
        match self {
            PruningMethod::None => "none",
            PruningMethod::Eap => "eap",
            PruningMethod::Wanda => "wanda",
        }
    }
}

/// `[pruning.eap]`: trigger and temporal-consistency parameters (`docs/pruning.md`).
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct EapConfig {
    /// p, in percent: the trigger fires when s_t is below the p-th percentile of the window.
    #[serde(
        default = "defaults::sensitivity",
        deserialize_with = "bounded::sensitivity"
    )]
    pub sensitivity: f64,
    /// T: how many past similarities the window holds (≥ 2).
    #[serde(default = "defaults::window", deserialize_with = "bounded::window")]
    pub window: usize,
    /// α: weight of the history in the fused feature, [0, 1).
    #[serde(default = "defaults::inertia", deserialize_with = "bounded::inertia")]
    pub inertia: f64,
    /// λ: momentum of the history update, [0, 1).
    #[serde(default = "defaults::momentum", deserialize_with = "bounded::momentum")]
    pub momentum: f64,
    /// E^(0) per block, written by `ecovla calibrate`; absent: the first dense step's ε.
    #[serde(default)]
    pub calibration: Option<PathBuf>,
}

impl Default for EapConfig {
    fn default() -> Self {
        Self {
            sensitivity: defaults::sensitivity(),
            window: defaults::window(),
            inertia: defaults::inertia(),
            momentum: defaults::momentum(),
            calibration: None,
        }
    }
}

/// `[pruning.wanda]`: the static baseline.
#[derive(Debug, Clone, PartialEq, Default, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct WandaConfig {
    /// Calibration statistics written by `ecovla calibrate`; absent: the first (dense) step
    /// is the calibration.
    #[serde(default)]
    pub calibration: Option<PathBuf>,
}

/// `[tokens]`: visual-token reduction (`docs/pruning.md#visual-token-reduction-tokens`), which
/// composes with any `[pruning]` method.
#[derive(Debug, Clone, PartialEq, Default, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct TokensConfig {
    #[serde(default)]
    pub method: TokenMethodName,
    #[serde(default)]
    pub fastv: FastVConfig,
    #[serde(default, rename = "vla-cache")]
    pub vla_cache: VlaCacheConfig,
}

impl TokensConfig {
    fn is_default(&self) -> bool {
        *self == Self::default()
    }
}

/// Which token reduction runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum TokenMethodName {
    /// Every layer runs on every token.
    #[default]
    None,
    /// FastV: drop the least-attended visual tokens after layer K.
    Fastv,
    /// VLA-Cache: reuse last step's keys and values of static, task-irrelevant tokens.
    #[serde(rename = "vla-cache")]
    VlaCache,
}

/// `[tokens.vla-cache]`: VLA-Cache's thresholds and layers (the original's defaults are for
/// a 32-layer Llama-2; locations and the attention layer are checked against the LLM when
/// the model is loaded).
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct VlaCacheConfig {
    /// τ ∈ [0, 1]: a patch is static when its pixels' cosine similarity to the last frame is ≥ τ.
    #[serde(
        default = "defaults::vla_cache_similarity",
        deserialize_with = "bounded::vla_cache_similarity"
    )]
    pub similarity: f64,
    /// Static patches kept per camera (≥ 1).
    #[serde(
        default = "defaults::vla_cache_static_top_k",
        deserialize_with = "bounded::vla_cache_static_top_k"
    )]
    pub static_top_k: usize,
    /// Most-attended visual tokens per camera that are never reused.
    #[serde(default = "defaults::vla_cache_relevant_top_k")]
    pub relevant_top_k: usize,
    /// The layer whose text→vision attention ranks relevance.
    #[serde(default = "defaults::vla_cache_attention_layer")]
    pub attention_layer: usize,
    /// Layers at which reusable tokens leave the residual stream, ascending.
    #[serde(default = "defaults::vla_cache_locations")]
    pub locations: Vec<usize>,
    /// γ ∈ [0, 1]: the share of a rise in the reuse proportion between layers that is kept.
    #[serde(
        default = "defaults::vla_cache_growth",
        deserialize_with = "bounded::vla_cache_growth"
    )]
    pub growth: f64,
}

impl Default for VlaCacheConfig {
    fn default() -> Self {
        Self {
            similarity: defaults::vla_cache_similarity(),
            static_top_k: defaults::vla_cache_static_top_k(),
            relevant_top_k: defaults::vla_cache_relevant_top_k(),
            attention_layer: defaults::vla_cache_attention_layer(),
            locations: defaults::vla_cache_locations(),
            growth: defaults::vla_cache_growth(),
        }
    }
}

/// `[tokens.fastv]`: FastV's K and R (the original's `fast_v_agg_layer` and the pruned
/// share of `fast_v_image_token_length`).
#[derive(Debug, Clone, Copy, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct FastVConfig {
    /// K ≥ 1: layers `K…` run on the kept tokens (K below the LLM's layer count, checked
    /// when the model is loaded).
    #[serde(
        default = "defaults::fastv_layer",
        deserialize_with = "bounded::fastv_layer"
    )]
    pub layer: usize,
    /// R ∈ [0, 1): the fraction of the visual tokens dropped.
    #[serde(
        default = "defaults::fastv_ratio",
        deserialize_with = "bounded::fastv_ratio"
    )]
    pub ratio: f64,
}

impl Default for FastVConfig {
    fn default() -> Self {
        Self {
            layer: defaults::fastv_layer(),
            ratio: defaults::fastv_ratio(),
        }
    }
}

/// `[orchestration]`: how pruning work is scheduled against inference
/// (`docs/pruning.md#interleaved-inference-orchestration-orchestration`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct OrchestrationConfig {
    #[serde(default)]
    pub mode: OrchestrationMode,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum OrchestrationMode {
    /// Pruning work overlaps the action-expert stage on its own worker (I²O).
    #[default]
    Interleaved,
    /// Pruning work runs serially after the step.
    Sync,
}

/// `[plugin]`: a shared library exporting an adapter.
#[derive(Debug, Clone, PartialEq, Eq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct PluginConfig {
    pub path: PathBuf,
}

/// `[serve]`: the openpi-protocol server (`ecovla serve`). The request keys come from a
/// preset of the keys openpi's example clients send, overridden field by field.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct ServeConfig {
    #[serde(default)]
    pub preset: ServePreset,
    /// Request keys of the camera images, in the adapter's camera order (`a.b` reads key `b`
    /// of the map under `a`); the model reads the first as many as it has cameras.
    #[serde(default)]
    pub images: Option<Vec<String>>,
    /// Request keys whose arrays are concatenated into the state vector.
    #[serde(default)]
    pub state: Option<Vec<String>>,
    /// Request key of the instruction.
    #[serde(default)]
    pub prompt: Option<String>,
    /// The instruction when a request has none (openpi's `serve_policy.py --default_prompt`;
    /// its ALOHA simulation client sends no prompt).
    #[serde(default)]
    pub default_prompt: Option<String>,
    /// The largest request accepted, in MiB (openpi's server has no limit).
    #[serde(
        default = "defaults::max_message_mib",
        deserialize_with = "bounded::max_message_mib"
    )]
    pub max_message_mib: usize,
    /// Inferences that run at once; the clients beyond it wait their turn (their sockets
    /// keep answering meanwhile).
    #[serde(
        default = "defaults::concurrent_inferences",
        deserialize_with = "bounded::concurrent_inferences"
    )]
    pub concurrent_inferences: usize,
    /// Test knob: seconds added to every inference (the keepalive test slows one past the
    /// client's 40 s ping window).
    #[serde(default, deserialize_with = "bounded::test_inference_delay_s")]
    pub test_inference_delay_s: f64,
}

impl Default for ServeConfig {
    fn default() -> Self {
        Self {
            preset: ServePreset::default(),
            images: None,
            state: None,
            prompt: None,
            default_prompt: None,
            max_message_mib: defaults::max_message_mib(),
            concurrent_inferences: defaults::concurrent_inferences(),
            test_inference_delay_s: 0.0,
        }
    }
}

/// The request keys of openpi's example clients.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum ServePreset {
    /// `examples/libero`: `observation/image`, `observation/wrist_image`,
    /// `observation/state`, `prompt`.
    #[default]
    Libero,
    /// `examples/aloha_*`: `images.cam_high`, `images.cam_left_wrist`,
    /// `images.cam_right_wrist` (π0.5's base, left and right wrist slots, as openpi's
    /// `AlohaInputs` maps them; `cam_low` is not read), `state`, `prompt`.
    Aloha,
    /// `examples/droid`: `observation/exterior_image_1_left`, `observation/wrist_image_left`,
    /// state from `observation/joint_position` + `observation/gripper_position`, `prompt`.
    Droid,
}

impl ServePreset {
    pub const fn name(self) -> &'static str {
        match self {
            ServePreset::Libero => "libero",
            ServePreset::Aloha => "aloha",
            ServePreset::Droid => "droid",
        }
    }

    /// (image keys, state keys, prompt key).
    pub fn keys(
        self,
    ) -> (
        &'static [&'static str],
        &'static [&'static str],
        &'static str,
    ) {
        match self {
            ServePreset::Libero => (
                &["observation/image", "observation/wrist_image"],
                &["observation/state"],
                "prompt",
            ),
            ServePreset::Aloha => (
                &[
                    "images.cam_high",
                    "images.cam_left_wrist",
                    "images.cam_right_wrist",
                ],
                &["state"],
                "prompt",
            ),
            ServePreset::Droid => (
                &[
                    "observation/exterior_image_1_left",
                    "observation/wrist_image_left",
                ],
                &["observation/joint_position", "observation/gripper_position"],
                "prompt",
            ),
        }
    }
}

impl ServeConfig {
    /// The image keys in effect.
    pub fn image_keys(&self) -> Vec<String> {
        self.images
            .clone()
            .unwrap_or_else(|| self.preset.keys().0.iter().map(|s| s.to_string()).collect())
    }

    /// The state keys in effect.
    pub fn state_keys(&self) -> Vec<String> {
        self.state
            .clone()
            .unwrap_or_else(|| self.preset.keys().1.iter().map(|s| s.to_string()).collect())
    }

    /// The prompt key in effect.
    pub fn prompt_key(&self) -> String {
        self.prompt
            .clone()
            .unwrap_or_else(|| self.preset.keys().2.to_string())
    }
}

mod defaults {
    pub fn max_message_mib() -> usize {
        64
    }
    pub fn concurrent_inferences() -> usize {
        1
    }
    pub fn ratio() -> f64 {
        0.25
    }
    pub fn channel_multiple() -> usize {
        1
    }
    /// The paper's setting for OpenVLA-OFT and CogACT (App. implementation details).
    pub fn sensitivity() -> f64 {
        5.0
    }
    pub fn window() -> usize {
        32
    }
    /// The paper's α for most suites.
    pub fn inertia() -> f64 {
        0.7
    }
    pub fn momentum() -> f64 {
        0.99
    }
    pub fn enabled() -> bool {
        true
    }
    /// FastV's K (its scripts' and the EcoVLA paper's setting).
    pub fn fastv_layer() -> usize {
        2
    }
    /// FastV's R as the EcoVLA paper combines it ("FastV with a 50% pruning ratio").
    pub fn fastv_ratio() -> f64 {
        0.5
    }
    /// VLA-Cache's OpenVLA-OFT settings (`find_static_patches`, `task_relevant_selection`,
    /// `get_layer_mask_schedule` and the fork's `pruning_loc`).
    pub fn vla_cache_similarity() -> f64 {
        0.996
    }
    pub fn vla_cache_static_top_k() -> usize {
        150
    }
    pub fn vla_cache_relevant_top_k() -> usize {
        100
    }
    pub fn vla_cache_attention_layer() -> usize {
        15
    }
    pub fn vla_cache_locations() -> Vec<usize> {
        vec![2, 6, 9, 11]
    }
    pub fn vla_cache_growth() -> f64 {
        0.55
    }
    /// `adaptive_ensemble_alpha` of CogACT's SIMPLER policy.
    pub fn ensemble_alpha() -> f64 {
        0.1
    }
}

/// A config file could not be read or is not a valid config.
#[derive(Debug, Error)]
pub enum ConfigError {
    #[error("cannot read config file {path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// Bad TOML syntax, an unknown key, a wrong type or an out-of-range value.
    #[error("{path}:{line}:{column}: {message}")]
    Invalid {
        path: PathBuf,
        line: usize,
        column: usize,
        message: String,
    },
    /// An adapter-specific `[model]` key set for an adapter that does not read it.
    #[error("`{key}` is not used by adapter `{adapter}`; remove it (it would be ignored)")]
    UnusedKey { key: String, adapter: String },
}

impl Config {
    /// Reads and validates a config file; relative paths resolve against its directory.
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        let mut cfg = Self::parse(&text, path)?;
        let base = path.parent().unwrap_or(Path::new(""));
        cfg.resolve_paths(base);
        Ok(cfg)
    }

    /// Parses config text; `origin` names it in errors. Paths are left as written.
    pub fn parse(text: &str, origin: &Path) -> Result<Self, ConfigError> {
        toml::from_str(text).map_err(|e| {
            let (line, column) = e
                .span()
                .map(|s| line_column(text, s.start))
                .unwrap_or((1, 1));
            ConfigError::Invalid {
                path: origin.to_path_buf(),
                line,
                column,
                message: e.message().trim().to_string(),
            }
        })
    }

    fn resolve_paths(&mut self, base: &Path) {
        let paths = [
            self.model.path.as_mut(),
            self.model.tokenizer.as_mut(),
            self.model.vision_checkpoint.as_mut(),
            self.pruning.eap.calibration.as_mut(),
            self.pruning.wanda.calibration.as_mut(),
            self.plugin.as_mut().map(|p| &mut p.path),
        ];
        for p in paths.into_iter().flatten() {
            if p.is_relative() {
                *p = base.join(&*p);
            }
        }
    }
}

/// 1-based line and column (in characters) of a byte offset.
fn line_column(text: &str, offset: usize) -> (usize, usize) {
    let before = &text[..offset.min(text.len())];
    let line = before.matches('\n').count() + 1;
    let line_start = before.rfind('\n').map_or(0, |i| i + 1);
    (line, before[line_start..].chars().count() + 1)
}

#[cfg(test)]
mod tests;
