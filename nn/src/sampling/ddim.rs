//! Deterministic DDIM (η = 0) over a respaced diffusion schedule, as CogACT samples its
//! action model. CogACT carries OpenAI's improved-diffusion / DiT diffusion code:
//! `microsoft/CogACT: action_model/gaussian_diffusion.py` (the schedule, `ddim_sample`),
//! `action_model/respace.py` (`space_timesteps`, `SpacedDiffusion`) and
//! `action_model/__init__.py` (`create_diffusion`), and builds its sampler in
//! `action_model/action_model.py` (`ActionModel.create_ddim`) with
//! `create_diffusion(timestep_respacing="ddim10", noise_schedule="squaredcos_cap_v2",
//! diffusion_steps=100, sigma_small=True, learn_sigma=False)`; `vla/cogactvla.py` samples
//! with `clip_denoised=False`, `eta=0.0` and an ε-predicting network.
//!
//! The schedule, in f64 as numpy computes it:
//!
//! ```text
//! ᾱ(s)    = cos²((s + 0.008)/1.008 · π/2)                     (squaredcos_cap_v2)
//! β_i     = min(1 − ᾱ((i+1)/N) / ᾱ(i/N), 0.999)               (i = 0 … N−1)
//! ᾱ_i     = Π_{j ≤ i} (1 − β_j)                               (sequential cumprod)
//! kept    = space_timesteps(N, "ddimK")                       (ascending t_0 < … < t_{K−1})
//! β'_k    = 1 − ᾱ_{t_k} / ᾱ_{t_{k−1}}   (ᾱ_{t_{−1}} = 1)      (SpacedDiffusion)
//! ᾱ'_k    = Π_{j ≤ k} (1 − β'_j),   ᾱ'_prev(k) = ᾱ'_{k−1},   ᾱ'_prev(0) = 1
//! ```
//!
//! Sampling runs `k = K−1 … 0`; the network is called with the original timestep `t_k`
//! (`_WrappedModel`'s `timestep_map`: 90, 80, …, 0 for ddim10 over 100). Each step's
//! coefficients are the f64 tables rounded to f32 (`_extract_into_tensor(...).float()`),
//! and the square roots of ᾱ'_prev are then taken in f32 (`th.sqrt` of the f32 value):
//!
//! ```text
//! a = f32(sqrt(1/ᾱ'_k))          b = f32(sqrt(1/ᾱ'_k − 1))          (f64 sqrt, then rounded)
//! p = sqrt_f32(f32(ᾱ'_prev(k)))  q = sqrt_f32(1 − f32(ᾱ'_prev(k)))  (f32; σ = 0 for η = 0)
//! ```
//!
//! where `sqrt_f32` is the correctly rounded f32 root (IEEE 754; CUDA's `sqrtf` under nvcc's
//! default `-prec-sqrt=true`). PyTorch's x86-64 CPU build rounds some f32 roots one ulp off
//! (2 of ddim10's 20); nn/tests/sampling_fixture.rs checks against both. The update itself
//! is [`ops::ddim_step`] (formula in `ecovla_kernels::cpu::sampler::ddim_step`), all in f32.

use ecovla_core::ModelError;
use ecovla_kernels::ops::{self, DdimCoefficients};
use ecovla_kernels::{Device, Tensor, View, ViewMut};

/// The diffusion steps CogACT trains with (`ActionModel`'s `diffusion_steps`).
pub const COGACT_DIFFUSION_STEPS: usize = 100;

/// The cap on each β of [`betas_for_alpha_bar`] (upstream's `max_beta`).
pub const MAX_BETA: f64 = 0.999;

/// The `squaredcos_cap_v2` cumulative signal level `ᾱ(s)`, `s ∈ [0, 1]` (module docs).
pub fn squaredcos_cap_v2(s: f64) -> f64 {
    let c = ((s + 0.008) / 1.008 * std::f64::consts::PI / 2.0).cos();
    c * c // upstream's `** 2`; the fixture test checks the tables against numpy's
}

/// The betas `β_i` of the module docs discretizing any `alpha_bar` into `num_timesteps`
/// steps, each capped at `max_beta` (upstream's `betas_for_alpha_bar`).
pub fn betas_for_alpha_bar(
    num_timesteps: usize,
    alpha_bar: impl Fn(f64) -> f64,
    max_beta: f64,
) -> Vec<f64> {
    let n = num_timesteps as f64;
    (0..num_timesteps)
        .map(|i| {
            let (t1, t2) = (i as f64 / n, (i + 1) as f64 / n);
            (1.0 - alpha_bar(t2) / alpha_bar(t1)).min(max_beta)
        })
        .collect()
}

