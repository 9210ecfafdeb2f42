//! int8 products on Q8_0 blocks: `out [rows, out_dim] = x [rows, in_dim] · Wᵀ (+ b)` with W held
//! as GGML's `Q8_0` (blocks of [`Q8_BLOCK`] int8 values along `in_dim`, one scale each) and x
//! quantized per row and block of 32 as it is packed; each block's products summed in i32,
//! scaled by the two blocks' scales in f32, the blocks summed in f32.
//!
//! Quantization, GGML's `quantize_row_q8_0_ref` (`ggml/src/ggml-quants.c`): per block,
//! `d = max|v| / 127`, `q = round(v / d)` (half away from zero; all zero where `d` is 0), and the
//! scale stored as an f16, widened here to f32. A weight takes exactly that (a Q8_0 GGUF tensor's
//! blocks are the same numbers); x keeps its scale in f32, so its only rounding is the one of `q`.
//! The kernels multiply the int8 values as i16 and sum them in i32, so any int8 value a file
//! holds (−128 included) gives the exact block sum.
//!
//! Layout of a [`PackedQ8`]: the outputs in strips of [`STRIP`] (the last padded with zero
//! outputs), `in_dim` padded with zeros to a multiple of 32. A strip holds its int8 values
//! `[k_pad / 2, 16, 2]`: for each pair of in_dim steps, the 16 outputs' two values side by side,
//! so one 16-byte load widened to i16 holds 8 outputs' pairs and `vpmaddwd` against a row's
//! broadcast pair sums 8 outputs' two products at once, exactly, in i32; and its scales
//! `[blocks, 16]` in f32. A [`QuantRows`] holds each row's int8 values widened to i16 (a pair is
//! one 32-bit broadcast) and its scales `[rows, blocks]`.
//!
//! The product runs over tiles of rows × panels of [`PANEL`] outputs in parallel, each in steps
//! of blocks of in_dim: a tile's x stays in L2 while the panel's strips go over it, and a strip's
//! share of the step's blocks stays in L1 while the tile's rows go over it, [`ROW_GROUP`] rows at
//! a time.
//!
//! The files: this one the layout, the quantizers and the driver; `portable.rs` and `avx2.rs`
//! the kernels of the table's `products_int8` family.

use crate::table::Int8Variant;
use faer::Par;
use rayon::prelude::*;

mod portable;

#[cfg(target_arch = "x86_64")]
mod avx2;

#[cfg(test)]
mod tests;

/// Values of one Q8_0 block (GGML's `QK8_0`).
pub const Q8_BLOCK: usize = 32;
/// Outputs of one strip: two 8-lane registers of i32 sums per row.
pub(crate) const STRIP: usize = 16;
/// Pairs of in_dim steps in one block.
pub(crate) const PAIRS: usize = Q8_BLOCK / 2;
/// Outputs of one panel (4 strips); a panel and a tile of rows are one task of parallel work.
const PANEL: usize = 64;
/// Rows the kernels take at a time: 6 rows × 2 registers of sums, the two weight registers and the
/// broadcast pair are 15 of the 16 AVX2 registers.
pub(crate) const ROW_GROUP: usize = 6;
/// Rows of one tile: 48 rows × 1024 values of in_dim as i16 are 96 KiB, in L2 while the panel's
/// strips go over them.
const TILE_ROWS: usize = 8 * ROW_GROUP;
/// Blocks of one tile (1024 values of in_dim): a strip's share is 16 KiB, in L1 while the tile's
/// row groups go over it.
const TILE_BLOCKS: usize = 32;
/// Products below this many multiply-adds run on the calling thread.
const PARALLEL_MIN_MACS: usize = 2_000_000;

/// One block quantized as GGML's `quantize_row_q8_0_ref` does: `q` gets `round(v / d)`,
/// returns `d = max|v| / 127` (0 for an all-zero block).
pub use kv_format::dtype::quantize_q8_0_block as quantize_block;

/// [`quantize_block`] to the same bits, on AVX2 for a full block where the CPU has it.
fn quantize_block_fast(v: &[f32], q: &mut [i8]) -> f32 {
    #[cfg(target_arch = "x86_64")]
    if let (true, Ok(v32), Ok(q32)) = (Int8Variant::Avx2.available(), v.try_into(), q.try_into()) {
        // SAFETY: `available` said the CPU has AVX2 and FMA.
        return unsafe { avx2::quantize_block(v32, q32) };
    }
    quantize_block(v, q)
}

