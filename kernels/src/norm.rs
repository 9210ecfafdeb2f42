//! Norms over the last axis (docs/design.md §4). Statistics accumulate in f64, over 8 independent lanes
//! (a sum folded value by value is one dependency chain and does not vectorize), and every pass
//! runs AVX-512 wide where the CPU has it (the `norms` family of [`crate::table`]).

crate::table::multiversion! {
    norms:
    /// LayerNorm without affine: `(x − mean) / sqrt(var + eps)` per row of `dim`.
    pub fn layer_norm / layer_norm_on(x: &[f32], out: &mut [f32], dim: usize, eps: f64) {
        for (xr, or) in x.chunks_exact(dim).zip(out.chunks_exact_mut(dim)) {
            let (mean, inv) = moments(xr, eps);
            for (o, &v) in or.iter_mut().zip(xr) {
                *o = ((f64::from(v) - mean) * inv) as f32;
            }
        }
    }
}

crate::table::multiversion! {
    norms:
    /// LayerNorm with affine: `LN(x)·w + b`.
    pub fn layer_norm_affine / layer_norm_affine_on(x: &[f32], out: &mut [f32], dim: usize, eps: f64, w: &[f32], b: &[f32]) {
        for (xr, or) in x.chunks_exact(dim).zip(out.chunks_exact_mut(dim)) {
            let (mean, inv) = moments(xr, eps);
            for i in 0..dim {
                or[i] = ((f64::from(xr[i]) - mean) * inv) as f32 * w[i] + b[i];
            }
        }
    }
}

crate::table::multiversion! {
    norms:
    /// Modulated LayerNorm: `LN(x)·(1 + scale) + shift` (no affine; docs/design.md §5.1).
    pub fn layer_norm_modulated / layer_norm_modulated_on(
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

crate::table::multiversion! {
    norms:
    /// RMSNorm over the full width, in place: `x / sqrt(mean(x²) + eps) · w`.
    pub fn rms_norm_inplace / rms_norm_inplace_on(x: &mut [f32], dim: usize, eps: f64, w: &[f32]) {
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

    #[test]
    fn rms_norm_hand_case() {
        let mut x = [3.0, 4.0];
        rms_norm_inplace(&mut x, 2, 0.0, &[1.0, 2.0]);
        // rms = sqrt(12.5)
        let r = 12.5f32.sqrt();
        assert!((x[0] - 3.0 / r).abs() < 1e-6 && (x[1] - 8.0 / r).abs() < 1e-6);
    }
}
