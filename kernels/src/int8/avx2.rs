//! The AVX2 int8 kernel: up to [`ROW_GROUP`] rows × one strip of 16 outputs. Per pair of in_dim
//! steps, the strip's 32 int8 values load as two registers of 16 i16 (`vpmovsxbw`), each row's
//! pair of i16 is broadcast, and `vpmaddwd` sums each output's two products in an i32 lane
//! exactly (int8 factors widened to i16: no pair sum can leave i32); `vpaddd` gathers a block's
//! 16 pairs.
//! At a block's end the 12 sums are widened to f32 and added with the products of the blocks'
//! scales by one FMA each. Per pair: 2 loads of weights, 6 broadcasts, 12 `vpmaddwd` and 12
//! `vpaddd`, 192 multiply-adds.

use super::{Group, PackedQ8, QuantRows, PAIRS, ROW_GROUP, STRIP};
use std::arch::x86_64::*;

/// The group's sums into `sums[i][j]` (row `rows.start + i`, output `cols.start + j`).
///
/// # Safety
/// The CPU has AVX2 and FMA; the group's rows lie below `xq.rows`, its strip inside `w`, its
/// blocks below `w.blocks` (which is `xq.blocks`).
#[target_feature(enable = "avx2,fma")]
pub(super) unsafe fn group(
    xq: &QuantRows,
    w: &PackedQ8,
    group: &Group,
    sums: &mut [[f32; STRIP]; ROW_GROUP],
) {
    // SAFETY: the caller's promises, passed on.
    unsafe {
        match group.rows.len() {
            6 => rows::<6>(xq, w, group, sums),
            5 => rows::<5>(xq, w, group, sums),
            4 => rows::<4>(xq, w, group, sums),
            3 => rows::<3>(xq, w, group, sums),
            2 => rows::<2>(xq, w, group, sums),
            _ => rows::<1>(xq, w, group, sums),
        }
    }
}

/// [`group`] on exactly `R` rows (its 2·R sums in registers).
///
/// # Safety
/// As for [`group`]; `group.rows.len() == R`.
#[target_feature(enable = "avx2,fma")]
unsafe fn rows<const R: usize>(
    xq: &QuantRows,
    w: &PackedQ8,
    group: &Group,
    sums: &mut [[f32; STRIP]; ROW_GROUP],
) {
    let (wq, wd) = w.strip(group.cols.start / STRIP);
    let (xs, xd) = xq.group(group.rows.start / ROW_GROUP);
    let mut acc = [[_mm256_setzero_ps(); 2]; R];
    for b in group.blocks.clone() {
        // SAFETY: a strip holds blocks · 16 pairs of 32 bytes and 16 scales per block, the group
        // blocks · 16 steps of 6 pairs and 6 scales per block, and b < blocks.
        let (wb, xb, wdb, xdb) = unsafe {
            (
                wq.as_ptr().add(b * PAIRS * 2 * STRIP),
                xs.as_ptr().add(b * PAIRS * 2 * ROW_GROUP),
                wd.as_ptr().add(b * STRIP),
                xd.as_ptr().add(b * ROW_GROUP),
            )
        };
        let mut dots = [[_mm256_setzero_si256(); 2]; R];
        // A whole block in straight-line code: 16 steps (the loop's count is a constant).
        for p in 0..PAIRS {
            // SAFETY: step p < 16 of block b (above).
            unsafe {
                let wp = wb.add(p * 2 * STRIP);
                let w0 = _mm256_cvtepi8_epi16(_mm_loadu_si128(wp.cast()));
                let w1 = _mm256_cvtepi8_epi16(_mm_loadu_si128(wp.add(STRIP).cast()));
                let step = xb.add(p * ROW_GROUP * 2);
                for (i, dots) in dots.iter_mut().enumerate() {
                    let xv = _mm256_set1_epi32(step.add(2 * i).cast::<i32>().read_unaligned());
                    dots[0] = _mm256_add_epi32(dots[0], _mm256_madd_epi16(xv, w0));
                    dots[1] = _mm256_add_epi32(dots[1], _mm256_madd_epi16(xv, w1));
                }
            }
        }
        // SAFETY: block b's scales (above).
        let (d0, d1) = unsafe { (_mm256_loadu_ps(wdb), _mm256_loadu_ps(wdb.add(8))) };
        for (i, (acc, dots)) in acc.iter_mut().zip(&dots).enumerate() {
            // SAFETY: block b's scales (above), i < 6.
            let dx = _mm256_set1_ps(unsafe { *xdb.add(i) });
            acc[0] = _mm256_fmadd_ps(_mm256_cvtepi32_ps(dots[0]), _mm256_mul_ps(d0, dx), acc[0]);
            acc[1] = _mm256_fmadd_ps(_mm256_cvtepi32_ps(dots[1]), _mm256_mul_ps(d1, dx), acc[1]);
        }
    }
    for (s, a) in sums.iter_mut().zip(&acc) {
        // SAFETY: each row of `sums` holds 16 f32.
        unsafe {
            _mm256_storeu_ps(s.as_mut_ptr(), a[0]);
            _mm256_storeu_ps(s.as_mut_ptr().add(8), a[1]);
        }
    }
}

