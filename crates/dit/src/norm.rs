//! Norms over the last axis (DESIGN §4). Statistics accumulate in f64.

/// LayerNorm without affine: `(x − mean) / sqrt(var + eps)` per row of `dim`.
pub fn layer_norm(x: &[f32], out: &mut [f32], dim: usize, eps: f64) {
    for (xr, or) in x.chunks_exact(dim).zip(out.chunks_exact_mut(dim)) {
        let (mean, inv) = moments(xr, eps);
        for (o, &v) in or.iter_mut().zip(xr) {
            *o = ((f64::from(v) - mean) * inv) as f32;
        }
    }
}

/// LayerNorm with affine: `LN(x)·w + b`.
pub fn layer_norm_affine(x: &[f32], out: &mut [f32], dim: usize, eps: f64, w: &[f32], b: &[f32]) {
    for (xr, or) in x.chunks_exact(dim).zip(out.chunks_exact_mut(dim)) {
        let (mean, inv) = moments(xr, eps);
        for i in 0..dim {
            or[i] = ((f64::from(xr[i]) - mean) * inv) as f32 * w[i] + b[i];
        }
    }
}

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

fn moments(x: &[f32], eps: f64) -> (f64, f64) {
    let n = x.len() as f64;
    let mean = x.iter().map(|&v| f64::from(v)).sum::<f64>() / n;
    let var = x
        .iter()
        .map(|&v| (f64::from(v) - mean).powi(2))
        .sum::<f64>()
        / n;
    (mean, 1.0 / (var + eps).sqrt())
}

/// RMSNorm over the full width, in place: `x / sqrt(mean(x²) + eps) · w`.
pub fn rms_norm_inplace(x: &mut [f32], dim: usize, eps: f64, w: &[f32]) {
    for row in x.chunks_exact_mut(dim) {
        let ms = row
            .iter()
            .map(|&v| f64::from(v) * f64::from(v))
            .sum::<f64>()
            / dim as f64;
        let inv = (1.0 / (ms + eps).sqrt()) as f32;
        for (v, &g) in row.iter_mut().zip(w) {
            *v = *v * inv * g;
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
