//! The MLP half of a decoder layer as a prunable block: gate/up → act ⊙ → down.
//!
//! Groups are intermediate channels: rows of `gate_proj` and `up_proj`, columns of
//! `down_proj` (`docs/pruning.md`). The EAP energy is taken at the down_proj input (the
//! gated activations).

use ecovla_checkpoint::Checkpoint;
use ecovla_core::eap::{BlockDescriptor, BlockId, BlockKind, FinalWeightStats, GroupStructure};
use ecovla_core::model::{BlockPass, Module, ModuleVisitor, PrunableBlock};
use ecovla_core::ModelError;
use ecovla_kernels::ops::{self, GateActivation};
use ecovla_kernels::{Device, GateUp, Role, Tensor, View, ViewMut};

use crate::linear::TransposedLinear;
use crate::param;

/// SwiGLU (Llama: SiLU) or GeGLU (Gemma: GELU-tanh) MLP over checkpoint weights.
#[derive(Clone, Debug)]
pub struct GatedMlpBlock {
    gate_up: GateUp,
    down: TransposedLinear,
    activation: GateActivation,
    channels: usize,
    descriptor: BlockDescriptor,
    id: Option<BlockId>,
}

impl GatedMlpBlock {
    /// Loads `{prefix}.{gate,up,down}_proj` (HF naming, no biases).
    pub fn load(
        ckpt: &Checkpoint,
        prefix: &str,
        layer: usize,
        hidden: usize,
        intermediate: usize,
        activation: GateActivation,
    ) -> Result<Self, ModelError> {
        let lin = |n: &str| {
            param::load(
                ckpt,
                &format!("{prefix}.{n}.weight"),
                &[intermediate, hidden],
                Role::Linear,
            )
        };
        let gate_up = GateUp::new(lin("gate_proj")?, lin("up_proj")?)
            .map_err(ModelError::kernel(format!("{prefix}.gate_proj/up_proj")))?;
        let down = TransposedLinear::load(
            ckpt,
            &format!("{prefix}.down_proj"),
            hidden,
            intermediate,
            false,
        )?;
        let stats = FinalWeightStats::from_in_out(&down.weight_t_f32()?, intermediate, hidden);
        Ok(Self {
            gate_up,
            down,
            activation,
            channels: intermediate,
            descriptor: BlockDescriptor {
                layer,
                kind: BlockKind::Mlp,
                structure: GroupStructure::Channels {
                    channels: intermediate,
                },
                weight_stats: stats,
            },
            id: None,
        })
    }

    /// `y[s × hidden] = down(act(h·gateᵀ) ⊙ (h·upᵀ))` on the pass's channels (`s` = rows
    /// of `h`); `scratch` holds the gated activations afterwards.
    pub fn forward(
        &self,
        device: &Device,
        h: View<'_>,
        pass: BlockPass<'_>,
        scratch: &mut Tensor,
        y: ViewMut<'_>,
    ) -> Result<(), ModelError> {
        let err =
            |what: &str| ModelError::kernel(format!("layer{}.mlp.{what}", self.descriptor.layer));
        let (kept, energy) = pass.split();
        let channels = kept.map(|k| k.channels());
        let c = channels.map_or(self.channels, |k| k.len());
        scratch.resize(device, &[h.row_count(), c])?;
        ops::gated_mlp(
            device,
            h,
            &self.gate_up,
            self.activation,
            channels,
            scratch.view_mut(),
            energy,
        )
        .map_err(err("gate_up"))?;
        self.down
            .forward(device, scratch.view(), channels, y)
            .map_err(err("down_proj"))
    }
}

impl PrunableBlock for GatedMlpBlock {
    fn descriptor(&self) -> &BlockDescriptor {
        &self.descriptor
    }

    fn id(&self) -> Option<BlockId> {
        self.id
    }

    fn set_id(&mut self, id: BlockId) {
        self.id = Some(id);
    }
}

impl Module for GatedMlpBlock {
    fn visit(&mut self, v: &mut dyn ModuleVisitor) -> Result<(), ModelError> {
        v.block(self)?;
        self.gate_up.visit(v)?;
        self.down.visit(v)
    }
}
