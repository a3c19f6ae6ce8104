//! Range-checked field deserializers. A value outside its range fails *inside* the TOML
//! deserializer, so the error carries the span of the offending value and the message
//! names the key and the range.

use serde::{Deserialize, Deserializer};

/// How the ends of a numeric range are closed.
#[derive(Clone, Copy)]
enum Upper {
    Open(f64),
    Closed(f64),
}

fn check_f64<'de, D: Deserializer<'de>>(
    de: D,
    key: &str,
    lo: f64,
    hi: Upper,
) -> Result<f64, D::Error> {
    let v = f64::deserialize(de)?;
    let ok = v.is_finite()
        && v >= lo
        && match hi {
            Upper::Open(h) => v < h,
            Upper::Closed(h) => v <= h,
        };
    if ok {
        Ok(v)
    } else {
        let range = match hi {
            Upper::Open(h) => format!("[{lo}, {h})"),
            Upper::Closed(h) => format!("[{lo}, {h}]"),
        };
        Err(serde::de::Error::custom(format!(
            "`{key}` must be in {range}, found {v}"
        )))
    }
}

fn check_min_usize<'de, D: Deserializer<'de>>(
    de: D,
    key: &str,
    min: usize,
) -> Result<usize, D::Error> {
    let v = i64::deserialize(de)?;
    if v >= min as i64 {
        Ok(v as usize)
    } else {
        Err(serde::de::Error::custom(format!(
            "`{key}` must be an integer >= {min}, found {v}"
        )))
    }
}

/// `pruning.ratio` ∈ [0, 1).
pub fn ratio<'de, D: Deserializer<'de>>(de: D) -> Result<f64, D::Error> {
    check_f64(de, "pruning.ratio", 0.0, Upper::Open(1.0))
}

/// `pruning.eap.sensitivity` ∈ [0, 100] (a percentile).
pub fn sensitivity<'de, D: Deserializer<'de>>(de: D) -> Result<f64, D::Error> {
    check_f64(de, "pruning.eap.sensitivity", 0.0, Upper::Closed(100.0))
}

/// `pruning.eap.inertia` (α) ∈ [0, 1).
pub fn inertia<'de, D: Deserializer<'de>>(de: D) -> Result<f64, D::Error> {
    check_f64(de, "pruning.eap.inertia", 0.0, Upper::Open(1.0))
}

/// `pruning.eap.momentum` (λ) ∈ [0, 1).
pub fn momentum<'de, D: Deserializer<'de>>(de: D) -> Result<f64, D::Error> {
    check_f64(de, "pruning.eap.momentum", 0.0, Upper::Open(1.0))
}

/// `pruning.eap.window` (T) ≥ 2: a quantile over fewer than two values carries no signal.
pub fn window<'de, D: Deserializer<'de>>(de: D) -> Result<usize, D::Error> {
    check_min_usize(de, "pruning.eap.window", 2)
}

/// `tokens.fastv.ratio` (R) ∈ [0, 1).
pub fn fastv_ratio<'de, D: Deserializer<'de>>(de: D) -> Result<f64, D::Error> {
    check_f64(de, "tokens.fastv.ratio", 0.0, Upper::Open(1.0))
}

/// `tokens.fastv.layer` (K) ≥ 1: layer K − 1's attention ranks the tokens.
pub fn fastv_layer<'de, D: Deserializer<'de>>(de: D) -> Result<usize, D::Error> {
    check_min_usize(de, "tokens.fastv.layer", 1)
}

/// `tokens.vla-cache.similarity` (τ) ∈ [0, 1].
pub fn vla_cache_similarity<'de, D: Deserializer<'de>>(de: D) -> Result<f64, D::Error> {
    check_f64(de, "tokens.vla-cache.similarity", 0.0, Upper::Closed(1.0))
}

/// `tokens.vla-cache.growth` (γ) ∈ [0, 1].
pub fn vla_cache_growth<'de, D: Deserializer<'de>>(de: D) -> Result<f64, D::Error> {
    check_f64(de, "tokens.vla-cache.growth", 0.0, Upper::Closed(1.0))
}

/// `tokens.vla-cache.static_top_k` ≥ 1.
pub fn vla_cache_static_top_k<'de, D: Deserializer<'de>>(de: D) -> Result<usize, D::Error> {
    check_min_usize(de, "tokens.vla-cache.static_top_k", 1)
}

