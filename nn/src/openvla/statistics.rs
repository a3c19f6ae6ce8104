//! Dataset statistics and (un)normalization as the Prismatic family ships them: a
//! `dataset_statistics.json` of `{unnorm_key: {action, proprio}}` (OpenVLA-OFT, CogACT),
//! per-dimension bounds (`q01`/`q99` or `min`/`max`) with a mask of the dimensions that are
//! normalized, and the formulas of `prismatic/vla/datasets/rlds/utils/data_utils.py` and
//! `prismatic/extern/hf/modeling_prismatic.py` (openvla-oft).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::Deserialize;

use crate::files::{parse_json, LoadError};

/// The `+1e-8` OpenVLA-OFT adds to `hi − lo` when un-normalizing (`_unnormalize_actions`);
/// CogACT's `predict_action` adds nothing (0).
pub const OFT_RANGE_EPS: f64 = 1e-8;

/// Statistics of one quantity (`action` or `proprio`) of one dataset.
#[derive(Debug, Clone, PartialEq, Deserialize)]
pub struct QuantityStats {
    #[serde(default)]
    pub mean: Option<Vec<f64>>,
    #[serde(default)]
    pub std: Option<Vec<f64>>,
    #[serde(default)]
    pub max: Option<Vec<f64>>,
    #[serde(default)]
    pub min: Option<Vec<f64>>,
    #[serde(default)]
    pub q01: Option<Vec<f64>>,
    #[serde(default)]
    pub q99: Option<Vec<f64>>,
    /// Which dimensions are normalized (default all).
    #[serde(default)]
    pub mask: Option<Vec<bool>>,
}

/// The statistics of one `unnorm_key`.
#[derive(Debug, Clone, PartialEq, Deserialize)]
pub struct DatasetStats {
    pub action: QuantityStats,
    #[serde(default)]
    pub proprio: Option<QuantityStats>,
    #[serde(default)]
    pub num_transitions: Option<u64>,
    #[serde(default)]
    pub num_trajectories: Option<u64>,
}

/// `dataset_statistics.json`: `{unnorm_key: DatasetStats}`.
#[derive(Debug, Clone, PartialEq)]
pub struct DatasetStatistics {
    pub file: PathBuf,
    pub keys: BTreeMap<String, DatasetStats>,
}

impl DatasetStatistics {
    pub fn load(path: &Path) -> Result<Self, LoadError> {
        let text = std::fs::read_to_string(path).map_err(|e| LoadError::io(path, e))?;
        Self::parse(&text, path)
    }

    pub fn parse(text: &str, path: &Path) -> Result<Self, LoadError> {
        Ok(Self {
            file: path.to_path_buf(),
            keys: parse_json(text, path)?,
        })
    }

    /// The statistics for `unnorm_key`; without one, the only key there is.
    pub fn select(&self, unnorm_key: Option<&str>) -> Result<(String, &DatasetStats), LoadError> {
        let available = || self.keys.keys().cloned().collect::<Vec<_>>();
        match unnorm_key {
            Some(k) => self
                .keys
                .get_key_value(k)
                .map(|(k, v)| (k.clone(), v))
                .ok_or_else(|| LoadError::UnnormKey {
                    file: self.file.clone(),
                    detail: format!("unnorm_key `{k}` is not in the dataset statistics"),
                    available: available(),
                }),
            None if self.keys.len() == 1 => {
                let (k, v) = self.keys.iter().next().expect("one key");
                Ok((k.clone(), v))
            }
            None => Err(LoadError::UnnormKey {
                file: self.file.clone(),
                detail: format!(
                    "[model] unnorm_key is not set and the statistics hold {} keys; pick one",
                    self.keys.len()
                ),
                available: available(),
            }),
        }
    }
}

/// `ACTION_PROPRIO_NORMALIZATION_TYPE` (`prismatic/vla/constants.py`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
pub enum NormalizationType {
    /// `[min, max] → [−1, 1]` (ALOHA).
    Bounds,
    /// `[q01, q99] → [−1, 1]` (LIBERO, BRIDGE).
    BoundsQ99,
}

