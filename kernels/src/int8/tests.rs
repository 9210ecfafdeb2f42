//! Every int8 variant against literal f64 loops: over the quantized values as held (the i32 block
//! sums are exact, so only the f32 sum over blocks may differ) and over the unquantized ones
//! (the quantization's own error), on every edge of the driver: rows 1 to a row group + 1 and
//! a row tile + 1, partial strips and panels, several panels, several tiles of in_dim, in_dim not
//! a multiple of 32, strided rows, bias or not,
//! values at ±127, GGUF blocks taken as they are.

use super::*;
use crate::table::Int8Variant;

fn pattern(n: usize, seed: f32) -> Vec<f32> {
    (0..n)
        .map(|i| ((i as f32 + seed) * 0.731).sin() * (1.0 + (i % 7) as f32 * 0.3))
        .collect()
}

/// `out` against the f64 loop over the values as held, and against the unquantized product.
#[allow(clippy::too_many_arguments)]
fn check(
    variant: Int8Variant,
    (rows, k, n): (usize, usize, usize),
    (x_stride, out_stride): (usize, usize),
    x: &[f32],
    wf: &[f32],
    bias: Option<&[f32]>,
    par: Par,
) {
    let w = PackedQ8::quantize(wf, n, k);
    let mut out = vec![f32::NAN; rows.max(1) * out_stride];
    matmul_q8_on(
        variant, x, x_stride, rows, &w, bias, &mut out, out_stride, par,
    );
    let mut xq = QuantRows::default();
    xq.quantize(x, x_stride, rows, k, Par::Seq);
    let (mut worst, mut scale) = (0.0f64, 0.0f64);
    for r in 0..rows {
        for o in 0..n {
            let b = bias.map_or(0.0, |b| f64::from(b[o]));
            let held: f64 = (0..k)
                .map(|i| f64::from(xq.get(r, i)) * f64::from(w.get(o, i)))
                .sum::<f64>()
                + b;
            let exact: f64 = (0..k)
                .map(|i| f64::from(x[r * x_stride + i]) * f64::from(wf[o * k + i]))
                .sum::<f64>()
                + b;
            let got = f64::from(out[r * out_stride + o]);
            let tol = 1e-5 * (1.0 + held.abs()) + 1e-6 * k as f64;
            assert!(
                (got - held).abs() <= tol,
                "{variant} rows {rows} k {k} n {n}: out[{r}, {o}] = {got}, the held values give {held}"
            );
            worst = worst.max((got - exact).abs());
            scale = scale.max(exact.abs());
        }
        // The columns past out_dim are the caller's.
        for o in n..out_stride {
            assert!(
                out[r * out_stride + o].is_nan(),
                "{variant}: column {o} of row {r} was written"
            );
        }
    }
    assert!(
        worst <= 2e-2 * scale.max(1e-3),
        "{variant} rows {rows} k {k} n {n}: max |int8 - f64| {worst} against max |f64| {scale}"
    );
}

