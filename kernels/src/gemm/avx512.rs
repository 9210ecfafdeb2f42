//! The AVX-512 micro-kernel of the packed f32 product: up to 14 rows × one 32-feature panel in 28
//! accumulators, one monomorphized kernel per row count, the `in_dim` loop unrolled four steps.

use super::{Start, Tile, MAX_ROWS, PANEL};

impl Tile<'_> {
    /// One monomorphized kernel per row count (its accumulators live in registers).
    ///
    /// # Safety
    /// As [`Tile::avx512`].
    #[cfg(target_arch = "x86_64")]
    pub(super) unsafe fn avx512_rows<const STRIDED: bool>(&self, rows: usize) {
        // SAFETY: the caller's guarantees are the kernel's.
        unsafe {
            match rows {
                1 => self.avx512::<1, STRIDED>(),
                2 => self.avx512::<2, STRIDED>(),
                3 => self.avx512::<3, STRIDED>(),
                4 => self.avx512::<4, STRIDED>(),
                5 => self.avx512::<5, STRIDED>(),
                6 => self.avx512::<6, STRIDED>(),
                7 => self.avx512::<7, STRIDED>(),
                8 => self.avx512::<8, STRIDED>(),
                9 => self.avx512::<9, STRIDED>(),
                10 => self.avx512::<10, STRIDED>(),
                11 => self.avx512::<11, STRIDED>(),
                12 => self.avx512::<12, STRIDED>(),
                13 => self.avx512::<13, STRIDED>(),
                _ => self.avx512::<14, STRIDED>(),
            }
        }
    }

    /// `STRIDED`: x rows `x_stride` apart, else re-laid `[kc, R]`. The `in_dim` loop is unrolled
    /// four steps deep and every row is spelled out (`each_row!`), so that the accumulators stay
    /// in registers at every R (a loop over the rows inside the unrolled steps is past LLVM's
    /// unroll budget at 14 rows, which then keeps them on the stack), and the loop and prefetch
    /// bookkeeping runs once per four steps instead of every step.
    /// Measured side by side (one thread, weights in L2): 0.65-0.72 -> 0.70-0.86 of the FMA peak;
    /// a denoising step's six products 0.93-0.955x the time, the hub block's 0.92x.
    ///
    /// # Safety
    /// The CPU must have AVX-512F; `out` as [`Tile::run`].
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f")]
    unsafe fn avx512<const R: usize, const STRIDED: bool>(&self) {
        use std::arch::x86_64::*;
        /// `$m!(i)` for every row index a tile can have (those at or past R compile to nothing).
        const _: () = assert!(MAX_ROWS == 14, "each_row! spells out rows 0..14");
        macro_rules! each_row {
            ($m:ident) => {
                $m!(0);
                $m!(1);
                $m!(2);
                $m!(3);
                $m!(4);
                $m!(5);
                $m!(6);
                $m!(7);
                $m!(8);
                $m!(9);
                $m!(10);
                $m!(11);
                $m!(12);
                $m!(13);
            };
        }
        // Masks for the two 16-feature halves: only the panel's valid columns are read or
        // written, so the last panel never touches memory past `out_dim`.
        let full = |c: usize| -> __mmask16 {
            if c >= 16 {
                0xFFFF
            } else {
                ((1u32 << c) - 1) as __mmask16
            }
        };
        let m0 = full(self.cols);
        let m1 = full(self.cols.saturating_sub(16));
        let mut acc = [[_mm512_setzero_ps(); 2]; MAX_ROWS];
        match self.start {
            Start::Bias(Some(b)) => {
                // SAFETY: `b` holds `cols` values; masked-off lanes are not read.
                let (b0, b1) = unsafe {
                    (
                        _mm512_maskz_loadu_ps(m0, b.as_ptr()),
                        _mm512_maskz_loadu_ps(m1, b.as_ptr().wrapping_add(16)),
                    )
                };
                macro_rules! init {
                    ($i:literal) => {
                        if $i < R {
                            acc[$i] = [b0, b1];
                        }
                    };
                }
                each_row!(init);
            }
            Start::Bias(None) => {}
            Start::Accumulate => {
                macro_rules! load {
                    ($i:literal) => {
                        if $i < R {
                            let row = self.out.wrapping_add($i * self.out_stride);
                            // SAFETY: row i of the tile, its valid columns only (masks).
                            acc[$i] = unsafe {
                                [
                                    _mm512_maskz_loadu_ps(m0, row),
                                    _mm512_maskz_loadu_ps(m1, row.wrapping_add(16)),
                                ]
                            };
                        }
                    };
                }
                each_row!(load);
            }
        }
        let (kc, s) = (self.kc, self.x_stride);
        assert!(self.w.len() >= kc * PANEL);
        if STRIDED {
            assert!(self.x.len() >= (R - 1) * s + kc);
        } else {
            assert!(self.x.len() >= R * kc);
        }
        const U: usize = 4;
        let iters = kc / U;
        // Row i of step kk: `base[i / 3] + (i % 3)·s + kk` (strided: one moving pointer per
        // three rows, addressing them as base, base + s, base + 2s), or `base[0] + kk·R + i`.
        let xp = self.x.as_ptr();
        let mut base: [*const f32; MAX_ROWS.div_ceil(3)] =
            std::array::from_fn(|j| xp.wrapping_add(3 * j * s));
        let mut wq = self.w.as_ptr();
        let lines = self.prefetch.len() / 16;
        let pp = self.prefetch.as_ptr();
        let (mut line, mut credit) = (0usize, 0usize);
        // One `in_dim` step `u` ahead of `base` / `wq`.
        macro_rules! step {
            ($u:expr) => {{
                let u: usize = $u;
                // SAFETY: the step lies below kc, inside the panel chunk (asserted above).
                let (w0, w1) = unsafe {
                    (
                        _mm512_loadu_ps(wq.add(u * PANEL)),
                        _mm512_loadu_ps(wq.add(u * PANEL + 16)),
                    )
                };
                macro_rules! fma {
                    ($i:literal) => {
                        if $i < R {
                            // SAFETY: row i < R at a step below kc: inside `x` (asserted above).
                            let xv = _mm512_set1_ps(unsafe {
                                if STRIDED {
                                    *base[$i / 3].add(($i % 3) * s + u)
                                } else {
                                    *base[0].add(u * R + $i)
                                }
                            });
                            acc[$i][0] = _mm512_fmadd_ps(xv, w0, acc[$i][0]);
                            acc[$i][1] = _mm512_fmadd_ps(xv, w1, acc[$i][1]);
                        }
                    };
                }
                each_row!(fma);
            }};
        }
        macro_rules! advance {
            ($n:expr) => {{
                wq = wq.wrapping_add($n * PANEL);
                if STRIDED {
                    for b in base.iter_mut() {
                        *b = b.wrapping_add($n);
                    }
                } else {
                    base[0] = base[0].wrapping_add($n * R);
                }
            }};
        }
        for _ in 0..iters {
            // The prefetches spread evenly over the iterations (Bresenham): a burst of them
            // would hold the line-fill buffers that the weight loads need.
            credit += lines;
            while credit >= iters && line < lines {
                credit -= iters;
                // SAFETY: line < lines, so the address lies inside `prefetch`; a prefetch
                // reads nothing into registers.
                unsafe { _mm_prefetch::<_MM_HINT_T1>(pp.add(line * 16).cast()) };
                line += 1;
            }
            step!(0);
            step!(1);
            step!(2);
            step!(3);
            advance!(U);
        }
        for _ in iters * U..kc {
            step!(0);
            advance!(1);
        }
        macro_rules! store {
            ($i:literal) => {
                if $i < R {
                    let row = self.out.wrapping_add($i * self.out_stride);
                    // SAFETY: row i of the tile, its valid columns only (masks).
                    unsafe {
                        _mm512_mask_storeu_ps(row, m0, acc[$i][0]);
                        _mm512_mask_storeu_ps(row.wrapping_add(16), m1, acc[$i][1]);
                    }
                }
            };
        }
        each_row!(store);
    }
}
