//! Sharded safetensors checkpoints: `model.safetensors.index.json` maps every tensor name
//! to the shard file (beside the index) that holds it. The index is authoritative: shards
//! are read in name order, each indexed tensor must be in the shard it is mapped to, and a
//! shard's tensors that the index does not list are not loaded.

use std::collections::{BTreeMap, HashMap};
use std::path::{Component, Path, PathBuf};

use serde::Deserialize;

use super::error::CheckpointError;
use super::safetensors;
use ecovla_kernels::tensor::Tensor;

/// File name of the index in a Hugging Face checkpoint directory.
pub const INDEX_FILE_NAME: &str = "model.safetensors.index.json";

#[derive(Deserialize)]
struct Index {
    weight_map: BTreeMap<String, String>,
}

/// One shard's tensors, as `(stored name, tensor)`.
pub(crate) struct Shard {
    pub path: PathBuf,
    pub tensors: Vec<(String, Tensor)>,
}

/// Reads the index at `index_path` and every shard it names.
pub(crate) fn read_index(index_path: &Path) -> Result<Vec<Shard>, CheckpointError> {
    let text = std::fs::read(index_path).map_err(|e| CheckpointError::io(index_path, e))?;
    let corrupt = |detail: String| CheckpointError::CorruptIndex {
        file: index_path.to_path_buf(),
        detail,
    };
    let index: Index = serde_json::from_slice(&text).map_err(|e| corrupt(e.to_string()))?;
    let dir = index_path.parent().unwrap_or(Path::new("."));

    let mut by_shard: BTreeMap<&str, Vec<&str>> = BTreeMap::new();
    for (tensor, shard) in &index.weight_map {
        let is_plain_name = Path::new(shard)
            .components()
            .all(|c| matches!(c, Component::Normal(_)));
        if shard.is_empty() || !is_plain_name {
            return Err(corrupt(format!(
                "tensor `{tensor}` maps to `{shard}`, which is not a file name beside the index"
            )));
        }
        by_shard.entry(shard).or_default().push(tensor);
    }

    let mut shards = Vec::with_capacity(by_shard.len());
    for (shard, wanted) in by_shard {
        let path = dir.join(shard);
        if !path.is_file() {
            return Err(CheckpointError::MissingShard {
                index: index_path.to_path_buf(),
                shard: path,
                tensor: wanted[0].to_string(),
            });
        }
        let mut stored: HashMap<String, Tensor> =
            safetensors::read_file(&path)?.into_iter().collect();
        let mut tensors = Vec::with_capacity(wanted.len());
        for name in wanted {
            let tensor = stored
                .remove(name)
                .ok_or_else(|| CheckpointError::TensorNotInShard {
                    index: index_path.to_path_buf(),
                    shard: path.clone(),
                    tensor: name.to_string(),
                })?;
            tensors.push((name.to_string(), tensor));
        }
        shards.push(Shard { path, tensors });
    }
    Ok(shards)
}
