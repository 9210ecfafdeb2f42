//! The AVX-512 layer mix: up to 16 rows × 16 channels in registers over every layer, the rotation
//! undone there, each row stored (or streamed) in out's dtype; and the `VDPBF16PS` kernel of bf16
//! coefficients over a bf16 cache, two layers a multiply.

use super::{Mix, OutPtr, MAX_ROWS, PREFETCH_LINES};
use kv_format::dtype::KvValues;

/// The end of 16 channels `$c..` of the accumulators `$acc` (one per row of `$mix`'s out): the
/// rotation undone in registers, then each row stored in out's dtype (streamed where `$aligned`
/// says; bf16 rounded by `$to_bf16`). A macro, not a function, so that the accumulators stay in
/// the registers of the AVX-512 kernel it ends (a call would take them through memory). Inside
/// an `unsafe` AVX-512F function whose `out` holds the rows' `width` values `out_stride` apart,
/// with `$c + 16 <= width`, `$c` a multiple of 16.
#[cfg(target_arch = "x86_64")]
macro_rules! finish_x16 {
    ($mix:expr, $acc:expr, $c:expr, $out:expr, $aligned:expr, $to_bf16:path) => {{
        let (mix, c, out, aligned): (&Mix<'_>, usize, OutPtr, &[bool]) = ($mix, $c, $out, $aligned);
        debug_assert!(c + 16 <= mix.width);
        if let Some(r) = mix.rot {
            // SAFETY: c + 16 <= width <= the factors' length (asserted by `mix_rows`).
            let (cv, sv) = unsafe {
                (
                    _mm512_loadu_ps(r.cos.as_ptr().add(c)),
                    _mm512_loadu_ps(r.sin.as_ptr().add(c)),
                )
            };
            for s in $acc.iter_mut() {
                // Each pair's two values swapped: (s1, s0, s3, s2, ...).
                let swapped = _mm512_permute_ps::<0b10_11_00_01>(*s);
                *s = _mm512_fmadd_ps(swapped, sv, _mm512_mul_ps(*s, cv));
            }
        }
        // One loop per dtype, each small enough to unroll fully: the accumulators then stay in
        // registers (a loop left rolled indexes them, which puts them on the stack).
        match out {
            OutPtr::F32(base) => {
                for (i, s) in $acc.iter().enumerate() {
                    let dst = base.wrapping_add(i * mix.out_stride + c);
                    // SAFETY: row i, columns c..c + 16 inside out (the kernel's guarantee); a
                    // streamed store is 64 bytes of an aligned row (c a multiple of 16).
                    unsafe {
                        if aligned[i] {
                            _mm512_stream_ps(dst, *s);
                        } else {
                            _mm512_storeu_ps(dst, *s);
                        }
                    }
                }
            }
            OutPtr::Bf16(base) => {
                for (i, s) in $acc.iter().enumerate() {
                    let dst = base.wrapping_add(i * mix.out_stride + c);
                    // SAFETY: the kernel that expands this runs with the CPU features its
                    // converter needs.
                    let bits = unsafe { $to_bf16(*s) };
                    // SAFETY: as above (32 bytes of bf16 at c).
                    unsafe {
                        if aligned[i] {
                            _mm256_stream_si256(dst.cast(), bits);
                        } else {
                            _mm256_storeu_si256(dst.cast(), bits);
                        }
                    }
                }
            }
        }
    }};
}

impl Mix<'_> {
    /// Rows `0..rows` (at most [`MAX_ROWS`]) on the kernel of that many accumulators.
    ///
    /// # Safety
    /// The CPU must have AVX-512F; A, x and `out` as asserted by [`mix_rows`](super::mix_rows).
    #[cfg(target_arch = "x86_64")]
    pub(super) unsafe fn avx512(&self, rows: usize, out: OutPtr) {
        let bf16 = matches!(self.x, KvValues::Bf16(_));
        macro_rules! by_rows {
            ($($r:literal)*) => {
                // SAFETY: the caller's guarantees are the kernel's.
                unsafe {
                    match (rows, bf16) {
                        $(($r, false) => self.run::<$r, false>(out),
                          ($r, true) => self.run::<$r, true>(out),)*
                        _ => unreachable!("row groups hold 1 to {MAX_ROWS} rows"),
                    }
                }
            };
        }
        by_rows!(1 2 3 4 5 6 7 8 9 10 11 12 13 14 15 16);
    }

    /// Rows `0..rows` (at most [`MAX_ROWS`]) of a bf16 cache by bf16 coefficients on the
    /// `VDPBF16PS` kernel; `pairs` the rows' coefficient pairs
    /// ([`MixWeights`](super::MixWeights): pair p of row i at `p · stride + i`).
    ///
    /// # Safety
    /// The CPU must have AVX-512F, BW and AVX512-BF16; x is bf16; `pairs` holds the rows' pairs;
    /// x and `out` as asserted by [`mix_rows`](super::mix_rows).
    #[cfg(target_arch = "x86_64")]
    pub(super) unsafe fn avx512_dot(
        &self,
        rows: usize,
        chunks: usize,
        pairs: (&[u32], usize),
        out: OutPtr,
    ) {
        macro_rules! by_rows {
            ($($r:literal)*) => {
                // SAFETY: the caller's guarantees are the kernel's.
                unsafe {
                    match (rows, chunks) {
                        $(($r, 1) => self.run_dot::<$r, 1>(pairs, out),)*
                        $(($r, 2) if $r <= MAX_ROWS / 2 => self.run_dot::<$r, 2>(pairs, out),)*
                        _ => unreachable!("row groups hold 1 to {MAX_ROWS} rows of one chunk, half of two"),
                    }
                }
            };
        }
        by_rows!(1 2 3 4 5 6 7 8 9 10 11 12 13 14 15 16);
    }

    /// Which of `R` rows from `out` stream: only a row that starts on a 64-byte boundary (then
    /// every full 16-value chunk of it does).
    fn streamed<const R: usize>(&self, out: OutPtr) -> [bool; R] {
        std::array::from_fn(|i| {
            self.stream && out.add(i * self.out_stride).addr().is_multiple_of(64)
        })
    }

    /// `BF16`: x holds bf16 bits (`KvValues::Bf16`), else f32.
    ///
    /// # Safety
    /// The CPU must have AVX-512F; `width` is a multiple of 16; `out` holds `R` rows of `width`
    /// values `out_stride` apart, `a` `R · layers` values, x `layers` rows (asserted by
    /// [`mix_rows`](super::mix_rows)).
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f")]
    unsafe fn run<const R: usize, const BF16: bool>(&self, out: OutPtr) {
        use std::arch::x86_64::*;
        assert!(self.a.len() >= R * self.layers && self.width.is_multiple_of(16));
        assert_eq!(BF16, matches!(self.x, KvValues::Bf16(_)));
        let (xb, size) = self.x_bytes();
        let ap = self.a.as_ptr();
        let aligned = self.streamed::<R>(out);
        for c in (0..self.width).step_by(16) {
            let mut acc = [_mm512_setzero_ps(); R];
            for l in 0..self.layers {
                // The layers' rows are 30 streams at once (more than the hardware prefetchers
                // follow well): each fetched PREFETCH_LINES ahead. A prefetch never faults, so
                // the address past the end of x needs no check.
                _mm_prefetch::<_MM_HINT_T0>(
                    xb.wrapping_add((l * self.x_stride + c) * size + PREFETCH_LINES * 64)
                        .cast(),
                );
                let at = l * self.x_stride + c;
                // SAFETY: c + 16 <= width and layer l < layers: values at..at + 16 lie inside x
                // (the caller checked the rows).
                let xv = unsafe {
                    if BF16 {
                        // bf16 bits to f32: each 16-bit value shifted into the top half of its
                        // lane.
                        let half = _mm256_loadu_si256(xb.cast::<u16>().add(at).cast());
                        let bits = _mm512_cvtepu16_epi32(half);
                        _mm512_castsi512_ps(_mm512_slli_epi32::<16>(bits))
                    } else {
                        _mm512_loadu_ps(xb.cast::<f32>().add(at))
                    }
                };
                for (i, s) in acc.iter_mut().enumerate() {
                    // SAFETY: i < R and l < layers: inside a (asserted above).
                    let coef = _mm512_set1_ps(unsafe { *ap.add(i * self.layers + l) });
                    *s = _mm512_fmadd_ps(coef, xv, *s);
                }
            }
            finish_x16!(self, acc, c, out, &aligned, Self::bits_x16);
        }
        if self.stream {
            // Streamed stores are weakly ordered: fence them before another thread reads.
            _mm_sfence();
        }
    }

    /// 16 sums as bf16 bits, rounded as [`to_bf16`](kv_format::dtype::to_bf16) rounds them.
    ///
    /// # Safety
    /// The CPU must have AVX-512F.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f")]
    #[inline]
    unsafe fn bits_x16(x: std::arch::x86_64::__m512) -> std::arch::x86_64::__m256i {
        // SAFETY: the CPU has AVX-512F (the caller's guarantee).
        std::arch::x86_64::_mm512_cvtepi32_epi16(unsafe { crate::bf16::round_x16(x) })
    }

    /// 16 sums as bf16 bits by `VCVTNEPS2BF16`, one instruction: to nearest even and NaN quieted
    /// as [`to_bf16`](kv_format::dtype::to_bf16) does, f32 denormals (below 1.2e-38) to zero.
    ///
    /// # Safety
    /// The CPU must have AVX-512F and AVX512-BF16.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f,avx512bf16")]
    #[inline]
    unsafe fn bits_x16_cvtne(x: std::arch::x86_64::__m512) -> std::arch::x86_64::__m256i {
        // SAFETY: __m256bh and __m256i are both 32 bytes of plain bits.
        unsafe { std::mem::transmute(std::arch::x86_64::_mm512_cvtneps_pbh(x)) }
    }

    /// The `VDPBF16PS` kernel: per `C` chunks of 16 channels and pair of layers, the two layers'
    /// bf16 values of each channel packed into one 32-bit lane (layer 2p low, as the coefficient
    /// pairs; two loads, then one two-source word permute per chunk), and per row one broadcast
    /// of its pair and one `VDPBF16PS` per chunk; an odd last layer pairs with a zero. With
    /// `C = 2` (8 rows at most) each broadcast feeds two products:
    /// side by side at the paper shape (`head_profile mix`, bf16 cache, four alternations) the
    /// mix took 6.1-6.7 ms against 6.5-7.6 ms with one chunk of 16 rows.
    ///
    /// # Safety
    /// The CPU must have AVX-512F, BW and AVX512-BF16; x is bf16; `width` is a multiple of `16·C`;
    /// `pairs` holds pair p of row i at `p · stride + i` (`stride >= R`); `out` holds `R` rows of
    /// `width` values `out_stride` apart, x `layers` rows (asserted by
    /// [`mix_rows`](super::mix_rows)).
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f,avx512bw,avx512bf16")]
    unsafe fn run_dot<const R: usize, const C: usize>(
        &self,
        (pairs, stride): (&[u32], usize),
        out: OutPtr,
    ) {
        use std::arch::x86_64::*;
        let half = self.layers.div_ceil(2);
        assert!(stride >= R && (half == 0 || pairs.len() >= (half - 1) * stride + R));
        assert!((C == 1 || C == 2) && self.width.is_multiple_of(16 * C));
        let KvValues::Bf16(x) = self.x else {
            unreachable!("the VDPBF16PS mix reads a bf16 cache")
        };
        let (xb, pp) = (x.as_ptr(), pairs.as_ptr());
        let aligned = self.streamed::<R>(out);
        // Word j of chunk k's pairs: channel 16·k + j/2 of the even layer (word indices 0..32)
        // for even j, of the odd layer (32..64) for odd j.
        let interleave: [__m512i; C] = std::array::from_fn(|k| {
            let words: [i16; 32] = std::array::from_fn(|j| (16 * k + j / 2 + 32 * (j % 2)) as i16);
            // SAFETY: 32 i16 are the 64 bytes of one __m512i.
            unsafe { std::mem::transmute::<[i16; 32], __m512i>(words) }
        });
        for c in (0..self.width).step_by(16 * C) {
            let mut acc = [[_mm512_setzero_ps(); R]; C];
            for p in 0..half {
                let (l0, l1) = (2 * p, 2 * p + 1);
                for l in [l0, l1].into_iter().filter(|&l| l < self.layers) {
                    // As in `Mix::run`: every layer row fetched PREFETCH_LINES ahead.
                    _mm_prefetch::<_MM_HINT_T0>(
                        xb.wrapping_add(l * self.x_stride + c + PREFETCH_LINES * 32)
                            .cast(),
                    );
                }
                // The two layers' 16·C channels, then each channel's pair (l0 low, l1 high)
                // in one 32-bit lane: one two-source word permute per 16 channels.
                // SAFETY: layers l0 (and l1 where it exists) < layers, channels c..c + 16·C:
                // inside x (the caller checked the rows).
                let (even, odd) = unsafe {
                    let load = |l: usize| {
                        let at = xb.add(l * self.x_stride + c);
                        if C == 2 {
                            _mm512_loadu_si512(at.cast())
                        } else {
                            _mm512_zextsi256_si512(_mm256_loadu_si256(at.cast()))
                        }
                    };
                    let odd = if l1 < self.layers {
                        load(l1)
                    } else {
                        _mm512_setzero_si512()
                    };
                    (load(l0), odd)
                };
                let both: [__m512bh; C] = std::array::from_fn(|k| {
                    let pairs = _mm512_permutex2var_epi16(even, interleave[k], odd);
                    // SAFETY: both types are 512 bits of plain lanes.
                    unsafe { std::mem::transmute::<__m512i, __m512bh>(pairs) }
                });
                // Pair p of every row: R values side by side.
                let row_pairs = pp.wrapping_add(p * stride);
                // Row i's pair feeds acc[k][i] of every chunk k: an index over both dimensions.
                #[allow(clippy::needless_range_loop)]
                for i in 0..R {
                    // SAFETY: i < R and p < half: inside pairs (asserted above).
                    let pair = unsafe { *row_pairs.add(i) };
                    // SAFETY: both types are 512 bits of plain lanes.
                    let coef: __m512bh =
                        unsafe { std::mem::transmute(_mm512_set1_epi32(pair as i32)) };
                    for k in 0..C {
                        acc[k][i] = _mm512_dpbf16_ps(acc[k][i], coef, both[k]);
                    }
                }
            }
            finish_x16!(self, acc[0], c, out, &aligned, Self::bits_x16_cvtne);
            if C == 2 {
                finish_x16!(
                    self,
                    acc[C - 1],
                    c + 16,
                    out,
                    &aligned,
                    Self::bits_x16_cvtne
                );
            }
        }
        if self.stream {
            // Streamed stores are weakly ordered: fence them before another thread reads.
            _mm_sfence();
        }
    }
}
