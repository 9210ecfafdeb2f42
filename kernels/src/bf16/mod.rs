//! bf16 products (docs/design.md §11): `out [rows, out_dim] = x [rows, in_dim] · Wᵀ (+ b)` with W held as
//! bf16, x rounded to bf16 as it is packed, and every sum accumulated in f32.
//!
//! One packed layout serves all three kernels of the table's `products_bf16` family:
//! - AMX-BF16 (`TDPBF16PS` through `asm!`: the AMX intrinsics are unstable): C tiles of 16 rows
//!   × 16 features in f32, A tiles of 16 rows × 32 bf16 of x, B tiles of 32 `in_dim` steps × 16
//!   features stored VNNI-paired (16 rows of 16 pairs);
//! - AVX512-BF16 (`VDPBF16PS`): one B tile row is exactly one register of 16 features × one pair
//!   of `in_dim` steps, multiplied by a broadcast pair of x;
//! - a portable loop over the same layout.
//!
//! Layout of a [`PackedBf16`]: `in_dim` padded with zeros to a multiple of 32 and cut into chunks
//! of [`K_CHUNK`], `out_dim` padded to blocks of 32 features; a chunk holds its blocks one after
//! the other, a block its 32-step groups, a group its two B tiles (features 0..16 and 16..32 of the
//! block), a tile its 16 pairs of steps, each 16 features × 2 bf16. One block of one chunk is a
//! contiguous run of `kc × 32` bf16 (256 KiB at `kc` = 4096, so it stays in L2 while every row
//! group reuses it), read as one stream by the thread that owns the block.

use crate::simd::HugePageBuf;
use crate::table::Bf16Variant;
use faer::Par;
use rayon::prelude::*;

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

/// `src` rounded to bf16 (to nearest, ties to even; NaN stays NaN) into `dst`, the bits of
/// [`to_bf16`] exactly: the hub's stores of a layer's K and V into a bf16 KV cache. On AVX-512
/// (the table's `mix` variant: the KV cache's kernels) 32 values a step, on AVX2 16, and where
/// `dst` lies in whole 64-byte lines, streaming stores (the heads read the cache from other
/// cores, later: no line is read for ownership first, none evicts the hub's working set); fenced
/// before returning.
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

/// 16 f32 rounded to bf16 as [`to_bf16`] rounds them, each in the low 16 bits of its 32-bit lane
/// (the high bits zero): `b + 0x7fff + ((b >> 16) & 1)`, `>> 16`, and NaN lanes `(b >> 16) |
/// 0x40`, blended in with no branch (a branch per register would keep the mix's loops over its
/// accumulators rolled, the accumulators then on the stack).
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

