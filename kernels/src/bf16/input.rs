//! x as the bf16 kernels read it: packed into A tiles of 16 rows × 32 bf16, a row tile's steps
//! one after the other ([`x_tile`]), written row by row through a [`RowTile`] (by the callers of
//! the gather entry, or by [`pack_rows`] from f32 or bf16 rows); or bf16 rows read where they lie
//! ([`XSource::Rows`], the AVX512-BF16 kernel only).

use super::{to_bf16, K_STEP, TILE_ROWS};

/// One row tile of x as A tiles, written by the caller of
/// [`matmul_bf16_gather`](super::matmul_bf16_gather): row `i` (0..16) of the tile takes its
/// `in_dim` values run by run ([`RowTile::put`], [`RowTile::put_zeros`]), every position
/// `0..in_dim` of every row below the product's row count exactly once.
pub struct RowTile<'a> {
    pub(super) dst: &'a mut [u16],
}

impl RowTile<'_> {
    /// Rounds `values` to bf16 into row `i`, positions `k0..k0 + values.len()`.
    #[inline]
    pub fn put(&mut self, i: usize, k0: usize, values: &[f32]) {
        put_run(self.dst, i, k0, values);
    }

    /// Copies bf16 `bits` into row `i`, positions `k0..k0 + bits.len()` (an input already
    /// rounded: the docking's mixed matrices at bf16 precision).
    #[inline]
    pub fn put_bits(&mut self, i: usize, k0: usize, bits: &[u16]) {
        for_each_run(i, k0, bits.len(), |at, off, n| {
            if let (Ok(dst), Ok(src)) = (
                <&mut [u16; K_STEP]>::try_from(&mut self.dst[at..at + n]),
                <&[u16; K_STEP]>::try_from(&bits[off..off + n]),
            ) {
                // A whole step: a copy of known length, inlined (a call to memmove per 64
                // bytes took a tenth of the docking's projections).
                *dst = *src;
            } else {
                self.dst[at..at + n].copy_from_slice(&bits[off..off + n]);
            }
        });
    }

    /// Zeros row `i`, positions `k0..k0 + n`.
    #[inline]
    pub fn put_zeros(&mut self, i: usize, k0: usize, n: usize) {
        for_each_run(i, k0, n, |at, _, m| self.dst[at..at + m].fill(0));
    }

    /// Zeros what the products must see as zero: positions `k..k_pad` of the `present` rows,
    /// and every position of the rows past them.
    pub(super) fn zero_padding(&mut self, present: usize, k: usize, k_pad: usize) {
        for i in 0..TILE_ROWS {
            if i < present {
                self.put_zeros(i, k, k_pad - k);
            } else {
                self.put_zeros(i, 0, k_pad);
            }
        }
    }
}

/// Row `i`'s positions `k0..k0 + n` of a row tile as runs inside its A tiles: `f(at, offset,
/// len)` for each run, `at` in the tile's values, `offset` into the positions from `k0`.
#[inline(always)]
fn for_each_run(i: usize, k0: usize, n: usize, mut f: impl FnMut(usize, usize, usize)) {
    let mut k = k0;
    while k < k0 + n {
        let (s, within) = (k / K_STEP, k % K_STEP);
        let m = (K_STEP - within).min(k0 + n - k);
        f(s * TILE_ROWS * K_STEP + i * K_STEP + within, k - k0, m);
        k += m;
    }
}

crate::table::multiversion! {
    products:
    /// [`RowTile::put`] (at the width of the table's products).
        fn put_run / put_run_on(dst: &mut [u16], i: usize, k0: usize, values: &[f32]) {
        for_each_run(i, k0, values.len(), |at, off, n| {
            for (d, &v) in dst[at..at + n].iter_mut().zip(&values[off..off + n]) {
                *d = to_bf16(v);
            }
        });
    }
}

/// What [`product`](super::product) multiplies: a packer that writes each row tile, or bf16 rows
/// as they lie.
#[derive(Clone, Copy)]
pub(super) enum XInput<'a> {
    /// `pack(rt, dst)` writes row tile `rt`'s A tiles (all `k_pad` positions of all 16 rows).
    Pack(&'a (dyn Fn(usize, &mut [u16]) + Sync)),
    /// Rows of `in_dim` bf16 values, `stride` apart.
    Bits { bits: &'a [u16], stride: usize },
}

/// Where the kernels read x from: the packed A tiles ([`x_tile`]), or bf16 rows in place (the
/// AVX512-BF16 kernel only, `in_dim` a multiple of [`K_STEP`], so that no step needs padding).
#[derive(Clone, Copy)]
pub(super) enum XSource<'a> {
    Tiles(&'a [u16]),
    Rows { bits: &'a [u16], stride: usize },
}

impl XSource<'_> {
    /// Row `r` from position `k` (a multiple of [`K_STEP`]) on, `steps` = `k_pad / K_STEP`;
    /// the row's next step lies [`XSource::step_len`] values further.
    #[inline(always)]
    pub(super) fn row_at(&self, r: usize, k: usize, steps: usize) -> *const u16 {
        match *self {
            XSource::Tiles(xb) => {
                xb[x_tile(r / TILE_ROWS, k / K_STEP, steps) + (r % TILE_ROWS) * K_STEP..].as_ptr()
            }
            XSource::Rows { bits, stride } => bits[r * stride + k..].as_ptr(),
        }
    }

    /// Values from one step of a row to its next.
    #[inline(always)]
    pub(super) fn step_len(&self) -> usize {
        match self {
            XSource::Tiles(_) => TILE_ROWS * K_STEP,
            XSource::Rows { .. } => K_STEP,
        }
    }
}

/// Row tile `rt` of a product of `rows` rows: `put(tile, i, r)` writes tile row `i` from x's row
/// `r` for every row that exists, then the padding is zeroed (positions `k..k_pad`, and the
/// rows past the last).
#[inline]
pub(super) fn pack_rows(
    dst: &mut [u16],
    rt: usize,
    rows: usize,
    (k, k_pad): (usize, usize),
    put: impl Fn(&mut RowTile<'_>, usize, usize),
) {
    let mut tile = RowTile { dst };
    let present = rows.saturating_sub(rt * TILE_ROWS).min(TILE_ROWS);
    for i in 0..present {
        put(&mut tile, i, rt * TILE_ROWS + i);
    }
    tile.zero_padding(present, k, k_pad);
}

/// Where A tile (row tile `rt`, step `s`) of x starts in the packed x: x is stored as tiles of 16
/// rows × 32 bf16 (1 KiB, one tile load of 16 consecutive lines), a row tile's steps one after
/// the other. Read in place with rows `in_dim` apart, a tile's 16 rows would fall in two L1 sets
/// at in_dim = 3072 (rows 6 KiB apart).
#[inline(always)]
pub(super) fn x_tile(rt: usize, s: usize, steps: usize) -> usize {
    (rt * steps + s) * TILE_ROWS * K_STEP
}
