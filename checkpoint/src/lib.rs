//! Checkpoint loading: safetensors (single file or sharded with
//! `model.safetensors.index.json`) and PyTorch `.pt` state dicts, memory-mapped, into one
//! name → [`Tensor`] store.
//!
//! ```no_run
//! use ecovla_checkpoint::{Checkpoint, LoadOptions, NameRemap};
//!
//! let options = LoadOptions::default().remap(NameRemap::new().strip_prefix("module."));
//! let head = Checkpoint::open_with("ckpt/action_head--150000_checkpoint.pt", &options)?;
//! let w = head.get_with_shape("model.fc2.weight", &[7, 4096])?;
//! let view = w.weight_view()?; // bf16 bytes of the memory map, no copy
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```
//!
//! Dtype policy: tensors keep the dtype they are stored in (a bf16 checkpoint stays bf16 in
//! memory, mapped from the file); computation converts to f32 (the kernels read bf16/f16
//! while packing, [`Tensor::to_f32_vec`] for small tensors). [`DTypePolicy::UpcastSmall`]
//! converts small float tensors (norms, biases) to owned f32 at load instead.

mod atomic;
mod budget;
mod error;
mod pickle;
mod remap;
mod safetensors;
mod sharded;
mod torch_pt;
mod writer;

use std::collections::BTreeMap;
use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use ecovla_kernels::WeightView;
use memmap2::Mmap;

pub use atomic::{write_atomically, write_file_atomically};
pub use budget::{default_memory_cap, parse_memory_size, MEMORY_CAP_ENV};
pub use error::{CheckpointError, TensorOrigin};
pub use remap::NameRemap;
pub use sharded::INDEX_FILE_NAME;
pub use writer::write_safetensors;

use ecovla_kernels::tensor::{Buffer, DType, Tensor};

/// The restricted pickle reader on its own, for the fuzz targets under `fuzz/` (a
/// `.pt` file's pickle sits behind the zip's checksums, which a fuzzer rarely gets past).
/// Not a stable API.
#[cfg(feature = "fuzzing")]
#[doc(hidden)]
pub fn parse_pickle_for_fuzzing(data: &[u8]) -> Result<(), String> {
    pickle::parse(data)
        .map(|_| ())
        .map_err(|e| format!("{e:?}"))
}

/// Whether float tensors keep their stored dtype.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub enum DTypePolicy {
    /// Keep every tensor in its stored dtype (the default).
    #[default]
    KeepStored,
    /// Convert float tensors (bf16, f16, f64) with at most `max_numel` elements to owned
    /// f32 at load; larger tensors stay as stored.
    UpcastSmall { max_numel: usize },
}

/// How to load: name remapping, dtype policy, and how much memory the load may allocate.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct LoadOptions {
    pub remap: NameRemap,
    pub dtype_policy: DTypePolicy,
    /// The most bytes the load may allocate (beyond its memory maps); `None`:
    /// [`default_memory_cap`].
    pub memory_cap: Option<u64>,
}

impl LoadOptions {
    pub fn remap(mut self, remap: NameRemap) -> Self {
        self.remap = remap;
        self
    }

    pub fn dtype_policy(mut self, policy: DTypePolicy) -> Self {
        self.dtype_policy = policy;
        self
    }

    pub fn memory_cap(mut self, bytes: u64) -> Self {
        self.memory_cap = Some(bytes);
        self
    }
}

struct Entry {
    tensor: Tensor,
    origin: TensorOrigin,
}

/// The tensors of one checkpoint, by (remapped) name.
///
/// Opening a directory reads `model.safetensors.index.json` and its shards if the index is
/// there, else `model.safetensors`, else every `*.safetensors` file in name order (names
/// must then be unique across files). `.pt` files are opened one by one (a checkpoint
/// directory holds several unrelated ones, such as OpenVLA-OFT's action head and proprio
/// projector).
pub struct Checkpoint {
    path: PathBuf,
    files: Vec<PathBuf>,
    entries: BTreeMap<String, Entry>,
    /// `.pt` dict entries that are neither tensors nor dicts: (file, stored name, kind).
    other_entries: Vec<(PathBuf, String, &'static str)>,
}

/// Memory-maps `path` read-only.
pub(crate) fn mmap_file(path: &Path) -> Result<Arc<Buffer>, CheckpointError> {
    let file = File::open(path).map_err(|e| CheckpointError::io(path, e))?;
    // SAFETY: the map is read-only and private to this process. Like every reader of
    // memory-mapped checkpoints, we rely on the file not being truncated or rewritten
    // while it is loaded; every range handed out is bounds-checked against the map.
    let map = unsafe { Mmap::map(&file) }.map_err(|e| CheckpointError::io(path, e))?;
    Ok(Arc::new(Buffer::Mapped(map)))
}

/// Reads the first bytes of a file to tell a zip (`torch.save`) from safetensors.
fn is_torch_zip(path: &Path) -> Result<bool, CheckpointError> {
    use std::io::Read;
    let mut magic = [0u8; 4];
    let mut file = File::open(path).map_err(|e| CheckpointError::io(path, e))?;
    let n = file
        .read(&mut magic)
        .map_err(|e| CheckpointError::io(path, e))?;
    let is_pt_name = path
        .extension()
        .and_then(|e| e.to_str())
        .is_some_and(|e| matches!(e, "pt" | "pth" | "bin" | "ckpt"));
    Ok(torch_pt::looks_like_zip(&magic[..n]) || is_pt_name)
}

/// The files to read for a directory: the index, else `model.safetensors`, else every
/// `*.safetensors` in name order.
fn files_in_dir(dir: &Path) -> Result<Vec<PathBuf>, CheckpointError> {
    let index = dir.join(INDEX_FILE_NAME);
    if index.is_file() {
        return Ok(vec![index]);
    }
    let single = dir.join("model.safetensors");
    if single.is_file() {
        return Ok(vec![single]);
    }
    let mut found = Vec::new();
    for entry in std::fs::read_dir(dir).map_err(|e| CheckpointError::io(dir, e))? {
        let path = entry.map_err(|e| CheckpointError::io(dir, e))?.path();
        if path.is_file() && path.extension().is_some_and(|e| e == "safetensors") {
            found.push(path);
        }
    }
    if found.is_empty() {
        return Err(CheckpointError::NoCheckpointFiles {
            dir: dir.to_path_buf(),
        });
    }
    found.sort();
    Ok(found)
}

impl Checkpoint {
    /// Opens a checkpoint with the default options (names as stored, dtypes as stored).
    pub fn open(path: impl AsRef<Path>) -> Result<Self, CheckpointError> {
        Self::open_with(path, &LoadOptions::default())
    }

    /// Opens `path`: a directory (see [`Checkpoint`] on what it reads), a
    /// `*.index.json` shard index, a `.safetensors` file, or a `torch.save` file
    /// (`.pt`/`.pth`/`.bin`/`.ckpt` or any zip).
    pub fn open_with(
        path: impl AsRef<Path>,
        options: &LoadOptions,
    ) -> Result<Self, CheckpointError> {
        let path = path.as_ref();
        let files = if path.is_dir() {
            files_in_dir(path)?
        } else if path.is_file() {
            vec![path.to_path_buf()]
        } else {
            return Err(CheckpointError::io(
                path,
                std::io::Error::new(std::io::ErrorKind::NotFound, "no such file or directory"),
            ));
        };

        let cap = match options.memory_cap {
            Some(cap) => cap,
            None => default_memory_cap()?,
        };
        let mut budget = budget::AllocationBudget::new(cap);
        let mut checkpoint = Checkpoint {
            path: path.to_path_buf(),
            files: Vec::new(),
            entries: BTreeMap::new(),
            other_entries: Vec::new(),
        };
        for file in files {
            let is_index = file
                .file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| n.ends_with(".index.json"));
            if is_index {
                checkpoint.files.push(file.clone());
                for shard in sharded::read_index(&file)? {
                    checkpoint.insert_all(&shard.path, shard.tensors, options, &mut budget)?;
                }
            } else if is_torch_zip(&file)? {
                let contents = torch_pt::read_file(&file, &mut budget)?;
                checkpoint.insert_all(&file, contents.tensors, options, &mut budget)?;
                checkpoint.other_entries.extend(
                    contents
                        .other
                        .into_iter()
                        .map(|(name, kind)| (file.clone(), name, kind)),
                );
            } else {
                let tensors = safetensors::read_file(&file)?;
                checkpoint.insert_all(&file, tensors, options, &mut budget)?;
            }
        }
        Ok(checkpoint)
    }

    fn insert_all(
        &mut self,
        file: &Path,
        tensors: Vec<(String, Tensor)>,
        options: &LoadOptions,
        budget: &mut budget::AllocationBudget,
    ) -> Result<(), CheckpointError> {
        if !self.files.iter().any(|f| f == file) {
            self.files.push(file.to_path_buf());
        }
        for (stored_name, tensor) in tensors {
            let name = options.remap.apply(&stored_name);
            let origin = TensorOrigin {
                file: file.to_path_buf(),
                stored_name,
            };
            if let Some(first) = self.entries.get(&name) {
                return Err(CheckpointError::DuplicateTensor {
                    name,
                    first: first.origin.clone(),
                    second: origin,
                });
            }
            let tensor = match options.dtype_policy {
                DTypePolicy::UpcastSmall { max_numel }
                    if tensor.dtype().is_float()
                        && tensor.dtype() != DType::F32
                        && tensor.numel() <= max_numel =>
                {
                    let bytes = tensor.numel() as u64 * 4;
                    budget.reserve(file, || format!("the f32 copy of `{name}`"), bytes)?;
                    tensor
                        .to_f32()
                        .map_err(|source| CheckpointError::BadTensor {
                            file: file.to_path_buf(),
                            tensor: name.clone(),
                            source,
                        })?
                }
                _ => tensor,
            };
            self.entries.insert(name, Entry { tensor, origin });
        }
        Ok(())
    }

    /// The path that was opened.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Every file that was read (index and shards, or the single file).
    pub fn files(&self) -> &[PathBuf] {
        &self.files
    }

    /// Tensor names after remapping, sorted.
    pub fn names(&self) -> impl Iterator<Item = &str> {
        self.entries.keys().map(String::as_str)
    }

    /// `(name, tensor)` pairs, sorted by name.
    pub fn iter(&self) -> impl Iterator<Item = (&str, &Tensor)> {
        self.entries.iter().map(|(n, e)| (n.as_str(), &e.tensor))
    }

    pub fn len(&self) -> usize {
        self.entries.len()
    }

    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }

    /// The entries of `.pt` dicts that hold neither a tensor nor a dict (an `int` epoch, a
    /// list, a string), which are not loaded: `(file, stored name, kind)`. A loader whose
    /// format has only tensors and dicts refuses them by name.
    pub fn other_entries(&self) -> &[(PathBuf, String, &'static str)] {
        &self.other_entries
    }

    pub fn contains(&self, name: &str) -> bool {
        self.entries.contains_key(name)
    }

    /// The file and stored name a tensor came from.
    pub fn origin(&self, name: &str) -> Option<&TensorOrigin> {
        self.entries.get(name).map(|e| &e.origin)
    }

    /// The tensor called `name` (after remapping).
    pub fn get(&self, name: &str) -> Result<&Tensor, CheckpointError> {
        self.entries
            .get(name)
            .map(|e| &e.tensor)
            .ok_or_else(|| CheckpointError::MissingTensors {
                file: self.path.clone(),
                names: vec![name.to_string()],
            })
    }

    /// The tensor called `name`, which must have shape `expected`.
    pub fn get_with_shape(
        &self,
        name: &str,
        expected: &[usize],
    ) -> Result<&Tensor, CheckpointError> {
        let tensor = self.get(name)?;
        if tensor.shape() != expected {
            return Err(CheckpointError::ShapeMismatch {
                file: self.file_of(name),
                tensor: name.to_string(),
                expected: expected.to_vec(),
                found: tensor.shape().to_vec(),
            });
        }
        Ok(tensor)
    }

    /// A float weight of shape `expected` as the kernels read it (stored dtype, no copy).
    pub fn weight(
        &self,
        name: &str,
        expected: &[usize],
    ) -> Result<WeightView<'_>, CheckpointError> {
        let tensor = self.get_with_shape(name, expected)?;
        tensor
            .weight_view()
            .map_err(|_| CheckpointError::UnsupportedDType {
                file: self.file_of(name),
                tensor: name.to_string(),
                dtype: format!("{} (a weight must be F32, BF16 or F16)", tensor.dtype()),
            })
    }

    /// Checks that every name is present; the error lists all missing names at once.
    pub fn require_all<I, S>(&self, names: I) -> Result<(), CheckpointError>
    where
        I: IntoIterator<Item = S>,
        S: AsRef<str>,
    {
        let missing: Vec<String> = names
            .into_iter()
            .filter(|n| !self.contains(n.as_ref()))
            .map(|n| n.as_ref().to_string())
            .collect();
        if missing.is_empty() {
            Ok(())
        } else {
            Err(CheckpointError::MissingTensors {
                file: self.path.clone(),
                names: missing,
            })
        }
    }

    fn file_of(&self, name: &str) -> PathBuf {
        self.origin(name)
            .map(|o| o.file.clone())
            .unwrap_or_else(|| self.path.clone())
    }
}

impl std::fmt::Debug for Checkpoint {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Checkpoint")
            .field("path", &self.path)
            .field("files", &self.files)
            .field("tensors", &self.entries.len())
            .finish()
    }
}
