//! The AVX2 + FMA layer mix: 16 channels at a time, the rows in groups of at most 6 (BLIS's 6 × 16
//! shape), the rotation undone in registers.

use super::{Mix, OutPtr, MAX_ROWS_AVX2, PREFETCH_LINES};
use kv_format::dtype::KvValues;

impl Mix<'_> {
    /// Rows `0..rows` on the AVX2 kernel: 16 channels at a time, and for each 16 the rows in even
    /// groups of at most [`MAX_ROWS_AVX2`] ([`Mix::block_avx2`]), so that the layers' 16 values
    /// (30 × 64 bytes) stay in L1 while every group reads them.
    ///
    /// # Safety
    /// The CPU must have AVX2 and FMA; A, x and `out` as asserted by [`mix_rows`](super::mix_rows).
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn avx2(&self, rows: usize, out: OutPtr) {
        let bf16 = matches!(self.x, KvValues::Bf16(_));
        for c in (0..self.width).step_by(16) {
            for (r0, r) in crate::even_runs(rows, MAX_ROWS_AVX2) {
                macro_rules! by_rows {
                    ($($r:literal)*) => {
                        // SAFETY: rows r0..r0 + r < rows and channels c.. lie inside A, x
                        // and out (the caller's guarantees).
                        unsafe {
                            match (r, bf16) {
                                $(($r, false) => self.block_avx2::<$r, false>(c, r0, out),
                                  ($r, true) => self.block_avx2::<$r, true>(c, r0, out),)*
                                _ => unreachable!("row groups hold 1 to {MAX_ROWS_AVX2} rows"),
                            }
                        }
                    };
                }
                by_rows!(1 2 3 4 5 6);
            }
        }
        if self.stream {
            // Streamed stores are weakly ordered: fence them before another thread reads.
            std::arch::x86_64::_mm_sfence();
        }
    }

    /// Rows `r0..r0 + R` × channels `c..c + 16` (fewer at the end of the row): 2·R accumulators
    /// of 8, one load of each layer's 16 values and R broadcasts of A per layer (BLIS's 6 × 16
    /// shape: 8 loads per 12 FMAs), the rotation undone in registers, then stored (streamed
    /// where the row is 64-byte aligned).
    ///
    /// # Safety
    /// The CPU must have AVX2 and FMA; `out` holds rows `r0..r0 + R` of `width` values
    /// `out_stride` apart, `a` their `R · layers` values, x `layers` rows (asserted by
    /// [`mix_rows`](super::mix_rows)).
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    #[inline]
    unsafe fn block_avx2<const R: usize, const BF16: bool>(
        &self,
        c: usize,
        r0: usize,
        out: OutPtr,
    ) {
        use std::arch::x86_64::*;
        assert!(self.a.len() >= (r0 + R) * self.layers);
        assert_eq!(BF16, matches!(self.x, KvValues::Bf16(_)));
        let (xb, size) = self.x_bytes();
        let ap = self.a.as_ptr().wrapping_add(r0 * self.layers);
        let out = out.add(r0 * self.out_stride);
        let n = (self.width - c).min(16);
        let m0 = crate::simd::lanes_below(n);
        let m1 = crate::simd::lanes_below(n.saturating_sub(8));
        let mut acc = [[_mm256_setzero_ps(); 2]; R];
        for l in 0..self.layers {
            let at = l * self.x_stride + c;
            // As in `Mix::run`: each layer row fetched PREFETCH_LINES ahead (once per group of
            // rows is enough: the first).
            if r0 == 0 {
                _mm_prefetch::<_MM_HINT_T0>(
                    xb.wrapping_add(at * size + PREFETCH_LINES * 64).cast(),
                );
            }
            // The reads: values at..at + n lie inside x (the caller checked the rows), and only
            // those are read.
            let (x0, x1) = if BF16 {
                let p = xb.wrapping_add(at * 2);
                let v = if n == 16 {
                    // SAFETY: 16 values at `at` lie inside x (above).
                    unsafe { _mm256_loadu_si256(p.cast()) }
                } else {
                    let mut tail = [0u16; 16];
                    // SAFETY: n values at `at` lie inside x (above); tail holds 16.
                    unsafe {
                        std::ptr::copy_nonoverlapping(p.cast::<u16>(), tail.as_mut_ptr(), n);
                        _mm256_loadu_si256(tail.as_ptr().cast())
                    }
                };
                // bf16 bits to f32: each 16-bit value shifted into the top half of its lane.
                let widen = |h: __m128i| {
                    _mm256_castsi256_ps(_mm256_slli_epi32::<16>(_mm256_cvtepu16_epi32(h)))
                };
                (
                    widen(_mm256_castsi256_si128(v)),
                    widen(_mm256_extracti128_si256::<1>(v)),
                )
            } else {
                let p = xb.wrapping_add(at * 4).cast::<f32>();
                // SAFETY: the masks load only the n values at `at`, which lie inside x (above).
                unsafe {
                    (
                        _mm256_maskload_ps(p, m0),
                        _mm256_maskload_ps(p.wrapping_add(8), m1),
                    )
                }
            };
            for (i, s) in acc.iter_mut().enumerate() {
                // SAFETY: i < R and l < layers: inside a (asserted above).
                let coef = _mm256_broadcast_ss(unsafe { &*ap.add(i * self.layers + l) });
                s[0] = _mm256_fmadd_ps(coef, x0, s[0]);
                s[1] = _mm256_fmadd_ps(coef, x1, s[1]);
            }
        }
        if let Some(r) = self.rot {
            for (h, m) in [m0, m1].into_iter().enumerate() {
                // SAFETY: channels c + 8h.. (their valid lanes: m) lie inside the factors
                // (asserted by the caller).
                let (cv, sv) = unsafe {
                    (
                        _mm256_maskload_ps(r.cos.as_ptr().add(c + 8 * h), m),
                        _mm256_maskload_ps(r.sin.as_ptr().add(c + 8 * h), m),
                    )
                };
                for s in acc.iter_mut() {
                    // Each pair's two values swapped: (s1, s0, s3, s2, ...).
                    let swapped = _mm256_permute_ps::<0b10_11_00_01>(s[h]);
                    s[h] = _mm256_fmadd_ps(swapped, sv, _mm256_mul_ps(s[h], cv));
                }
            }
        }
        for (i, s) in acc.iter().enumerate() {
            let row = out.add(i * self.out_stride);
            let stream = self.stream && n == 16 && row.addr().is_multiple_of(64);
            for (h, m) in [m0, m1].into_iter().enumerate() {
                let valid = n.saturating_sub(8 * h).min(8);
                if valid == 0 {
                    break;
                }
                // SAFETY: row i < R, columns c..c + n inside out (caller's guarantee); a
                // streamed store is a full chunk of an aligned row (row 64-byte aligned, c a
                // multiple of 16: 32 bytes of f32, 16 of bf16 apart).
                unsafe {
                    match row.add(c + 8 * h) {
                        OutPtr::F32(dst) if stream => _mm256_stream_ps(dst, s[h]),
                        OutPtr::F32(dst) => _mm256_maskstore_ps(dst, m, s[h]),
                        OutPtr::Bf16(dst) => {
                            // The 8 rounded values' low halves, packed in order into 128 bits.
                            let r = crate::bf16::round_x8(s[h]);
                            let packed = _mm256_packus_epi32(r, r);
                            let bits = _mm256_castsi256_si128(_mm256_permute4x64_epi64::<
                                0b00_00_10_00,
                            >(packed));
                            if stream {
                                _mm_stream_si128(dst.cast(), bits);
                            } else if valid == 8 {
                                _mm_storeu_si128(dst.cast(), bits);
                            } else {
                                let mut tail = [0u16; 8];
                                _mm_storeu_si128(tail.as_mut_ptr().cast(), bits);
                                std::ptr::copy_nonoverlapping(tail.as_ptr(), dst, valid);
                            }
                        }
                    }
                }
            }
        }
    }
}