/// The `squaredcos_cap_v2` betas of `num_timesteps` steps (capped at [`MAX_BETA`]).
pub fn squaredcos_cap_v2_betas(num_timesteps: usize) -> Vec<f64> {
    betas_for_alpha_bar(num_timesteps, squaredcos_cap_v2, MAX_BETA)
}

/// `ᾱ_i = Π_{j ≤ i} (1 − β_j)`, multiplied in order (numpy's `cumprod`).
pub fn alphas_cumprod(betas: &[f64]) -> Vec<f64> {
    let mut acc = 1.0;
    betas
        .iter()
        .map(|b| {
            acc *= 1.0 - b;
            acc
        })
        .collect()
}

fn respacing_error(expected: impl Into<String>, found: impl Into<String>) -> ModelError {
    ModelError::Input {
        what: "timestep respacing".into(),
        expected: expected.into(),
        found: found.into(),
    }
}

/// The timesteps of a `num_timesteps` diffusion that a respaced sampler keeps, ascending,
/// as upstream's `space_timesteps` picks them from `section_counts`:
///
/// - `"ddimK"`: the first integer stride `s = 1, 2, …` for which `0, s, 2s, … < N` are
///   exactly `K` timesteps (`"ddim1"` is `{50}`); an error when no stride gives `K`;
/// - `"c_1,c_2,…"`: the diffusion cut into equal sections (the first `N mod n` one step
///   longer), section `i` strided to `c_i` timesteps at rounded fractional positions
///   (round half to even, as Python's `round`); an error when a section is shorter than
///   its count.
pub fn space_timesteps(
    num_timesteps: usize,
    section_counts: &str,
) -> Result<Vec<usize>, ModelError> {
    let n = num_timesteps;
    if let Some(count) = section_counts.strip_prefix("ddim") {
        let desired: usize = count
            .parse()
            .map_err(|_| respacing_error("\"ddim\" and a step count", section_counts))?;
        if desired == 1 {
            return Ok(vec![50]);
        }
        return (1..n)
            .find(|&stride| n.div_ceil(stride) == desired)
            .map(|stride| (0..n).step_by(stride).collect())
            .ok_or_else(|| {
                respacing_error(
                    format!("a DDIM step count that an integer stride over {n} timesteps gives"),
                    section_counts,
                )
            });
    }
    let counts = section_counts
        .split(',')
        .map(|c| c.trim().parse::<usize>())
        .collect::<Result<Vec<_>, _>>()
        .map_err(|_| respacing_error("\"ddimK\" or comma-separated step counts", section_counts))?;
    let (size_per, extra) = (n / counts.len(), n % counts.len());
    let mut start = 0;
    let mut steps = Vec::new();
    for (i, &count) in counts.iter().enumerate() {
        let size = size_per + usize::from(i < extra);
        if size < count {
            return Err(respacing_error(
                format!("at most {size} steps in section {i}"),
                count.to_string(),
            ));
        }
        let stride = if count <= 1 {
            1.0
        } else {
            (size - 1) as f64 / (count - 1) as f64
        };
        let mut position = 0.0f64;
        for _ in 0..count {
            steps.push(start + position.round_ties_even() as usize);
            position += stride;
        }
        start += size;
    }
    steps.sort_unstable();
    steps.dedup();
    Ok(steps)
}

/// A diffusion schedule respaced to the kept timesteps, with each DDIM step's f32
/// coefficients (module docs).
#[derive(Clone, Debug)]
pub struct DdimSchedule {
    timestep_map: Vec<usize>,
    betas: Vec<f64>,
    alphas_cumprod: Vec<f64>,
    coefficients: Vec<DdimCoefficients>,
}

