//! bf16 products (docs/design.md §11): `out [rows, out_dim] = x [rows, in_dim] · Wᵀ (+ b)` with W held as
//! bf16, x rounded to bf16 as it is packed, and every sum accumulated in f32.
//!
//! One packed layout serves all four kernels of the table's `products_bf16` family:
//! - AMX-BF16 (`TDPBF16PS` through `asm!`: the AMX intrinsics are unstable): C tiles of 16 rows
//!   × 16 features in f32, A tiles of 16 rows × 32 bf16 of x, B tiles of 32 `in_dim` steps × 16
//!   features stored VNNI-paired (16 rows of 16 pairs);
//! - AVX512-BF16 (`VDPBF16PS`): one B tile row is exactly one register of 16 features × one pair
//!   of `in_dim` steps, multiplied by a broadcast pair of x;
//! - AVX2 + FMA: the pairs widened to f32 exactly (a shift and a mask) in 8-lane accumulators;
//! - a portable loop over the same layout.
//!
//! Layout of a [`PackedBf16`]: `in_dim` padded with zeros to a multiple of 32 and cut into chunks
//! of [`K_CHUNK`], `out_dim` padded to blocks of 32 features; a chunk holds its blocks one after
//! the other, a block its 32-step groups, a group its two B tiles (features 0..16 and 16..32 of the
//! block), a tile its 16 pairs of steps, each 16 features × 2 bf16. One block of one chunk is a
//! contiguous run of `kc × 32` bf16 (256 KiB at `kc` = 4096, so it stays in L2 while every row
//! group reuses it), read as one stream by the thread that owns the block.
//!
//! The files: this one the layout, the public entry points, the product driver and its dispatch
//! to a kernel; `portable.rs`, `avx2.rs`, `avx512.rs` (AVX512-BF16) and `amx.rs` the kernels'
//! bodies; `in_place.rs` the products on W as a file holds it (row-major, never packed: a
//! memory map's page cache); `input.rs` x as the kernels read it (A tiles, or bf16 rows in place); `store.rs` the
//! bf16 stores.

use crate::simd::HugePageBuf;
use crate::table::Bf16Variant;
use faer::Par;
use rayon::prelude::*;

mod in_place;
mod input;
mod portable;
mod store;

#[cfg(target_arch = "x86_64")]
mod amx;
#[cfg(target_arch = "x86_64")]
mod avx2;
#[cfg(target_arch = "x86_64")]
mod avx512;

pub use in_place::{matmul_bf16_rows, matmul_bf16_rows_on, Bf16Bits, Bf16Rows};
pub use input::RowTile;
use input::{pack_rows, x_tile, XInput, XSource};
#[cfg(target_arch = "x86_64")]
pub(crate) use store::{round_x16, round_x8};
pub use store::{store_bf16, store_bf16_on, store_bf16_par};

/// `in_dim` steps of one AMX step (one A tile row: 32 bf16, 64 bytes).
pub const K_STEP: usize = 32;
/// Output features of one block (two B tiles of 16).
pub const BLOCK: usize = 32;
/// `in_dim` steps per chunk: x's chunk (rows × 4096 bf16, 0.9 MB at 112 rows) and one block of
/// W's chunk (256 KiB) stay in L2 while they are reused.
pub const K_CHUNK: usize = 4096;
/// Rows of one tile.
pub const TILE_ROWS: usize = 16;
/// Rows of one AVX512-BF16 register block (2 × 8 accumulators, 2 weight registers, 1 broadcast).
const DP_ROWS: usize = 8;
/// bf16 values of one B tile (16 pairs × 16 features × 2).
const TILE: usize = 512;
/// Products below this many FLOPs run on the calling thread (a parallel split costs more).
const PARALLEL_MIN_FLOPS: f64 = 4.0e6;

/// The one bf16 rounding and widening, shared with the KV cache's writers and readers.
pub use kv_format::dtype::{from_bf16, to_bf16};

