//! Writing tensors as one safetensors file (dumps, calibration, `ecovla forward --dump`).

use std::collections::HashMap;
use std::path::Path;

use safetensors::tensor::TensorView;
use safetensors::Dtype;

use super::CheckpointError;
use ecovla_kernels::tensor::{DType, Tensor};

fn safetensors_dtype(dtype: DType) -> Dtype {
    match dtype {
        DType::Bool => Dtype::BOOL,
        DType::U8 => Dtype::U8,
        DType::I8 => Dtype::I8,
        DType::I16 => Dtype::I16,
        DType::I32 => Dtype::I32,
        DType::I64 => Dtype::I64,
        DType::F16 => Dtype::F16,
        DType::BF16 => Dtype::BF16,
        DType::F32 => Dtype::F32,
        DType::F64 => Dtype::F64,
    }
}

/// Writes `tensors` (names unique) with `metadata` to `path`, replacing it all or nothing
/// ([`crate::write_atomically`]).
pub fn write_safetensors(
    path: &Path,
    tensors: &[(String, Tensor)],
    metadata: HashMap<String, String>,
) -> Result<(), CheckpointError> {
    let corrupt = |detail: String| CheckpointError::Write {
        file: path.to_path_buf(),
        detail,
    };
    let views = tensors
        .iter()
        .map(|(name, t)| {
            let bytes = t
                .bytes()
                .map_err(|e| corrupt(format!("tensor `{name}`: {e}")))?;
            TensorView::new(safetensors_dtype(t.dtype()), t.shape().to_vec(), bytes)
                .map(|v| (name.clone(), v))
                .map_err(|e| corrupt(format!("tensor `{name}`: {e}")))
        })
        .collect::<Result<Vec<_>, _>>()?;
    crate::write_atomically(path, |tmp, _| {
        safetensors::tensor::serialize_to_file(views, Some(metadata), tmp).map_err(|e| match e {
            safetensors::SafeTensorError::IoError(source) => CheckpointError::Io {
                path: path.to_path_buf(),
                source,
            },
            other => corrupt(other.to_string()),
        })
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Checkpoint;

    #[test]
    fn round_trip_keeps_names_dtypes_shapes_and_values() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("t.safetensors");
        let a = Tensor::from_f32(vec![2, 3], &[1.0, 2.0, 3.0, 4.0, 5.0, 6.0]).unwrap();
        let b = Tensor::from_i64(vec![2], &[7, -8]).unwrap();
        write_safetensors(
            &path,
            &[("a".into(), a), ("b.kept".into(), b)],
            HashMap::from([("format".into(), "test".into())]),
        )
        .unwrap();
        let c = Checkpoint::open(&path).unwrap();
        assert_eq!(c.get("a").unwrap().shape(), &[2, 3]);
        assert_eq!(c.get("a").unwrap().to_f32_vec().unwrap()[4], 5.0);
        assert_eq!(c.get("b.kept").unwrap().to_i64_vec().unwrap(), [7, -8]);
    }

    #[test]
    fn unwritable_path_is_an_io_error_naming_it() {
        let t = Tensor::from_f32(vec![1], &[1.0]).unwrap();
        let err = write_safetensors(
            Path::new("/nonexistent/dir/x.safetensors"),
            &[("t".into(), t)],
            HashMap::new(),
        )
        .unwrap_err();
        assert!(
            err.to_string().contains("/nonexistent/dir/x.safetensors"),
            "{err}"
        );
    }
}