impl DdimSchedule {
    /// The schedule of the base `betas` respaced to `use_timesteps` (any order; each kept
    /// once). An error when none is kept, one is outside the base schedule, or a beta is
    /// outside `(0, 1]`.
    pub fn respaced(base_betas: &[f64], use_timesteps: &[usize]) -> Result<Self, ModelError> {
        check_betas(base_betas, "base betas")?;
        let n = base_betas.len();
        if let Some(&t) = use_timesteps.iter().find(|&&t| t >= n) {
            return Err(respacing_error(
                format!("timesteps below {n}"),
                t.to_string(),
            ));
        }
        let mut kept = vec![false; n];
        use_timesteps.iter().for_each(|&t| kept[t] = true);
        let mut timestep_map = Vec::new();
        let mut betas = Vec::new();
        let mut last = 1.0;
        for (t, &ab) in alphas_cumprod(base_betas).iter().enumerate() {
            if kept[t] {
                betas.push(1.0 - ab / last);
                last = ab;
                timestep_map.push(t);
            }
        }
        if betas.is_empty() {
            return Err(respacing_error("at least one kept timestep", "none"));
        }
        check_betas(&betas, "respaced betas")?;
        let alphas_cumprod = alphas_cumprod(&betas);
        let coefficients = (0..betas.len())
            .map(|k| {
                let ab = alphas_cumprod[k];
                let prev = if k == 0 { 1.0 } else { alphas_cumprod[k - 1] } as f32;
                DdimCoefficients {
                    sqrt_recip_alpha_bar: (1.0 / ab).sqrt() as f32,
                    sqrt_recipm1_alpha_bar: (1.0 / ab - 1.0).sqrt() as f32,
                    sqrt_alpha_bar_prev: prev.sqrt(),
                    sqrt_one_minus_alpha_bar_prev: (1.0 - prev).sqrt(),
                }
            })
            .collect();
        Ok(Self {
            timestep_map,
            betas,
            alphas_cumprod,
            coefficients,
        })
    }

    /// CogACT's DDIM schedule of `ddim_steps` steps: `squaredcos_cap_v2` over
    /// [`COGACT_DIFFUSION_STEPS`], respaced by `"ddim{ddim_steps}"`.
    pub fn cogact(ddim_steps: usize) -> Result<Self, ModelError> {
        let n = COGACT_DIFFUSION_STEPS;
        let kept = space_timesteps(n, &format!("ddim{ddim_steps}"))?;
        Self::respaced(&squaredcos_cap_v2_betas(n), &kept)
    }

    /// Number of sampling steps `K`.
    pub fn len(&self) -> usize {
        self.betas.len()
    }

    pub fn is_empty(&self) -> bool {
        self.betas.is_empty()
    }

    /// The original timestep of each respaced index, ascending.
    pub fn timestep_map(&self) -> &[usize] {
        &self.timestep_map
    }

    /// The respaced betas `β'`.
    pub fn betas(&self) -> &[f64] {
        &self.betas
    }

    /// The respaced `ᾱ'`.
    pub fn alphas_cumprod(&self) -> &[f64] {
        &self.alphas_cumprod
    }

    /// `ᾱ'_prev(k)`: `ᾱ'_{k−1}`, 1 for the last sampling step (`k = 0`).
    pub fn alphas_cumprod_prev(&self, k: usize) -> f64 {
        if k == 0 {
            1.0
        } else {
            self.alphas_cumprod[k - 1]
        }
    }

    /// The f32 coefficients of the step at respaced index `k`.
    pub fn coefficients(&self, k: usize) -> DdimCoefficients {
        self.coefficients[k]
    }

    /// The respaced indices in sampling order with their model timesteps:
    /// `(K−1, t_{K−1}), …, (0, t_0)`.
    pub fn sampling_order(&self) -> impl Iterator<Item = (usize, usize)> + '_ {
        self.timestep_map.iter().copied().enumerate().rev()
    }
}

fn check_betas(betas: &[f64], what: &str) -> Result<(), ModelError> {
    match betas.iter().find(|&&b| !(b > 0.0 && b <= 1.0)) {
        Some(b) => Err(respacing_error(format!("{what} in (0, 1]"), b.to_string())),
        None => Ok(()),
    }
}

/// The DDIM sampler (η = 0) of an ε-predicting expert; keeps its ε buffer from call to
/// call.
#[derive(Clone)]
pub struct DdimSampler {
    schedule: DdimSchedule,
    eps: Tensor,
}

impl DdimSampler {
    pub fn new(schedule: DdimSchedule) -> Self {
        Self {
            schedule,
            eps: Tensor::default(),
        }
    }

    pub fn schedule(&self) -> &DdimSchedule {
        &self.schedule
    }

    /// One update of `x` at respaced index `k` given the network's `eps`
    /// ([`ops::ddim_step`] with the step's coefficients).
    pub fn step(
        &self,
        device: &Device,
        k: usize,
        eps: View<'_>,
        x: ViewMut<'_>,
    ) -> Result<(), ModelError> {
        ops::ddim_step(device, self.schedule.coefficients(k), eps, x)
            .map_err(ModelError::kernel("ddim.step"))
    }