/// One row tile of x as A tiles, written by the caller of [`matmul_bf16_gather`]: row `i`
/// (0..16) of the tile takes its `in_dim` values run by run ([`RowTile::put`],
/// [`RowTile::put_zeros`]), every position `0..in_dim` of every row below the product's row
/// count exactly once.
pub struct RowTile<'a> {
    dst: &'a mut [u16],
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
    fn zero_padding(&mut self, present: usize, k: usize, k_pad: usize) {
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

/// What [`product`] multiplies: a packer that writes each row tile, or bf16 rows as they lie.
#[derive(Clone, Copy)]
enum XInput<'a> {
    /// `pack(rt, dst)` writes row tile `rt`'s A tiles (all `k_pad` positions of all 16 rows).
    Pack(&'a (dyn Fn(usize, &mut [u16]) + Sync)),
    /// Rows of `in_dim` bf16 values, `stride` apart.
    Bits { bits: &'a [u16], stride: usize },
}

/// Where the kernels read x from: the packed A tiles ([`x_tile`]), or bf16 rows in place (the
/// AVX512-BF16 kernel only, `in_dim` a multiple of [`K_STEP`], so that no step needs padding).
#[derive(Clone, Copy)]
enum XSource<'a> {
    Tiles(&'a [u16]),
    Rows { bits: &'a [u16], stride: usize },
}

impl XSource<'_> {
    /// Row `r` from position `k` (a multiple of [`K_STEP`]) on, `steps` = `k_pad / K_STEP`;
    /// the row's next step lies [`XSource::step_len`] values further.
    #[inline(always)]
    fn row_at(&self, r: usize, k: usize, steps: usize) -> *const u16 {
        match *self {
            XSource::Tiles(xb) => {
                xb[x_tile(r / TILE_ROWS, k / K_STEP, steps) + (r % TILE_ROWS) * K_STEP..].as_ptr()
            }
            XSource::Rows { bits, stride } => bits[r * stride + k..].as_ptr(),
        }
    }

    /// Values from one step of a row to its next.
    #[inline(always)]
    fn step_len(&self) -> usize {
        match self {
            XSource::Tiles(_) => TILE_ROWS * K_STEP,
            XSource::Rows { .. } => K_STEP,
        }
    }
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

/// Row tile `rt` of a product of `rows` rows: `put(tile, i, r)` writes tile row `i` from x's row
/// `r` for every row that exists, then the padding is zeroed (positions `k..k_pad`, and the
/// rows past the last).
#[inline]
fn pack_rows(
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

/// Where A tile (row tile `rt`, step `s`) of x starts in the packed x: x is stored as tiles of 16
/// rows × 32 bf16 (1 KiB, one tile load of 16 consecutive lines), a row tile's steps one after
/// the other. Read in place with rows `in_dim` apart, a tile's 16 rows would fall in two L1 sets
/// at in_dim = 3072 (rows 6 KiB apart).
#[inline(always)]
fn x_tile(rt: usize, s: usize, steps: usize) -> usize {
    (rt * steps + s) * TILE_ROWS * K_STEP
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
        Bf16Variant::Avx512Bf16 => unsafe { dp::blocks(x, rows, w, acc.0, part) },
        #[cfg(target_arch = "x86_64")]
        // SAFETY: as above; the CPU has AVX2 and FMA (`available`).
        Bf16Variant::Avx2 => unsafe { avx2::blocks(tiles(), rows, row_tiles, w, acc.0, part) },
        // SAFETY: as above.
        _ => unsafe { portable_blocks(tiles(), rows, row_tiles, w, acc.0, part) },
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

/// The portable kernel: the same sums, one value at a time.
///
/// # Safety
/// As for [`blocks_product`].
unsafe fn portable_blocks(
    xb: &[u16],
    rows: usize,
    row_tiles: usize,
    w: &PackedBf16,
    acc: *mut f32,
    part: &Part,
) {
    let steps = w.k_pad / K_STEP;
    for c in 0..w.chunks() {
        let (k0, kc) = (c * K_CHUNK, w.chunk_len(c));
        for nb in part.blocks.clone() {
            let region = &w.buf[w.region_start(c, nb)..][..kc * BLOCK];
            for r in part.rows(rows) {
                let mut sums = [0.0f32; BLOCK];
                for s in 0..kc / K_STEP {
                    let at =
                        x_tile(r / TILE_ROWS, k0 / K_STEP + s, steps) + (r % TILE_ROWS) * K_STEP;
                    let xr = &xb[at..at + K_STEP];
                    let group = &region[s * 2 * TILE..(s + 1) * 2 * TILE];
                    for pair in 0..K_STEP / 2 {
                        let (x0, x1) = (from_bf16(xr[2 * pair]), from_bf16(xr[2 * pair + 1]));
                        for (f, sum) in sums.iter_mut().enumerate() {
                            let at = (f / TILE_ROWS) * TILE + pair * 32 + (f % TILE_ROWS) * 2;
                            *sum += x0 * from_bf16(group[at]) + x1 * from_bf16(group[at + 1]);
                        }
                    }
                }
                for (t, half) in sums.chunks_exact(16).enumerate() {
                    let at = acc_tile(nb, r / TILE_ROWS, t, row_tiles) + (r % TILE_ROWS) * 16;
                    // SAFETY: the tile row lies inside acc and is this thread's alone (caller).
                    let dst = unsafe { std::slice::from_raw_parts_mut(acc.add(at), 16) };
                    if c == 0 {
                        dst.copy_from_slice(half);
                    } else {
                        dst.iter_mut().zip(half).for_each(|(d, s)| *d += s);
                    }
                }
            }
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod dp {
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
}

#[cfg(target_arch = "x86_64")]
mod avx2 {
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
}

#[cfg(target_arch = "x86_64")]
mod amx {
    //! The AMX-BF16 kernel. Tiles: 0-3 the f32 sums of 32 rows × 32 features (two row tiles ×
    //! two feature tiles), 4-5 the A tiles of x (rows 0..16 and 16..32 of the group), 6-7 the B
    //! tiles of W (features 0..16 and 16..32 of the block). The tile registers keep their values
    //! between `asm!` blocks (the compiler never allocates them: the AMX target features are not
    //! enabled for Rust code).
    use super::{acc_tile, x_tile, PackedBf16, Part, BLOCK, K_CHUNK, K_STEP, TILE, TILE_ROWS};
    use std::arch::asm;

    /// Row tiles of one panel: a panel's x (128 rows × a chunk, up to 1 MiB) stays in L2 while
    /// every block of the part reuses it.
    const PANEL_TILES: usize = 8;

    /// The tile configuration: palette 1, eight tiles of 16 rows × 64 bytes.
    #[repr(C, align(64))]
    struct TileConfig([u8; 64]);

    impl TileConfig {
        fn full() -> Self {
            let mut c = [0u8; 64];
            c[0] = 1;
            for t in 0..8 {
                c[16 + 2 * t] = 64;
                c[48 + t] = TILE_ROWS as u8;
            }
            Self(c)
        }
    }

    /// # Safety
    /// As for `blocks_product`; AMX is granted to this process.
    pub(super) unsafe fn blocks(
        xb: &[u16],
        row_tiles: usize,
        w: &PackedBf16,
        acc: *mut f32,
        direct: Option<(super::SharedOut, usize, usize)>,
        part: &Part,
    ) {
        let range = &part.blocks;
        // Where the C tile (block nb, row tile rt, half t) lives, its row stride in bytes, and
        // whether it starts from what is stored there (the bias in `out`) rather than from zero.
        let c_tile = |nb: usize, rt: usize, t: usize| -> (*mut f32, usize, bool) {
            match direct {
                Some((out, stride, tiles)) if rt < tiles => (
                    // SAFETY: row tile rt (< tiles, whole) of out holds 16 rows of this block's
                    // 32 columns (the caller's guarantee).
                    unsafe { out.0.add(rt * TILE_ROWS * stride + nb * BLOCK + t * 16) },
                    stride * 4,
                    true,
                ),
                // SAFETY: the tile lies inside acc (the caller's guarantee).
                _ => (
                    unsafe { acc.add(acc_tile(nb, rt, t, row_tiles)) },
                    64,
                    false,
                ),
            }
        };
        let cfg = TileConfig::full();
        // SAFETY: the configuration is a valid palette-1 layout; the tile state is granted.
        unsafe { asm!("ldtilecfg [{}]", in(reg) cfg.0.as_ptr(), options(nostack, readonly)) };
        let steps = w.k_pad / K_STEP;

        let xb = xb.as_ptr();
        for c in 0..w.chunks() {
            let (s0, kc) = (c * K_CHUNK / K_STEP, w.chunk_len(c));
            for panel in part.row_tiles.clone().step_by(PANEL_TILES) {
                let panel = panel..(panel + PANEL_TILES).min(part.row_tiles.end);
                for nb in range.clone() {
                    let region = w.buf[w.region_start(c, nb)..][..kc * BLOCK].as_ptr();
                    // The block after this one: the next of the range, else the first of the next
                    // chunk (none after the last); its kc × 64 bytes are kc lines.
                    let (next, next_lines) = if nb + 1 < range.end {
                        (w.region_start(c, nb + 1), kc)
                    } else if c + 1 < w.chunks() {
                        (w.region_start(c + 1, range.start), w.chunk_len(c + 1))
                    } else {
                        (0, 0)
                    };
                    let next = w.buf[next..].as_ptr().cast::<i8>();
                    let groups = panel.len().div_ceil(2);
                    let pf_per_step = next_lines.div_ceil(groups * (kc / K_STEP));
                    let mut pf = 0;
                    let first = c == 0;
                    for rt in panel.clone().step_by(2) {
                        let two = rt + 1 < panel.end;
                        // SAFETY: rows rt·16.. of acc's block nb are this thread's (caller); the
                        // tile reads stay inside xb (row_tiles × steps tiles) and the region.
                        unsafe {
                            let (cp, cs, kept) = c_tile(nb, rt, 0);
                            let cp1 = c_tile(nb, rt, 1).0;
                            // The second row tile only where there is one.
                            let (cp2, cs2, kept2) = if two {
                                c_tile(nb, rt + 1, 0)
                            } else {
                                (cp, cs, kept)
                            };
                            let cp3 = if two { c_tile(nb, rt + 1, 1).0 } else { cp1 };
                            if first && !kept {
                                asm!("tilezero tmm0", "tilezero tmm1", options(nostack, nomem));
                            } else {
                                asm!(
                                    "tileloadd tmm0, [{c0} + {cs}*1]",
                                    "tileloadd tmm1, [{c1} + {cs}*1]",
                                    c0 = in(reg) cp,
                                    c1 = in(reg) cp1,
                                    cs = in(reg) cs,
                                    options(nostack, readonly)
                                );
                            }
                            if two && first && !kept2 {
                                asm!("tilezero tmm2", "tilezero tmm3", options(nostack, nomem));
                            } else if two {
                                asm!(
                                    "tileloadd tmm2, [{c0} + {cs}*1]",
                                    "tileloadd tmm3, [{c1} + {cs}*1]",
                                    c0 = in(reg) cp2,
                                    c1 = in(reg) cp3,
                                    cs = in(reg) cs2,
                                    options(nostack, readonly)
                                );
                            }
                            let a = xb.add(x_tile(rt, s0, steps));
                            let a2 = xb.add(x_tile(rt + 1, s0, steps));
                            for s in 0..kc / K_STEP {
                                let b0 = region.add(s * 2 * TILE);
                                let a0 = a.add(s * TILE_ROWS * K_STEP);
                                // The next block's weights, from memory into L2, spread
                                // evenly over this block's steps (every row group's).
                                let until = (pf + pf_per_step).min(next_lines);
                                while pf < until {
                                    std::arch::x86_64::_mm_prefetch::<
                                        { std::arch::x86_64::_MM_HINT_T1 },
                                    >(next.add(pf * 64));
                                    pf += 1;
                                }
                                if two {
                                    // Each load just before the first product that
                                    // reads it: tiles are not renamed, so a load waits
                                    // for the last product that read its tile.
                                    asm!(
                                        "tileloadd tmm4, [{a0} + {st}*1]",
                                        "tileloadd tmm6, [{b0} + {st}*1]",
                                        "tdpbf16ps tmm0, tmm4, tmm6",
                                        "tileloadd tmm7, [{b1} + {st}*1]",
                                        "tdpbf16ps tmm1, tmm4, tmm7",
                                        "tileloadd tmm5, [{a1} + {st}*1]",
                                        "tdpbf16ps tmm2, tmm5, tmm6",
                                        "tdpbf16ps tmm3, tmm5, tmm7",
                                        a0 = in(reg) a0,
                                        a1 = in(reg) a2.add(s * TILE_ROWS * K_STEP),
                                        b0 = in(reg) b0,
                                        b1 = in(reg) b0.add(TILE),
                                        st = in(reg) 64usize,
                                        options(nostack, readonly)
                                    );
                                } else {
                                    asm!(
                                        "tileloadd tmm4, [{a0} + {st}*1]",
                                        "tileloadd tmm6, [{b0} + {st}*1]",
                                        "tdpbf16ps tmm0, tmm4, tmm6",
                                        "tileloadd tmm7, [{b1} + {st}*1]",
                                        "tdpbf16ps tmm1, tmm4, tmm7",
                                        a0 = in(reg) a0,
                                        b0 = in(reg) b0,
                                        b1 = in(reg) b0.add(TILE),
                                        st = in(reg) 64usize,
                                        options(nostack, readonly)
                                    );
                                }
                            }
                            asm!(
                                "tilestored [{c0} + {cs}*1], tmm0",
                                "tilestored [{c1} + {cs}*1], tmm1",
                                c0 = in(reg) cp,
                                c1 = in(reg) cp1,
                                cs = in(reg) cs,
                                options(nostack)
                            );
                            if two {
                                asm!(
                                    "tilestored [{c0} + {cs}*1], tmm2",
                                    "tilestored [{c1} + {cs}*1], tmm3",
                                    c0 = in(reg) cp2,
                                    c1 = in(reg) cp3,
                                    cs = in(reg) cs2,
                                    options(nostack)
                                );
                            }
                        }
                    }
                }
            }
        }
        // SAFETY: releases the tile state this call configured.
        unsafe { asm!("tilerelease", options(nostack, nomem)) };
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::reference::{f64s, linear};

    #[test]
    fn rounding_is_to_nearest_even() {
        assert_eq!(to_bf16(1.0), 0x3f80);
        // 1 + 2^-8 is halfway between 1 and 1 + 2^-7: ties to the even 1.0.
        assert_eq!(to_bf16(f32::from_bits(0x3f80_8000)), 0x3f80);
        // Just above halfway rounds up; 1 + 3·2^-8 (halfway, odd below) rounds up to even.
        assert_eq!(to_bf16(f32::from_bits(0x3f80_8001)), 0x3f81);
        assert_eq!(to_bf16(f32::from_bits(0x3f81_8000)), 0x3f82);
        assert_eq!(to_bf16(-2.5), 0xc020);
        assert!(from_bf16(to_bf16(f32::NAN)).is_nan());
        assert_eq!(from_bf16(to_bf16(f32::INFINITY)), f32::INFINITY);
        for v in [0.1f32, -3.7, 1e-3, 12345.0] {
            assert!(((from_bf16(to_bf16(v)) - v) / v).abs() <= 1.0 / 256.0);
        }
    }

    /// Rows 3072 or 1024 floats apart share one L1 set; 160, 640 or an odd stride spread.
    #[test]
    fn row_spread_by_stride() {
        for stride in [1024, 3072, 4096, 14336] {
            assert!(!spread_rows(stride), "{stride}");
        }
        for stride in [160, 640, 67, 3, 48] {
            assert!(spread_rows(stride), "{stride}");
        }
    }

    /// Several weights over one packed x give what each gives alone, bit for bit.
    #[test]
    fn shared_x_products_equal_single_ones() {
        let (rows, k) = (50, 96);
        let x: Vec<f32> = (0..rows * k).map(|v| (v as f32 * 0.21).sin()).collect();
        let ws: Vec<PackedBf16> = [40, 7, 96]
            .iter()
            .map(|&n| {
                let w: Vec<f32> = (0..n * k)
                    .map(|v| (v as f32 * 0.05 + n as f32).cos())
                    .collect();
                PackedBf16::from_f32(&w, n, k)
            })
            .collect();
        let bias: Vec<f32> = (0..7).map(|c| c as f32).collect();
        for par in [Par::Seq, Par::rayon(2)] {
            let mut alone: Vec<Vec<f32>> = Vec::new();
            for (i, w) in ws.iter().enumerate() {
                let mut out = vec![0.0; rows * w.out_dim()];
                let b = (i == 1).then_some(&bias[..]);
                matmul_bf16(&x, k, rows, w, b, &mut out, w.out_dim(), par);
                alone.push(out);
            }
            let mut bufs: Vec<Vec<f32>> = ws
                .iter()
                .map(|w| vec![f32::NAN; rows * w.out_dim()])
                .collect();
            let mut outs: Vec<Out<'_>> = ws
                .iter()
                .zip(bufs.iter_mut())
                .enumerate()
                .map(|(i, (w, out))| Out {
                    w,
                    bias: (i == 1).then_some(&bias[..]),
                    out,
                    stride: w.out_dim(),
                })
                .collect();
            matmul_bf16_shared(&x, k, rows, &mut outs, par);
            drop(outs);
            assert_eq!(bufs, alone);
        }
    }

    #[test]
    fn packing_round_trips_every_value() {
        for &(n, k) in &[(1, 1), (33, 5), (40, 65), (64, K_CHUNK + 40)] {
            let w: Vec<f32> = (0..n * k).map(|v| (v as f32 * 0.7).sin()).collect();
            let p = PackedBf16::from_f32(&w, n, k);
            let bits: Vec<u16> = w.iter().map(|&v| to_bf16(v)).collect();
            let q = PackedBf16::from_bits(&bits, n, k);
            for o in 0..n {
                for i in 0..k {
                    assert_eq!(p.get_bits(o, i), bits[o * k + i], "[{o}, {i}]");
                    assert_eq!(q.get_bits(o, i), bits[o * k + i]);
                }
            }
            // Padding is zero.
            assert_eq!(
                p.buf.iter().filter(|&&b| b != 0).count(),
                bits.iter().filter(|&&b| b != 0).count()
            );
        }
    }

    /// Every variant this CPU runs against f64 loops on the bf16-rounded operands: every row
    /// count from 1 to a tile group's 32 + 1 and past, partial blocks, several chunks, odd
    /// in_dim, strided x and out (their padding NaN or untouched), with and without bias, on
    /// one thread and two (splitting blocks, or row tiles).
    #[test]
    fn every_variant_matches_f64_over_every_edge() {
        let variants = Bf16Variant::tested("bf16 products");
        let every_rows = (1..=2 * TILE_ROWS + 1).map(|r| (r, 37, 40));
        let cases: Vec<(usize, usize, usize)> = every_rows
            .chain([
                (1, 1, 1),
                (5, 7, 3),
                (16, 64, 32),
                (17, 33, 47),
                (98, 96, 70),
                (40, 2 * K_CHUNK + 72, 33),
                (3, 0, 5),
                // Many rows, few features (a convolution): the threads split the row tiles, the
                // AMX kernel walks several panels.
                (600, 200, 20),
                (1000, 70, 40),
                // Whole feature blocks: AMX keeps whole row tiles' sums in out itself (the
                // partial last row tile, and several chunks, through acc).
                (5, 37, 32),
                (98, 96, 64),
                (33, 2 * K_CHUNK + 72, 64),
                (600, 200, 64),
                // in_dim a whole number of steps: AVX512-BF16 reads bf16 rows in place.
                (98, 3 * K_STEP, 128),
                (13, 2 * K_CHUNK + K_STEP, 40),
            ])
            .collect();
        for &(rows, k, n) in &cases {
            let x: Vec<f32> = (0..rows * k).map(|v| (v as f32 * 0.37).sin()).collect();
            let w: Vec<f32> = (0..n * k).map(|v| (v as f32 * 0.11).cos()).collect();
            let b: Vec<f32> = (0..n).map(|c| c as f32 * 0.25 - 1.0).collect();
            let packed = PackedBf16::from_f32(&w, n, k);
            // The reference multiplies the rounded operands exactly, in f64.
            let xr: Vec<f32> = x.iter().map(|&v| from_bf16(to_bf16(v))).collect();
            let wr: Vec<f32> = w.iter().map(|&v| from_bf16(to_bf16(v))).collect();
            let want = linear(&f64s(&xr), rows, &f64s(&wr), &f64s(&b), n);
            let want_nb = linear(&f64s(&xr), rows, &f64s(&wr), &[], n);
            let (xs, os) = (k + 5, n + 3);
            let mut strided = vec![f32::NAN; rows * xs];
            for r in 0..rows {
                strided[r * xs..r * xs + k].copy_from_slice(&x[r * k..(r + 1) * k]);
            }
            // NaN past each row: a kernel reading past in_dim would spread it.
            let strided_bits: Vec<u16> = strided.iter().map(|&v| to_bf16(v)).collect();
            for &variant in &variants {
                for par in [Par::Seq, Par::rayon(2)] {
                    for with_bias in [true, false] {
                        let mut out = vec![7.0f32; rows * os];
                        let bias = with_bias.then_some(&b[..]);
                        #[rustfmt::skip]
                        matmul_bf16_on(variant, &strided, xs, rows, &packed, bias, &mut out, os, par);
                        // The same x as bf16 rows (read in place where the kernel can):
                        // the same sums, bit for bit, and nothing written past a row.
                        let mut from_bits = vec![7.0f32; rows * os];
                        #[rustfmt::skip]
                        matmul_bf16_bits_on(variant, (&strided_bits, xs), rows, &packed, bias, (&mut from_bits, os), par);
                        for (i, (a, b)) in from_bits.iter().zip(&out).enumerate() {
                            assert_eq!(
                                a.to_bits(),
                                b.to_bits(),
                                "{variant} {rows}x{k}x{n} from bf16 rows [{}, {}]: {a} vs {b}",
                                i / os,
                                i % os
                            );
                        }
                        let want = if with_bias { &want } else { &want_nb };
                        let tol = 1e-5 * (k as f64).sqrt().max(1.0);
                        for r in 0..rows {
                            for c in 0..os {
                                let o = out[r * os + c];
                                if c < n {
                                    let e = want[r * n + c];
                                    assert!(
                                        (f64::from(o) - e).abs() <= tol,
                                        "{variant} {rows}x{k}x{n} bias {with_bias} [{r}, {c}]: {o} vs {e}"
                                    );
                                } else {
                                    assert_eq!(
                                        o, 7.0,
                                        "{variant}: wrote past the row at [{r}, {c}]"
                                    );
                                }
                            }
                        }
                    }
                }
            }
        }
    }
}
