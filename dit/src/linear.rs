//! `Linear(x) = x·Wᵀ + b` with W given `[out, in]` as in PyTorch, into a preallocated output.
//!
//! [`Linear`] keeps W packed for [`crate::gemm`] (32-feature panels, packed once at load);
//! [`matmul_xwt`] is the faer product for callers that hold W `[out, in]` in a slice.

use crate::gemm::{matmul_packed, PackedWeight};
use crate::weights::{Init, WeightError, WeightSource};
use faer::linalg::matmul::matmul;
use faer::{Accum, MatMut, MatRef, Par};

/// A dense layer with its weights in f32.
#[derive(Debug, Clone)]
pub struct Linear {
    /// W `[out_dim, in_dim]`, packed for the product (it carries both dimensions).
    pub weight: PackedWeight,
    pub bias: Option<Vec<f32>>,
}

impl Linear {
    /// A layer from W `[out_dim, in_dim]` row-major and an optional bias `[out_dim]`.
    pub fn new(weight: &[f32], bias: Option<Vec<f32>>, in_dim: usize, out_dim: usize) -> Self {
        assert!(bias.as_ref().is_none_or(|b| b.len() == out_dim));
        Self {
            weight: PackedWeight::pack(weight, out_dim, in_dim),
            bias,
        }
    }

    pub fn in_dim(&self) -> usize {
        self.weight.in_dim()
    }

    pub fn out_dim(&self) -> usize {
        self.weight.out_dim()
    }

    /// Loads `<prefix>.weight [out, in]` and (with `bias`) `<prefix>.bias [out]`; seeded init is
    /// PyTorch's default (uniform ±1/sqrt(in) for both).
    pub fn load(
        w: &mut dyn WeightSource,
        prefix: &str,
        in_dim: usize,
        out_dim: usize,
        bias: bool,
    ) -> Result<Self, WeightError> {
        let bound = 1.0 / (in_dim as f32).sqrt();
        let weight = w.tensor(
            &format!("{prefix}.weight"),
            &[out_dim, in_dim],
            Init::Uniform(bound),
        )?;
        let bias = if bias {
            Some(w.tensor(&format!("{prefix}.bias"), &[out_dim], Init::Uniform(bound))?)
        } else {
            None
        };
        Ok(Self::new(&weight, bias, in_dim, out_dim))
    }

    /// `out [rows, out_dim] = x [rows, in_dim] · Wᵀ + b`, no allocation.
    pub fn forward(&self, x: &[f32], rows: usize, out: &mut [f32], par: Par) {
        matmul_packed(x, rows, &self.weight, self.bias.as_deref(), out, par);
    }

    /// FLOPs of one forward over `rows` rows (multiply-adds count 2).
    pub fn flops(&self, rows: usize) -> f64 {
        2.0 * rows as f64 * self.in_dim() as f64 * self.out_dim() as f64
    }
}

/// `out [rows, out_dim] = x [rows, in_dim] · Wᵀ (+ b)` for W `[out_dim, in_dim]` row-major in a
/// slice (the VAE's attention), through faer.
///
/// faer writes a column-major `[rows, out_dim]` result with W read in place; a row-major
/// destination would make it repack all of W on every call (measured: 98×3072×14336 at 140
/// GFLOP/s row-major against 190 column-major on 2 threads). So the product lands in a
/// per-thread scratch, column-major, and a blocked transpose writes `out` with the bias added.
/// The scratch grows to the largest product once and is reused: no allocation per frame.
#[allow(clippy::too_many_arguments)]
pub fn matmul_xwt(
    x: &[f32],
    rows: usize,
    w: &[f32],
    in_dim: usize,
    out_dim: usize,
    bias: Option<&[f32]>,
    out: &mut [f32],
    par: Par,
) {
    debug_assert!(
        x.len() >= rows * in_dim && out.len() >= rows * out_dim && w.len() == in_dim * out_dim
    );
    let (m, n) = (rows, out_dim);
    SCRATCH.with(|cell| {
        let mut tmp = cell.borrow_mut();
        if tmp.len() < m * n {
            tmp.resize(m * n, 0.0);
        }
        let lhs = MatRef::from_row_major_slice(&x[..m * in_dim], m, in_dim);
        let w = MatRef::from_row_major_slice(w, n, in_dim);
        let dst = MatMut::from_column_major_slice_mut(&mut tmp[..m * n], m, n);
        matmul(dst, Accum::Replace, lhs, w.transpose(), 1.0f32, par);
        crate::simd::clear_upper_state();
        transpose_add_bias(&tmp[..m * n], m, n, bias, &mut out[..m * n]);
    });
}

thread_local! {
    /// The column-major product of [`Linear::forward`], reused across calls on this thread.
    static SCRATCH: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
}

/// `out[r, c] = t[c·m + r] + b[c]` (row-major `out` from column-major `t`), in 32×32 tiles.
fn transpose_add_bias(t: &[f32], m: usize, n: usize, bias: Option<&[f32]>, out: &mut [f32]) {
    const B: usize = 32;
    for r0 in (0..m).step_by(B) {
        for c0 in (0..n).step_by(B) {
            for r in r0..(r0 + B).min(m) {
                let row = &mut out[r * n..(r + 1) * n];
                for c in c0..(c0 + B).min(n) {
                    row[c] = t[c * m + r] + bias.map_or(0.0, |b| b[c]);
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matches_plain_loops() {
        for (rows, i, o) in [(5, 7, 3), (40, 9, 70), (1, 4, 33)] {
            check(rows, i, o);
        }
    }

    fn check(rows: usize, i: usize, o: usize) {
        let weight: Vec<f32> = (0..o * i).map(|v| (v as f32 * 0.37).sin()).collect();
        let bias: Vec<f32> = (0..o).map(|c| c as f32 * 0.25 - 1.0).collect();
        let l = Linear::new(&weight, Some(bias.clone()), i, o);
        let x: Vec<f32> = (0..rows * i).map(|v| (v as f32 * 0.11).cos()).collect();
        let mut out = vec![0.0; rows * o];
        l.forward(&x, rows, &mut out, Par::Seq);
        for r in 0..rows {
            for c in 0..o {
                let want: f64 = (0..i)
                    .map(|k| f64::from(x[r * i + k]) * f64::from(weight[c * i + k]))
                    .sum::<f64>()
                    + f64::from(bias[c]);
                assert!((f64::from(out[r * o + c]) - want).abs() < 1e-5);
                let mut faer_out = vec![0.0; rows * o];
                matmul_xwt(
                    &x,
                    rows,
                    &weight,
                    i,
                    o,
                    Some(&bias),
                    &mut faer_out,
                    Par::Seq,
                );
                assert!((f64::from(faer_out[r * o + c]) - want).abs() < 1e-5);
            }
        }
    }
}