#[test]
fn every_int8_variant_matches_the_f64_loops_on_every_edge() {
    for variant in Int8Variant::tested("int8 products") {
        for (rows, k, n) in [
            // Every length of the last row group (1 to 6 rows), strips partial and whole.
            (1, 32, 1),
            (2, 64, 3),
            (3, 7, 5),
            (4, 33, 16),
            (5, 100, 17),
            (6, 96, 64),
            (7, 96, 65),
            (13, 320, 130),
            // Several tiles of in_dim (32 blocks each) and of rows (48 each): a tile + 1.
            (5, 1056, 3),
            (49, 1088, 66),
        ] {
            let x = pattern(rows * k, 0.5);
            let w = pattern(n * k, 3.0);
            let bias = pattern(n, 9.0);
            check(variant, (rows, k, n), (k, n), &x, &w, Some(&bias), Par::Seq);
            check(variant, (rows, k, n), (k, n), &x, &w, None, Par::Seq);
            // Strided rows: x and out rows further apart than their widths.
            let (xs, os) = (k + 5, n + 3);
            let mut xw = vec![1e9; rows * xs];
            for r in 0..rows {
                xw[r * xs..r * xs + k].copy_from_slice(&x[r * k..(r + 1) * k]);
            }
            check(
                variant,
                (rows, k, n),
                (xs, os),
                &xw,
                &w,
                Some(&bias),
                Par::Seq,
            );
        }
        // Every row count from 1 to a row tile + 1, on a small product.
        for rows in 1..=TILE_ROWS + 1 {
            let (k, n) = (40, 20);
            let (x, w) = (pattern(rows * k, 0.2), pattern(n * k, 4.0));
            check(variant, (rows, k, n), (k, n), &x, &w, None, Par::Seq);
        }
        // Large enough to run in parallel over panels.
        let (rows, k, n) = (40, 288, 300);
        let (x, w) = (pattern(rows * k, 1.0), pattern(n * k, 2.0));
        check(variant, (rows, k, n), (k, n), &x, &w, None, crate::par(2));
    }
}

/// Every value at ±127 (the largest magnitudes a Q8_0 block holds): each product at its largest
/// and the block sums (up to 32 · 127 · 127 in i32) exact.
#[test]
fn values_at_127_do_not_saturate() {
    for variant in Int8Variant::tested("int8 products at ±127") {
        let (rows, k, n) = (5, 96, 3);
        let x: Vec<f32> = (0..rows * k)
            .map(|i| if i % 3 == 0 { -1.0 } else { 1.0 })
            .collect();
        // ±127/64: the scale 1/64 is exact in f16, so the weights are held exactly.
        let w: Vec<f32> = (0..n * k)
            .map(|i| if i % 5 == 0 { -1.984375 } else { 1.984375 })
            .collect();
        let packed = PackedQ8::quantize(&w, n, k);
        assert_eq!(packed.get(0, 1), 1.984375, "held as 127 · 1/64");
        let mut out = vec![0.0; rows * n];
        matmul_q8_on(variant, &x, k, rows, &packed, None, &mut out, n, Par::Seq);
        for r in 0..rows {
            for o in 0..n {
                let want: f64 = (0..k)
                    .map(|i| f64::from(x[r * k + i]) * f64::from(w[o * k + i]))
                    .sum();
                let got = f64::from(out[r * n + o]);
                assert!(
                    (got - want).abs() <= 1e-4 * want.abs().max(1.0),
                    "{variant}: {got} against {want}"
                );
            }
        }
    }
}

/// GGML's reference quantizer on one block, by hand: d = max|v|/127, q = round(v/d) (half away
/// from zero), the scale held as an f16; an all-zero block stays zero.
#[test]
fn blocks_quantize_as_ggml_does() {
    let mut v = [0.0f32; 32];
    v[0] = 127.0;
    v[1] = -63.5;
    v[2] = 0.5;
    v[3] = 1.5;
    v[4] = -0.49;
    let mut q = [0i8; 32];
    let d = quantize_block(&v, &mut q);
    assert_eq!(d, 1.0);
    assert_eq!(&q[..5], &[127, -64, 1, 2, 0][..]);
    assert!(q[5..].iter().all(|&x| x == 0));
    assert_eq!(f16_round(d), half::f16::from_f32(d).to_f32());
    assert_eq!(quantize_block(&[0.0; 32], &mut q), 0.0);
    assert!(q.iter().all(|&x| x == 0));
    // A partial block: the values past the input are zero.
    let d = quantize_block(&[0.5, -1.0, 0.25], &mut q);
    assert_eq!(d, 1.0 / 127.0);
    assert_eq!(&q[..4], &[64, -127, 32, 0][..]);
}

