//! Quantile normalization statistics (`docs/architectures.md`, π0.5), from either
//! source a checkpoint carries:
//!
//! - openpi `norm_stats.json` (`{"norm_stats": {"state": {q01, q99, …}, "actions": {…}}}`,
//!   at the top of the directory or in `assets/<asset_id>/`): `norm (x−q01)/(q99−q01+1e-6)·2−1`,
//!   `unnorm (x+1)/2·(q99−q01+1e-6)+q01`;
//! - LeRobot normalizer safetensors (`policy_preprocessor_step_*_normalizer_processor` /
//!   `policy_postprocessor_step_*_unnormalizer_processor.safetensors`, keys
//!   `observation.state.q01`, `action.q99`, …): `2(x−q01)/(q99−q01)−1`, with 1e-8 only where
//!   `q99 == q01`.
//!
//! Dims beyond the statistics pass through unchanged (openpi's rule).

use std::path::{Path, PathBuf};

use ecovla_checkpoint::Checkpoint;
use ecovla_nn::LoadError;
use serde_json::Value;

use crate::error::Pi05Error;

/// Which formula (the two differ only in the denominator's epsilon).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum QuantileConvention {
    /// `q99 − q01 + 1e-6`.
    Openpi,
    /// `q99 − q01`, 1e-8 where it is 0.
    LeRobot,
}

/// `q01`, `q99` of one feature.
#[derive(Debug, Clone, PartialEq)]
pub struct Quantiles {
    pub q01: Vec<f32>,
    pub q99: Vec<f32>,
    pub convention: QuantileConvention,
}

impl Quantiles {
    fn denom(&self, i: usize) -> f32 {
        let d = self.q99[i] - self.q01[i];
        match self.convention {
            QuantileConvention::Openpi => d + 1e-6,
            QuantileConvention::LeRobot if d == 0.0 => 1e-8,
            QuantileConvention::LeRobot => d,
        }
    }

    /// To `≈[-1, 1]`, in place.
    pub fn normalize(&self, x: &mut [f32]) {
        for (i, v) in x.iter_mut().enumerate().take(self.q01.len()) {
            *v = match self.convention {
                QuantileConvention::Openpi => (*v - self.q01[i]) / self.denom(i) * 2.0 - 1.0,
                QuantileConvention::LeRobot => 2.0 * (*v - self.q01[i]) / self.denom(i) - 1.0,
            };
        }
    }

    /// Back to robot units, in place.
    pub fn unnormalize(&self, x: &mut [f32]) {
        for (i, v) in x.iter_mut().enumerate().take(self.q01.len()) {
            *v = match self.convention {
                QuantileConvention::Openpi => (*v + 1.0) / 2.0 * self.denom(i) + self.q01[i],
                QuantileConvention::LeRobot => (*v + 1.0) * self.denom(i) / 2.0 + self.q01[i],
            };
        }
    }
}

/// State and action statistics, and where they came from.
#[derive(Debug, Clone, PartialEq)]
pub struct NormStats {
    pub file: PathBuf,
    pub state: Option<Quantiles>,
    pub actions: Quantiles,
}

fn f32s(file: &Path, key: &str, v: Option<&Value>) -> Result<Vec<f32>, Pi05Error> {
    let arr = v
        .and_then(Value::as_array)
        .ok_or_else(|| Pi05Error::key(file, key, "missing (expected an array of numbers)"))?;
    arr.iter()
        .map(|x| x.as_f64().map(|f| f as f32))
        .collect::<Option<Vec<_>>>()
        .ok_or_else(|| Pi05Error::key(file, key, "expected numbers"))
}

fn check_len(file: &Path, key: &str, q: &Quantiles) -> Result<(), Pi05Error> {
    if q.q01.len() != q.q99.len() || q.q01.is_empty() {
        return Err(Pi05Error::key(
            file,
            key,
            format!("q01 has {} entries, q99 {}", q.q01.len(), q.q99.len()),
        ));
    }
    Ok(())
}

impl NormStats {
    /// openpi `norm_stats.json`.
    pub fn from_openpi_json(path: &Path) -> Result<Self, Pi05Error> {
        let text = std::fs::read_to_string(path).map_err(|e| Pi05Error::io(path, e))?;
        let v: Value = serde_json::from_str(&text).map_err(|e| LoadError::Json {
            file: path.to_path_buf(),
            detail: e.to_string(),
        })?;
        let root = v
            .get("norm_stats")
            .ok_or_else(|| Pi05Error::key(path, "norm_stats", "missing"))?;
        let feature = |name: &str| -> Result<Option<Quantiles>, Pi05Error> {
            let Some(f) = root.get(name) else {
                return Ok(None);
            };
            let q = Quantiles {
                q01: f32s(path, &format!("norm_stats.{name}.q01"), f.get("q01"))?,
                q99: f32s(path, &format!("norm_stats.{name}.q99"), f.get("q99"))?,
                convention: QuantileConvention::Openpi,
            };
            check_len(path, &format!("norm_stats.{name}"), &q)?;
            Ok(Some(q))
        };
        Ok(Self {
            file: path.to_path_buf(),
            state: feature("state")?,
            actions: feature("actions")?
                .ok_or_else(|| Pi05Error::key(path, "norm_stats.actions", "missing"))?,
        })
    }

    /// LeRobot normalizer safetensors (one or more files; later files fill what earlier
    /// ones lack).
    pub fn from_lerobot(files: &[PathBuf]) -> Result<Self, Pi05Error> {
        let mut state = None;
        let mut actions = None;
        let first = files.first().cloned().unwrap_or_default();
        for path in files {
            let ckpt = Checkpoint::open(path)?;
            let feature = |name: &str| -> Result<Option<Quantiles>, Pi05Error> {
                let (a, b) = (format!("{name}.q01"), format!("{name}.q99"));
                if !ckpt.contains(&a) && !ckpt.contains(&b) {
                    return Ok(None);
                }
                let q = Quantiles {
                    q01: ckpt.get(&a)?.to_f32_vec()?,
                    q99: ckpt.get(&b)?.to_f32_vec()?,
                    convention: QuantileConvention::LeRobot,
                };
                check_len(path, name, &q)?;
                Ok(Some(q))
            };
            if state.is_none() {
                state = feature("observation.state")?;
            }
            if actions.is_none() {
                actions = feature("action")?;
            }
        }
        Ok(Self {
            actions: actions.ok_or_else(|| {
                Pi05Error::key(
                    &first,
                    "action.q01",
                    "no normalizer file holds the action quantiles",
                )
            })?,
            state,
            file: first,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn formulas_and_round_trip() {
        let mut q = Quantiles {
            q01: vec![-2.0, 0.0],
            q99: vec![2.0, 0.0],
            convention: QuantileConvention::LeRobot,
        };
        let mut x = vec![1.0, 0.0, 5.0];
        q.normalize(&mut x);
        assert_eq!(
            x,
            vec![0.5, -1.0, 5.0],
            "dims beyond the stats pass through"
        );
        q.unnormalize(&mut x);
        assert_eq!(x, vec![1.0, 0.0, 5.0]);
        q.convention = QuantileConvention::Openpi;
        let mut y = vec![1.0f32];
        q.normalize(&mut y);
        assert!((y[0] as f64 - (3.0 / (4.0 + 1e-6) * 2.0 - 1.0)).abs() < 1e-7);
        let mut z = vec![0.0f32];
        q.unnormalize(&mut z);
        assert!((z[0] as f64 - (0.5 * (4.0 + 1e-6) - 2.0)).abs() < 1e-6);
    }
}