/// One full block quantized as [`super::quantize_block`] does, to the same bits: `d = max|v| /
/// 127` (NaN ignored, as `f32::max` does), `q = round(v / d)` half away from zero (`v · id`
/// clamped to [−128, 127], then `trunc(y + copysign(0.49999997, y))`, exact for every f32 of
/// that range), NaN to 0 as `as i8` does. Returns `d`.
///
/// # Safety
/// The CPU has AVX2 and FMA.
#[target_feature(enable = "avx2,fma")]
pub(super) unsafe fn quantize_block(v: &[f32; 32], q: &mut [i8; 32]) -> f32 {
    // SAFETY: `v` holds 32 f32, `q` 32 bytes.
    unsafe {
        let x: [__m256; 4] = std::array::from_fn(|i| _mm256_loadu_ps(v.as_ptr().add(8 * i)));
        let magnitude = _mm256_set1_ps(f32::from_bits(0x7fff_ffff));
        // maxps gives its second operand where one is NaN: the running max stays a number.
        let mut m = _mm256_setzero_ps();
        for x in &x {
            m = _mm256_max_ps(_mm256_and_ps(*x, magnitude), m);
        }
        let m = _mm_max_ps(_mm256_castps256_ps128(m), _mm256_extractf128_ps(m, 1));
        let m = _mm_max_ps(m, _mm_movehl_ps(m, m));
        let m = _mm_max_ss(m, _mm_shuffle_ps(m, m, 1));
        let amax = _mm_cvtss_f32(m);
        let d = amax / 127.0;
        let id = if d != 0.0 { 1.0 / d } else { 0.0 };
        let (idv, lo, hi) = (
            _mm256_set1_ps(id),
            _mm256_set1_ps(-128.0),
            _mm256_set1_ps(127.0),
        );
        let half = _mm256_set1_ps(0.49999997);
        let sign = _mm256_set1_ps(-0.0);
        let r: [__m256i; 4] = std::array::from_fn(|i| {
            let y = _mm256_mul_ps(x[i], idv);
            // NaN to +0 (all its bits cleared), then the clamp (as `as i8` saturates).
            let y = _mm256_and_ps(y, _mm256_cmp_ps(y, y, _CMP_ORD_Q));
            let y = _mm256_min_ps(_mm256_max_ps(y, lo), hi);
            let y = _mm256_add_ps(y, _mm256_or_ps(half, _mm256_and_ps(y, sign)));
            _mm256_cvttps_epi32(y)
        });
        let a = _mm256_packs_epi32(r[0], r[1]);
        let b = _mm256_packs_epi32(r[2], r[3]);
        // Dwords of packs_epi16(a, b) hold values 0-3, 8-11, 16-19, 24-27, 4-7, 12-15, ...
        let c = _mm256_permutevar8x32_epi32(
            _mm256_packs_epi16(a, b),
            _mm256_setr_epi32(0, 4, 1, 5, 2, 6, 3, 7),
        );
        _mm256_storeu_si256(q.as_mut_ptr().cast(), c);
        d
    }
}
