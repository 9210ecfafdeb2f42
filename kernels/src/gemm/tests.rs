//! The packed f32 product against the f64 references on every kernel this CPU runs, over every
//! row-block size, partial panels and several `in_dim` chunks; the packing's row and column
//! writers; the in-place entry's strides.

use super::*;

fn reference(x: &[f32], rows: usize, w: &[f32], n: usize, _k: usize, b: &[f32]) -> Vec<f64> {
    use crate::reference::{f64s, linear};
    linear(&f64s(x), rows, &f64s(w), &f64s(b), n)
}

/// Filled row by row or column by column, a zero weight equals the packed matrix.
#[test]
fn set_row_set_rows_and_set_col_fill_the_packed_layout() {
    for &(n, k) in &[(1, 1), (33, 5), (130, 128), (128, 130), (40, 1100)] {
        let w: Vec<f32> = (0..n * k).map(|v| (v as f32 * 0.7).sin()).collect();
        let mut by_rows = PackedWeight::zeros(n, k);
        for o in 0..n {
            by_rows.set_row(o, &w[o * k..(o + 1) * k]);
        }
        // In two blocks of rows read from a padded source (the second starting mid-panel).
        let mut by_blocks = PackedWeight::zeros(n, k);
        let stride = k + 3;
        let mut src = vec![f32::NAN; n * stride];
        for o in 0..n {
            src[o * stride..o * stride + k].copy_from_slice(&w[o * k..(o + 1) * k]);
        }
        let half = n / 2 + 1;
        by_blocks.set_rows(0, half.min(n), &src, stride);
        by_blocks.set_rows(
            half.min(n),
            n - half.min(n),
            &src[half.min(n) * stride..],
            stride,
        );
        let mut by_cols = PackedWeight::zeros(n, k);
        for i in 0..k {
            let col: Vec<f32> = (0..n).map(|o| w[o * k + i]).collect();
            by_cols.set_col(i, &col);
        }
        // The panels as laid out, padding included (each buffer has its own alignment).
        let panels = |p: &PackedWeight| p.buf.to_vec();
        let packed = PackedWeight::pack(&w, n, k);
        assert_eq!(panels(&by_rows), panels(&packed), "{n}x{k} by rows");
        assert_eq!(panels(&by_cols), panels(&packed), "{n}x{k} by columns");
        assert_eq!(
            panels(&by_blocks),
            panels(&packed),
            "{n}x{k} by blocks of rows"
        );
    }
}

/// Every row-block size, partial panels, `in_dim` past one chunk, and both thread counts.
#[test]
fn matches_plain_loops_f64() {
    let _ = rayon::ThreadPoolBuilder::new()
        .num_threads(2)
        .build_global();
    // Every row-block size (each its own kernel) at k = 4·2 + 1 (unrolled steps and one
    // left over), then the shapes that split rows, panels and `in_dim` chunks.
    let every_block = (1..=MAX_ROWS).map(|rows| (rows, 9, 40));
    for (rows, k, n) in every_block.chain([
        (1, 3, 1),
        (5, 7, 3),
        (14, 16, 32),
        (15, 33, 47),
        (29, 600, 70),
        (98, 64, 96),
        (32, 1100, 130),
        (3, 0, 5),
    ]) {
        let x: Vec<f32> = (0..rows * k).map(|v| (v as f32 * 0.37).sin()).collect();
        let w: Vec<f32> = (0..n * k).map(|v| (v as f32 * 0.11).cos()).collect();
        let b: Vec<f32> = (0..n).map(|c| c as f32 * 0.25 - 1.0).collect();
        let want = reference(&x, rows, &w, n, k, &b);
        let packed = PackedWeight::pack(&w, n, k);
        assert_eq!(packed.to_row_major(), w);
        assert_eq!(packed.clone().to_row_major(), w);
        for (par, kernel) in [Par::Seq, Par::rayon(2)]
            .into_iter()
            .flat_map(|p| Kernel::available_all().map(move |k| (p, k)))
        {
            // x re-laid, and x read in place at a padded stride whose padding is NaN
            // (a read of it would show in every sum).
            let stride = k + 5;
            let mut strided = vec![f32::NAN; rows * stride];
            for r in 0..rows {
                strided[r * stride..r * stride + k].copy_from_slice(&x[r * k..(r + 1) * k]);
            }
            for layout in ["relaid", "rows"] {
                let mut out = vec![f32::NAN; rows * n];
                let xin = match layout {
                    "relaid" => XIn::Relaid(&x),
                    _ => XIn::Rows {
                        x: &strided,
                        stride,
                    },
                };
                if k == 0 {
                    matmul_packed(&x, rows, &packed, Some(&b), &mut out, par);
                } else {
                    product(xin, rows, &packed, Some(&b), (&mut out, n), par, kernel);
                }
                let scale = (k as f64).sqrt().max(1.0);
                for (i, (&o, &e)) in out.iter().zip(&want).enumerate() {
                    let err = (f64::from(o) - e).abs();
                    assert!(
                        err <= 1e-5 * scale,
                        "{kernel:?} {layout} {rows}x{k}x{n} at {i}: {o} vs {e} (err {err:e})"
                    );
                }
            }
        }
    }
}

#[test]
fn without_bias_and_leaves_the_rest_of_out_alone() {
    let (rows, k, n) = (3, 40, 20);
    let x: Vec<f32> = (0..rows * k).map(|v| v as f32 * 0.01).collect();
    let w: Vec<f32> = (0..n * k).map(|v| (v % 7) as f32 - 3.0).collect();
    let packed = PackedWeight::pack(&w, n, k);
    let mut out = vec![7.0; rows * n + 5];
    matmul_packed(&x, rows, &packed, None, &mut out, Par::Seq);
    let want = reference(&x, rows, &w, n, k, &vec![0.0; n]);
    for (o, e) in out.iter().zip(&want) {
        assert!((f64::from(*o) - e).abs() < 1e-4);
    }
    assert!(out[rows * n..].iter().all(|&v| v == 7.0));
    // The same through the in-place entry: x rows 3 values further apart, out rows 4
    // (the 4 columns between them, and what follows the last row, untouched).
    let (xs, os) = (k + 3, n + 4);
    let mut strided = vec![0.0; (rows - 1) * xs + k];
    for r in 0..rows {
        strided[r * xs..r * xs + k].copy_from_slice(&x[r * k..(r + 1) * k]);
    }
    let mut out2 = vec![7.0; rows * os + 5];
    matmul_packed_rows(&strided, xs, rows, &packed, None, &mut out2, os, Par::Seq);
    for r in 0..rows {
        assert_eq!(out2[r * os..r * os + n], out[r * n..(r + 1) * n]);
        assert!(out2[r * os + n..(r + 1) * os].iter().all(|&v| v == 7.0));
    }
    assert!(out2[rows * os..].iter().all(|&v| v == 7.0));
}