/// Normalization bounds of one quantity: `(low, high, mask)` per dimension.
#[derive(Debug, Clone, PartialEq)]
pub struct Bounds {
    pub low: Vec<f64>,
    pub high: Vec<f64>,
    pub mask: Vec<bool>,
}

impl Bounds {
    /// The bounds of `q` (`what` = `action` or `proprio`, for errors) for `norm`.
    pub fn from_stats(
        q: &QuantityStats,
        norm: NormalizationType,
        file: &Path,
        key: &str,
    ) -> Result<Self, LoadError> {
        let (lo_name, hi_name, lo, hi) = match norm {
            NormalizationType::BoundsQ99 => ("q01", "q99", &q.q01, &q.q99),
            NormalizationType::Bounds => ("min", "max", &q.min, &q.max),
        };
        let missing = |n: &str| LoadError::Key {
            file: file.to_path_buf(),
            key: format!("{key}.{n}"),
            detail: "missing (needed by the normalization)".into(),
        };
        let low = lo.clone().ok_or_else(|| missing(lo_name))?;
        let high = hi.clone().ok_or_else(|| missing(hi_name))?;
        if low.len() != high.len() {
            return Err(LoadError::Key {
                file: file.to_path_buf(),
                key: format!("{key}.{hi_name}"),
                detail: format!("has {} entries, {lo_name} has {}", high.len(), low.len()),
            });
        }
        let mask = match &q.mask {
            Some(m) if m.len() != low.len() => {
                return Err(LoadError::Key {
                    file: file.to_path_buf(),
                    key: format!("{key}.mask"),
                    detail: format!("has {} entries, {lo_name} has {}", m.len(), low.len()),
                })
            }
            Some(m) => m.clone(),
            None => vec![true; low.len()],
        };
        Ok(Self { low, high, mask })
    }

    pub fn dim(&self) -> usize {
        self.low.len()
    }

    /// `normalize_proprio`: `clip(where(mask, 2·(x−lo)/(hi−lo+1e-8) − 1, x), −1, 1)` —
    /// the clip applies to every dimension, and constant dimensions are not special-cased
    /// (inference; `docs/architectures.md`, OpenVLA-OFT).
    pub fn normalize(&self, x: &[f32], out: &mut [f32]) {
        for (i, (o, &v)) in out.iter_mut().zip(x).enumerate() {
            let v = v as f64;
            let n = if self.mask[i] {
                2.0 * (v - self.low[i]) / (self.high[i] - self.low[i] + 1e-8) - 1.0
            } else {
                v
            };
            *o = n.clamp(-1.0, 1.0) as f32;
        }
    }

    /// `where(mask, 0.5·(a+1)·(hi−lo+range_eps) + lo, a)` in f64, no clip, cycling over the
    /// dimensions (`a` may hold a whole chunk): OFT's `_unnormalize_actions` with
    /// [`OFT_RANGE_EPS`], CogACT's with 0.
    pub fn unnormalize(&self, a: &[f32], range_eps: f64, out: &mut [f32]) {
        let d = self.dim();
        for (j, (o, &v)) in out.iter_mut().zip(a).enumerate() {
            let i = j % d;
            *o = if self.mask[i] {
                (0.5 * (v as f64 + 1.0) * (self.high[i] - self.low[i] + range_eps) + self.low[i])
                    as f32
            } else {
                v
            };
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bounds_follow_the_upstream_formulas() {
        let b = Bounds {
            low: vec![-1.0, 0.0, 2.0],
            high: vec![1.0, 4.0, 2.0],
            mask: vec![true, true, false],
        };
        let mut n = [0.0; 3];
        b.normalize(&[0.5, 5.0, 3.0], &mut n);
        assert!((n[0] - 0.5).abs() < 1e-6);
        assert_eq!(n[1], 1.0, "clipped");
        assert_eq!(n[2], 1.0, "masked dims are still clipped");
        let mut a = [0.0; 6];
        b.unnormalize(&[0.0, 0.0, 0.7, 1.0, -1.0, 3.0], OFT_RANGE_EPS, &mut a);
        assert!((a[1] - 2.0).abs() < 1e-6 && a[2] == 0.7 && a[5] == 3.0);
        assert!((a[4] - 0.0).abs() < 1e-6);
    }
}