/// `pruning.channel_multiple` ≥ 1.
pub fn channel_multiple<'de, D: Deserializer<'de>>(de: D) -> Result<usize, D::Error> {
    check_min_usize(de, "pruning.channel_multiple", 1)
}

/// `model.threads` ≥ 0 (0: one per logical CPU).
pub fn threads<'de, D: Deserializer<'de>>(de: D) -> Result<usize, D::Error> {
    check_min_usize(de, "model.threads", 0)
}

/// `model.seed`: a non-negative integer.
pub fn seed<'de, D: Deserializer<'de>>(de: D) -> Result<u64, D::Error> {
    let v = i64::deserialize(de)?;
    u64::try_from(v)
        .map_err(|_| serde::de::Error::custom(format!("`model.seed` must be >= 0, found {v}")))
}

/// `pruning.skip_layers`: distinct non-negative layer indices, kept sorted.
pub fn skip_layers<'de, D: Deserializer<'de>>(de: D) -> Result<Vec<usize>, D::Error> {
    let raw = Vec::<i64>::deserialize(de)?;
    let mut out = Vec::with_capacity(raw.len());
    for v in raw {
        let l = usize::try_from(v).map_err(|_| {
            serde::de::Error::custom(format!(
                "`pruning.skip_layers` holds layer indices >= 0, found {v}"
            ))
        })?;
        if out.contains(&l) {
            return Err(serde::de::Error::custom(format!(
                "`pruning.skip_layers` lists layer {l} twice"
            )));
        }
        out.push(l);
    }
    out.sort_unstable();
    Ok(out)
}

/// A positive integer (a model dimension).
pub fn positive<'de, D: Deserializer<'de>>(de: D) -> Result<usize, D::Error> {
    let v = i64::deserialize(de)?;
    if v >= 1 {
        Ok(v as usize)
    } else {
        Err(serde::de::Error::custom(format!(
            "a model dimension must be a positive integer, found {v}"
        )))
    }
}

/// An optional positive integer.
pub fn positive_opt<'de, D: Deserializer<'de>>(de: D) -> Result<Option<usize>, D::Error> {
    positive(de).map(Some)
}

/// `model.cfg_scale` ∈ [1, 100] (1: no guidance).
pub fn cfg_scale<'de, D: Deserializer<'de>>(de: D) -> Result<Option<f64>, D::Error> {
    check_f64(de, "model.cfg_scale", 1.0, Upper::Closed(100.0)).map(Some)
}

/// `model.ddim_steps` ∈ [1, 100] (the base diffusion has 100 steps).
pub fn ddim_steps<'de, D: Deserializer<'de>>(de: D) -> Result<Option<usize>, D::Error> {
    let v = check_min_usize(de, "model.ddim_steps", 1)?;
    if v <= 100 {
        Ok(Some(v))
    } else {
        Err(serde::de::Error::custom(format!(
            "`model.ddim_steps` must be at most 100 (the diffusion's step count), found {v}"
        )))
    }
}

/// `model.ensemble.alpha` ∈ [0, 100].
pub fn ensemble_alpha<'de, D: Deserializer<'de>>(de: D) -> Result<f64, D::Error> {
    check_f64(de, "model.ensemble.alpha", 0.0, Upper::Closed(100.0))
}

/// `serve.max_message_mib` ∈ [1, 4096].
pub fn max_message_mib<'de, D: Deserializer<'de>>(de: D) -> Result<usize, D::Error> {
    let v = check_min_usize(de, "serve.max_message_mib", 1)?;
    if v <= 4096 {
        Ok(v)
    } else {
        Err(serde::de::Error::custom(format!(
            "`serve.max_message_mib` must be at most 4096, found {v}"
        )))
    }
}

/// `serve.concurrent_inferences` ≥ 1.
pub fn concurrent_inferences<'de, D: Deserializer<'de>>(de: D) -> Result<usize, D::Error> {
    check_min_usize(de, "serve.concurrent_inferences", 1)
}

/// `serve.test_inference_delay_s` ∈ [0, 600].
pub fn test_inference_delay_s<'de, D: Deserializer<'de>>(de: D) -> Result<f64, D::Error> {
    check_f64(
        de,
        "serve.test_inference_delay_s",
        0.0,
        Upper::Closed(600.0),
    )
}
