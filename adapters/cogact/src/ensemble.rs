//! CogACT's adaptive action ensemble (`microsoft/CogACT: sim_cogact/adaptive_ensemble.py`,
//! used by `sim_cogact/cogact_policy.py` and `scripts/deploy.py`). The policy is queried
//! every control step and only ONE action is executed: with the last K chunks kept (the
//! newest last), the chunk predicted k steps ago contributes its action at offset k, and
//!
//! ```text
//! cos_k = ⟨a_k, a_0⟩ / (‖a_k‖·‖a_0‖ + 1e-7)      a_0: the newest chunk's first action
//! w_k   = exp(α·cos_k) / Σ_j exp(α·cos_j)
//! a     = Σ_k w_k · a_k
//! ```
//!
//! on the un-normalized actions, in f64 (numpy). The same weights applied to the
//! normalized actions give the model-space action the executed one came from (the
//! un-normalization is affine per dimension and the weights sum to 1).

use std::collections::VecDeque;

use ecovla_core::model::ActionChunk;

/// The ensemble over one episode (cleared by [`AdaptiveEnsemble::reset`]).
#[derive(Debug, Clone)]
pub struct AdaptiveEnsemble {
    horizon: usize,
    alpha: f64,
    history: VecDeque<ActionChunk>,
}

impl AdaptiveEnsemble {
    /// Keeps `horizon` (≥ 1) chunks; weights `exp(alpha · cos)`.
    pub fn new(horizon: usize, alpha: f64) -> Self {
        Self {
            horizon: horizon.max(1),
            alpha,
            history: VecDeque::with_capacity(horizon),
        }
    }

    pub fn horizon(&self) -> usize {
        self.horizon
    }

    pub fn alpha(&self) -> f64 {
        self.alpha
    }

    /// Forgets the episode.
    pub fn reset(&mut self) {
        self.history.clear();
    }

    /// Adds the newest chunk (at least `horizon` actions long, checked when the ensemble is
    /// configured) and returns the one action to execute, with its normalized counterpart,
    /// as a chunk of one.
    pub fn push(&mut self, chunk: ActionChunk) -> ActionChunk {
        if self.history.len() == self.horizon {
            self.history.pop_front();
        }
        let dim = chunk.dim;
        self.history.push_back(chunk);
        let n = self.history.len();
        // preds[i]: the i-th kept chunk (oldest first) at offset n−1−i, as f64.
        let preds = |normalized: bool| -> Vec<Vec<f64>> {
            self.history
                .iter()
                .enumerate()
                .map(|(i, c)| {
                    let src = if normalized {
                        &c.normalized
                    } else {
                        &c.actions
                    };
                    let k = n - 1 - i;
                    src[k * dim..(k + 1) * dim]
                        .iter()
                        .map(|&v| v as f64)
                        .collect()
                })
                .collect()
        };
        let (actions, normalized) = (preds(false), preds(true));
        let reference = &actions[n - 1];
        let norm = |v: &[f64]| v.iter().map(|x| x * x).sum::<f64>().sqrt();
        let ref_norm = norm(reference);
        let weights: Vec<f64> = actions
            .iter()
            .map(|p| {
                let dot: f64 = p.iter().zip(reference).map(|(a, b)| a * b).sum();
                (self.alpha * (dot / (norm(p) * ref_norm + 1e-7))).exp()
            })
            .collect();
        let total: f64 = weights.iter().sum();
        let combine = |preds: &[Vec<f64>]| -> Vec<f32> {
            let mut out = vec![0.0f64; dim];
            for (p, w) in preds.iter().zip(&weights) {
                for (o, v) in out.iter_mut().zip(p) {
                    *o += (w / total) * v;
                }
            }
            out.into_iter().map(|v| v as f32).collect()
        };
        ActionChunk {
            horizon: 1,
            dim,
            actions: combine(&actions),
            normalized: combine(&normalized),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn chunk(actions: &[[f32; 2]]) -> ActionChunk {
        let flat: Vec<f32> = actions.iter().flatten().copied().collect();
        ActionChunk {
            horizon: actions.len(),
            dim: 2,
            actions: flat.clone(),
            normalized: flat,
        }
    }

    #[test]
    fn first_step_returns_the_first_action() {
        let mut e = AdaptiveEnsemble::new(3, 0.1);
        let out = e.push(chunk(&[[1.0, 2.0], [3.0, 4.0], [5.0, 6.0]]));
        assert_eq!((out.horizon, out.actions.clone()), (1, vec![1.0, 2.0]));
    }

    #[test]
    fn weights_follow_the_cosine_to_the_newest_first_action() {
        // Step 2: the old chunk's action at offset 1 is (0, 1), the new chunk's first (1, 0):
        // cos = 0 and 1, weights ∝ exp(0), exp(α).
        let alpha = 0.5;
        let mut e = AdaptiveEnsemble::new(2, alpha);
        e.push(chunk(&[[9.0, 9.0], [0.0, 1.0]]));
        let out = e.push(chunk(&[[1.0, 0.0], [7.0, 7.0]]));
        let (w_old, w_new) = (1.0, alpha.exp());
        let s = w_old + w_new;
        let want = [(w_new / s) as f32, (w_old / s) as f32];
        assert!((out.actions[0] - want[0]).abs() < 1e-6 && (out.actions[1] - want[1]).abs() < 1e-6);
        // The window slides: a third chunk drops the first.
        let out = e.push(chunk(&[[0.0, 2.0], [5.0, 5.0]]));
        // old = (7, 7) (second chunk at offset 1), new = (0, 2).
        let c = 14.0 / (98f64.sqrt() * 2.0 + 1e-7);
        let (wo, wn) = ((alpha * c).exp(), alpha.exp());
        let x = (wo * 7.0) / (wo + wn);
        assert!((out.actions[0] as f64 - x).abs() < 1e-6);
        e.reset();
        assert_eq!(
            e.push(chunk(&[[3.0, 3.0], [0.0, 0.0]])).actions,
            vec![3.0, 3.0]
        );
    }
}
