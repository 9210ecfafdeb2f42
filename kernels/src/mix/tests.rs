//! The layer mix against f64 loops on every kernel pair this CPU runs (f32 and bf16 x,
//! coefficients and out; with and without the rotation; streamed and not), and the per-head sums
//! on every variant.

use super::*;
use kv_format::dtype::to_bf16;

#[test]
fn head_scaled_sums_match_f64_on_every_variant() {
    // 3 rows of 2 heads x 12 (the rows longer than the weights: they cycle per row).
    let (heads, d, rows) = (2, 12, 3);
    let n = rows * heads * d;
    let x: Vec<f32> = (0..n).map(|i| ((i as f32) * 0.37).sin()).collect();
    let bits: Vec<u16> = x.iter().map(|&v| to_bf16(v)).collect();
    let start: Vec<f32> = (0..n).map(|i| ((i as f32) * 0.11).cos()).collect();
    let w = [0.25f32, -1.5];
    for v in Variant::tested("mix") {
        for bf16 in [false, true] {
            let mut out = start.clone();
            if bf16 {
                add_head_scaled_bf16_on(v, &mut out, &bits, &w, d);
            } else {
                add_head_scaled_f32_on(v, &mut out, &x, &w, d);
            }
            for c in 0..n {
                let xc = if bf16 { from_bf16(bits[c]) } else { x[c] };
                let want = f64::from(start[c]) + f64::from(w[c / d % heads]) * f64::from(xc);
                assert!(
                    (f64::from(out[c]) - want).abs() <= 1e-6,
                    "{v:?} bf16 {bf16}, value {c}: {} vs {want}",
                    out[c]
                );
            }
        }
    }
}

#[allow(clippy::too_many_arguments)]
fn reference(
    a: &[f32],
    rows: usize,
    layers: usize,
    x: &[f32],
    x_stride: usize,
    width: usize,
    rot: Option<(&[f32], &[f32])>,
) -> Vec<f64> {
    let mut y = vec![0.0f64; rows * width];
    for i in 0..rows {
        let s: Vec<f64> = (0..width)
            .map(|c| {
                (0..layers)
                    .map(|l| f64::from(a[i * layers + l]) * f64::from(x[l * x_stride + c]))
                    .sum()
            })
            .collect();
        for c in 0..width {
            y[i * width + c] = match rot {
                Some((cos, sin)) => s[c] * f64::from(cos[c]) + s[c ^ 1] * f64::from(sin[c]),
                None => s[c],
            };
        }
    }
    y
}

/// The (f32, bf16) kernel pairs this CPU runs: every f32 variant with the widening bf16
/// family of the same name, and the `VDPBF16PS` kernel with the best f32 variant.
fn kernel_pairs() -> Vec<(Variant, Bf16Variant)> {
    let mut pairs: Vec<(Variant, Bf16Variant)> = Variant::available_all()
        .map(|v| match v {
            Variant::Portable => (v, Bf16Variant::Portable),
            Variant::Avx2 | Variant::Avx512 => (v, Bf16Variant::Avx2),
        })
        .collect();
    if Bf16Variant::Avx512Bf16.available() {
        let best = Variant::available_all().last().unwrap();
        pairs.push((best, Bf16Variant::Avx512Bf16));
    }
    pairs
}

/// Against f64 loops: every row count up to two groups, widths with a tail, odd and even
/// layer counts, with and without the rotation, streamed and not, out rows at a padded
/// stride (left untouched between the rows), x in f32 and in bf16 (the reference reads the
/// same values, widened), coefficients in f32 and in bf16 (the reference reads their
/// values), out in f32 and in bf16 (each value exactly the f32 sum's rounding where the
/// kernel wrote both), on every kernel pair this CPU runs, the portable loop too.
#[test]
fn matches_f64_loops() {
    for bf16 in [false, true] {
        for bf16_weights in [false, true] {
            check_against_f64(bf16, bf16_weights);
        }
    }
}

