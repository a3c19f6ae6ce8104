//! Elementwise and row-moving kernels over row-major f32 buffers: residual adds (plain, per
//! channel scaled, scaled by a constant), copies, fills, the column concatenation of two
//! feature sets, and the gather of embedding rows. They are memory-bound and run on the
//! calling thread; each states its formula once, since models depend on its exact rounding.

use crate::error::{check_len, check_rows, KernelError};
use crate::WeightView;

/// `x[i] += y[i]`.
pub fn add(x: &mut [f32], y: &[f32]) -> Result<(), KernelError> {
    check_len("add", "y", x.len(), y.len())?;
    x.iter_mut().zip(y).for_each(|(a, &b)| *a += b);
    Ok(())
}

/// `x[r, c] += s[c] · y[r, c]` (LayerScale on a residual branch), `dim = s.len()` columns.
pub fn add_scaled(x: &mut [f32], y: &[f32], s: &[f32]) -> Result<(), KernelError> {
    const OP: &str = "add_scaled";
    check_len(OP, "y", x.len(), y.len())?;
    let dim = s.len();
    if dim == 0 || !x.len().is_multiple_of(dim) {
        return Err(KernelError::Shape {
            op: OP,
            detail: format!("{} elements are not rows of the {dim} scales", x.len()),
        });
    }
    x.chunks_exact_mut(dim)
        .zip(y.chunks_exact(dim))
        .for_each(|(xr, yr)| {
            for ((xv, &yv), &sv) in xr.iter_mut().zip(yr).zip(s) {
                *xv += sv * yv;
            }
        });
    Ok(())
}

/// `y[i] += alpha · x[i]` (an Euler step).
pub fn axpy(alpha: f32, x: &[f32], y: &mut [f32]) -> Result<(), KernelError> {
    check_len("axpy", "x", y.len(), x.len())?;
    y.iter_mut().zip(x).for_each(|(a, &b)| *a += alpha * b);
    Ok(())
}

/// `x[i] = x[i] · alpha`.
pub fn scale(x: &mut [f32], alpha: f32) {
    x.iter_mut().for_each(|v| *v *= alpha);
}

/// `dst = src`.
pub fn copy(src: &[f32], dst: &mut [f32]) -> Result<(), KernelError> {
    check_len("copy", "src", dst.len(), src.len())?;
    dst.copy_from_slice(src);
    Ok(())
}

/// Row `i` of `out` is row `rows[i]` of `src` (both `cols` wide): a sequence shortened to
/// the kept tokens. A row outside `src` is an error naming it.
pub fn select_rows(
    src: &[f32],
    cols: usize,
    rows: &[usize],
    out: &mut [f32],
) -> Result<(), KernelError> {
    const OP: &str = "select_rows";
    check_len(OP, "out", rows.len() * cols, out.len())?;
    check_rows(OP, rows, src.len(), cols, "source")?;
    for (dst, &r) in out.chunks_exact_mut(cols.max(1)).zip(rows) {
        dst.copy_from_slice(&src[r * cols..(r + 1) * cols]);
    }
    Ok(())
}

/// Row `rows[i]` of `out` becomes row `i` of `src` (both `cols` wide); the other rows of
/// `out` keep their values: recomputed tokens written into a sequence's K/V. A row outside
/// `out` is an error naming it.
pub fn scatter_rows(
    src: &[f32],
    cols: usize,
    rows: &[usize],
    out: &mut [f32],
) -> Result<(), KernelError> {
    const OP: &str = "scatter_rows";
    check_len(OP, "src", rows.len() * cols, src.len())?;
    check_rows(OP, rows, out.len(), cols, "output")?;
    for (row, &r) in src.chunks_exact(cols.max(1)).zip(rows) {
        out[r * cols..(r + 1) * cols].copy_from_slice(row);
    }
    Ok(())
}

/// Row `r` of `out` is row `r` of every part, side by side (`torch.cat(parts, dim=-1)`).
pub fn concat_cols(parts: &[(&[f32], usize)], out: &mut [f32]) -> Result<(), KernelError> {
    const OP: &str = "concat_cols";
    let width: usize = parts.iter().map(|p| p.1).sum();
    if width == 0 {
        return Err(KernelError::Shape {
            op: OP,
            detail: "no columns to concatenate".into(),
        });
    }
    let rows = out.len() / width;
    check_len(OP, "out", rows * width, out.len())?;
    for (data, cols) in parts {
        check_len(OP, "part", rows * cols, data.len())?;
    }
    for (r, row) in out.chunks_exact_mut(width).enumerate() {
        let mut c0 = 0;
        for (data, cols) in parts {
            row[c0..c0 + cols].copy_from_slice(&data[r * cols..(r + 1) * cols]);
            c0 += cols;
        }
    }
    Ok(())
}

