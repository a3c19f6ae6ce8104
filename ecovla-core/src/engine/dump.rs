//! Writing what the engine computed: `--dump-pruning` (every update's intermediate
//! quantities) and calibration energies, both as safetensors.
//!
//! Dump layout (the engine issue's contract): for every trigger step `t` and pruned block,
//! `step{t}.layer{l}.{mlp|attn}.{energy|history_prev|fused|score|kept}`, and once per block
//! `layer{l}.{mlp|attn}.weight_norm`. `energy`, `history_prev`, `fused` and `weight_norm`
//! are per channel (attention: o_proj input channels, heads × head_dim); `score` is per
//! group; `kept` holds the kept group indices ascending, as I64. Enough to recompute every
//! pattern from the dump alone. With a visual-token reduction, every step `t` also has
//! `step{t}.tokens.kept`: the kept visual tokens' LLM input positions, ascending, as I64.

use std::collections::HashMap;
use std::path::Path;

use crate::eap::{BlockDescriptor, EnergySet};
use crate::orchestration::UpdateRecord;
use ecovla_checkpoint::write_safetensors;
use ecovla_kernels::Tensor;

use super::settings::calibration_tensor_name;
use super::EngineError;

fn vector(name: String, v: &[f32]) -> (String, Tensor) {
    let t = Tensor::from_f32(vec![v.len()], v).expect("a vector's shape matches its length");
    (name, t)
}

fn indices(name: String, v: impl IntoIterator<Item = i64>) -> (String, Tensor) {
    let v: Vec<i64> = v.into_iter().collect();
    let t = Tensor::from_i64(vec![v.len()], &v).expect("a vector's shape matches its length");
    (name, t)
}

/// Writes the `--dump-pruning` file from the recorded updates `(step, record)` and the
/// recorded kept visual tokens `(step, positions)`.
pub fn write_pruning_dump(
    path: &Path,
    blocks: &[BlockDescriptor],
    updates: &[(u64, UpdateRecord)],
    tokens: &[(u64, Vec<usize>)],
) -> Result<(), EngineError> {
    let mut tensors: Vec<(String, Tensor)> = blocks
        .iter()
        .map(|b| {
            vector(
                format!("{}.weight_norm", b.key()),
                &b.weight_stats.l4_squared,
            )
        })
        .collect();
    for (step, record) in updates {
        for (block, rec) in blocks.iter().zip(&record.blocks) {
            if !rec.pruned {
                continue;
            }
            let p = format!("step{step}.{}", block.key());
            tensors.push(vector(format!("{p}.energy"), &rec.energy));
            tensors.push(vector(format!("{p}.history_prev"), &rec.history_prev));
            tensors.push(vector(format!("{p}.fused"), &rec.fused));
            tensors.push(vector(format!("{p}.score"), &rec.score));
            tensors.push(indices(
                format!("{p}.kept"),
                rec.kept.iter().map(|&k| i64::from(k)),
            ));
        }
    }
    for (step, kept) in tokens {
        let kept = kept.iter().map(|&p| p as i64);
        tensors.push(indices(format!("step{step}.tokens.kept"), kept));
    }
    let steps: Vec<String> = updates.iter().map(|(s, _)| s.to_string()).collect();
    let metadata = HashMap::from([
        ("format".to_string(), "ecovla-pruning-dump".to_string()),
        ("trigger_steps".to_string(), steps.join(",")),
    ]);
    Ok(write_safetensors(path, &tensors, metadata)?)
}

/// Writes calibration energies (`layer{l}.{mlp|attn}.energy`) as `ecovla calibrate` does.
pub fn write_calibration(
    path: &Path,
    blocks: &[BlockDescriptor],
    energies: &EnergySet,
    frames: usize,
) -> Result<(), EngineError> {
    let tensors: Vec<(String, Tensor)> = blocks
        .iter()
        .enumerate()
        .map(|(b, block)| vector(calibration_tensor_name(block), energies.block(b)))
        .collect();
    let metadata = HashMap::from([
        ("format".to_string(), "ecovla-calibration".to_string()),
        ("frames".to_string(), frames.to_string()),
    ]);
    Ok(write_safetensors(path, &tensors, metadata)?)
}
