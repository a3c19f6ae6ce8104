//! The temporal-context-conditioned sparsity trigger (`docs/pruning.md#the-trigger-eaptriggerrs`).
//!
//! `s_t` is the mean token-wise cosine similarity of the vision features at `t` and `t−1`.
//! The window `H_t = {s_{t−T}, …, s_{t−1}}` holds the last `T` similarities *before* `s_t`;
//! the trigger fires iff `s_t < Quantile(H_t, p/100)`.
//!
//! Start-up, decided here:
//! - step 0 has no previous frame: it always runs dense and initializes the pattern
//!   ([`TriggerDecision::Initial`]); nothing enters the window;
//! - step 1 has a similarity but an empty window: no quantile exists, so it does not fire
//!   (the pattern from step 0 is one frame old); `s_1` enters the window;
//! - while the window holds fewer than `T` values, the quantile is taken over the values it
//!   holds (with one value, the trigger fires iff `s_t` is below it); once full, the oldest
//!   value leaves as each new one enters.
//!
//! A NaN similarity (an all-zero frame compared with itself) fires the trigger — an
//! unreadable camera is not evidence of a stable scene — and does not enter the window.

use super::quantile::quantile_sorted;

/// What the trigger decided for one step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum TriggerDecision {
    /// Step 0: dense, initializes the pattern.
    Initial,
    /// A step with a similarity; `threshold` is `None` while the window is empty.
    Evaluated {
        similarity: f64,
        threshold: Option<f64>,
        triggered: bool,
    },
}

impl TriggerDecision {
    /// Whether this step runs dense and recomputes the pattern.
    pub fn triggered(&self) -> bool {
        match *self {
            TriggerDecision::Initial => true,
            TriggerDecision::Evaluated { triggered, .. } => triggered,
        }
    }

    pub fn similarity(&self) -> Option<f64> {
        match *self {
            TriggerDecision::Initial => None,
            TriggerDecision::Evaluated { similarity, .. } => Some(similarity),
        }
    }

    pub fn threshold(&self) -> Option<f64> {
        match *self {
            TriggerDecision::Initial => None,
            TriggerDecision::Evaluated { threshold, .. } => threshold,
        }
    }
}

/// The sliding window of similarities and the quantile rule. Allocates only at
/// construction: the ring and the sort scratch hold `window` values each.
#[derive(Debug, Clone)]
pub struct SimilarityTrigger {
    quantile: f64,
    capacity: usize,
    /// Ring buffer of the last `len` similarities; `head` is the slot the next one takes.
    ring: Vec<f64>,
    head: usize,
    len: usize,
    sorted: Vec<f64>,
    steps: u64,
}

impl SimilarityTrigger {
    /// `sensitivity` is p in percent ([0, 100]); `window` is T (≥ 1).
    pub fn new(sensitivity: f64, window: usize) -> Self {
        let capacity = window.max(1);
        Self {
            quantile: (sensitivity / 100.0).clamp(0.0, 1.0),
            capacity,
            ring: vec![0.0; capacity],
            head: 0,
            len: 0,
            sorted: Vec::with_capacity(capacity),
            steps: 0,
        }
    }

    /// Decides one step. `similarity` is `None` exactly at the first frame of an episode.
    pub fn decide(&mut self, similarity: Option<f64>) -> TriggerDecision {
        let step = self.steps;
        self.steps += 1;
        let Some(s) = similarity else {
            return TriggerDecision::Initial;
        };
        debug_assert!(step > 0, "only the first step lacks a similarity");
        if s.is_nan() {
            return TriggerDecision::Evaluated {
                similarity: s,
                threshold: self.threshold(),
                triggered: true,
            };
        }
        let threshold = self.threshold();
        let triggered = threshold.is_some_and(|q| s < q);
        self.push(s);
        TriggerDecision::Evaluated {
            similarity: s,
            threshold,
            triggered,
        }
    }

    /// `Quantile(H_t, p)` over the values the window holds now; `None` when empty.
    pub fn threshold(&mut self) -> Option<f64> {
        if self.len == 0 {
            return None;
        }
        self.sorted.clear();
        self.sorted.extend_from_slice(&self.ring[..self.len]);
        self.sorted.sort_unstable_by(f64::total_cmp);
        Some(quantile_sorted(&self.sorted, self.quantile))
    }

