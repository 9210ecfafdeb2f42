//! The bf16 stores: f32 rounded to bf16 into a slice ([`store_bf16`]: the hub's K and V into a
//! bf16 KV cache), on AVX-512 and AVX2 in registers with streaming stores, elsewhere by the
//! scalar rounding of `kv_format`; and the register roundings ([`round_x16`], [`round_x8`]) that
//! the layer mix's bf16 outputs share.

use faer::Par;
use rayon::prelude::*;

/// `src` rounded to bf16 (to nearest, ties to even; NaN stays NaN) into `dst`, the bits of
/// [`to_bf16`](super::to_bf16) exactly: the hub's stores of a layer's K and V into a bf16 KV
/// cache. On AVX-512 (the table's `mix` variant: the KV cache's kernels) 32 values a step, on
/// AVX2 16, and where `dst` lies in whole 64-byte lines, streaming stores (the heads read the
/// cache from other cores, later: no line is read for ownership first, none evicts the hub's
/// working set); fenced before returning.
pub fn store_bf16(src: &[f32], dst: &mut [u16]) {
    store_bf16_on(crate::table::table().mix, src, dst)
}

/// [`store_bf16`] split over rayon's pool in 64 KiB pieces where `par` has several threads.
pub fn store_bf16_par(src: &[f32], dst: &mut [u16], par: Par) {
    const PIECE: usize = 1 << 15;
    if crate::is_parallel(par) && src.len() > PIECE {
        dst.par_chunks_mut(PIECE)
            .zip(src.par_chunks(PIECE))
            .for_each(|(d, s)| store_bf16(s, d));
    } else {
        store_bf16(src, dst);
    }
}

/// [`store_bf16`] on `variant` (the portable loop where the CPU lacks it).
pub fn store_bf16_on(variant: crate::table::Variant, src: &[f32], dst: &mut [u16]) {
    assert_eq!(
        src.len(),
        dst.len(),
        "bf16 store of {} values into {}",
        src.len(),
        dst.len()
    );
    #[cfg(target_arch = "x86_64")]
    {
        if variant == crate::table::Variant::Avx512
            && variant.available()
            && std::arch::is_x86_feature_detected!("avx512bw")
        {
            // SAFETY: AVX-512F and BW are present (checked just above); the slices have equal
            // lengths.
            unsafe { store_bf16_avx512(src, dst) };
            crate::simd::clear_upper_state();
            return;
        }
        if variant == crate::table::Variant::Avx2 && variant.available() {
            // SAFETY: AVX2 is present (checked just above); the slices have equal lengths.
            unsafe { store_bf16_avx2(src, dst) };
            crate::simd::clear_upper_state();
            return;
        }
    }
    let _ = variant;
    kv_format::dtype::round_into(src, dst);
}

/// 16 f32 rounded to bf16 as [`to_bf16`](super::to_bf16) rounds them, each in the low 16 bits of
/// its 32-bit lane (the high bits zero): `b + 0x7fff + ((b >> 16) & 1)`, `>> 16`, and NaN lanes
/// `(b >> 16) | 0x40`, blended in with no branch (a branch per register would keep the mix's
/// loops over its accumulators rolled, the accumulators then on the stack).
///
/// # Safety
/// The CPU must have AVX-512F.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[inline]
pub(crate) unsafe fn round_x16(x: std::arch::x86_64::__m512) -> std::arch::x86_64::__m512i {
    use std::arch::x86_64::*;
    let b = _mm512_castps_si512(x);
    let top = _mm512_srli_epi32::<16>(b);
    let odd = _mm512_and_si512(top, _mm512_set1_epi32(1));
    let biased = _mm512_add_epi32(_mm512_add_epi32(b, _mm512_set1_epi32(0x7fff)), odd);
    let rounded = _mm512_srli_epi32::<16>(biased);
    let is_nan = _mm512_cmp_ps_mask::<_CMP_UNORD_Q>(x, x);
    _mm512_mask_blend_epi32(
        is_nan,
        rounded,
        _mm512_or_si512(top, _mm512_set1_epi32(0x40)),
    )
}

