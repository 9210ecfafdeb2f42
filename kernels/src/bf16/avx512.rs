//! The AVX512-BF16 kernel: up to [`DP_ROWS`] rows × one block of 32 features in 16
//! accumulators; per pair of `in_dim` steps, two weight registers (one B tile row each) and
//! one broadcast pair of x per row.

use super::{
    acc_tile, PackedBf16, Part, XSource, BLOCK, DP_ROWS, K_CHUNK, K_STEP, TILE, TILE_ROWS,
};
use std::arch::x86_64::*;

/// # Safety
/// As for `blocks_product`; the CPU has AVX-512F and AVX512-BF16.
pub(super) unsafe fn blocks(
    x: XSource<'_>,
    rows: usize,
    w: &PackedBf16,
    acc: *mut f32,
    part: &Part,
) {
    let row_tiles = rows.div_ceil(TILE_ROWS);
    let mine = part.rows(rows);
    let (first, rows) = (mine.start, mine.len());
    for c in 0..w.chunks() {
        for nb in part.blocks.clone() {
            for (r0, r) in crate::even_runs(rows, DP_ROWS) {
                // SAFETY: the caller's guarantees; rows first + r0.. + r lie inside rows.
                unsafe { block(x, (first + r0, r), row_tiles, w, c, nb, acc) };
            }
        }
    }
}

/// Rows `r0..r0 + rows` of block `nb`, chunk `c`.
///
/// # Safety
/// As for [`blocks`]; rows `r0..r0 + rows` (at most [`DP_ROWS`]) lie inside its rows and
/// their accumulator tiles are this thread's alone.
#[allow(clippy::too_many_arguments)]
unsafe fn block(
    x: XSource<'_>,
    (r0, rows): (usize, usize),
    row_tiles: usize,
    w: &PackedBf16,
    c: usize,
    nb: usize,
    acc: *mut f32,
) {
    macro_rules! rows {
        ($($n:literal)*) => {
            match rows {
                // SAFETY: the caller's guarantees.
                $($n => unsafe { block_rows::<$n>(x, r0, row_tiles, w, c, nb, acc) },)*
                _ => unreachable!("row groups hold 1 to {DP_ROWS} rows"),
            }
        };
    }
    rows!(1 2 3 4 5 6 7 8);
}

/// `R` rows from `r0` of block `nb`, chunk `c`, into their accumulator tiles.
///
/// # Safety
/// As for [`block`], with `R` its rows; the CPU has AVX-512F and AVX512-BF16.
#[target_feature(enable = "avx512f,avx512bf16")]
unsafe fn block_rows<const R: usize>(
    x: XSource<'_>,
    r0: usize,
    row_tiles: usize,
    w: &PackedBf16,
    c: usize,
    nb: usize,
    acc: *mut f32,
) {
    let (k0, kc) = (c * K_CHUNK, w.chunk_len(c));
    let region = w.buf[w.region_start(c, nb)..][..kc * BLOCK].as_ptr();
    let mut lo = [_mm512_setzero_ps(); R];
    let mut hi = [_mm512_setzero_ps(); R];
    let steps = w.k_pad / K_STEP;
    // Row r's step s lies at xrows[r] + s·step (packed tiles or the rows in place).
    let step = x.step_len();
    let xrows: [*const u16; R] = std::array::from_fn(|i| x.row_at(r0 + i, k0, steps));
    for s in 0..kc / K_STEP {
        for pair in 0..K_STEP / 2 {
            // SAFETY: the group of step s lies inside the region (kc × 32 values), and each
            // x row holds kc values from k0 on.
            unsafe {
                let at = region.add(s * 2 * TILE + pair * 32);
                let w0: __m512bh = std::mem::transmute(_mm512_loadu_si512(at.cast()));
                let w1: __m512bh = std::mem::transmute(_mm512_loadu_si512(at.add(TILE).cast()));
                for i in 0..R {
                    let p = xrows[i]
                        .add(s * step + 2 * pair)
                        .cast::<i32>()
                        .read_unaligned();
                    let xv: __m512bh = std::mem::transmute(_mm512_set1_epi32(p));
                    lo[i] = _mm512_dpbf16_ps(lo[i], xv, w0);
                    hi[i] = _mm512_dpbf16_ps(hi[i], xv, w1);
                }
            }
        }
    }
    for i in 0..R {
        // SAFETY: row r0 + i's 32 columns of block nb lie inside acc and are this thread's.
        unsafe {
            let (rt, ri) = ((r0 + i) / TILE_ROWS, (r0 + i) % TILE_ROWS);
            let dlo = acc.add(acc_tile(nb, rt, 0, row_tiles) + ri * 16);
            let dhi = acc.add(acc_tile(nb, rt, 1, row_tiles) + ri * 16);
            if c > 0 {
                lo[i] = _mm512_add_ps(lo[i], _mm512_loadu_ps(dlo));
                hi[i] = _mm512_add_ps(hi[i], _mm512_loadu_ps(dhi));
            }
            _mm512_storeu_ps(dlo, lo[i]);
            _mm512_storeu_ps(dhi, hi[i]);
        }
    }
}
