//! The AVX2 + FMA kernel: up to [`ROWS`] rows × one block of 32 features in 8 accumulators
//! of 8 f32. The packed layout holds each feature's pair of `in_dim` steps in one 32-bit lane
//! (even step low, odd step high), so a shift left by 16 widens the even steps to f32 and a
//! mask keeps the odd ones, exactly; x's pair is widened the same way and broadcast.

use super::{acc_tile, x_tile, PackedBf16, Part, BLOCK, K_CHUNK, K_STEP, TILE, TILE_ROWS};
use std::arch::x86_64::*;

/// Rows per group: 2 rows × 4 accumulators, 4 broadcasts of x and the widened weights fit
/// the 16 ymm registers.
const ROWS: usize = 2;

/// # Safety
/// As for `blocks_product`; the CPU has AVX2 and FMA.
pub(super) unsafe fn blocks(
    xb: &[u16],
    rows: usize,
    row_tiles: usize,
    w: &PackedBf16,
    acc: *mut f32,
    part: &Part,
) {
    let mine = part.rows(rows);
    let (first, rows) = (mine.start, mine.len());
    let run = |r0: usize, r: usize, c: usize, nb: usize| {
        // SAFETY: the caller's guarantees; rows r0..r0 + r lie inside rows.
        unsafe {
            if r == 2 {
                block_rows::<2>(xb, r0, row_tiles, w, c, nb, acc)
            } else {
                block_rows::<1>(xb, r0, row_tiles, w, c, nb, acc)
            }
        }
    };
    // Few blocks of features and many rows (a convolution): every block of the chunk stays
    // in L2 while each pair of rows goes over all of them, so that x streams in once, not
    // once per block.
    let blocks_fit_l2 = part.blocks.len() * w.chunk_len(0) * BLOCK * 2 <= 256 << 10;
    for c in 0..w.chunks() {
        if blocks_fit_l2 {
            let mut r0 = first;
            while r0 < first + rows {
                let r = ROWS.min(first + rows - r0);
                for nb in part.blocks.clone() {
                    run(r0, r, c, nb);
                }
                r0 += r;
            }
        } else {
            for nb in part.blocks.clone() {
                let mut r0 = first;
                while r0 < first + rows {
                    let r = ROWS.min(first + rows - r0);
                    run(r0, r, c, nb);
                    r0 += r;
                }
            }
        }
    }
}

/// The pair of bf16 in each 32-bit lane of `v` as f32: (even, odd).
///
/// # Safety
/// The CPU has AVX2.
#[inline(always)]
unsafe fn widen(v: __m256i) -> (__m256, __m256) {
    // SAFETY: called only from the AVX2 kernels below, so the CPU has AVX2.
    unsafe {
        let even = _mm256_castsi256_ps(_mm256_slli_epi32(v, 16));
        let odd = _mm256_castsi256_ps(_mm256_and_si256(
            v,
            _mm256_set1_epi32(0xFFFF_0000u32 as i32),
        ));
        (even, odd)
    }
}

/// `R` rows from `r0` of block `nb`, chunk `c`, into their accumulator tiles.
///
/// # Safety
/// As for [`blocks`]; rows `r0..r0 + R` lie inside its rows and their accumulator tiles
/// are this thread's alone; the CPU has AVX2 and FMA.
#[target_feature(enable = "avx2,fma")]
unsafe fn block_rows<const R: usize>(
    xb: &[u16],
    r0: usize,
    row_tiles: usize,
    w: &PackedBf16,
    c: usize,
    nb: usize,
    acc: *mut f32,
) {
    let (k0, kc) = (c * K_CHUNK, w.chunk_len(c));
    let region = w.buf[w.region_start(c, nb)..][..kc * BLOCK].as_ptr();
    let mut sums = [[_mm256_setzero_ps(); 4]; R];
    let steps = w.k_pad / K_STEP;
    // Row r's step s lies at xrows[r] + s·TILE_ROWS·K_STEP (see `x_tile`).
    let xrows: [*const u16; R] = std::array::from_fn(|i| {
        let r = r0 + i;
        let at = x_tile(r / TILE_ROWS, k0 / K_STEP, steps) + (r % TILE_ROWS) * K_STEP;
        xb[at..].as_ptr()
    });
    for s in 0..kc / K_STEP {
        for pair in 0..K_STEP / 2 {
            // SAFETY: the group of step s lies inside the region (kc × 32 values), and each
            // x row holds kc values from k0 on.
            unsafe {
                let at = region.add(s * 2 * TILE + pair * 32);
                let mut xs = [(_mm256_setzero_ps(), _mm256_setzero_ps()); R];
                for (i, x) in xs.iter_mut().enumerate() {
                    let p = xrows[i]
                        .add(s * TILE_ROWS * K_STEP + 2 * pair)
                        .cast::<i32>()
                        .read_unaligned();
                    *x = widen(_mm256_set1_epi32(p));
                }
                // Features 0-7, 8-15 (the first B tile row), 16-23, 24-31 (the second).
                for (q, off) in [0, 16, TILE, TILE + 16].into_iter().enumerate() {
                    let (even, odd) = widen(_mm256_loadu_si256(at.add(off).cast()));
                    for i in 0..R {
                        sums[i][q] = _mm256_fmadd_ps(xs[i].0, even, sums[i][q]);
                        sums[i][q] = _mm256_fmadd_ps(xs[i].1, odd, sums[i][q]);
                    }
                }
            }
        }
    }
    for (i, row) in sums.iter_mut().enumerate() {
        // SAFETY: row r0 + i's 32 columns of block nb lie inside acc and are this thread's.
        unsafe {
            let (rt, ri) = ((r0 + i) / TILE_ROWS, (r0 + i) % TILE_ROWS);
            for (q, v) in row.iter_mut().enumerate() {
                let d = acc.add(acc_tile(nb, rt, q / 2, row_tiles) + ri * 16 + (q % 2) * 8);
                if c > 0 {
                    *v = _mm256_add_ps(*v, _mm256_loadu_ps(d));
                }
                _mm256_storeu_ps(d, *v);
            }
        }
    }
}
