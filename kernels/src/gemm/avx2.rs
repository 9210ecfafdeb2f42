//! The AVX2 + FMA micro-kernel of the packed f32 product: BLIS's 6-row × 16-feature shape, each
//! 32-feature panel in two halves, the next chunk's prefetches shared out over the passes.

use super::{Start, Tile, AVX2_ROWS, PANEL};

/// One call of [`Tile::avx2`]: the rows from `r0` of a tile of `rows` rows, the panel's
/// 16-feature `half`, and the share of the next chunk it prefetches.
#[derive(Clone, Copy)]
struct Avx2Group<'a> {
    r0: usize,
    rows: usize,
    half: usize,
    prefetch: &'a [f32],
}

impl Tile<'_> {
    /// The tile on the AVX2 + FMA micro-kernel ([`Tile::avx2`]): its rows in even groups of at
    /// most [`AVX2_ROWS`], each group over one 16-feature half of the panel at a time; the next
    /// chunk's prefetches are shared out over the passes.
    ///
    /// # Safety
    /// As [`Tile::run`]; the CPU has AVX2 and FMA.
    #[cfg(target_arch = "x86_64")]
    pub(super) unsafe fn avx2_tile<const STRIDED: bool>(&self, rows: usize) {
        let groups = rows.div_ceil(AVX2_ROWS);
        let halves = self.cols.div_ceil(16);
        let passes = groups * halves;
        let lines = self.prefetch.len() / 16;
        for (g, (r0, r)) in crate::even_runs(rows, AVX2_ROWS).enumerate() {
            for half in 0..halves {
                let pass = g * halves + half;
                let prefetch = &self.prefetch[lines * pass / passes * 16..]
                    [..(lines * (pass + 1) / passes - lines * pass / passes) * 16];
                let group = Avx2Group {
                    r0,
                    rows,
                    half,
                    prefetch,
                };
                // SAFETY: rows r0..r0 + r of the tile, one half of its panel: the caller's
                // guarantees are the kernel's; the CPU has AVX2 and FMA (the caller's).
                unsafe {
                    match r {
                        1 => self.avx2::<1, STRIDED>(group),
                        2 => self.avx2::<2, STRIDED>(group),
                        3 => self.avx2::<3, STRIDED>(group),
                        4 => self.avx2::<4, STRIDED>(group),
                        5 => self.avx2::<5, STRIDED>(group),
                        _ => self.avx2::<6, STRIDED>(group),
                    }
                }
            }
        }
    }

    /// `R` rows (from the group's `r0`) × 16 features (the group's half of the panel) over the
    /// chunk, in 2·R accumulators of 8 f32: BLIS's 6 × 16 shape for AVX2, where 12 accumulators,
    /// the two weight registers and a broadcast fit the 16 ymm registers and 12 independent FMAs
    /// a step cover two FMA pipes of 4-5 cycles' latency. `STRIDED` as in [`Tile::avx512`].
    ///
    /// # Safety
    /// The CPU must have AVX2 and FMA; `out` as [`Tile::run`]; rows `r0..r0 + R` lie in the tile.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn avx2<const R: usize, const STRIDED: bool>(&self, group: Avx2Group<'_>) {
        use std::arch::x86_64::*;
        let Avx2Group {
            r0,
            rows,
            half,
            prefetch,
        } = group;
        let c0 = half * 16;
        let valid = (self.cols - c0).min(16);
        // Lane masks of the half's two registers: only its valid columns are read or written.
        let m0 = crate::simd::lanes_below(valid);
        let m1 = crate::simd::lanes_below(valid.saturating_sub(8));
        let out = self.out.wrapping_add(r0 * self.out_stride + c0);
        let mut acc = [[_mm256_setzero_ps(); 2]; R];
        match self.start {
            Start::Bias(Some(b)) => {
                // SAFETY: `b` holds `cols` values; masked-off lanes are not read.
                let (b0, b1) = unsafe {
                    (
                        _mm256_maskload_ps(b.as_ptr().wrapping_add(c0), m0),
                        _mm256_maskload_ps(b.as_ptr().wrapping_add(c0 + 8), m1),
                    )
                };
                for a in acc.iter_mut() {
                    *a = [b0, b1];
                }
            }
            Start::Bias(None) => {}
            Start::Accumulate => {
                for (i, a) in acc.iter_mut().enumerate() {
                    let row = out.wrapping_add(i * self.out_stride);
                    // SAFETY: row r0 + i of the tile, its valid columns only (masks).
                    *a = unsafe {
                        [
                            _mm256_maskload_ps(row, m0),
                            _mm256_maskload_ps(row.wrapping_add(8), m1),
                        ]
                    };
                }
            }
        }
        let (kc, s) = (self.kc, self.x_stride);
        assert!(self.w.len() >= kc * PANEL && r0 + R <= rows);
        if STRIDED {
            assert!(self.x.len() >= (r0 + R - 1) * s + kc);
        } else {
            assert!(self.x.len() >= rows * kc);
        }
        // Row i of step kk: `xp + i·s + kk` (strided) or `xp + kk·rows + i` (re-laid).
        let xp = if STRIDED {
            self.x.as_ptr().wrapping_add(r0 * s)
        } else {
            self.x.as_ptr().wrapping_add(r0)
        };
        let wq = self.w.as_ptr().wrapping_add(c0);
        let lines = prefetch.len() / 16;
        let pp = prefetch.as_ptr();
        const U: usize = 4;
        let iters = kc / U;
        let (mut line, mut credit) = (0usize, 0usize);
        let step = |kk: usize, acc: &mut [[__m256; 2]; R]| {
            // SAFETY: step kk < kc lies inside the panel chunk, and rows below R inside x
            // (asserted above).
            unsafe {
                let w0 = _mm256_loadu_ps(wq.add(kk * PANEL));
                let w1 = _mm256_loadu_ps(wq.add(kk * PANEL + 8));
                for (i, a) in acc.iter_mut().enumerate() {
                    let xv = _mm256_broadcast_ss(&*if STRIDED {
                        xp.add(i * s + kk)
                    } else {
                        xp.add(kk * rows + i)
                    });
                    a[0] = _mm256_fmadd_ps(xv, w0, a[0]);
                    a[1] = _mm256_fmadd_ps(xv, w1, a[1]);
                }
            }
        };
        for it in 0..iters {
            // The prefetches spread evenly over the iterations, as in `Tile::avx512`.
            credit += lines;
            while credit >= iters && line < lines {
                credit -= iters;
                // SAFETY: line < lines lies inside `prefetch`; a prefetch reads nothing into
                // registers.
                unsafe { _mm_prefetch::<_MM_HINT_T1>(pp.add(line * 16).cast()) };
                line += 1;
            }
            let kk = it * U;
            step(kk, &mut acc);
            step(kk + 1, &mut acc);
            step(kk + 2, &mut acc);
            step(kk + 3, &mut acc);
        }
        for kk in iters * U..kc {
            step(kk, &mut acc);
        }
        for (i, a) in acc.iter().enumerate() {
            let row = out.wrapping_add(i * self.out_stride);
            // SAFETY: row r0 + i of the tile, its valid columns only (masks).
            unsafe {
                _mm256_maskstore_ps(row, m0, a[0]);
                _mm256_maskstore_ps(row.wrapping_add(8), m1, a[1]);
            }
        }
    }
}