/// [`round_x16`] over 8 lanes (NaN lanes blended only where the vector has one).
///
/// # Safety
/// The CPU must have AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[inline]
pub(crate) unsafe fn round_x8(x: std::arch::x86_64::__m256) -> std::arch::x86_64::__m256i {
    use std::arch::x86_64::*;
    let b = _mm256_castps_si256(x);
    let top = _mm256_srli_epi32::<16>(b);
    let odd = _mm256_and_si256(top, _mm256_set1_epi32(1));
    let biased = _mm256_add_epi32(_mm256_add_epi32(b, _mm256_set1_epi32(0x7fff)), odd);
    let rounded = _mm256_srli_epi32::<16>(biased);
    let is_nan = _mm256_cmp_ps::<_CMP_UNORD_Q>(x, x);
    if _mm256_movemask_ps(is_nan) == 0 {
        rounded
    } else {
        let quiet = _mm256_or_si256(top, _mm256_set1_epi32(0x40));
        _mm256_blendv_epi8(rounded, quiet, _mm256_castps_si256(is_nan))
    }
}

/// # Safety
/// The CPU must have AVX-512F and AVX-512BW; `src` and `dst` have the same length.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw")]
unsafe fn store_bf16_avx512(src: &[f32], dst: &mut [u16]) {
    use std::arch::x86_64::*;
    let n = src.len();
    // Scalar up to the first 64-byte line of dst, so that the body's stores stream.
    let head = dst.as_ptr().align_offset(64).min(n);
    kv_format::dtype::round_into(&src[..head], &mut dst[..head]);
    let body = (n - head) / 32 * 32;
    // SAFETY: head <= n: at most one past the end of both slices.
    let (sp, dp) = unsafe { (src.as_ptr().add(head), dst.as_mut_ptr().add(head)) };
    // packus interleaves the two vectors' 128-bit lanes: this puts the 64-bit pieces back in
    // order (lo 0-3, hi 0-3, lo 4-7, ... → lo 0-15, hi 0-15).
    let order = _mm512_set_epi64(7, 5, 3, 1, 6, 4, 2, 0);
    for i in (0..body).step_by(32) {
        // SAFETY: i + 32 <= body <= n - head: inside both slices; dp + i is 64-byte aligned
        // (head aligned it, and 32 u16 are 64 bytes).
        unsafe {
            let lo = round_x16(_mm512_loadu_ps(sp.add(i)));
            let hi = round_x16(_mm512_loadu_ps(sp.add(i + 16)));
            // Every lane holds a value below 2^16: the unsigned saturation never clips.
            let v = _mm512_permutexvar_epi64(order, _mm512_packus_epi32(lo, hi));
            _mm512_stream_si512(dp.add(i).cast(), v);
        }
    }
    _mm_sfence();
    let done = head + body;
    kv_format::dtype::round_into(&src[done..], &mut dst[done..]);
}

/// [`store_bf16_avx512`] in 8-lane registers: the same rounding in integer lanes, one pack and one
/// permute per 16 values, streaming stores from the first 64-byte line of `dst` on.
///
/// # Safety
/// The CPU must have AVX2; `src` and `dst` have the same length.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn store_bf16_avx2(src: &[f32], dst: &mut [u16]) {
    use std::arch::x86_64::*;
    let n = src.len();
    let head = dst.as_ptr().align_offset(64).min(n);
    kv_format::dtype::round_into(&src[..head], &mut dst[..head]);
    let body = (n - head) / 16 * 16;
    // SAFETY: head <= n: at most one past the end of both slices.
    let (sp, dp) = unsafe { (src.as_ptr().add(head), dst.as_mut_ptr().add(head)) };
    for i in (0..body).step_by(16) {
        // SAFETY: i + 16 <= body <= n - head: inside both slices; dp + i is 32-byte aligned
        // (head aligned it to 64, and 16 u16 are 32 bytes).
        unsafe {
            let lo = round_x8(_mm256_loadu_ps(sp.add(i)));
            let hi = round_x8(_mm256_loadu_ps(sp.add(i + 8)));
            // packus works within 128-bit lanes (lo 0-3, hi 0-3, lo 4-7, hi 4-7): the permute
            // puts the 64-bit pieces back in order. No lane reaches 2^16: nothing saturates.
            let v = _mm256_permute4x64_epi64::<0b11_01_10_00>(_mm256_packus_epi32(lo, hi));
            _mm256_stream_si256(dp.add(i).cast(), v);
        }
    }
    _mm_sfence();
    let done = head + body;
    kv_format::dtype::round_into(&src[done..], &mut dst[done..]);
}
