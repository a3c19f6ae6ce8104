//! Classifier-free guidance of an ε-predicting expert, as CogACT's DiT applies it
//! (`microsoft/CogACT: action_model/models.py`, `DiT.forward_with_cfg`; set up in
//! `vla/cogactvla.py`, `predict_action`, when `cfg_scale > 1`):
//!
//! ```text
//! ε = ε_u + s · (ε_c − ε_u)        (f32: a difference, a product, a sum)
//! ```
//!
//! with `s` the guidance scale as f32, `ε_c` the prediction conditioned on the cognition
//! feature and `ε_u` the one conditioned on the learned "unconditional" embedding.
//!
//! How an adapter runs it: the conditional and unconditional halves are ONE network call
//! over a batch of two sequences, the current sample twice, with the conditions
//! `[cond; uncond]` in that order; the network's output is the pair `[ε_c; ε_u]`
//! (`2·rows × cols`), and [`ClassifierFreeGuidance::combine_pair`] turns it into the one ε
//! the sampler steps with. Upstream keeps a batch of two samples, but both halves start
//! from the same noise and are stepped with the same ε, so they stay identical: one
//! trajectory is kept here (`rows × cols`), and it is the sample upstream returns for each
//! half. The network call itself is the adapter's business.

use ecovla_core::ModelError;
use ecovla_kernels::{ops, Device, View, ViewMut};

/// Classifier-free guidance with a fixed scale (see the module docs).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ClassifierFreeGuidance {
    scale: f32,
}

impl ClassifierFreeGuidance {
    /// Guidance of scale `scale` (CogACT's default `cfg_scale` is 1.5).
    pub fn new(scale: f32) -> Self {
        Self { scale }
    }

    pub fn scale(&self) -> f32 {
        self.scale
    }

    /// Whether guidance changes anything: CogACT runs the unconditional half only when
    /// `cfg_scale > 1` and otherwise calls the network once, conditioned.
    pub fn is_enabled(&self) -> bool {
        self.scale > 1.0
    }

    /// `out = uncond + scale · (cond − uncond)` ([`ops::cfg_combine`]).
    pub fn combine(
        &self,
        device: &Device,
        cond: View<'_>,
        uncond: View<'_>,
        out: ViewMut<'_>,
    ) -> Result<(), ModelError> {
        ops::cfg_combine(device, self.scale, cond, uncond, out)
            .map_err(ModelError::kernel("cfg.combine"))
    }

    /// [`ClassifierFreeGuidance::combine`] over the network's output for the batch of two
    /// sequences: `pair` is `[ε_c; ε_u]`, twice the rows of `out`.
    pub fn combine_pair(
        &self,
        device: &Device,
        pair: View<'_>,
        out: ViewMut<'_>,
    ) -> Result<(), ModelError> {
        let rows = out.row_count();
        if pair.row_count() != 2 * rows || pair.cols() != out.cols() {
            return Err(ModelError::Input {
                what: "guidance pair".into(),
                expected: format!(
                    "the conditional and unconditional predictions, {} × {}",
                    2 * rows,
                    out.cols()
                ),
                found: format!("{} × {}", pair.row_count(), pair.cols()),
            });
        }
        let cond = pair.rows(0..rows)?;
        let uncond = pair.rows(rows..2 * rows)?;
        self.combine(device, cond, uncond, out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use ecovla_kernels::Tensor;

    #[test]
    fn combine_pair_reads_the_conditional_half_first() {
        let dev = Device::cpu(Some(1));
        let guidance = ClassifierFreeGuidance::new(1.5);
        assert!(guidance.is_enabled());
        assert!(!ClassifierFreeGuidance::new(1.0).is_enabled());
        // cond rows then uncond rows, 2 × 2 each.
        let pair =
            Tensor::from_f32(vec![4, 2], &[3.0, 1.0, 0.0, 2.0, 1.0, 1.0, 2.0, -2.0]).unwrap();
        let mut out = Tensor::zeros(&dev, &[2, 2]).unwrap();
        guidance
            .combine_pair(&dev, pair.view(), out.view_mut())
            .unwrap();
        // 1 + 1.5·(3 − 1), 1 + 1.5·0, 2 + 1.5·(0 − 2), −2 + 1.5·(2 + 2)
        assert_eq!(out.to_f32_vec().unwrap(), [4.0, 1.0, -1.0, 4.0]);
    }

    #[test]
    fn combine_pair_needs_twice_the_rows() {
        let dev = Device::cpu(Some(1));
        let guidance = ClassifierFreeGuidance::new(1.5);
        let pair = Tensor::from_f32(vec![3, 2], &[0.0; 6]).unwrap();
        let mut out = Tensor::zeros(&dev, &[2, 2]).unwrap();
        let err = guidance
            .combine_pair(&dev, pair.view(), out.view_mut())
            .unwrap_err();
        assert_eq!(
            err.to_string(),
            "invalid input `guidance pair`: expected the conditional and unconditional \
             predictions, 4 × 2, found 3 × 2"
        );
    }
}