/// Q8_0 blocks as a GGUF file holds them load as they are, and lengths that disagree with the
/// dims are refused.
#[test]
fn gguf_blocks_are_taken_as_they_are() {
    let (n, k) = (3, 64);
    let qs: Vec<i8> = (0..n * k).map(|i| ((i * 37) % 255) as i8).collect();
    let scales: Vec<u16> = (0..n * 2)
        .map(|i| half::f16::from_f32(0.01 * (i + 1) as f32).to_bits())
        .collect();
    let w = PackedQ8::from_blocks(&scales, &qs, n, k).expect("well-formed blocks");
    assert_eq!(
        w.get(1, 40),
        f32::from(qs[k + 40]) * half::f16::from_bits(scales[3]).to_f32()
    );
    assert!(
        PackedQ8::from_blocks(&scales, &qs, n, 48).is_none(),
        "in_dim not a multiple of 32"
    );
    assert!(
        PackedQ8::from_blocks(&scales[1..], &qs, n, k).is_none(),
        "a scale short"
    );
    let x = pattern(2 * k, 0.1);
    for variant in Int8Variant::tested("int8 products on GGUF blocks") {
        let mut out = vec![0.0; 2 * n];
        matmul_q8_on(variant, &x, k, 2, &w, None, &mut out, n, Par::Seq);
        let mut xq = QuantRows::default();
        xq.quantize(&x, k, 2, k, Par::Seq);
        for r in 0..2 {
            for o in 0..n {
                let held: f64 = (0..k)
                    .map(|i| f64::from(xq.get(r, i)) * f64::from(w.get(o, i)))
                    .sum();
                assert!(
                    (f64::from(out[r * n + o]) - held).abs() <= 1e-4 * (1.0 + held.abs()),
                    "{variant}"
                );
            }
        }
    }
}

/// The AVX2 quantizer gives the scalar one's bits on every kind of block: ties at every half of
/// [−127, 127] (scale exactly 1) and the f32 just below each, random magnitudes from 1e-30 to 1e30, subnormal and zero
/// blocks, NaN and infinities.
#[test]
fn the_avx2_quantizer_gives_the_scalar_ones_bits() {
    #[cfg(target_arch = "x86_64")]
    {
        if !Int8Variant::Avx2.available() {
            eprintln!("the AVX2 quantizer: not on this CPU (needs avx2 and fma)");
            return;
        }
        let mut blocks: Vec<[f32; 32]> = Vec::new();
        for start in (-127..127).step_by(32) {
            let mut v = [0.0f32; 32];
            for (i, v) in v.iter_mut().enumerate() {
                *v = (start + i as i32) as f32 + 0.5;
            }
            v[31] = 127.0;
            blocks.push(v);
            // Just below each half: adding 0.5 would round them up.
            for v in &mut v[..31] {
                *v = f32::from_bits(v.to_bits() - 1);
            }
            blocks.push(v);
        }
        let mut state = 0x9e37_79b9_7f4a_7c15u64;
        let mut next = || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            state
        };
        for n in 0..20_000 {
            let scale = 10f32.powi((n % 61) - 30);
            let v: [f32; 32] =
                std::array::from_fn(|_| (next() as i64 as f32 / i64::MAX as f32) * scale);
            blocks.push(v);
        }
        let mut tiny = [0.0f32; 32];
        tiny[3] = 1e-40;
        tiny[4] = -2e-39;
        blocks.push(tiny);
        blocks.push([0.0; 32]);
        blocks.push([-0.0; 32]);
        let mut odd = [1.0f32; 32];
        odd[0] = f32::NAN;
        odd[1] = 3.0;
        blocks.push(odd);
        odd[2] = f32::INFINITY;
        odd[5] = f32::NEG_INFINITY;
        blocks.push(odd);
        for v in &blocks {
            let (mut want, mut got) = ([0i8; 32], [0i8; 32]);
            let dw = quantize_block(v, &mut want);
            // SAFETY: the CPU has AVX2 and FMA (checked above).
            let dg = unsafe { avx2::quantize_block(v, &mut got) };
            assert_eq!(dw.to_bits(), dg.to_bits(), "scale of {v:?}");
            assert_eq!(want, got, "values of {v:?}");
        }
    }
}
