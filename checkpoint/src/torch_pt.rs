//! PyTorch `.pt` files as `torch.save` writes them (the zip format of torch ≥ 1.6).
//!
//! The archive holds one top folder (the file stem at save time, so it is discovered, not
//! assumed) with `data.pkl` (the pickled object), `data/<key>` (one record per storage),
//! `byteorder`, `version` and a few bookkeeping records. The pickle is read by the
//! restricted reader in [`super::pickle`]; nested dicts are flattened into `.`-joined
//! names and every non-tensor leaf (ints, strings, `_metadata`) is skipped.
//!
//! Storage records that are stored uncompressed (what `torch.save` writes, 64-byte
//! aligned) are used in place: tensors are ranges of the file's memory map. Compressed
//! records (a re-zipped file) are decompressed once into memory and shared by the tensors
//! that view them. Contiguous views (any storage offset) are zero-copy; a non-contiguous
//! view (e.g. a saved transpose) is copied into a new row-major tensor.

use std::collections::HashMap;
use std::io::{Cursor, Read};
use std::path::Path;
use std::rc::Rc;
use std::sync::Arc;

use zip::result::ZipError;
use zip::{CompressionMethod, ZipArchive};

use super::budget::AllocationBudget;
use super::error::CheckpointError;
use super::mmap_file;
use super::pickle::{self, Pickle, PickleErrorKind, TensorRef, Value};
use ecovla_kernels::tensor::{checked_numel, Buffer, Tensor};

/// Largest `data.pkl` accepted; a state dict's pickle is kilobytes to a few megabytes.
const MAX_PICKLE_BYTES: u64 = 1 << 30;
/// Deepest dict nesting accepted when flattening.
const MAX_DEPTH: usize = 64;

const ZIP_MAGIC: &[u8] = b"PK\x03\x04";

/// Whether `bytes` start like a `torch.save` zip archive.
pub(crate) fn looks_like_zip(bytes: &[u8]) -> bool {
    bytes.starts_with(ZIP_MAGIC)
}

/// A storage's bytes: `len` bytes of `buffer` from `start`.
struct StorageBytes {
    buffer: Arc<Buffer>,
    start: usize,
    len: usize,
}

