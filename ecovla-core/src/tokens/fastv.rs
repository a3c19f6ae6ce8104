//! FastV's selection rule (the module docs of [`crate::tokens`] state it).

use crate::error::ModelError;

use super::{KeptTokens, KeyRows, Probe, VisualTokens};

/// `[tokens.fastv]`: drop the fraction `ratio` (R) of the visual tokens after layer `layer`
/// (K), ranked by the attention the last position gives them at layer K − 1.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FastV {
    pub layer: usize,
    pub ratio: f64,
}

impl FastV {
    /// That K names a layer of an LLM of `layers` layers with one before it: `1 ≤ K < L`.
    pub fn check_layer(&self, layers: usize) -> Result<(), ModelError> {
        if self.layer == 0 || self.layer >= layers {
            return Err(ModelError::Input {
                what: "tokens.fastv.layer".into(),
                expected: format!("1 ≤ K < {layers} (the LLM's layers)"),
                found: self.layer.to_string(),
            });
        }
        Ok(())
    }

    /// Visual tokens kept of `n`: `n − ⌊R·n⌋` (at least one while `n > 0`, as R < 1).
    pub fn keep_count(&self, n: usize) -> usize {
        n - ((self.ratio * n as f64).floor() as usize).min(n)
    }

    /// The kept positions for the received attention `received` (one value per position of
    /// the sequence): every non-visual position, and the `keep_count` visual ones with the
    /// largest received attention (ties: the earlier position), in position order.
    pub fn select(
        &self,
        visual: &VisualTokens,
        received: &[f32],
    ) -> Result<KeptTokens, ModelError> {
        let seq = received.len();
        visual.check_sequence(seq)?;
        if let Some(j) = received.iter().position(|a| !a.is_finite()) {
            return Err(ModelError::Input {
                what: "FastV received attention".into(),
                expected: "finite values".into(),
                found: format!("{} at position {j}", received[j]),
            });
        }
        let mut ranked: Vec<usize> = visual.cameras().iter().flat_map(Clone::clone).collect();
        let keep = self.keep_count(ranked.len());
        // Descending by score, ascending by position among equal scores.
        ranked.sort_by(|&a, &b| received[b].total_cmp(&received[a]).then(a.cmp(&b)));
        ranked.truncate(keep);
        ranked.sort_unstable();
        let mut next_visual = ranked.iter().copied().peekable();
        let positions = (0..seq)
            .filter(|&p| {
                if visual.contains(p) {
                    next_visual.next_if_eq(&p).is_some()
                } else {
                    true
                }
            })
            .collect();
        Ok(KeptTokens {
            seq,
            layer: self.layer,
            positions,
            visual: ranked,
            cameras: visual.cameras().to_vec(),
            earlier: Vec::new(),
            keys: KeyRows::Kept,
            probe: Probe::BeforeCut,
            stat_rows: Vec::new(),
        })
    }
}