    /// Denoises `x` (the initial noise on entry, the sample on return) in place: for each
    /// sampling step `s = 0 … K−1` (respaced index `k = K−1−s`), `eps_model(s, t_k, x, ε)`
    /// writes the network's noise prediction at model timestep `t_k` into `ε` (the shape
    /// of `x`), then [`DdimSampler::step`]. No allocation after the first call for a shape.
    pub fn sample<F>(
        &mut self,
        device: &Device,
        x: &mut Tensor,
        mut eps_model: F,
    ) -> Result<(), ModelError>
    where
        F: FnMut(usize, usize, View<'_>, ViewMut<'_>) -> Result<(), ModelError>,
    {
        self.eps.resize(device, x.shape())?;
        for (s, (k, t)) in self.schedule.sampling_order().enumerate() {
            eps_model(s, t, x.view(), self.eps.view_mut())?;
            ops::ddim_step(
                device,
                self.schedule.coefficients[k],
                self.eps.view(),
                x.view_mut(),
            )
            .map_err(ModelError::kernel("ddim.step"))?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// ᾱ of the 100-step `squaredcos_cap_v2` schedule at t = 0, 10, …, 90 (numpy's values
    /// from CogACT's `GaussianDiffusion`, to 8 decimals).
    const ALPHA_BAR_EVERY_10: [f64; 10] = [
        0.99936872, 0.96671670, 0.88910313, 0.77400621, 0.63251575, 0.47826463, 0.32611525,
        0.19072748, 0.08514621, 0.01954438,
    ];

    #[test]
    fn base_schedule_matches_upstream_alphas_cumprod() {
        let betas = squaredcos_cap_v2_betas(100);
        assert_eq!(betas.len(), 100);
        assert_eq!(betas[99], MAX_BETA, "the last beta is capped");
        let ab = alphas_cumprod(&betas);
        for (i, want) in ALPHA_BAR_EVERY_10.iter().enumerate() {
            let got = ab[10 * i];
            assert!((got - want).abs() < 1e-8, "t = {}: {got} vs {want}", 10 * i);
        }
    }

    #[test]
    fn ddim10_keeps_every_tenth_timestep() {
        let kept = space_timesteps(100, "ddim10").unwrap();
        assert_eq!(kept, (0..100).step_by(10).collect::<Vec<_>>());
        let schedule = DdimSchedule::cogact(10).unwrap();
        assert_eq!(schedule.len(), 10);
        assert_eq!(schedule.timestep_map(), kept);
        let order: Vec<usize> = schedule.sampling_order().map(|(_, t)| t).collect();
        assert_eq!(order, [90, 80, 70, 60, 50, 40, 30, 20, 10, 0]);
        // Respacing keeps ᾱ at the kept timesteps (up to the round-off of re-deriving it).
        for (got, want) in schedule.alphas_cumprod().iter().zip(ALPHA_BAR_EVERY_10) {
            assert!((got - want).abs() < 1e-8, "{got} vs {want}");
        }
        assert_eq!(schedule.alphas_cumprod_prev(0), 1.0);
        assert_eq!(
            schedule.alphas_cumprod_prev(3),
            schedule.alphas_cumprod()[2]
        );
    }

    #[test]
    fn space_timesteps_follows_upstream_striding() {
        assert_eq!(space_timesteps(100, "ddim5").unwrap(), [0, 20, 40, 60, 80]);
        // The first stride giving the count: 100 / 7 needs stride 15 (ceil(100/15) = 7).
        assert_eq!(
            space_timesteps(100, "ddim7").unwrap(),
            [0, 15, 30, 45, 60, 75, 90]
        );
        assert_eq!(space_timesteps(100, "ddim1").unwrap(), [50]);
        assert!(space_timesteps(100, "ddim0").is_err());
        // No stride gives 45 steps over 100 (ceil(100/2) = 50, ceil(100/3) = 34).
        let err = space_timesteps(100, "ddim45").unwrap_err();
        assert!(err.to_string().contains("ddim45"), "{err}");
        assert!(space_timesteps(100, "ddimx").is_err());
        // Sections: 300 steps in sections of 100, strided to 10, 15 and 20 (upstream's
        // docstring example); the fractional positions are rounded half to even.
        let steps = space_timesteps(300, "10,15,20").unwrap();
        assert_eq!(steps.len(), 45);
        assert_eq!(steps[..3], [0, 11, 22]);
        assert_eq!(steps[10..13], [100, 107, 114]);
        assert_eq!(*steps.last().unwrap(), 299);
        // 4 steps over 10: positions 0, 3, 6, 9; over 8: 0, 2.33, 4.67, 7 → 0, 2, 5, 7.
        assert_eq!(space_timesteps(10, "4").unwrap(), [0, 3, 6, 9]);
        assert_eq!(space_timesteps(8, "4").unwrap(), [0, 2, 5, 7]);
        // Half-way positions round to even: 3 steps over 6 sit at 0, 2.5, 5.
        assert_eq!(space_timesteps(6, "3").unwrap(), [0, 2, 5]);
        assert!(space_timesteps(5, "6").is_err());
        assert!(space_timesteps(100, "").is_err());
    }

    #[test]
    fn respacing_rejects_what_upstream_cannot_build() {
        let betas = squaredcos_cap_v2_betas(100);
        assert!(DdimSchedule::respaced(&betas, &[]).is_err());
        assert!(DdimSchedule::respaced(&betas, &[0, 100]).is_err());
        assert!(DdimSchedule::respaced(&[0.5, 0.0], &[0]).is_err());
        // "ddim1" keeps timestep 50, which a 40-step diffusion does not have.
        let kept = space_timesteps(40, "ddim1").unwrap();
        assert!(DdimSchedule::respaced(&squaredcos_cap_v2_betas(40), &kept).is_err());
        // Unsorted and repeated timesteps are the same set.
        let a = DdimSchedule::respaced(&betas, &[90, 0, 50, 50]).unwrap();
        let b = DdimSchedule::respaced(&betas, &[0, 50, 90]).unwrap();
        assert_eq!(a.timestep_map(), [0, 50, 90]);
        assert_eq!(a.alphas_cumprod(), b.alphas_cumprod());
    }

    #[test]
    fn coefficients_round_the_f64_tables_then_take_f32_roots() {
        let schedule = DdimSchedule::cogact(10).unwrap();
        let last = schedule.coefficients(0);
        assert_eq!(
            (last.sqrt_alpha_bar_prev, last.sqrt_one_minus_alpha_bar_prev),
            (1.0, 0.0)
        );
        for k in 1..schedule.len() {
            let c = schedule.coefficients(k);
            let ab = schedule.alphas_cumprod()[k];
            let prev = schedule.alphas_cumprod_prev(k);
            assert_eq!(c.sqrt_recip_alpha_bar, (1.0 / ab).sqrt() as f32);
            assert_eq!(c.sqrt_recipm1_alpha_bar, (1.0 / ab - 1.0).sqrt() as f32);
            assert_eq!(c.sqrt_alpha_bar_prev, (prev as f32).sqrt());
            assert_eq!(c.sqrt_one_minus_alpha_bar_prev, (1.0 - prev as f32).sqrt());
        }
        // f32 roots of the rounded ᾱ are not always the rounded f64 roots: at least one
        // step of ddim10 tells the two apart, so the fixture test checks the choice.
        let differs = (1..schedule.len()).any(|k| {
            let prev = schedule.alphas_cumprod_prev(k);
            let c = schedule.coefficients(k);
            c.sqrt_alpha_bar_prev != prev.sqrt() as f32
                || c.sqrt_one_minus_alpha_bar_prev != (1.0 - prev).sqrt() as f32
        });
        assert!(differs);
    }

    #[test]
    fn sample_calls_the_network_at_each_model_timestep_in_order() {
        let dev = Device::cpu(Some(1));
        let mut sampler = DdimSampler::new(DdimSchedule::cogact(5).unwrap());
        let mut x = Tensor::from_f32(vec![2, 2], &[0.5, -1.0, 2.0, 0.25]).unwrap();
        let mut calls = Vec::new();
        sampler
            .sample(&dev, &mut x, |s, t, _, eps| {
                calls.push((s, t));
                ops::fill(&dev, eps, 0.1).map_err(ModelError::kernel("test"))
            })
            .unwrap();
        assert_eq!(calls, [(0, 80), (1, 60), (2, 40), (3, 20), (4, 0)]);
        // The same steps driven one by one give the same sample.
        let mut y = vec![0.5f32, -1.0, 2.0, 0.25];
        let eps = [0.1f32; 4];
        for (k, _) in sampler.schedule().sampling_order() {
            let eps = View::host(&eps, 2).unwrap();
            sampler
                .step(&dev, k, eps, ViewMut::host(&mut y, 2).unwrap())
                .unwrap();
        }
        assert_eq!(x.to_f32_vec().unwrap(), y);
    }
}
