//! The bf16 products against the f64 references on every variant this CPU runs, over every edge
//! of the packed layout; the packing's round trip, the rounding, the row spread by stride.

use super::*;
use crate::reference::{f64s, linear};

#[test]
fn rounding_is_to_nearest_even() {
    assert_eq!(to_bf16(1.0), 0x3f80);
    // 1 + 2^-8 is halfway between 1 and 1 + 2^-7: ties to the even 1.0.
    assert_eq!(to_bf16(f32::from_bits(0x3f80_8000)), 0x3f80);
    // Just above halfway rounds up; 1 + 3·2^-8 (halfway, odd below) rounds up to even.
    assert_eq!(to_bf16(f32::from_bits(0x3f80_8001)), 0x3f81);
    assert_eq!(to_bf16(f32::from_bits(0x3f81_8000)), 0x3f82);
    assert_eq!(to_bf16(-2.5), 0xc020);
    assert!(from_bf16(to_bf16(f32::NAN)).is_nan());
    assert_eq!(from_bf16(to_bf16(f32::INFINITY)), f32::INFINITY);
    for v in [0.1f32, -3.7, 1e-3, 12345.0] {
        assert!(((from_bf16(to_bf16(v)) - v) / v).abs() <= 1.0 / 256.0);
    }
}

/// Rows 3072 or 1024 floats apart share one L1 set; 160, 640 or an odd stride spread.
#[test]
fn row_spread_by_stride() {
    for stride in [1024, 3072, 4096, 14336] {
        assert!(!spread_rows(stride), "{stride}");
    }
    for stride in [160, 640, 67, 3, 48] {
        assert!(spread_rows(stride), "{stride}");
    }
}

/// Several weights over one packed x give what each gives alone, bit for bit.
#[test]
fn shared_x_products_equal_single_ones() {
    let (rows, k) = (50, 96);
    let x: Vec<f32> = (0..rows * k).map(|v| (v as f32 * 0.21).sin()).collect();
    let ws: Vec<PackedBf16> = [40, 7, 96]
        .iter()
        .map(|&n| {
            let w: Vec<f32> = (0..n * k)
                .map(|v| (v as f32 * 0.05 + n as f32).cos())
                .collect();
            PackedBf16::from_f32(&w, n, k)
        })
        .collect();
    let bias: Vec<f32> = (0..7).map(|c| c as f32).collect();
    for par in [Par::Seq, Par::rayon(2)] {
        let mut alone: Vec<Vec<f32>> = Vec::new();
        for (i, w) in ws.iter().enumerate() {
            let mut out = vec![0.0; rows * w.out_dim()];
            let b = (i == 1).then_some(&bias[..]);
            matmul_bf16(&x, k, rows, w, b, &mut out, w.out_dim(), par);
            alone.push(out);
        }
        let mut bufs: Vec<Vec<f32>> = ws
            .iter()
            .map(|w| vec![f32::NAN; rows * w.out_dim()])
            .collect();
        let mut outs: Vec<Out<'_>> = ws
            .iter()
            .zip(bufs.iter_mut())
            .enumerate()
            .map(|(i, (w, out))| Out {
                w,
                bias: (i == 1).then_some(&bias[..]),
                out,
                stride: w.out_dim(),
            })
            .collect();
        matmul_bf16_shared(&x, k, rows, &mut outs, par);
        drop(outs);
        assert_eq!(bufs, alone);
    }
}

#[test]
fn packing_round_trips_every_value() {
    for &(n, k) in &[(1, 1), (33, 5), (40, 65), (64, K_CHUNK + 40)] {
        let w: Vec<f32> = (0..n * k).map(|v| (v as f32 * 0.7).sin()).collect();
        let p = PackedBf16::from_f32(&w, n, k);
        let bits: Vec<u16> = w.iter().map(|&v| to_bf16(v)).collect();
        let q = PackedBf16::from_bits(&bits, n, k);
        for o in 0..n {
            for i in 0..k {
                assert_eq!(p.get_bits(o, i), bits[o * k + i], "[{o}, {i}]");
                assert_eq!(q.get_bits(o, i), bits[o * k + i]);
            }
        }
        // Padding is zero.
        assert_eq!(
            p.buf.iter().filter(|&&b| b != 0).count(),
            bits.iter().filter(|&&b| b != 0).count()
        );
    }
}

