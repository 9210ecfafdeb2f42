//! The AVX2 int8 kernel: up to [`ROW_GROUP`] rows × one strip of 16 outputs. Per pair of in_dim
//! steps, the strip's 32 int8 values load as two registers of 16 i16 (`vpmovsxbw`), each row's
//! pair of i16 is broadcast, and `vpmaddwd` sums each output's two products in an i32 lane
//! exactly (no saturation: both factors lie in [−127, 127]); `vpaddd` gathers a block's 16 pairs.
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

/// [`group`] on exactly `R` rows (the sums and the rows' pointers in registers).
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
