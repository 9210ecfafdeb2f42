//! Loading the VAE's convolutions: a causal 3D conv's last temporal tap (the one a single frame
//! sees) or a 2D conv, its kernel permuted once to the im2col order `(ky, kx, c)` of
//! [`kernels::conv::Conv2d`], at the source's precision.

use checkpoint::{Init, WeightError, WeightSource};
pub use kernels::conv::{Conv2d, SHIFTED_MAX_IN};

/// `<prefix>.weight` as `[out, in, kt, k, k]` (a causal 3D conv: its last temporal tap is the
/// one a single frame sees) or `[out, in, k, k]` (a 2D conv), and `<prefix>.bias [out]`.
pub fn load_conv(
    w: &mut dyn WeightSource,
    prefix: &str,
    in_c: usize,
    out_c: usize,
    k: usize,
    temporal: bool,
    stride: usize,
) -> Result<Conv2d, WeightError> {
    let name = format!("{prefix}.weight");
    let fan_in = in_c * k * k * if temporal { k } else { 1 };
    let bound = 1.0 / (fan_in as f32).sqrt();
    let kt = if temporal { k } else { 1 };
    let mut shapes = vec![vec![out_c, in_c, k, k]];
    if temporal {
        shapes.insert(0, vec![out_c, in_c, kt, k, k]);
    }
    let (raw, shape) = tensor_of_shapes(w, &name, &shapes, Init::Uniform(bound))?;
    let taps = if shape.len() == 5 { kt } else { 1 };
    let mut weight = vec![0.0; out_c * k * k * in_c];
    for o in 0..out_c {
        for c in 0..in_c {
            for ky in 0..k {
                for kx in 0..k {
                    // [o][c][taps − 1][ky][kx]
                    let src = (((o * in_c + c) * taps + taps - 1) * k + ky) * k + kx;
                    weight[o * k * k * in_c + (ky * k + kx) * in_c + c] = raw[src];
                }
            }
        }
    }
    let bias = w.tensor(&format!("{prefix}.bias"), &[out_c], Init::Uniform(bound))?;
    // A BF16 file's values come back exactly from f32, so rounding them keeps them as they are.
    Ok(Conv2d::new(
        weight,
        bias,
        (in_c, out_c, k),
        stride,
        w.precision(),
    ))
}

/// The tensor `name` in the first of `shapes` the source has (seeded sources: the first).
pub(super) fn tensor_of_shapes(
    w: &mut dyn WeightSource,
    name: &str,
    shapes: &[Vec<usize>],
    init: Init,
) -> Result<(Vec<f32>, Vec<usize>), WeightError> {
    let mut first = None;
    for s in shapes {
        match w.tensor(name, s, init) {
            Ok(t) => return Ok((t, s.clone())),
            Err(e @ WeightError::Shape { .. }) => {
                first.get_or_insert(e);
            }
            Err(e) => return Err(e),
        }
    }
    Err(first.unwrap_or_else(|| WeightError::Invalid {
        detail: format!("no shape given for {name}"),
    }))
}