/// Where value `i` of lane `j` lies in a layout of `lanes` lanes with the values in pairs
/// (`[i / 2, lanes, 2]`): a [`PackedQ8`] strip's (lanes: its 16 outputs) and a [`QuantRows`]
/// group's (lanes: its 6 rows).
fn paired(i: usize, j: usize, lanes: usize) -> usize {
    (i / 2 * lanes + j) * 2 + i % 2
}

/// The f16 an f32 scale is stored as (GGML's `GGML_FP32_TO_FP16`), back as f32.
pub fn f16_round(d: f32) -> f32 {
    half::f16::from_f32(d).to_f32()
}

/// W `[out_dim, in_dim]` as Q8_0 blocks, in the strips of the module doc.
#[derive(Debug, Clone)]
pub struct PackedQ8 {
    /// `[strips, k_pad / 2, STRIP, 2]`.
    qs: Vec<i8>,
    /// `[strips, blocks, STRIP]`.
    d: Vec<f32>,
    in_dim: usize,
    out_dim: usize,
    blocks: usize,
}

impl PackedQ8 {
    /// Quantizes a row-major f32 `w [out_dim, in_dim]`, block by block (scales rounded to f16).
    pub fn quantize(w: &[f32], out_dim: usize, in_dim: usize) -> Self {
        assert_eq!(
            w.len(),
            out_dim * in_dim,
            "weight is not [{out_dim}, {in_dim}]"
        );
        Self::from_rows(out_dim, in_dim, |o, q, d| {
            let row = &w[o * in_dim..(o + 1) * in_dim];
            for (b, v) in row.chunks(Q8_BLOCK).enumerate() {
                d[b] = f16_round(quantize_block_fast(
                    v,
                    &mut q[b * Q8_BLOCK..(b + 1) * Q8_BLOCK],
                ));
            }
        })
    }

    /// Q8_0 blocks as a GGUF file holds them: per output, `in_dim / 32` blocks of an f16 scale
    /// (`scales`, bits) and 32 int8 values (`qs`, row-major `[out_dim, in_dim]`); the values are
    /// kept as they are, placed in strips. None where the lengths disagree with the dims.
    pub fn from_blocks(scales: &[u16], qs: &[i8], out_dim: usize, in_dim: usize) -> Option<Self> {
        let blocks = in_dim / Q8_BLOCK;
        if !in_dim.is_multiple_of(Q8_BLOCK)
            || scales.len() != out_dim * blocks
            || qs.len() != out_dim * in_dim
        {
            return None;
        }
        Some(Self::from_rows(out_dim, in_dim, |o, q, d| {
            q.copy_from_slice(&qs[o * in_dim..(o + 1) * in_dim]);
            for (d, &s) in d.iter_mut().zip(&scales[o * blocks..(o + 1) * blocks]) {
                *d = half::f16::from_bits(s).to_f32();
            }
        }))
    }

    /// Builds the strips from each output's row of `k_pad` int8 values and `blocks` scales, as
    /// `row(o, q, d)` fills them (q and d zeroed before; outputs past out_dim stay zero).
    fn from_rows(
        out_dim: usize,
        in_dim: usize,
        row: impl Fn(usize, &mut [i8], &mut [f32]) + Sync,
    ) -> Self {
        let blocks = in_dim.div_ceil(Q8_BLOCK);
        let k_pad = blocks * Q8_BLOCK;
        let strips = out_dim.div_ceil(STRIP);
        let mut qs = vec![0i8; strips * STRIP * k_pad];
        let mut d = vec![0f32; strips * STRIP * blocks];
        qs.par_chunks_mut(STRIP * k_pad)
            .zip(d.par_chunks_mut(STRIP * blocks))
            .enumerate()
            .for_each(|(s, (sq, sd))| {
                let (mut q, mut rd) = (vec![0i8; k_pad], vec![0f32; blocks]);
                for j in 0..STRIP.min(out_dim - s * STRIP) {
                    q.fill(0);
                    rd.fill(0.0);
                    row(s * STRIP + j, &mut q, &mut rd);
                    for (i, &v) in q.iter().enumerate() {
                        sq[paired(i, j, STRIP)] = v;
                    }
                    for (b, &v) in rd.iter().enumerate() {
                        sd[b * STRIP + j] = v;
                    }
                }
            });
        Self {
            qs,
            d,
            in_dim,
            out_dim,
            blocks,
        }
    }