/// Row `i` of `out` (`ids.len() × cols`) is row `ids[i]` of `table` (`rows × cols`, stored
/// dtype) converted to f32, times `scale` when given. An id outside `0..rows` is an error.
pub fn gather_rows(
    table: WeightView<'_>,
    cols: usize,
    ids: &[i64],
    scale: Option<f32>,
    out: &mut [f32],
) -> Result<(), KernelError> {
    const OP: &str = "embedding";
    if cols == 0 {
        return Err(KernelError::Shape {
            op: OP,
            detail: "the table has no columns".into(),
        });
    }
    let rows = table.len() / cols;
    check_len(OP, "out", ids.len() * cols, out.len())?;
    for (&id, row) in ids.iter().zip(out.chunks_exact_mut(cols)) {
        if id < 0 || id as usize >= rows {
            return Err(KernelError::IndexOutOfRange {
                op: OP,
                index: id.clamp(0, u32::MAX as i64) as u32,
                dim: rows,
            });
        }
        table.read_into(id as usize * cols, row);
        if let Some(s) = scale {
            row.iter_mut().for_each(|v| *v *= s);
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn select_rows_picks_rows_in_the_order_given_and_refuses_a_row_outside() {
        let src: Vec<f32> = (0..12).map(|x| x as f32).collect();
        let mut out = vec![0.0; 6];
        select_rows(&src, 3, &[3, 0], &mut out).unwrap();
        assert_eq!(out, [9.0, 10.0, 11.0, 0.0, 1.0, 2.0]);
        assert!(select_rows(&src, 3, &[4, 0], &mut out).is_err());
        assert!(select_rows(&src, 3, &[1], &mut out).is_err());
    }

    #[test]
    fn scatter_rows_writes_the_rows_given_and_keeps_the_others() {
        let src: Vec<f32> = (0..6).map(|x| x as f32).collect();
        let mut out = vec![-1.0; 12];
        scatter_rows(&src, 3, &[3, 1], &mut out).unwrap();
        assert_eq!(
            out,
            [-1.0, -1.0, -1.0, 3.0, 4.0, 5.0, -1.0, -1.0, -1.0, 0.0, 1.0, 2.0]
        );
        assert!(scatter_rows(&src, 3, &[4, 0], &mut out).is_err());
        assert!(scatter_rows(&src, 3, &[1], &mut out).is_err());
    }

    #[test]
    fn formulas_hold_elementwise() {
        let mut x = vec![1.0f32, 2.0, 3.0, 4.0];
        add(&mut x, &[0.5, 0.5, 0.5, 0.5]).unwrap();
        assert_eq!(x, [1.5, 2.5, 3.5, 4.5]);
        add_scaled(&mut x, &[1.0, 1.0, 2.0, 2.0], &[10.0, 0.0]).unwrap();
        assert_eq!(x, [11.5, 2.5, 23.5, 4.5]);
        axpy(-0.5, &[2.0, 2.0, 2.0, 2.0], &mut x).unwrap();
        assert_eq!(x, [10.5, 1.5, 22.5, 3.5]);
        assert!(add(&mut x, &[1.0]).is_err());
        assert!(add_scaled(&mut x, &[0.0; 4], &[1.0, 2.0, 3.0]).is_err());
    }

    #[test]
    fn concat_and_gather_move_rows() {
        let a = [1.0f32, 2.0, 3.0, 4.0]; // 2 × 2
        let b = [9.0f32, 8.0]; // 2 × 1
        let mut out = [0.0f32; 6];
        concat_cols(&[(&a, 2), (&b, 1)], &mut out).unwrap();
        assert_eq!(out, [1.0, 2.0, 9.0, 3.0, 4.0, 8.0]);
        let table = [0.0f32, 1.0, 10.0, 11.0, 20.0, 21.0]; // 3 × 2
        let mut rows = [0.0f32; 4];
        gather_rows(
            WeightView::from_f32(&table),
            2,
            &[2, 0],
            Some(2.0),
            &mut rows,
        )
        .unwrap();
        assert_eq!(rows, [40.0, 42.0, 0.0, 2.0]);
        let e = gather_rows(WeightView::from_f32(&table), 2, &[3], None, &mut rows[..2]);
        assert!(matches!(
            e,
            Err(KernelError::IndexOutOfRange { dim: 3, .. })
        ));
        assert!(gather_rows(WeightView::from_f32(&table), 2, &[-1], None, &mut rows[..2]).is_err());
    }
}
