//! Flow matching integrated by Euler steps from `t = 1` (noise) to `t = 0` (actions), as
//! LeRobot's π0.5 samples (`huggingface/lerobot: src/lerobot/policies/common/flow_matching.py`,
//! `euler_integrate`, called by `src/lerobot/policies/pi05/modeling_pi05.py`):
//!
//! ```text
//! dt  = f32(−1 / steps)                  (the step, rounded once from f64)
//! t_k = f32(1 + k · (−1 / steps))        (k = 0 … steps−1, computed in f64)
//! x  ← x + dt · v(x, t_k)                (f32, one rounding for the product, one for the sum)
//! ```
//!
//! Each time is computed in f64 and rounded once, so 10 steps give 1.0, 0.9, …, 0.1 as
//! f32, not the drifting values of a time accumulated in f32 (`time += dt` on an f32
//! tensor).

use ecovla_core::ModelError;
use ecovla_kernels::{ops, Device, Tensor, View, ViewMut};

/// The times `t_k` of the module docs, first (1.0) to last.
pub fn euler_times(steps: usize) -> Vec<f32> {
    let dt = -1.0 / steps as f64;
    (0..steps).map(|k| (1.0 + k as f64 * dt) as f32).collect()
}

/// The Euler step `dt` of the module docs.
pub fn euler_dt(steps: usize) -> f32 {
    (-1.0 / steps as f64) as f32
}

/// The Euler integrator of a flow-matching expert over a fixed number of steps; keeps its
/// velocity buffer from call to call.
#[derive(Clone, Default)]
pub struct EulerSampler {
    times: Vec<f32>,
    dt: f32,
    velocity: Tensor,
}

impl EulerSampler {
    /// An integrator of `steps` Euler steps (at least one).
    pub fn new(steps: usize) -> Result<Self, ModelError> {
        if steps == 0 {
            return Err(ModelError::Input {
                what: "flow-matching steps".into(),
                expected: "at least 1".into(),
                found: "0".into(),
            });
        }
        Ok(Self {
            times: euler_times(steps),
            dt: euler_dt(steps),
            velocity: Tensor::default(),
        })
    }

    /// The times `t_k`, one per step.
    pub fn times(&self) -> &[f32] {
        &self.times
    }

    pub fn steps(&self) -> usize {
        self.times.len()
    }

    /// The step `dt` (negative).
    pub fn dt(&self) -> f32 {
        self.dt
    }

    /// Integrates `x` (the initial noise on entry, the sample on return) in place: at each
    /// step `k`, `velocity(k, t_k, x, v)` writes `v(x, t_k)` into `v` (the shape of `x`),
    /// then `x ← x + dt · v` ([`ops::axpy`]). No allocation after the first call for a
    /// shape.
    pub fn sample<F>(
        &mut self,
        device: &Device,
        x: &mut Tensor,
        mut velocity: F,
    ) -> Result<(), ModelError>
    where
        F: FnMut(usize, f32, View<'_>, ViewMut<'_>) -> Result<(), ModelError>,
    {
        self.velocity.resize(device, x.shape())?;
        for (k, &t) in self.times.iter().enumerate() {
            velocity(k, t, x.view(), self.velocity.view_mut())?;
            ops::axpy(device, self.dt, self.velocity.view(), x.view_mut())
                .map_err(ModelError::kernel("flow.euler_step"))?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn times_are_lerobots_f32_sequence() {
        let want = [1.0f32, 0.9, 0.8, 0.7, 0.6, 0.5, 0.4, 0.3, 0.2, 0.1];
        assert_eq!(euler_times(10), want);
        // An accumulated f32 sum would have drifted off these values.
        let mut t = 1.0f32;
        let summed: Vec<f32> = (0..10)
            .map(|_| {
                let v = t;
                t += euler_dt(10);
                v
            })
            .collect();
        assert_ne!(summed, want);
        assert_eq!(euler_dt(10), -0.1f32);
        assert_eq!(euler_times(4), [1.0, 0.75, 0.5, 0.25]);
    }

    #[test]
    fn sample_runs_every_step_on_the_current_state() {
        let dev = Device::cpu(Some(1));
        let mut sampler = EulerSampler::new(4).unwrap();
        let x0 = [1.0f32, -2.0, 0.5, 3.0, 0.0, -1.5];
        let mut x = Tensor::from_f32(vec![2, 3], &x0).unwrap();
        let mut seen = Vec::new();
        // v = x + t: each step must see the state the previous step left.
        sampler
            .sample(&dev, &mut x, |k, t, xv, v| {
                seen.push((k, t));
                let xs = Tensor::from_f32(vec![2, 3], &host(xv)).unwrap();
                let vs: Vec<f32> = xs.to_f32_vec()?.iter().map(|a| a + t).collect();
                ops::copy(&dev, View::host(&vs, 3)?, v).map_err(ModelError::kernel("test"))
            })
            .unwrap();
        assert_eq!(seen, [(0, 1.0), (1, 0.75), (2, 0.5), (3, 0.25)]);
        let dt = -0.25f32;
        let want: Vec<f32> = x0
            .iter()
            .map(|&a| {
                let mut a = a;
                for t in [1.0f32, 0.75, 0.5, 0.25] {
                    a += dt * (a + t);
                }
                a
            })
            .collect();
        assert_eq!(x.to_f32_vec().unwrap(), want);
    }

    #[test]
    fn a_failing_velocity_stops_the_integration() {
        let dev = Device::cpu(Some(1));
        let mut sampler = EulerSampler::new(3).unwrap();
        let mut x = Tensor::from_f32(vec![1, 2], &[1.0, 2.0]).unwrap();
        let mut calls = 0;
        let err = sampler
            .sample(&dev, &mut x, |k, _, _, _| {
                calls += 1;
                if k == 1 {
                    return Err(ModelError::Unsupported {
                        what: "test".into(),
                        detail: "stop".into(),
                    });
                }
                Ok(())
            })
            .unwrap_err();
        assert!(matches!(err, ModelError::Unsupported { .. }), "{err}");
        assert_eq!(calls, 2);
        assert!(EulerSampler::new(0).is_err());
    }

    /// The values of a host-readable view (a test helper: views are read by ops).
    fn host(v: View<'_>) -> Vec<f32> {
        let mut out = vec![0.0; v.len()];
        let dev = Device::cpu(Some(1));
        ops::copy(&dev, v, ViewMut::host(&mut out, v.cols()).unwrap()).unwrap();
        out
    }
}