/// Reads every tensor of the state dict in `path`, with `.`-joined names.
/// The tensors of a `torch.save` file, and the dict entries that hold neither a tensor nor
/// a dict (name, kind), which are skipped.
pub(crate) struct PtContents {
    pub tensors: Vec<(String, Tensor)>,
    pub other: Vec<(String, &'static str)>,
}

pub(crate) fn read_file(
    path: &Path,
    budget: &mut AllocationBudget,
) -> Result<PtContents, CheckpointError> {
    let buffer = mmap_file(path)?;
    let bytes = buffer.as_slice();
    let archive_error = |detail: String| CheckpointError::CorruptArchive {
        file: path.to_path_buf(),
        detail,
    };
    if !looks_like_zip(bytes) {
        let detail = if bytes.first() == Some(&0x80) {
            "a legacy (pre-1.6, non-zip) torch.save file; re-save it with a current torch"
        } else {
            "not a zip archive, so not a torch.save file"
        };
        return Err(CheckpointError::UnsupportedFormat {
            file: path.to_path_buf(),
            detail: detail.into(),
        });
    }
    let mut zip = ZipArchive::new(Cursor::new(bytes)).map_err(|e| archive_error(e.to_string()))?;

    let names: Vec<String> = zip
        .file_names()
        .filter_map(Result::ok)
        .map(String::from)
        .collect();
    let pickles: Vec<&String> = names
        .iter()
        .filter(|n| n.ends_with("/data.pkl") && n.matches('/').count() == 1)
        .collect();
    let pkl_name = match pickles[..] {
        [one] => one.clone(),
        [] => return Err(archive_error("no <archive>/data.pkl record".into())),
        _ => {
            return Err(archive_error(
                "more than one <archive>/data.pkl record".into(),
            ))
        }
    };
    let prefix = &pkl_name[..pkl_name.len() - "data.pkl".len()];

    if let Ok(entry) = zip.by_name(&format!("{prefix}byteorder")) {
        let mut order = String::new();
        entry
            .take(16)
            .read_to_string(&mut order)
            .map_err(|e| archive_error(format!("byteorder record: {e}")))?;
        if order != "little" {
            return Err(CheckpointError::UnsupportedFormat {
                file: path.to_path_buf(),
                detail: format!("byteorder `{order}` (only little-endian files are supported)"),
            });
        }
    }

    let pkl = read_record(&mut zip, &pkl_name, MAX_PICKLE_BYTES, path, budget, |e| {
        archive_error(format!("{pkl_name}: {e}"))
    })?;
    let pickle = pickle::parse(&pkl).map_err(|e| {
        let (file, entry, offset) = (path.to_path_buf(), pkl_name.clone(), e.offset);
        match e.kind {
            PickleErrorKind::UnsupportedOpcode { opcode, name } => {
                CheckpointError::UnsupportedPickleOpcode {
                    file,
                    entry,
                    offset,
                    opcode,
                    name,
                }
            }
            PickleErrorKind::DisallowedGlobal { module, name } => {
                CheckpointError::DisallowedPickleGlobal {
                    file,
                    entry,
                    offset,
                    module,
                    name,
                }
            }
            PickleErrorKind::Malformed(detail) => CheckpointError::MalformedPickle {
                file,
                entry,
                offset,
                detail,
            },
        }
    })?;

    let mut refs = Vec::new();
    let mut other = Vec::new();
    if pickle.dict_items(&pickle.root).is_none() {
        return Err(CheckpointError::UnsupportedFormat {
            file: path.to_path_buf(),
            detail: "the saved object is not a dict (state dict)".into(),
        });
    }
    flatten(&pickle, &pickle.root, "", 0, &mut refs, &mut other).map_err(archive_error)?;

    let mut storages: HashMap<String, Rc<StorageBytes>> = HashMap::new();
    let mut tensors = Vec::with_capacity(refs.len());
    for (name, tref) in refs {
        let storage = match storages.get(&tref.storage.key) {
            Some(s) => Rc::clone(s),
            None => {
                let s = Rc::new(load_storage(
                    path, &buffer, &mut zip, prefix, &name, &tref, budget,
                )?);
                storages.insert(tref.storage.key.clone(), Rc::clone(&s));
                s
            }
        };
        let tensor = build_tensor(path, &name, &tref, &storage, budget)?;
        tensors.push((name, tensor));
    }
    Ok(PtContents { tensors, other })
}

/// Reads a whole record (decompressing if needed), refusing more than `limit` bytes and
/// reserving what it declares in `budget` first. A problem of the record itself goes
/// through `corrupt`, which names the record the way the caller wants.
fn read_record(
    zip: &mut ZipArchive<Cursor<&[u8]>>,
    name: &str,
    limit: u64,
    file: &Path,
    budget: &mut AllocationBudget,
    corrupt: impl Fn(String) -> CheckpointError,
) -> Result<Vec<u8>, CheckpointError> {
    let entry = zip.by_name(name).map_err(|e| corrupt(e.to_string()))?;
    let declared = entry.size();
    if declared > limit {
        return Err(corrupt(format!(
            "{declared} bytes exceeds the {limit}-byte limit"
        )));
    }
    budget.reserve(file, || format!("record {name}"), declared)?;
    let mut out = Vec::with_capacity(declared as usize);
    entry
        .take(limit + 1)
        .read_to_end(&mut out)
        .map_err(|e| corrupt(e.to_string()))?;
    if out.len() as u64 != declared {
        return Err(corrupt(format!(
            "declared {declared} bytes, decompressed {}",
            out.len()
        )));
    }
    Ok(out)
}

/// Collects `(name, tensor)` pairs from nested dicts, in pickle order, and the names and
/// kinds of the entries that are neither.
fn flatten(
    pickle: &Pickle,
    value: &Value,
    prefix: &str,
    depth: usize,
    out: &mut Vec<(String, Rc<TensorRef>)>,
    other: &mut Vec<(String, &'static str)>,
) -> Result<(), String> {
    let Some(items) = pickle.dict_items(value) else {
        return Ok(());
    };
    if depth > MAX_DEPTH {
        return Err(format!(
            "dicts nested more than {MAX_DEPTH} deep under `{prefix}`"
        ));
    }
    for (key, v) in items {
        let key = match key {
            Value::Str(s) => s.to_string(),
            Value::Int(i) => i.to_string(),
            _ => continue,
        };
        let name = if prefix.is_empty() {
            key
        } else {
            format!("{prefix}.{key}")
        };
        match v {
            Value::Tensor(t) => out.push((name, Rc::clone(t))),
            Value::Dict(_) => flatten(pickle, v, &name, depth + 1, out, other)?,
            _ => other.push((name, v.kind())),
        }
    }
    Ok(())
}

/// Locates the record of `tensor`'s storage; maps it when stored, reads it otherwise.
fn load_storage(
    path: &Path,
    buffer: &Arc<Buffer>,
    zip: &mut ZipArchive<Cursor<&[u8]>>,
    prefix: &str,
    tensor: &str,
    tref: &TensorRef,
    budget: &mut AllocationBudget,
) -> Result<StorageBytes, CheckpointError> {
    let record = format!("{prefix}data/{}", tref.storage.key);
    let archive_error = |detail: String| CheckpointError::CorruptArchive {
        file: path.to_path_buf(),
        detail: format!("{record} (storage of `{tensor}`): {detail}"),
    };
    let elem = tref.storage.dtype.size_bytes() as u64;
    let needed = tref
        .storage
        .numel
        .checked_mul(elem)
        .ok_or_else(|| archive_error("storage size overflows".into()))?;
    let index = zip
        .index_for_name(&record)
        .ok_or_else(|| archive_error("record is missing".into()))?;
    let (method, data_start, size) = {
        let entry = zip
            .by_index_raw(index)
            .map_err(|e: ZipError| archive_error(e.to_string()))?;
        (entry.compression(), entry.data_start(), entry.size())
    };
    if size < needed {
        return Err(CheckpointError::Truncated {
            file: path.to_path_buf(),
            what: format!("storage record {record} of `{tensor}`"),
            expected: needed,
            found: size,
        });
    }
    if method == CompressionMethod::Stored {
        let start = data_start.ok_or_else(|| archive_error("no data offset".into()))?;
        let file_len = buffer.as_slice().len() as u64;
        let end = start.saturating_add(needed);
        if end > file_len {
            return Err(CheckpointError::DataOutOfRange {
                file: path.to_path_buf(),
                tensor: tensor.to_string(),
                start,
                end,
                limit: file_len,
            });
        }
        return Ok(StorageBytes {
            buffer: Arc::clone(buffer),
            start: start as usize,
            len: needed as usize,
        });
    }
    let data = read_record(zip, &record, needed, path, budget, archive_error)?;
    let len = data.len();
    Ok(StorageBytes {
        buffer: Arc::new(Buffer::Owned(data)),
        start: 0,
        len,
    })
}

/// A row-major tensor for `tref`: a range of the storage when contiguous, a copy otherwise.
fn build_tensor(
    path: &Path,
    name: &str,
    tref: &TensorRef,
    storage: &StorageBytes,
    budget: &mut AllocationBudget,
) -> Result<Tensor, CheckpointError> {
    let dtype = tref.storage.dtype;
    let elem = dtype.size_bytes();
    let bad = |source| CheckpointError::BadTensor {
        file: path.to_path_buf(),
        tensor: name.to_string(),
        source,
    };
    let out_of_range = |start: u64, end: u64| CheckpointError::DataOutOfRange {
        file: path.to_path_buf(),
        tensor: name.to_string(),
        start,
        end,
        limit: storage.len as u64,
    };
    let numel = checked_numel(&tref.shape).ok_or_else(|| {
        bad(ecovla_kernels::tensor::TensorError::Overflow {
            op: "torch tensor",
            shape: tref.shape.clone(),
        })
    })?;
    if numel == 0 {
        return Tensor::from_bytes(tref.shape.clone(), dtype, Vec::new()).map_err(bad);
    }
    // Element span the view touches: offset + Σ (size−1)·stride, all checked.
    let span = tref
        .shape
        .iter()
        .zip(&tref.stride)
        .try_fold(tref.offset, |acc, (&d, &s)| {
            (d as u64 - 1)
                .checked_mul(s as u64)
                .and_then(|x| acc.checked_add(x))
        })
        .and_then(|last| last.checked_add(1))
        .and_then(|n| n.checked_mul(elem as u64));
    let start_byte = tref.offset.saturating_mul(elem as u64);
    match span {
        Some(end) if end <= storage.len as u64 => {}
        _ => return Err(out_of_range(start_byte, span.unwrap_or(u64::MAX))),
    }

    if is_contiguous(&tref.shape, &tref.stride) {
        return Tensor::from_buffer(
            tref.shape.clone(),
            dtype,
            Arc::clone(&storage.buffer),
            storage.start + start_byte as usize,
            numel * elem,
        )
        .map_err(bad);
    }
    if numel as u64 > tref.storage.numel {
        return Err(CheckpointError::UnsupportedFormat {
            file: path.to_path_buf(),
            detail: format!(
                "tensor `{name}`: a view of shape {:?} with strides {:?} repeats elements \
                 of its {}-element storage (broadcast views are not supported)",
                tref.shape, tref.stride, tref.storage.numel
            ),
        });
    }
    budget.reserve(
        path,
        || format!("the row-major copy of `{name}`"),
        (numel * elem) as u64,
    )?;
    let src = &storage.buffer.as_slice()[storage.start..storage.start + storage.len];
    let bytes = gather_strided(src, elem, tref.offset as usize, &tref.shape, &tref.stride);
    Tensor::from_bytes(tref.shape.clone(), dtype, bytes).map_err(bad)
}

/// Row-major strides, ignoring dimensions of size 1 (their stride is irrelevant).
fn is_contiguous(shape: &[usize], stride: &[usize]) -> bool {
    let mut expected = 1usize;
    for (&d, &s) in shape.iter().zip(stride).rev() {
        if d != 1 && s != expected {
            return false;
        }
        expected = expected.saturating_mul(d);
    }
    true
}

/// Copies a strided view into row-major order. The caller has checked every index.
fn gather_strided(
    src: &[u8],
    elem: usize,
    offset: usize,
    shape: &[usize],
    stride: &[usize],
) -> Vec<u8> {
    let numel: usize = shape.iter().product();
    let mut out = Vec::with_capacity(numel * elem);
    let mut index = vec![0usize; shape.len()];
    for _ in 0..numel {
        let at = offset + index.iter().zip(stride).map(|(i, s)| i * s).sum::<usize>();
        out.extend_from_slice(&src[at * elem..(at + 1) * elem]);
        for dim in (0..shape.len()).rev() {
            index[dim] += 1;
            if index[dim] < shape[dim] {
                break;
            }
            index[dim] = 0;
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn contiguity_ignores_unit_dims() {
        assert!(is_contiguous(&[2, 3], &[3, 1]));
        assert!(is_contiguous(&[1, 3], &[99, 1]));
        assert!(is_contiguous(&[], &[]));
        assert!(!is_contiguous(&[3, 2], &[1, 3]));
    }

    #[test]
    fn gathers_a_transpose() {
        // storage [0, 1, 2, 3, 4, 5] as 2×3; its transpose is 3×2 with strides (1, 3).
        let src: Vec<u8> = (0u8..6).collect();
        assert_eq!(
            gather_strided(&src, 1, 0, &[3, 2], &[1, 3]),
            vec![0, 3, 1, 4, 2, 5]
        );
        assert_eq!(gather_strided(&src, 1, 1, &[2], &[2]), vec![1, 3]);
    }
}