/// W `[out_dim, in_dim]` as bf16 in the layout of the module doc.
#[derive(Debug, Clone)]
pub struct PackedBf16 {
    buf: HugePageBuf<u16>,
    in_dim: usize,
    out_dim: usize,
    /// `in_dim` rounded up to [`K_STEP`].
    k_pad: usize,
    /// `out_dim` rounded up to [`BLOCK`].
    n_pad: usize,
}

impl PackedBf16 {
    /// Packs a row-major f32 `w [out_dim, in_dim]`, each value rounded to bf16 once.
    pub fn from_f32(w: &[f32], out_dim: usize, in_dim: usize) -> Self {
        assert_eq!(
            w.len(),
            out_dim * in_dim,
            "weight is not [{out_dim}, {in_dim}]"
        );
        let mut p = Self::zeros(out_dim, in_dim);
        for o in 0..out_dim {
            p.set_row_with(o, |i| to_bf16(w[o * in_dim + i]));
        }
        p
    }

    /// Packs row-major bf16 bits `w [out_dim, in_dim]` as they are.
    pub fn from_bits(w: &[u16], out_dim: usize, in_dim: usize) -> Self {
        assert_eq!(
            w.len(),
            out_dim * in_dim,
            "weight is not [{out_dim}, {in_dim}]"
        );
        let mut p = Self::zeros(out_dim, in_dim);
        for o in 0..out_dim {
            p.set_row_with(o, |i| w[o * in_dim + i]);
        }
        p
    }

    /// W = 0.
    pub fn zeros(out_dim: usize, in_dim: usize) -> Self {
        let (k_pad, n_pad) = (
            in_dim.next_multiple_of(K_STEP),
            out_dim.next_multiple_of(BLOCK),
        );
        Self {
            buf: HugePageBuf::zeros(k_pad * n_pad),
            in_dim,
            out_dim,
            k_pad,
            n_pad,
        }
    }

    /// `W[o, i] = f(i)` for every `i`.
    fn set_row_with(&mut self, o: usize, f: impl Fn(usize) -> u16) {
        let (nb, t, j) = (o / BLOCK, (o % BLOCK) / TILE_ROWS, o % TILE_ROWS);
        for c in 0..self.chunks() {
            let k0 = c * K_CHUNK;
            let region = self.region_start(c, nb);
            for k in 0..K_CHUNK.min(self.in_dim.saturating_sub(k0)) {
                let (s, r, p) = (k / K_STEP, (k % K_STEP) / 2, k % 2);
                self.buf[region + s * 2 * TILE + t * TILE + r * 32 + j * 2 + p] = f(k0 + k);
            }
        }
    }

    pub fn in_dim(&self) -> usize {
        self.in_dim
    }

    pub fn out_dim(&self) -> usize {
        self.out_dim
    }

    /// `W[o, i]` as bf16 bits.
    pub fn get_bits(&self, o: usize, i: usize) -> u16 {
        assert!(o < self.out_dim && i < self.in_dim);
        let (c, k) = (i / K_CHUNK, i % K_CHUNK);
        let (nb, t, j) = (o / BLOCK, (o % BLOCK) / TILE_ROWS, o % TILE_ROWS);
        let (s, r, p) = (k / K_STEP, (k % K_STEP) / 2, k % 2);
        self.buf[self.region_start(c, nb) + s * 2 * TILE + t * TILE + r * 32 + j * 2 + p]
    }

    /// `W[o, i]`.
    pub fn get(&self, o: usize, i: usize) -> f32 {
        from_bf16(self.get_bits(o, i))
    }

    /// Bytes of the weights (without padding): what one product streams.
    pub fn bytes(&self) -> usize {
        self.out_dim * self.in_dim * 2
    }

    fn chunks(&self) -> usize {
        self.k_pad.div_ceil(K_CHUNK)
    }

    /// `in_dim` steps of chunk `c` (a multiple of [`K_STEP`]).
    fn chunk_len(&self, c: usize) -> usize {
        K_CHUNK.min(self.k_pad - c * K_CHUNK)
    }

    /// Where block `nb` of chunk `c` starts.
    fn region_start(&self, c: usize, nb: usize) -> usize {
        c * K_CHUNK * self.n_pad + nb * self.chunk_len(c) * BLOCK
    }