    /// The similarities in the window, oldest first.
    pub fn window(&self) -> impl Iterator<Item = f64> + '_ {
        let start = if self.len < self.capacity {
            0
        } else {
            self.head
        };
        (0..self.len).map(move |i| self.ring[(start + i) % self.capacity])
    }

    /// Forgets every similarity (a new episode).
    pub fn reset(&mut self) {
        self.head = 0;
        self.len = 0;
        self.steps = 0;
    }

    fn push(&mut self, s: f64) {
        self.ring[self.head] = s;
        self.head = (self.head + 1) % self.capacity;
        self.len = (self.len + 1).min(self.capacity);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn first_step_initializes_and_second_cannot_fire() {
        let mut t = SimilarityTrigger::new(5.0, 4);
        assert_eq!(t.decide(None), TriggerDecision::Initial);
        assert!(TriggerDecision::Initial.triggered());
        let d = t.decide(Some(0.1));
        assert_eq!(
            d,
            TriggerDecision::Evaluated {
                similarity: 0.1,
                threshold: None,
                triggered: false
            }
        );
        assert_eq!(t.window().collect::<Vec<_>>(), [0.1]);
    }

    #[test]
    fn partial_window_uses_the_values_it_holds() {
        let mut t = SimilarityTrigger::new(50.0, 4);
        t.decide(None);
        t.decide(Some(0.9)); // H = {}
                             // H = {0.9}: median 0.9; 0.8 < 0.9 fires.
        let d = t.decide(Some(0.8));
        assert_eq!(d.threshold(), Some(0.9));
        assert!(d.triggered());
        // H = {0.9, 0.8}: median 0.85; 0.86 does not fire.
        let d = t.decide(Some(0.86));
        assert!((d.threshold().unwrap() - 0.85).abs() < 1e-12);
        assert!(!d.triggered());
    }

    #[test]
    fn full_window_slides_and_uses_linear_quantile() {
        let mut t = SimilarityTrigger::new(25.0, 3);
        t.decide(None);
        for s in [0.5, 0.6, 0.7, 0.8] {
            t.decide(Some(s));
        }
        // Window keeps the last 3: {0.6, 0.7, 0.8}; q = 0.25 → h = 0.5 → 0.65.
        assert_eq!(t.window().collect::<Vec<_>>(), [0.6, 0.7, 0.8]);
        let d = t.decide(Some(0.64));
        assert!((d.threshold().unwrap() - 0.65).abs() < 1e-12);
        assert!(d.triggered());
        // 0.64 entered, 0.6 left: {0.7, 0.8, 0.64} sorted {0.64, 0.7, 0.8} → 0.67.
        let d = t.decide(Some(0.67));
        assert!((d.threshold().unwrap() - 0.67).abs() < 1e-12);
        assert!(!d.triggered(), "equal to the quantile is not below it");
    }

    #[test]
    fn nan_similarity_fires_and_stays_out_of_the_window() {
        let mut t = SimilarityTrigger::new(5.0, 4);
        t.decide(None);
        t.decide(Some(0.9));
        assert!(t.decide(Some(f64::NAN)).triggered());
        assert_eq!(t.window().collect::<Vec<_>>(), [0.9]);
    }

    #[test]
    fn stationary_noise_fires_near_the_sensitivity_rate() {
        // I.i.d. uniform similarities: P(s < Q_p(H)) with T = 32, p = 0.2 is E[F(Q)] where
        // Q interpolates order statistics 7 and 8 of 32: (6.2 + 1) / 33 ≈ 0.218.
        let mut t = SimilarityTrigger::new(20.0, 32);
        t.decide(None);
        let mut state = 0x9E37_79B9_7F4A_7C15_u64;
        let mut fired = 0;
        let n = 20_000;
        for _ in 0..n {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            let s = 0.9 + 0.05 * ((state >> 11) as f64 / (1u64 << 53) as f64);
            fired += t.decide(Some(s)).triggered() as usize;
        }
        let rate = fired as f64 / n as f64;
        assert!((rate - 0.218).abs() < 0.02, "rate {rate}");
    }

    #[test]
    fn reset_starts_a_new_episode() {
        let mut t = SimilarityTrigger::new(5.0, 4);
        t.decide(None);
        t.decide(Some(0.9));
        t.reset();
        assert_eq!(t.window().count(), 0);
        assert_eq!(t.decide(None), TriggerDecision::Initial);
    }
}
