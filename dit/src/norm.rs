//! Norms over the last axis (DESIGN §4). Statistics accumulate in f64, over 8 independent lanes
//! (a sum folded value by value is one dependency chain and does not vectorize), and every pass
//! runs AVX-512 wide where the CPU has it ([`crate::simd::multiversion`]).

use crate::simd::multiversion;

multiversion! {
    /// LayerNorm without affine: `(x − mean) / sqrt(var + eps)` per row of `dim`.
    pub fn layer_norm(x: &[f32], out: &mut [f32], dim: usize, eps: f64) {
        for (xr, or) in x.chunks_exact(dim).zip(out.chunks_exact_mut(dim)) {
            let (mean, inv) = moments(xr, eps);
            for (o, &v) in or.iter_mut().zip(xr) {
                *o = ((f64::from(v) - mean) * inv) as f32;
            }
        }
    }
}

multiversion! {
    /// LayerNorm with affine: `LN(x)·w + b`.
    pub fn layer_norm_affine(x: &[f32], out: &mut [f32], dim: usize, eps: f64, w: &[f32], b: &[f32]) {
        for (xr, or) in x.chunks_exact(dim).zip(out.chunks_exact_mut(dim)) {
            let (mean, inv) = moments(xr, eps);
            for i in 0..dim {
                or[i] = ((f64::from(xr[i]) - mean) * inv) as f32 * w[i] + b[i];
            }
        }
    }
}

multiversion! {
    /// Modulated LayerNorm: `LN(x)·(1 + scale) + shift` (no affine; DESIGN §5.1).
    pub fn layer_norm_modulated(
        x: &[f32],
        out: &mut [f32],
        dim: usize,
        eps: f64,
        shift: &[f32],
        scale: &[f32],
    ) {
        for (xr, or) in x.chunks_exact(dim).zip(out.chunks_exact_mut(dim)) {
            let (mean, inv) = moments(xr, eps);
            for i in 0..dim {
                or[i] = ((f64::from(xr[i]) - mean) * inv) as f32 * (1.0 + scale[i]) + shift[i];
            }
        }
    }
}

/// `Σ f(v)` over `x` in f64, in 8 independent lanes.
#[inline(always)]
fn lanes_sum_f64(x: &[f32], f: impl Fn(f64) -> f64) -> f64 {
    let mut acc = [0.0f64; 8];
    let chunks = x.chunks_exact(8);
    let rest = chunks.remainder();
    for c in chunks {
        for (a, &v) in acc.iter_mut().zip(c) {
            *a += f(f64::from(v));
        }
    }
    acc.iter().sum::<f64>() + rest.iter().map(|&v| f(f64::from(v))).sum::<f64>()
}

#[inline(always)]
fn moments(x: &[f32], eps: f64) -> (f64, f64) {
    let n = x.len() as f64;
    let mean = lanes_sum_f64(x, |v| v) / n;
    let var = lanes_sum_f64(x, |v| (v - mean) * (v - mean)) / n;
    (mean, 1.0 / (var + eps).sqrt())
}

multiversion! {
    /// RMSNorm over the full width, in place: `x / sqrt(mean(x²) + eps) · w`.
    pub fn rms_norm_inplace(x: &mut [f32], dim: usize, eps: f64, w: &[f32]) {
        for row in x.chunks_exact_mut(dim) {
            let ms = lanes_sum_f64(row, |v| v * v) / dim as f64;
            let inv = (1.0 / (ms + eps).sqrt()) as f32;
            for (v, &g) in row.iter_mut().zip(w) {
                *v = *v * inv * g;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn layer_norm_hand_case() {
        let x = [1.0, 2.0, 3.0, 4.0];
        let mut o = [0.0; 4];
        layer_norm(&x, &mut o, 4, 0.0);
        // mean 2.5, var 1.25
        let s = 1.25f32.sqrt();
        for (a, b) in o.iter().zip([-1.5 / s, -0.5 / s, 0.5 / s, 1.5 / s]) {
            assert!((a - b).abs() < 1e-6);
        }
        layer_norm_affine(&x, &mut o, 4, 0.0, &[2.0; 4], &[1.0; 4]);
        assert!((o[0] - (1.0 - 3.0 / s)).abs() < 1e-6);
        layer_norm_modulated(&x, &mut o, 4, 0.0, &[1.0; 4], &[1.0; 4]);
        assert!((o[3] - (1.0 + 3.0 / s)).abs() < 1e-6);
    }

    /// Rows past the 8 lanes and with a tail, against f64 loops.
    #[test]
    fn long_rows_match_f64_loops() {
        for dim in [3, 37, 3072] {
            let x: Vec<f32> = (0..2 * dim)
                .map(|i| ((i as f32) * 0.37).sin() * 3.0 + 0.5)
                .collect();
            let w: Vec<f32> = (0..dim)
                .map(|i| 1.0 + (i as f32 * 0.1).cos() * 0.5)
                .collect();
            let b: Vec<f32> = (0..dim).map(|i| (i as f32 * 0.2).sin() * 0.1).collect();
            let (mut ln, mut rms) = (vec![0.0; 2 * dim], x.clone());
            layer_norm_modulated(&x, &mut ln, dim, 1e-6, &b, &w);
            rms_norm_inplace(&mut rms, dim, 1e-6, &w);
            for r in 0..2 {
                let row: Vec<f64> = x[r * dim..(r + 1) * dim]
                    .iter()
                    .map(|&v| f64::from(v))
                    .collect();
                let mean = row.iter().sum::<f64>() / dim as f64;
                let var = row.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / dim as f64;
                let ms = row.iter().map(|v| v * v).sum::<f64>() / dim as f64;
                for i in 0..dim {
                    let want_ln = (row[i] - mean) / (var + 1e-6).sqrt() * (1.0 + f64::from(w[i]))
                        + f64::from(b[i]);
                    let want_rms = row[i] / (ms + 1e-6).sqrt() * f64::from(w[i]);
                    assert!(
                        (f64::from(ln[r * dim + i]) - want_ln).abs() < 1e-5,
                        "ln {dim} [{r}, {i}]"
                    );
                    assert!(
                        (f64::from(rms[r * dim + i]) - want_rms).abs() < 1e-5,
                        "rms {dim} [{r}, {i}]"
                    );
                }
            }
        }
    }

    #[test]
    fn rms_norm_hand_case() {
        let mut x = [3.0, 4.0];
        rms_norm_inplace(&mut x, 2, 0.0, &[1.0, 2.0]);
        // rms = sqrt(12.5)
        let r = 12.5f32.sqrt();
        assert!((x[0] - 3.0 / r).abs() < 1e-6 && (x[1] - 8.0 / r).abs() < 1e-6);
    }
}