    fn blocks(&self) -> usize {
        self.n_pad / BLOCK
    }
}

thread_local! {
    /// x rounded to bf16 `[rows rounded up to 32, k_pad]` and the f32 sums `[rows rounded up to
    /// 32, n_pad]`, grown to the largest product once (no allocation per frame).
    static SCRATCH: std::cell::RefCell<(Vec<u16>, Vec<f32>)> =
        const { std::cell::RefCell::new((Vec::new(), Vec::new())) };
}

/// `out [rows, out_dim] = x · Wᵀ (+ b)` on the table's bf16 product kernel, x rows `x_stride`
/// values apart, out rows `out_stride` apart (out's other columns untouched); the blocks of
/// features spread over `par`'s threads.
#[allow(clippy::too_many_arguments)]
pub fn matmul_bf16(
    x: &[f32],
    x_stride: usize,
    rows: usize,
    w: &PackedBf16,
    bias: Option<&[f32]>,
    out: &mut [f32],
    out_stride: usize,
    par: Par,
) {
    let variant = crate::table::table().products_bf16;
    #[rustfmt::skip]
    matmul_bf16_on(variant, x, x_stride, rows, w, bias, out, out_stride, par);
}

/// [`matmul_bf16`] on one variant of the family (the portable loop where the CPU lacks it).
#[allow(clippy::too_many_arguments)]
pub fn matmul_bf16_on(
    variant: Bf16Variant,
    x: &[f32],
    x_stride: usize,
    rows: usize,
    w: &PackedBf16,
    bias: Option<&[f32]>,
    out: &mut [f32],
    out_stride: usize,
    par: Par,
) {
    let mut outs = [Out {
        w,
        bias,
        out,
        stride: out_stride,
    }];
    shared_on(variant, x, x_stride, rows, &mut outs, par);
}

crate::table::multiversion! {
    products:
    /// `out = acc + b` (or `acc`) over one row's columns (at the width of the table's products).
    fn add_bias_row / add_bias_row_on(out: &mut [f32], acc: &[f32], bias: Option<&[f32]>) {
        match bias {
            Some(b) => out
                .iter_mut()
                .zip(acc)
                .zip(b)
                .for_each(|((o, a), b)| *o = a + b),
            None => out.copy_from_slice(acc),
        }
    }
}

/// [`matmul_bf16`] with x never held in f32: `fill(rt, tile)` writes row tile `rt` (rows
/// `16·rt..`) straight into its bf16 A tiles, on whichever thread packs it (a convolution's
/// im2col rows, gathered from the input as they are packed). Rows past `rows` and positions past
/// `in_dim` are zeroed here.
pub fn matmul_bf16_gather(
    rows: usize,
    fill: impl Fn(usize, &mut RowTile<'_>) + Sync,
    w: &PackedBf16,
    bias: Option<&[f32]>,
    (out, out_stride): (&mut [f32], usize),
    par: Par,
) {
    let k = w.in_dim;
    let pack = |rt: usize, dst: &mut [u16]| {
        let present = rows.saturating_sub(rt * TILE_ROWS).min(TILE_ROWS);
        let mut tile = RowTile { dst };
        fill(rt, &mut tile);
        tile.zero_padding(present, k, w.k_pad);
    };
    let variant = crate::table::table().products_bf16;
    let mut outs = [Out {
        w,
        bias,
        out,
        stride: out_stride,
    }];
    product(variant, rows, XInput::Pack(&pack), &mut outs, par);
}

/// [`matmul_bf16`] of an x already in bf16 (`x_bits`, rows `x_stride` values apart): the
/// docking's mixed matrices. On the AVX512-BF16 kernel, where `in_dim` is a whole number of
/// [`K_STEP`]s, the kernel broadcasts each row's pairs from where they lie and nothing is
/// packed; elsewhere the rows are copied into A tiles as they are (the AMX tiles' layout). The
/// same sums either way, bit for bit.
pub fn matmul_bf16_bits(
    (x_bits, x_stride): (&[u16], usize),
    rows: usize,
    w: &PackedBf16,
    bias: Option<&[f32]>,
    (out, out_stride): (&mut [f32], usize),
    par: Par,
) {
    let variant = crate::table::table().products_bf16;
    matmul_bf16_bits_on(
        variant,
        (x_bits, x_stride),
        rows,
        w,
        bias,
        (out, out_stride),
        par,
    );
}

/// [`matmul_bf16_bits`] on one variant of the family (the portable loop where the CPU lacks it).
pub fn matmul_bf16_bits_on(
    variant: Bf16Variant,
    (x_bits, x_stride): (&[u16], usize),
    rows: usize,
    w: &PackedBf16,
    bias: Option<&[f32]>,
    (out, out_stride): (&mut [f32], usize),
    par: Par,
) {
    let k = w.in_dim;
    assert!(
        x_stride >= k && (rows == 0 || x_bits.len() >= (rows - 1) * x_stride + k),
        "matmul_bf16_bits: x holds {} values, not {rows} rows of {k} at stride {x_stride}",
        x_bits.len()
    );
    let mut outs = [Out {
        w,
        bias,
        out,
        stride: out_stride,
    }];
    let x = XInput::Bits {
        bits: x_bits,
        stride: x_stride,
    };
    product(variant, rows, x, &mut outs, par);
}

/// One product of [`matmul_bf16_shared`]: its weight, bias and output (rows `stride` apart).
pub struct Out<'a> {
    pub w: &'a PackedBf16,
    pub bias: Option<&'a [f32]>,
    pub out: &'a mut [f32],
    pub stride: usize,
}