    pub fn in_dim(&self) -> usize {
        self.in_dim
    }

    pub fn out_dim(&self) -> usize {
        self.out_dim
    }

    /// `in_dim` padded to whole blocks.
    fn k_pad(&self) -> usize {
        self.blocks * Q8_BLOCK
    }

    /// Output `o`'s value `i` and the scale of its block.
    fn held(&self, o: usize, i: usize) -> (i8, f32) {
        let (s, j) = (o / STRIP, o % STRIP);
        let q = self.qs[s * STRIP * self.k_pad() + paired(i, j, STRIP)];
        let d = self.d[(s * self.blocks + i / Q8_BLOCK) * STRIP + j];
        (q, d)
    }

    /// `W[o, i]` as held: `q · d`.
    pub fn get(&self, o: usize, i: usize) -> f32 {
        let (q, d) = self.held(o, i);
        f32::from(q) * d
    }

    /// Strip `s`'s int8 values and scales.
    fn strip(&self, s: usize) -> (&[i8], &[f32]) {
        let (q, d) = (STRIP * self.k_pad(), STRIP * self.blocks);
        (&self.qs[s * q..(s + 1) * q], &self.d[s * d..(s + 1) * d])
    }

    /// Bytes one product streams: an int8 per value and an f32 scale per block, strips padded.
    pub fn bytes(&self) -> usize {
        self.qs.len() + 4 * self.d.len()
    }
}

/// x quantized for a product, in groups of [`ROW_GROUP`] rows (the kernels read only the last
/// group's rows below `rows`; its other slots are left as they were): a group's values in i16 `[k_pad / 2, ROW_GROUP, 2]` (the int8 values widened once, so a row's
/// pair is one 32-bit broadcast and a group's pairs of one step are 24 adjacent bytes, one stream
/// for the kernel) and its scales `[blocks, ROW_GROUP]`.
#[derive(Debug, Default)]
pub struct QuantRows {
    qs: Vec<i16>,
    d: Vec<f32>,
    rows: usize,
    blocks: usize,
}

impl QuantRows {
    /// Quantizes rows of `x` (`x_stride` apart, the first `in_dim` of each), reusing the buffers
    /// (they grow to the largest product once).
    pub fn quantize(&mut self, x: &[f32], x_stride: usize, rows: usize, in_dim: usize, par: Par) {
        let blocks = in_dim.div_ceil(Q8_BLOCK);
        let k_pad = blocks * Q8_BLOCK;
        let groups = rows.div_ceil(ROW_GROUP);
        let (group_values, group_scales) = (ROW_GROUP * k_pad, ROW_GROUP * blocks);
        if self.qs.len() < groups * group_values {
            self.qs.resize(groups * group_values, 0);
        }
        if self.d.len() < groups * group_scales {
            self.d.resize(groups * group_scales, 0.0);
        }
        (self.rows, self.blocks) = (rows, blocks);
        let quantize_group = |g: usize, (q, d): (&mut [i16], &mut [f32])| {
            let mut block = [0i8; Q8_BLOCK];
            for (i, r) in (g * ROW_GROUP..rows.min((g + 1) * ROW_GROUP)).enumerate() {
                let row = &x[r * x_stride..r * x_stride + in_dim];
                for (b, v) in row.chunks(Q8_BLOCK).enumerate() {
                    d[b * ROW_GROUP + i] = quantize_block_fast(v, &mut block);
                    for (t, &v) in block.iter().enumerate() {
                        q[paired(b * Q8_BLOCK + t, i, ROW_GROUP)] = i16::from(v);
                    }
                }
            }
        };
        let qs = &mut self.qs[..groups * group_values];
        let d = &mut self.d[..groups * group_scales];
        // Sequential (one run of all groups, on the calling thread) unless parallel and large.
        let min_groups = if crate::is_parallel(par) && rows * in_dim >= 1 << 16 {
            2
        } else {
            usize::MAX
        };
        qs.par_chunks_mut(group_values)
            .zip(d.par_chunks_mut(group_scales))
            .enumerate()
            .with_min_len(min_groups)
            .for_each(|(g, p)| quantize_group(g, p));
    }