/// Every variant this CPU runs against f64 loops on the bf16-rounded operands: every row
/// count from 1 to a tile group's 32 + 1 and past, partial blocks, several chunks, odd
/// in_dim, strided x and out (their padding NaN or untouched), with and without bias, on
/// one thread and two (splitting blocks, or row tiles).
#[test]
fn every_variant_matches_f64_over_every_edge() {
    let variants = Bf16Variant::tested("bf16 products");
    let every_rows = (1..=2 * TILE_ROWS + 1).map(|r| (r, 37, 40));
    let cases: Vec<(usize, usize, usize)> = every_rows
        .chain([
            (1, 1, 1),
            (5, 7, 3),
            (16, 64, 32),
            (17, 33, 47),
            (98, 96, 70),
            (40, 2 * K_CHUNK + 72, 33),
            (3, 0, 5),
            // Many rows, few features (a convolution): the threads split the row tiles, the
            // AMX kernel walks several panels.
            (600, 200, 20),
            (1000, 70, 40),
            // Whole feature blocks: AMX keeps whole row tiles' sums in out itself (the
            // partial last row tile, and several chunks, through acc).
            (5, 37, 32),
            (98, 96, 64),
            (33, 2 * K_CHUNK + 72, 64),
            (600, 200, 64),
            // in_dim a whole number of steps: AVX512-BF16 reads bf16 rows in place.
            (98, 3 * K_STEP, 128),
            (13, 2 * K_CHUNK + K_STEP, 40),
        ])
        .collect();
    for &(rows, k, n) in &cases {
        let x: Vec<f32> = (0..rows * k).map(|v| (v as f32 * 0.37).sin()).collect();
        let w: Vec<f32> = (0..n * k).map(|v| (v as f32 * 0.11).cos()).collect();
        let b: Vec<f32> = (0..n).map(|c| c as f32 * 0.25 - 1.0).collect();
        let packed = PackedBf16::from_f32(&w, n, k);
        // The reference multiplies the rounded operands exactly, in f64.
        let xr: Vec<f32> = x.iter().map(|&v| from_bf16(to_bf16(v))).collect();
        let wr: Vec<f32> = w.iter().map(|&v| from_bf16(to_bf16(v))).collect();
        let want = linear(&f64s(&xr), rows, &f64s(&wr), &f64s(&b), n);
        let want_nb = linear(&f64s(&xr), rows, &f64s(&wr), &[], n);
        let (xs, os) = (k + 5, n + 3);
        let mut strided = vec![f32::NAN; rows * xs];
        for r in 0..rows {
            strided[r * xs..r * xs + k].copy_from_slice(&x[r * k..(r + 1) * k]);
        }
        // NaN past each row: a kernel reading past in_dim would spread it.
        let strided_bits: Vec<u16> = strided.iter().map(|&v| to_bf16(v)).collect();
        for &variant in &variants {
            for par in [Par::Seq, Par::rayon(2)] {
                for with_bias in [true, false] {
                    let mut out = vec![7.0f32; rows * os];
                    let bias = with_bias.then_some(&b[..]);
                    #[rustfmt::skip]
                    matmul_bf16_on(variant, &strided, xs, rows, &packed, bias, &mut out, os, par);
                    // The same x as bf16 rows (read in place where the kernel can):
                    // the same sums, bit for bit, and nothing written past a row.
                    let mut from_bits = vec![7.0f32; rows * os];
                    #[rustfmt::skip]
                    matmul_bf16_bits_on(variant, (&strided_bits, xs), rows, &packed, bias, (&mut from_bits, os), par);
                    for (i, (a, b)) in from_bits.iter().zip(&out).enumerate() {
                        assert_eq!(
                            a.to_bits(),
                            b.to_bits(),
                            "{variant} {rows}x{k}x{n} from bf16 rows [{}, {}]: {a} vs {b}",
                            i / os,
                            i % os
                        );
                    }
                    let want = if with_bias { &want } else { &want_nb };
                    let tol = 1e-5 * (k as f64).sqrt().max(1.0);
                    for r in 0..rows {
                        for c in 0..os {
                            let o = out[r * os + c];
                            if c < n {
                                let e = want[r * n + c];
                                assert!(
                                    (f64::from(o) - e).abs() <= tol,
                                    "{variant} {rows}x{k}x{n} bias {with_bias} [{r}, {c}]: {o} vs {e}"
                                );
                            } else {
                                assert_eq!(o, 7.0, "{variant}: wrote past the row at [{r}, {c}]");
                            }
                        }
                    }
                }
            }
        }
    }
}