/// Several products of one x (the q, k and v projections of one normed input): x is rounded
/// and packed once, then each weight runs over it. Every weight must have x's `in_dim`.
pub fn matmul_bf16_shared(x: &[f32], x_stride: usize, rows: usize, outs: &mut [Out<'_>], par: Par) {
    let variant = crate::table::table().products_bf16;
    shared_on(variant, x, x_stride, rows, outs, par);
}

/// [`matmul_bf16_shared`] on one variant (both entries over an f32 x).
fn shared_on(
    variant: Bf16Variant,
    x: &[f32],
    x_stride: usize,
    rows: usize,
    outs: &mut [Out<'_>],
    par: Par,
) {
    let Some(k) = outs.first().map(|o| o.w.in_dim) else {
        return;
    };
    assert!(
        outs.iter().all(|o| o.w.in_dim == k),
        "matmul_bf16_shared: weights of different in_dim"
    );
    assert!(
        x_stride >= k && (rows == 0 || x.len() >= (rows - 1) * x_stride + k),
        "matmul_bf16: x holds {} values, not {rows} rows of {k} at stride {x_stride}",
        x.len()
    );
    let k_pad = outs[0].w.k_pad;
    let pack = |rt: usize, dst: &mut [u16]| {
        pack_rows(dst, rt, rows, (k, k_pad), |tile, i, r| {
            tile.put(i, 0, &x[r * x_stride..r * x_stride + k])
        })
    };
    product(variant, rows, XInput::Pack(&pack), outs, par);
}

/// The products of every entry of `outs` (which share `in_dim`) over one x: packed once for all
/// of them, or read in place ([`XInput::Bits`] on the AVX512-BF16 kernel).
fn product(variant: Bf16Variant, rows: usize, x: XInput<'_>, outs: &mut [Out<'_>], par: Par) {
    for o in outs.iter() {
        let n = o.w.out_dim;
        assert!(o.bias.is_none_or(|b| b.len() == n), "bias is not [{n}]");
        assert!(
            o.stride >= n && (rows == 0 || o.out.len() >= (rows - 1) * o.stride + n),
            "bf16 product: out holds {} values, not {rows} rows of {n} at stride {}",
            o.out.len(),
            o.stride
        );
    }
    let Some(first) = outs.first() else {
        return;
    };
    let (k, k_pad) = (first.w.in_dim, first.w.k_pad);
    if rows == 0 {
        return;
    }
    if k == 0 {
        for o in outs.iter_mut() {
            let n = o.w.out_dim;
            for r in 0..rows {
                let row = &mut o.out[r * o.stride..r * o.stride + n];
                match o.bias {
                    Some(b) => row.copy_from_slice(b),
                    None => row.fill(0.0),
                }
            }
        }
        return;
    }
    let variant = if variant.available() {
        variant
    } else {
        Bf16Variant::Portable
    };
    let rows_pad = rows.next_multiple_of(TILE_ROWS);
    // bf16 rows are read where they lie by the kernel that broadcasts them pair by pair; the AMX
    // kernel loads whole A tiles and the others read the tiles' layout: for them the rows are
    // copied in.
    let in_place = match x {
        XInput::Bits { bits, stride }
            if variant == Bf16Variant::Avx512Bf16 && k.is_multiple_of(K_STEP) =>
        {
            Some(XSource::Rows { bits, stride })
        }
        _ => None,
    };
    let copy_bits;
    let pack: &(dyn Fn(usize, &mut [u16]) + Sync) = match x {
        XInput::Pack(pack) => pack,
        XInput::Bits { bits, stride } => {
            copy_bits = move |rt: usize, dst: &mut [u16]| {
                pack_rows(dst, rt, rows, (k, k_pad), |tile, i, r| {
                    tile.put_bits(i, 0, &bits[r * stride..r * stride + k])
                })
            };
            &copy_bits
        }
    };
    SCRATCH.with(|cell| {
        let mut scratch = cell.borrow_mut();
        let (xb, acc) = &mut *scratch;
        let n_pad_max = outs.iter().map(|o| o.w.n_pad).max().unwrap_or(0);
        let xb_len = if in_place.is_some() {
            0
        } else {
            rows_pad * k_pad
        };
        let acc_len = rows_pad * n_pad_max;
        if xb.len() < xb_len {
            xb.resize(xb_len, 0);
        }
        if acc.len() < acc_len {
            acc.resize(acc_len, 0.0);
        }
        let xb = &mut xb[..xb_len];
        let flops: f64 = outs
            .iter()
            .map(|o| 2.0 * (rows * k * o.w.out_dim) as f64)
            .sum();
        let threads = if flops < PARALLEL_MIN_FLOPS {
            1
        } else {
            crate::threads(par)
        };
        // x as A tiles ([`x_tile`]): one row tile after the other, on every thread (on one, the
        // others would wait for it).
        let steps = k_pad / K_STEP;
        let row_tiles = rows_pad / TILE_ROWS;
        let tile_len = steps * TILE_ROWS * K_STEP;
        let pack = |(rt, dst): (usize, &mut [u16])| pack(rt, dst);
        if in_place.is_none() {
            if threads > 1 && row_tiles > 1 {
                xb.par_chunks_mut(tile_len).enumerate().for_each(pack);
            } else {
                xb.chunks_mut(tile_len).enumerate().for_each(pack);
            }
        }
        let x = in_place.unwrap_or(XSource::Tiles(&*xb));
        for o in outs.iter_mut() {
            let (w, bias, out_stride) = (o.w, o.bias, o.stride);
            if w.out_dim == 0 {
                continue;
            }
            let acc = SharedOut(acc[..rows_pad * w.n_pad].as_mut_ptr());
            let dst = SharedOut(o.out.as_mut_ptr());
            let blocks = w.blocks();
            let threads = if 2.0 * ((rows * k * w.out_dim) as f64) < PARALLEL_MIN_FLOPS {
                1
            } else {
                threads
            };
            // The threads split the blocks of features (each weight read once) while there are
            // enough of them; a product with few features and many rows (a convolution) splits
            // its row tiles instead.
            let split_rows = blocks < 4 * threads && row_tiles >= 4 * threads;
            // AMX with whole feature blocks keeps the sums of every whole row tile in `out`
            // itself (its rows start as the bias, its C tiles are loaded from and stored to
            // it): no pass over the sums afterwards. The last, partial row tile goes through
            // `acc`. Only where out's 16 rows of a tile fall in different L1 sets: at 3072
            // features (rows 12 KiB apart, one set) the paper block ran 1.1x as long so.
            let direct_tiles =
                if variant == Bf16Variant::Amx && w.out_dim == w.n_pad && spread_rows(out_stride) {
                    rows / TILE_ROWS
                } else {
                    0
                };
            let run = |part: Part| {
                // SAFETY: `acc` holds rows_pad × n_pad sums and `out` `rows` rows of `n` values
                // `out_stride` apart (asserted above), both outlive this call; the parts of the
                // threads are disjoint (blocks, or row tiles), so no two threads touch one value.
                unsafe {
                    let mine = part.rows(rows);
                    let direct_end = (direct_tiles * TILE_ROWS).min(mine.end).max(mine.start);
                    if direct_tiles > 0 {
                        let c0 = part.blocks.start * BLOCK;
                        let c1 = (part.blocks.end * BLOCK).min(w.out_dim);
                        for r in mine.start..direct_end {
                            let row = std::slice::from_raw_parts_mut(
                                dst.0.add(r * out_stride + c0),
                                c1 - c0,
                            );
                            match bias {
                                Some(b) => row.copy_from_slice(&b[c0..c1]),
                                None => row.fill(0.0),
                            }
                        }
                    }
                    let direct = (direct_tiles > 0).then_some((dst, out_stride, direct_tiles));
                    blocks_product(variant, x, rows, w, acc, direct, &part);
                    epilogue(rows, w, bias, acc, (dst, out_stride), &part, direct_end);
                }
            };
            let all = Part {
                blocks: 0..blocks,
                row_tiles: 0..row_tiles,
            };
            if threads <= 1 {
                run(all);
            } else if split_rows {
                let per = row_tiles.div_ceil(threads).next_multiple_of(2);
                (0..threads).into_par_iter().for_each(|t| {
                    let r = (t * per).min(row_tiles)..((t + 1) * per).min(row_tiles);
                    run(Part {
                        blocks: 0..blocks,
                        row_tiles: r,
                    })
                });
            } else {
                let threads = threads.min(blocks);
                let per = blocks.div_ceil(threads);
                (0..threads).into_par_iter().for_each(|t| {
                    run(Part {
                        blocks: t * per..((t + 1) * per).min(blocks),
                        row_tiles: 0..row_tiles,
                    })
                });
            }
        }
    });
    crate::simd::clear_upper_state();
}

/// Whether 16 rows `stride` f32 apart fall in at least 4 of the L1's 64 sets (of 64-byte
/// lines), at most 4 rows a set: a tile load or store of 16 rows in one set (more than its ways)
/// thrashes it.
fn spread_rows(stride: usize) -> bool {
    let bytes = stride * 4;
    if !bytes.is_multiple_of(64) {
        return true;
    }
    let lines = bytes / 64;
    let mut g = 64usize;
    let mut l = lines % 64;
    while l != 0 {
        (g, l) = (l, g % l);
    }
    g <= 16
}

/// One thread's share of a product: blocks of features × row tiles.
struct Part {
    blocks: std::ops::Range<usize>,
    row_tiles: std::ops::Range<usize>,
}

impl Part {
    /// The rows of its row tiles that exist (`< rows`).
    fn rows(&self, rows: usize) -> std::ops::Range<usize> {
        (self.row_tiles.start * TILE_ROWS).min(rows)..(self.row_tiles.end * TILE_ROWS).min(rows)
    }
}

/// A pointer to f32 values that the threads of one product write in disjoint columns.
#[derive(Clone, Copy)]
struct SharedOut(*mut f32);
// SAFETY: the threads of one product write disjoint blocks' columns (see `matmul_bf16_on`).
unsafe impl Send for SharedOut {}
// SAFETY: as above; the pointer itself is only copied.
unsafe impl Sync for SharedOut {}

/// Where C tile (block `nb`, row tile `rt`, feature half `t`) of the sums starts: the sums are
/// stored as tiles of 16 rows × 16 f32 (1 KiB, one tile load or store of 16 consecutive lines), a
/// block's row tiles one after the other. Stored row-major, a tile's rows would lie `n_pad` floats
/// apart (12 KiB at 3072 features: all 16 in one L1 set).
#[inline(always)]
fn acc_tile(nb: usize, rt: usize, t: usize, row_tiles: usize) -> usize {
    ((nb * row_tiles + rt) * 2 + t) * TILE_ROWS * 16
}

/// The sums of `part` over every chunk into `acc` (tiles of [`acc_tile`]).
///
/// # Safety
/// `acc` must hold `rows_pad × w.n_pad` values that no other thread touches in this part's
/// tiles; x's tiles hold `rows_pad × w.k_pad` values, or its rows `rows` rows of `in_dim`
/// (a multiple of [`K_STEP`], AVX512-BF16 only); `variant` is available on this CPU. With
/// `direct = (out, out_stride, tiles)` (AMX only, whole feature blocks), the sums of row tiles
/// below `tiles` go to `out` (`rows` rows `out_stride` apart, this part's columns this thread's
/// alone, already holding the bias) instead of `acc`.
unsafe fn blocks_product(
    variant: Bf16Variant,
    x: XSource<'_>,
    rows: usize,
    w: &PackedBf16,
    acc: SharedOut,
    direct: Option<(SharedOut, usize, usize)>,
    part: &Part,
) {
    let row_tiles = rows.div_ceil(TILE_ROWS);
    // Only the AVX512-BF16 kernel reads bf16 rows in place; `product` packs tiles for the others.
    let tiles = || match x {
        XSource::Tiles(xb) => {
            debug_assert!(xb.len() >= row_tiles * TILE_ROWS * w.k_pad);
            xb
        }
        XSource::Rows { .. } => unreachable!("bf16 rows are read in place only by AVX512-BF16"),
    };
    match variant {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: the caller's guarantees are the kernel's; AMX is granted (`available`).
        Bf16Variant::Amx => unsafe { amx::blocks(tiles(), row_tiles, w, acc.0, direct, part) },
        #[cfg(target_arch = "x86_64")]
        // SAFETY: as above; the CPU has AVX512-BF16 (`available`).
        Bf16Variant::Avx512Bf16 => unsafe { avx512::blocks(x, rows, w, acc.0, part) },
        #[cfg(target_arch = "x86_64")]
        // SAFETY: as above; the CPU has AVX2 and FMA (`available`).
        Bf16Variant::Avx2 => unsafe { avx2::blocks(tiles(), rows, row_tiles, w, acc.0, part) },
        // SAFETY: as above.
        _ => unsafe { portable::blocks(tiles(), rows, row_tiles, w, acc.0, part) },
    }
}

/// `out[r, c] = acc[r, c] + b[c]` over the rows (from `from_row` on) and columns of `part`.
///
/// # Safety
/// As for [`blocks_product`]; `out` holds `rows` rows of `w.out_dim` values `out_stride` apart
/// that no other thread touches in this part.
unsafe fn epilogue(
    rows: usize,
    w: &PackedBf16,
    bias: Option<&[f32]>,
    acc: SharedOut,
    (out, out_stride): (SharedOut, usize),
    part: &Part,
    from_row: usize,
) {
    let row_tiles = rows.div_ceil(TILE_ROWS);
    for nb in part.blocks.clone() {
        for t in 0..2 {
            let c0 = nb * BLOCK + t * 16;
            let c1 = (c0 + 16).min(w.out_dim);
            if c0 >= c1 {
                break;
            }
            for r in part.rows(rows).filter(|&r| r >= from_row) {
                let at = acc_tile(nb, r / TILE_ROWS, t, row_tiles) + (r % TILE_ROWS) * 16;
                // SAFETY: the tile row lies inside acc, and row r's columns c0..c1 inside out
                // (caller); both are this thread's alone.
                let (a, o) = unsafe {
                    (
                        std::slice::from_raw_parts(acc.0.add(at), c1 - c0),
                        std::slice::from_raw_parts_mut(out.0.add(r * out_stride + c0), c1 - c0),
                    )
                };
                add_bias_row(o, a, bias.map(|b| &b[c0..c1]));
            }
        }
    }
}

#[cfg(test)]
mod tests;