    /// Group `g`'s values and scales (rows `g·6 .. g·6 + 6`).
    fn group(&self, g: usize) -> (&[i16], &[f32]) {
        let (v, d) = (ROW_GROUP * self.blocks * Q8_BLOCK, ROW_GROUP * self.blocks);
        (&self.qs[g * v..(g + 1) * v], &self.d[g * d..(g + 1) * d])
    }

    /// Row `r`'s int8 value `i` and the scale of its block.
    fn held(&self, r: usize, i: usize) -> (i16, f32) {
        let (q, d) = self.group(r / ROW_GROUP);
        let row = r % ROW_GROUP;
        (
            q[paired(i, row, ROW_GROUP)],
            d[i / Q8_BLOCK * ROW_GROUP + row],
        )
    }

    /// Row `r`'s values as the product reads them: `q · d`.
    pub fn get(&self, r: usize, i: usize) -> f32 {
        let (q, d) = self.held(r, i);
        f32::from(q) * d
    }
}

thread_local! {
    /// The quantized x of [`matmul_q8`], reused across calls on this thread.
    static QUANT: std::cell::RefCell<QuantRows> = std::cell::RefCell::new(QuantRows::default());
}

/// Where a task writes: `out` row-major, rows `stride` apart. Tasks write disjoint rectangles.
#[derive(Clone, Copy)]
struct OutPtr {
    ptr: *mut f32,
    stride: usize,
}

// SAFETY: every task writes only its own rows × columns (disjoint from every other task's), and
// the product waits for all of them before it returns.
unsafe impl Send for OutPtr {}
// SAFETY: as for Send: no two tasks write one element.
unsafe impl Sync for OutPtr {}

/// `out [rows, out_dim] = x [rows, in_dim] · Wᵀ (+ b)` on the table's int8 kernel, x rows
/// `x_stride` apart and out rows `out_stride` apart (out's other columns untouched).
#[allow(clippy::too_many_arguments)]
pub fn matmul_q8(
    x: &[f32],
    x_stride: usize,
    rows: usize,
    w: &PackedQ8,
    bias: Option<&[f32]>,
    out: &mut [f32],
    out_stride: usize,
    par: Par,
) {
    let variant = crate::table::table().products_int8;
    #[rustfmt::skip]
    matmul_q8_on(variant, x, x_stride, rows, w, bias, out, out_stride, par);
}

/// [`matmul_q8`] on one variant of the family (the portable loop where the CPU lacks it).
#[allow(clippy::too_many_arguments)]
pub fn matmul_q8_on(
    variant: Int8Variant,
    x: &[f32],
    x_stride: usize,
    rows: usize,
    w: &PackedQ8,
    bias: Option<&[f32]>,
    out: &mut [f32],
    out_stride: usize,
    par: Par,
) {
    let (k, n) = (w.in_dim, w.out_dim);
    if rows == 0 || n == 0 {
        return;
    }
    assert!(
        x_stride >= k && x.len() >= (rows - 1) * x_stride + k,
        "x is not [{rows}, {k}] rows {x_stride} apart"
    );
    assert!(
        out_stride >= n && out.len() >= (rows - 1) * out_stride + n,
        "out is not [{rows}, {n}] rows {out_stride} apart"
    );
    if let Some(b) = bias {
        assert_eq!(b.len(), n, "bias of {n}");
    }
    let variant = if variant.available() {
        variant
    } else {
        Int8Variant::Portable
    };
    QUANT.with(|cell| {
        let mut xq = cell.borrow_mut();
        xq.quantize(x, x_stride, rows, k, par);
        let xq = &*xq;
        let dst = OutPtr {
            ptr: out.as_mut_ptr(),
            stride: out_stride,
        };
        // One task per panel and tile of rows, panel-major (a thread's run of tasks mostly
        // shares a panel's weights): few outputs (a VAE convolution's 160) still keep every
        // thread busy.
        let row_tiles = rows.div_ceil(TILE_ROWS);
        let task = |t: usize| {
            let (p, r) = (t / row_tiles, t % row_tiles);
            let cols = p * PANEL..((p + 1) * PANEL).min(n);
            let tile_rows = r * TILE_ROWS..((r + 1) * TILE_ROWS).min(rows);
            // SAFETY: `out` holds rows × out_stride (checked above); this task writes only rows
            // `tile_rows` × columns `cols` (disjoint from every other task's).
            unsafe { tile_on(variant, xq, w, (tile_rows, cols), bias, dst) };
        };
        let tasks = n.div_ceil(PANEL) * row_tiles;
        if crate::is_parallel(par) && rows * k * n >= PARALLEL_MIN_MACS && tasks > 1 {
            (0..tasks).into_par_iter().for_each(task);
        } else {
            (0..tasks).for_each(task);
        }
    });
}

