//! The MLP half of a decoder layer as a prunable block: gate/up → act ⊙ → down.
//!
//! Groups are intermediate channels: rows of `gate_proj` and `up_proj`, columns of
//! `down_proj` (`vla-architectures.md` §4.1, §4.3). The EAP energy is taken at the
//! down_proj input (the gated activations).

use std::sync::Arc;

use ecovla_kernels::cpu::{gated_mlp, gated_mlp_packed, Cpu, GateActivation, PackedWeight};
use ecovla_kernels::KernelError;

use crate::linear::{Linear, TransposedLinear};
use ecovla_checkpoint::{Checkpoint, CheckpointError};
use ecovla_core::eap::{BlockDescriptor, BlockKind, FinalWeightStats, GroupStructure};
use ecovla_core::model::{BlockPass, ModelError, PrunableBlock};

/// SwiGLU (Llama: SiLU) or GeGLU (Gemma: GELU-tanh) MLP over checkpoint weights.
#[derive(Clone)]
pub struct GatedMlpBlock {
    gate: Linear,
    up: Linear,
    /// Gate and up packed once for dense passes ([`GatedMlpBlock::prepack`]).
    gate_up_packed: Option<Arc<PackedWeight>>,
    down: TransposedLinear,
    activation: GateActivation,
    descriptor: BlockDescriptor,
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
    ) -> Result<Self, CheckpointError> {
        let gate = Linear::load(
            ckpt,
            &format!("{prefix}.gate_proj"),
            intermediate,
            hidden,
            false,
        )?;
        let up = Linear::load(
            ckpt,
            &format!("{prefix}.up_proj"),
            intermediate,
            hidden,
            false,
        )?;
        let down = TransposedLinear::load(
            ckpt,
            &format!("{prefix}.down_proj"),
            hidden,
            intermediate,
            false,
        )?;
        let stats = FinalWeightStats::from_in_out(&down.weight_t_f32(), intermediate, hidden);
        Ok(Self {
            gate,
            up,
            gate_up_packed: None,
            down,
            activation,
            descriptor: BlockDescriptor {
                layer,
                kind: BlockKind::Mlp,
                structure: GroupStructure::Channels {
                    channels: intermediate,
                },
                weight_stats: stats,
            },
        })
    }

    /// Packs gate/up and down once for `cpu`'s microkernel (see [`Linear::prepack`]):
    /// dense passes on a context of that ISA skip packing; pruned passes are unchanged.
    pub fn prepack(&mut self, cpu: &Cpu) -> Result<(), KernelError> {
        let packed = PackedWeight::pack_gated(cpu, self.gate.mat(), self.up.mat(), None)?;
        self.gate_up_packed = Some(Arc::new(packed));
        self.down.prepack(cpu)
    }

    /// `y[s × hidden] = down(act(h·gateᵀ) ⊙ (h·upᵀ))` on the pass's channels; `scratch`
    /// holds the gated activations afterwards.
    pub fn forward(
        &self,
        cpu: &Cpu,
        h: &[f32],
        s: usize,
        pass: BlockPass<'_>,
        scratch: &mut Vec<f32>,
        y: &mut [f32],
    ) -> Result<(), ModelError> {
        let err =
            |what: &str| ModelError::kernel(format!("layer{}.mlp.{what}", self.descriptor.layer));
        let (kept, energy) = pass.split();
        let c = kept.map_or(self.gate.out_features(), <[u32]>::len);
        scratch.resize(s * c, 0.0);
        match (&self.gate_up_packed, kept) {
            (Some(p), None) if p.isa() == cpu.isa() => {
                gated_mlp_packed(cpu, h, s, p, self.activation, scratch, energy)
            }
            _ => gated_mlp(
                cpu,
                h,
                s,
                self.gate.mat(),
                self.up.mat(),
                kept,
                self.activation,
                scratch,
                energy,
            ),
        }
        .map_err(err("gate_up"))?;
        self.down
            .forward(cpu, scratch, s, kept, y)
            .map_err(err("down_proj"))
    }
}

impl PrunableBlock for GatedMlpBlock {
    fn descriptor(&self) -> &BlockDescriptor {
        &self.descriptor
    }
}
