//! One `.safetensors` file, memory-mapped: every tensor points into the map (no copy).
//!
//! Layout: an 8-byte little-endian header length `n`, `n` bytes of JSON
//! (`{name: {dtype, shape, data_offsets: [start, end]}, "__metadata__": {…}}`), then the
//! data section; offsets are relative to the start of the data section.

use std::collections::HashMap;
use std::path::Path;
use std::sync::Arc;

use safetensors::tensor::TensorInfo;
use safetensors::Dtype;

use super::error::CheckpointError;
use super::mmap_file;
use ecovla_kernels::tensor::{checked_numel, DType, Tensor};

/// Largest header accepted, the same bound the safetensors crate uses.
const MAX_HEADER_BYTES: u64 = 100_000_000;
const LENGTH_PREFIX_BYTES: u64 = 8;

fn dtype_of(dtype: Dtype) -> Option<DType> {
    Some(match dtype {
        Dtype::BOOL => DType::Bool,
        Dtype::U8 => DType::U8,
        Dtype::I8 => DType::I8,
        Dtype::I16 => DType::I16,
        Dtype::I32 => DType::I32,
        Dtype::I64 => DType::I64,
        Dtype::F16 => DType::F16,
        Dtype::BF16 => DType::BF16,
        Dtype::F32 => DType::F32,
        Dtype::F64 => DType::F64,
        _ => return None,
    })
}

/// Reads the header of `path` and returns its tensors (stored names, in offset order),
/// each a view of the file's memory map.
pub(crate) fn read_file(path: &Path) -> Result<Vec<(String, Tensor)>, CheckpointError> {
    let buffer = mmap_file(path)?;
    let bytes = buffer.as_slice();
    let file_len = bytes.len() as u64;
    let corrupt = |detail: String| CheckpointError::CorruptHeader {
        file: path.to_path_buf(),
        detail,
    };

    let Some(prefix) = bytes.get(..LENGTH_PREFIX_BYTES as usize) else {
        return Err(CheckpointError::Truncated {
            file: path.to_path_buf(),
            what: "the 8-byte header length".into(),
            expected: LENGTH_PREFIX_BYTES,
            found: file_len,
        });
    };
    let mut le = [0u8; 8];
    le.copy_from_slice(prefix);
    let header_len = u64::from_le_bytes(le);
    if header_len > MAX_HEADER_BYTES {
        return Err(corrupt(format!(
            "header length {header_len} exceeds the {MAX_HEADER_BYTES}-byte limit"
        )));
    }
    let data_start = LENGTH_PREFIX_BYTES + header_len;
    if data_start > file_len {
        return Err(corrupt(format!(
            "header length {header_len} (+8) is larger than the file ({file_len} bytes)"
        )));
    }
    let header = &bytes[LENGTH_PREFIX_BYTES as usize..data_start as usize];
    let entries: HashMap<String, serde_json::Value> = serde_json::from_slice(header)
        .map_err(|e| corrupt(format!("header is not a JSON object: {e}")))?;
    let data_len = file_len - data_start;

    let mut infos = Vec::with_capacity(entries.len());
    for (name, value) in entries {
        if name == "__metadata__" {
            continue;
        }
        let info: TensorInfo =
            serde_json::from_value(value).map_err(|e| corrupt(format!("tensor `{name}`: {e}")))?;
        infos.push((name, info));
    }
    infos.sort_by(|a, b| a.1.data_offsets.cmp(&b.1.data_offsets).then(a.0.cmp(&b.0)));

    let mut tensors = Vec::with_capacity(infos.len());
    for (name, info) in infos {
        let dtype = dtype_of(info.dtype).ok_or_else(|| CheckpointError::UnsupportedDType {
            file: path.to_path_buf(),
            tensor: name.clone(),
            dtype: format!("{:?}", info.dtype),
        })?;
        let (start, end) = (info.data_offsets.0 as u64, info.data_offsets.1 as u64);
        let needed = checked_numel(&info.shape)
            .and_then(|n| n.checked_mul(dtype.size_bytes()))
            .ok_or_else(|| corrupt(format!("tensor `{name}`: shape {:?} overflows", info.shape)))?;
        if end < start || end - start != needed as u64 {
            return Err(corrupt(format!(
                "tensor `{name}`: data_offsets [{start}, {end}] hold {} bytes, \
                 shape {:?} of {dtype} needs {needed}",
                end.saturating_sub(start),
                info.shape
            )));
        }
        if end > data_len {
            return Err(CheckpointError::Truncated {
                file: path.to_path_buf(),
                what: format!("tensor `{name}` (data bytes {start}..{end})"),
                expected: data_start.saturating_add(end),
                found: file_len,
            });
        }
        let tensor = Tensor::from_buffer(
            info.shape,
            dtype,
            Arc::clone(&buffer),
            (data_start + start) as usize,
            needed,
        )
        .map_err(|source| CheckpointError::BadTensor {
            file: path.to_path_buf(),
            tensor: name.clone(),
            source,
        })?;
        tensors.push((name, tensor));
    }
    Ok(tensors)
}