/// One tile of rows `tile_rows` (whole row groups but the last, below `xq.rows`) × one panel of
/// outputs `cols` (whole strips but the last), in tiles of [`TILE_BLOCKS`] blocks; each strip
/// goes over the tile's rows in groups of [`ROW_GROUP`] (the last group shorter), adding its
/// blocks' sums into the outputs (the first tile of in_dim writes them with the bias).
///
/// # Safety
/// `dst` points at `xq.rows` rows of at least `cols.end` values, `dst.stride` apart, that no
/// other thread writes in rows `tile_rows` × columns `cols`.
unsafe fn tile_on(
    variant: Int8Variant,
    xq: &QuantRows,
    w: &PackedQ8,
    (tile_rows, cols): (std::ops::Range<usize>, std::ops::Range<usize>),
    bias: Option<&[f32]>,
    dst: OutPtr,
) {
    for b0 in (0..w.blocks).step_by(TILE_BLOCKS) {
        let blocks = b0..(b0 + TILE_BLOCKS).min(w.blocks);
        for c0 in cols.clone().step_by(STRIP) {
            for g in tile_rows.clone().step_by(ROW_GROUP) {
                let group = Group {
                    rows: g..(g + ROW_GROUP).min(tile_rows.end),
                    cols: c0..(c0 + STRIP).min(cols.end),
                    blocks: blocks.clone(),
                };
                let mut sums = [[0f32; STRIP]; ROW_GROUP];
                match variant {
                    #[cfg(target_arch = "x86_64")]
                    // SAFETY: `available` said the CPU has AVX2 and FMA (checked by the
                    // caller); the group's rows, strip and blocks lie inside xq and w.
                    Int8Variant::Avx2 => unsafe { avx2::group(xq, w, &group, &mut sums) },
                    _ => portable::group(xq, w, &group, &mut sums),
                }
                // SAFETY: the caller's promise on `dst`; the group's rows lie inside
                // `tile_rows` and its columns inside `cols`.
                unsafe { group.store(dst, &sums, b0 == 0, bias) };
            }
        }
    }
}

/// Rows × one strip's outputs × blocks of in_dim: the unit of a kernel's work. `cols` holds up
/// to [`STRIP`] outputs, starting at a strip's first.
pub(crate) struct Group {
    rows: std::ops::Range<usize>,
    cols: std::ops::Range<usize>,
    blocks: std::ops::Range<usize>,
}

impl Group {
    /// Stores the group's sums (`sums[i][j]`: row `rows.start + i`, output `cols.start + j`):
    /// written with the bias where `first`, added to what is there after.
    ///
    /// # Safety
    /// The group's rows × cols lie inside `dst` and this thread alone writes them.
    unsafe fn store(
        &self,
        dst: OutPtr,
        sums: &[[f32; STRIP]; ROW_GROUP],
        first: bool,
        bias: Option<&[f32]>,
    ) {
        let (c0, n) = (self.cols.start, self.cols.len());
        for (r, sums) in self.rows.clone().zip(sums) {
            // SAFETY: the caller's promise: row r's columns c0..c0 + n are this thread's alone.
            let out =
                unsafe { std::slice::from_raw_parts_mut(dst.ptr.add(r * dst.stride + c0), n) };
            let sums = &sums[..n];
            match (first, bias) {
                (true, Some(b)) => {
                    for ((o, s), b) in out.iter_mut().zip(sums).zip(&b[c0..c0 + n]) {
                        *o = s + b;
                    }
                }
                (true, None) => out.copy_from_slice(sums),
                (false, _) => {
                    for (o, s) in out.iter_mut().zip(sums) {
                        *o += s;
                    }
                }
            }
        }
    }
}