fn check_against_f64(bf16: bool, bf16_weights: bool) {
    for &(rows, layers, width) in &[
        (1, 1, 2),
        (3, 5, 18),
        (24, 30, 64),
        (25, 7, 40),
        (48, 3, 16),
        (13, 30, 130),
        (12, 4, 22),
    ] {
        let a: Vec<f32> = (0..rows * layers)
            .map(|v| (v as f32 * 0.37).sin())
            .collect();
        let a_bits: Vec<u16> = a.iter().map(|&v| to_bf16(v)).collect();
        let weights = if bf16_weights {
            MixWeights::bf16(&a_bits, rows, layers)
        } else {
            MixWeights::f32(a.clone(), rows, layers)
        };
        let x_stride = width + 3;
        let x: Vec<f32> = (0..layers * x_stride)
            .map(|v| (v as f32 * 0.11).cos())
            .collect();
        let bits: Vec<u16> = x.iter().map(|&v| to_bf16(v)).collect();
        let widened: Vec<f32> = bits.iter().map(|&b| from_bf16(b)).collect();
        let (x, xv) = if bf16 {
            (&widened[..], KvValues::Bf16(&bits))
        } else {
            (&x[..], KvValues::F32(&x))
        };
        let cos: Vec<f32> = (0..width).map(|c| ((c / 2) as f32 * 0.3).cos()).collect();
        let sin: Vec<f32> = (0..width)
            .map(|c| ((c / 2) as f32 * 0.3).sin() * if c % 2 == 0 { 1.0 } else { -1.0 })
            .collect();
        for with_rot in [false, true] {
            #[rustfmt::skip]
            let want = reference(weights.values(), rows, layers, x, x_stride, width, with_rot.then_some((&cos[..], &sin[..])));
            let rot = with_rot.then_some(PairRotation {
                cos: &cos,
                sin: &sin,
            });
            // out rows 16 apart past the width, so that streamed rows can be aligned.
            let out_stride = width.next_multiple_of(16) + 16;
            let cases = kernel_pairs()
                .into_iter()
                .flat_map(|k| [(k, false), (k, true)]);
            for (kernels, stream) in cases {
                let what = format!("{kernels:?} x bf16 {bf16} A bf16 {bf16_weights} stream {stream} rot {with_rot} {rows}x{layers}x{width}");
                // Rows start on 64-byte boundaries, so that the streamed stores run.
                let mut buf = vec![7.0f32; rows * out_stride + 32 + 16];
                let off = buf.as_ptr().align_offset(64).min(15);
                let out = &mut buf[off..off + rows * out_stride + 32];
                #[rustfmt::skip]
                mix_rows_on(kernels, &weights, xv, x_stride, width, rot, MixOut::F32(out), out_stride, stream);
                let mut buf16 = vec![7u16; rows * out_stride + 64 + 32];
                let off = buf16.as_ptr().align_offset(64).min(31);
                let out16 = &mut buf16[off..off + rows * out_stride + 64];
                #[rustfmt::skip]
                mix_rows_on(kernels, &weights, xv, x_stride, width, rot, MixOut::Bf16(out16), out_stride, stream);
                for i in 0..rows {
                    for c in 0..out_stride {
                        let (o, o16) = (out[i * out_stride + c], out16[i * out_stride + c]);
                        if c < width {
                            let e = want[i * width + c];
                            assert!(
                                (f64::from(o) - e).abs() <= 1e-5 * (layers as f64).sqrt(),
                                "{what} [{i}, {c}]: {o} vs {e}"
                            );
                            assert_eq!(o16, to_bf16(o), "{what}: bf16 out [{i}, {c}] of {o}");
                        } else {
                            assert_eq!(o, 7.0, "{what}: wrote past the row at [{i}, {c}]");
                            assert_eq!(o16, 7, "{what}: wrote bf16 past the row at [{i}, {c}]");
                        }
                    }
                }
                assert!(out[rows * out_stride..].iter().all(|&v| v == 7.0));
                assert!(out16[rows * out_stride..].iter().all(|&v| v == 7));
            }
        }
    }
}
