//! Layer mixing, the docking's first step on its fast path (docs/design.md §5.2): for one token,
//! `out[i] = undo(Σ_ℓ A[i, ℓ] · x_ℓ)` with A small and fixed (`[H_a·L_a, L_v]`), `x_ℓ` the token's
//! row in hub layer ℓ read where it lies in the KV cache (rows `x_stride` apart), and `undo` an
//! optional pairwise rotation (the 3D RoPE's undo) applied while the sums are in registers.
//!
//! Why a kernel of its own: the mix reads the whole cache (72 MB at the paper shape in f32) and
//! writes 80 % of that; faer's small-matrix GEMM wrote the rows through the caches (each line read
//! for ownership first) and the undo re-read them. With those passes gone, the kernel's own
//! instructions bound it: each output value takes only 30 multiply-adds (one per hub layer) and
//! then its rounding and store; on one thread it mixes K's 98 tokens as fast from rows kept hot
//! as from the cache (`cargo run --release -p kernels --example mix_time`). Here the AVX-512
//! kernel keeps up to 16 output rows of 16 values in registers over all layers, undoes the
//! rotation there, and can stream the results to memory (non-temporal stores: no read for
//! ownership, no eviction of the cache that the next step reads).
//!
//! The layer rows are read in the cache's own dtype ([`KvValues`]), and the sums are written in
//! f32 or rounded to bf16 ([`MixOut`]: a head at bf16 precision, whose projections round their
//! input to bf16 anyway, writes and reads half the bytes). The coefficients are f32 or bf16
//! ([`MixWeights`]):
//! - f32 coefficients, or an f32 cache: bf16 rows are widened to f32 in registers (a shift of each
//!   16-bit value into the top half of its lane), f32 multiply-adds: the same sums from half the
//!   bytes;
//! - bf16 coefficients over a bf16 cache (the table's `mix_bf16` family): with AVX512-BF16, one
//!   `VDPBF16PS` multiplies two layers at once (each channel's pair of layer values against the
//!   row's pair of coefficients, exactly, summed in f32): half the multiply instructions of the
//!   f32 kernel and no widening; elsewhere the widening kernel computes the same products.
//!
//! With AVX2 and no AVX-512 a 6-row × 16-channel kernel computes the same sums (the rows in
//! groups over each 16 channels, the rotation undone in registers); elsewhere a portable loop
//! does.

use crate::table::{Bf16Variant, Variant};
use kv_format::dtype::{from_bf16, to_bf16, KvValues};

/// The undo of a pairwise rotation over one row, as two factors per value:
/// `y[c] = s[c]·cos[c] + s[c ^ 1]·sin[c]` (see [`crate::rope::RopeTable::undo_factors`]).
#[derive(Debug, Clone, Copy)]
pub struct PairRotation<'a> {
    pub cos: &'a [f32],
    pub sin: &'a [f32],
}

/// How far ahead of its loads the kernel fetches each layer row, in 64-byte lines: measured
/// side by side at the paper shape (alternating runs of the docking, `wamctl bench head`), it took 0.73-0.80x as long
/// with 4 to 32 lines as with none, 16 among the best.
const PREFETCH_LINES: usize = 16;

/// Most rows the AVX-512 kernels keep in registers at once (16 accumulators, the layer row, the
/// two rotation factors and temporaries). Not 24, which the 32 registers would hold: from 17 rows
/// on, LLVM leaves the loops over the accumulators rolled, which puts them on the stack (a
/// memset of them every 16 channels, a load and a store around every multiply-add; seen in the
/// disassembly). The paper's 24 rows run as two groups of 12, the second reading the layers'
/// rows from L2; side by side (`head_profile mix`, paper shape, bf16 cache) the mix took 6.3-6.6
/// ms so against 12-19 ms as one group of 24.
const MAX_ROWS: usize = 16;

/// Most rows the AVX2 kernel keeps in registers at once (12 accumulators of 8, the layer's two
/// registers of 8 and a broadcast: 15 of the 16 ymm registers).
const MAX_ROWS_AVX2: usize = 6;

/// The coefficients `A [rows, layers]` of a mix, held once per head.
#[derive(Debug, Clone, PartialEq)]
pub struct MixWeights {
    rows: usize,
    layers: usize,
    values: Vec<f32>,
    /// bf16 coefficients only: row i's layers `2p, 2p + 1` as one 32-bit pair (layer 2p in the
    /// low half, a zero past the last layer), `[layers.div_ceil(2), rows]`: `VDPBF16PS`'s
    /// operand, the rows of one pair side by side (each a fixed offset from one pointer).
    pairs: Option<Vec<u32>>,
}

impl MixWeights {
    /// f32 coefficients `[rows, layers]` row-major.
    pub fn f32(values: Vec<f32>, rows: usize, layers: usize) -> Self {
        assert_eq!(
            values.len(),
            rows * layers,
            "mix weights of {rows}x{layers}"
        );
        Self {
            rows,
            layers,
            values,
            pairs: None,
        }
    }

    /// bf16 coefficients `[rows, layers]` row-major, as bits.
    pub fn bf16(bits: &[u16], rows: usize, layers: usize) -> Self {
        assert_eq!(bits.len(), rows * layers, "mix weights of {rows}x{layers}");
        let half = layers.div_ceil(2);
        let pairs = (0..half * rows)
            .map(|q| {
                let (p, i) = (q / rows, q % rows);
                let at = |l: usize| if l < layers { bits[i * layers + l] } else { 0 };
                u32::from(at(2 * p)) | (u32::from(at(2 * p + 1)) << 16)
            })
            .collect();
        Self {
            rows,
            layers,
            values: bits.iter().map(|&b| from_bf16(b)).collect(),
            pairs: Some(pairs),
        }
    }

    /// The coefficients as f32 (for bf16 ones, their exact values).
    pub fn values(&self) -> &[f32] {
        &self.values
    }

    pub fn rows(&self) -> usize {
        self.rows
    }

    pub fn layers(&self) -> usize {
        self.layers
    }
}

/// Where a mix writes its sums: f32, or rounded to bf16 ([`to_bf16`]'s bits).
pub enum MixOut<'a> {
    F32(&'a mut [f32]),
    Bf16(&'a mut [u16]),
}

impl MixOut<'_> {
    fn len(&self) -> usize {
        match self {
            MixOut::F32(o) => o.len(),
            MixOut::Bf16(o) => o.len(),
        }
    }

    /// The values from `at` on.
    fn from(&mut self, at: usize) -> MixOut<'_> {
        match self {
            MixOut::F32(o) => MixOut::F32(&mut o[at..]),
            MixOut::Bf16(o) => MixOut::Bf16(&mut o[at..]),
        }
    }

    /// A pointer to value `at` (inside the slice: the caller checks).
    fn at(&mut self, at: usize) -> OutPtr {
        match self {
            MixOut::F32(o) => OutPtr::F32(o[at..].as_mut_ptr()),
            MixOut::Bf16(o) => OutPtr::Bf16(o[at..].as_mut_ptr()),
        }
    }
}

/// [`MixOut`] as the kernels write it.
#[derive(Clone, Copy)]
enum OutPtr {
    F32(*mut f32),
    Bf16(*mut u16),
}

impl OutPtr {
    /// Value `n` further on (a pointer never dereferenced out of bounds by the kernels).
    fn add(self, n: usize) -> Self {
        match self {
            OutPtr::F32(p) => OutPtr::F32(p.wrapping_add(n)),
            OutPtr::Bf16(p) => OutPtr::Bf16(p.wrapping_add(n)),
        }
    }

    fn addr(self) -> usize {
        match self {
            OutPtr::F32(p) => p as usize,
            OutPtr::Bf16(p) => p as usize,
        }
    }
}

/// One token's mix: `out[i·out_stride + c] = rot(Σ_ℓ a[i, ℓ] · x[ℓ·x_stride + c])` for
/// `i < a.rows()`, `c < width`, `x` f32 or bf16 (widened exactly), `out` f32 or bf16 (rounded
/// to nearest even). `stream`: write `out` with non-temporal stores where a row is 64-byte
/// aligned (the caller reads it back much later, from memory); the stores are fenced before
/// returning.
#[allow(clippy::too_many_arguments)]
pub fn mix_rows(
    a: &MixWeights,
    x: KvValues<'_>,
    x_stride: usize,
    width: usize,
    rot: Option<PairRotation<'_>>,
    out: MixOut<'_>,
    out_stride: usize,
    stream: bool,
) {
    let t = crate::table::table();
    #[rustfmt::skip]
    mix_rows_on((t.mix, t.mix_bf16), a, x, x_stride, width, rot, out, out_stride, stream);
}

/// [`mix_rows`] on the variants `(f32, bf16)` of the `mix` and `mix_bf16` families (the portable
/// loop where the CPU lacks one).
#[allow(clippy::too_many_arguments)]
pub fn mix_rows_on(
    (variant, dot): (Variant, Bf16Variant),
    a: &MixWeights,
    x: KvValues<'_>,
    x_stride: usize,
    width: usize,
    rot: Option<PairRotation<'_>>,
    mut out: MixOut<'_>,
    out_stride: usize,
    stream: bool,
) {
    let (rows, layers) = (a.rows, a.layers);
    assert!(
        layers == 0 || (x_stride >= width && x.len() >= (layers - 1) * x_stride + width),
        "mix: x holds {} values, not {layers} rows of {width} at stride {x_stride}",
        x.len()
    );
    assert!(
        rows == 0 || (out_stride >= width && out.len() >= (rows - 1) * out_stride + width),
        "mix: out holds {} values, not {rows} rows of {width} at stride {out_stride}",
        out.len()
    );
    if let Some(r) = rot {
        assert!(
            r.cos.len() >= width && r.sin.len() >= width && width.is_multiple_of(2),
            "mix: rotation factors of {}/{} values for rows of {width}",
            r.cos.len(),
            r.sin.len()
        );
    }
    if rows == 0 || width == 0 {
        return;
    }
    let m = Mix {
        a: &a.values,
        layers,
        x,
        x_stride,
        width,
        rot,
        out_stride,
        stream,
    };
    #[cfg(target_arch = "x86_64")]
    {
        // Both operands bf16: the bf16 coefficients' pairs, read by VDPBF16PS where the table
        // asks for it and the CPU has it; else the widening kernel of the table's choice (the
        // best f32 one where VDPBF16PS was asked for and is absent).
        let pairs = match (&a.pairs, x) {
            (Some(p), KvValues::Bf16(_)) => Some(&p[..]),
            _ => None,
        };
        let asks_dot = matches!(dot, Bf16Variant::Avx512Bf16 | Bf16Variant::Amx);
        let dot_pairs = pairs.filter(|_| asks_dot && Bf16Variant::Avx512Bf16.available());
        let widen = match (pairs, dot) {
            (None, _) => variant,
            (Some(_), Bf16Variant::Avx2) => Variant::Avx2,
            (Some(_), Bf16Variant::Portable) => Variant::Portable,
            (Some(_), _) => Variant::available_all().last().unwrap_or(Variant::Portable),
        };
        if dot_pairs.is_some() || (widen == Variant::Avx512 && widen.available()) {
            // The AVX-512 kernels run whole chunks of 16 channels (no tail code in their loops,
            // which would keep them rolled, the accumulators on the stack); the last width % 16
            // channels (none at the paper shape) run on the portable loop.
            let whole = width / 16 * 16;
            let body = Mix { width: whole, ..m };
            // The VDPBF16PS kernel takes two chunks a pass where the width allows, so that each
            // broadcast coefficient pair feeds two products (half the rows a group).
            let chunks = if dot_pairs.is_some() && whole.is_multiple_of(32) {
                2
            } else {
                1
            };
            for (r0, r) in crate::even_runs(rows, MAX_ROWS / chunks) {
                let dst = out.at(r0 * out_stride);
                match dot_pairs {
                    // SAFETY: AVX512-BF16 is present (`available` checked it just above); rows
                    // r0..r0 + r of the pairs and of out lie inside them (the weights' shape, and
                    // asserted above), and x's layer rows do; whole is a multiple of 16·chunks.
                    Some(pairs) => unsafe { body.avx512_dot(r, chunks, (&pairs[r0..], rows), dst) },
                    _ => {
                        let group = Mix {
                            a: &m.a[r0 * layers..],
                            ..body
                        };
                        // SAFETY: AVX-512F is present (`available` checked it just above); rows
                        // r0..r0 + r of A and out lie inside the slices (asserted above), and x's
                        // layer rows do.
                        unsafe { group.avx512(r, dst) };
                    }
                }
            }
            crate::simd::clear_upper_state();
            if whole < width {
                let tail = Mix {
                    x: x.slice(whole..x.len()),
                    width: width - whole,
                    rot: rot.map(|r| PairRotation {
                        cos: &r.cos[whole..],
                        sin: &r.sin[whole..],
                    }),
                    ..m
                };
                tail.portable(rows, &mut out.from(whole));
            }
            return;
        }
        if widen == Variant::Avx2 && widen.available() {
            let dst = out.at(0);
            // SAFETY: AVX2 and FMA are present (`available` checked it just above); A, x and out
            // as asserted above.
            unsafe { m.avx2(rows, dst) };
            crate::simd::clear_upper_state();
            return;
        }
    }
    let _ = (variant, dot);
    m.portable(rows, &mut out);
}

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

/// One token's mix, its arguments checked by [`mix_rows`] (`out` apart: the kernels write it).
#[derive(Clone, Copy)]
struct Mix<'a> {
    a: &'a [f32],
    layers: usize,
    x: KvValues<'a>,
    x_stride: usize,
    width: usize,
    rot: Option<PairRotation<'a>>,
    out_stride: usize,
    stream: bool,
}

impl Mix<'_> {
    /// The same sums in plain loops (CPUs without AVX2, and the test of the kernels).
    #[inline(always)]
    fn portable(&self, rows: usize, out: &mut MixOut<'_>) {
        match self.x {
            KvValues::F32(x) => self.portable_over(rows, out, |i| x[i]),
            KvValues::Bf16(x) => self.portable_over(rows, out, |i| from_bf16(x[i])),
        }
    }

    /// [`Mix::portable`] with x's value `i` read by `x`.
    #[inline(always)]
    fn portable_over(&self, rows: usize, out: &mut MixOut<'_>, x: impl Fn(usize) -> f32) {
        // Columns in blocks of 64 (even, so that a pair never straddles two): the sums live on
        // the stack, nothing is allocated per token.
        const BLOCK: usize = 64;
        let (layers, width, x_stride) = (self.layers, self.width, self.x_stride);
        for i in 0..rows {
            for c0 in (0..width).step_by(BLOCK) {
                let n = BLOCK.min(width - c0);
                let mut sums = [0.0f32; BLOCK];
                for l in 0..layers {
                    let c = self.a[i * layers + l];
                    let row = l * x_stride + c0;
                    for (j, s) in sums[..n].iter_mut().enumerate() {
                        *s += c * x(row + j);
                    }
                }
                let mut done = [0.0f32; BLOCK];
                for c in 0..n {
                    done[c] = match self.rot {
                        Some(r) => sums[c] * r.cos[c0 + c] + sums[c ^ 1] * r.sin[c0 + c],
                        None => sums[c],
                    };
                }
                let at = i * self.out_stride + c0;
                match out {
                    MixOut::F32(o) => o[at..at + n].copy_from_slice(&done[..n]),
                    MixOut::Bf16(o) => {
                        for (d, &v) in o[at..at + n].iter_mut().zip(&done[..n]) {
                            *d = to_bf16(v);
                        }
                    }
                }
            }
        }
    }

    /// Rows `0..rows` (at most [`MAX_ROWS`]) on the kernel of that many accumulators.
    ///
    /// # Safety
    /// The CPU must have AVX-512F; A, x and `out` as asserted by [`mix_rows`].
    #[cfg(target_arch = "x86_64")]
    unsafe fn avx512(&self, rows: usize, out: OutPtr) {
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
    /// `VDPBF16PS` kernel; `pairs` the rows' coefficient pairs ([`MixWeights`]: pair p of row i
    /// at `p · stride + i`).
    ///
    /// # Safety
    /// The CPU must have AVX-512F, BW and AVX512-BF16; x is bf16; `pairs` holds the rows' pairs;
    /// x and `out` as asserted by [`mix_rows`].
    #[cfg(target_arch = "x86_64")]
    unsafe fn avx512_dot(&self, rows: usize, chunks: usize, pairs: (&[u32], usize), out: OutPtr) {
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
    /// [`mix_rows`]).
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

    /// 16 sums as bf16 bits, rounded as [`to_bf16`] rounds them.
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
    /// as [`to_bf16`] does, f32 denormals (below 1.2e-38) to zero.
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
    /// `width` values `out_stride` apart, x `layers` rows (asserted by [`mix_rows`]).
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

    /// x's first byte and the bytes of one value.
    fn x_bytes(&self) -> (*const u8, usize) {
        match self.x {
            KvValues::F32(x) => (x.as_ptr().cast(), 4),
            KvValues::Bf16(x) => (x.as_ptr().cast(), 2),
        }
    }

    /// Rows `0..rows` on the AVX2 kernel: 16 channels at a time, and for each 16 the rows in even
    /// groups of at most [`MAX_ROWS_AVX2`] ([`Mix::block_avx2`]), so that the layers' 16 values
    /// (30 × 64 bytes) stay in L1 while every group reads them.
    ///
    /// # Safety
    /// The CPU must have AVX2 and FMA; A, x and `out` as asserted by [`mix_rows`].
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn avx2(&self, rows: usize, out: OutPtr) {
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
    /// [`mix_rows`]).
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

/// `out[c] += w[(c / head_dim) mod heads] · x[c]` over rows of `heads · head_dim` values: one
/// layer's rows added into running sums at a weight per head (the Lite KV-Fusion mix, docs/design.md
/// §13, which streams each layer's rows once into sums that stay in cache), `x` f32 or bf16
/// (widened exactly).
pub fn add_head_scaled(out: &mut [f32], x: KvValues<'_>, w: &[f32], head_dim: usize) {
    assert!(
        out.len() == x.len() && head_dim > 0 && out.len().is_multiple_of(head_dim * w.len()),
        "add_head_scaled: {} sums, {} values, {} heads of {head_dim}",
        out.len(),
        x.len(),
        w.len()
    );
    match x {
        KvValues::F32(x) => add_head_scaled_f32(out, x, w, head_dim),
        KvValues::Bf16(x) => add_head_scaled_bf16(out, x, w, head_dim),
    }
}

crate::table::multiversion! {
    mix:
    /// [`add_head_scaled`] of f32 values.
    fn add_head_scaled_f32 / add_head_scaled_f32_on(out: &mut [f32], x: &[f32], w: &[f32], head_dim: usize) {
        let heads = out.chunks_exact_mut(head_dim).zip(x.chunks_exact(head_dim));
        for ((o, x), &w) in heads.zip(w.iter().cycle()) {
            for (o, &x) in o.iter_mut().zip(x) {
                *o += w * x;
            }
        }
    }
}

crate::table::multiversion! {
    mix:
    /// [`add_head_scaled`] of bf16 values (the high half of an f32: widened by a shift).
    fn add_head_scaled_bf16 / add_head_scaled_bf16_on(out: &mut [f32], x: &[u16], w: &[f32], head_dim: usize) {
        let heads = out.chunks_exact_mut(head_dim).zip(x.chunks_exact(head_dim));
        for ((o, x), &w) in heads.zip(w.iter().cycle()) {
            for (o, &x) in o.iter_mut().zip(x) {
                *o += w * f32::from_bits(u32::from(x) << 16);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn head_scaled_sums_match_f64_on_every_variant() {
        // 3 rows of 2 heads x 12 (the rows longer than the weights: they cycle per row).
        let (heads, d, rows) = (2, 12, 3);
        let n = rows * heads * d;
        let x: Vec<f32> = (0..n).map(|i| ((i as f32) * 0.37).sin()).collect();
        let bits: Vec<u16> = x.iter().map(|&v| to_bf16(v)).collect();
        let start: Vec<f32> = (0..n).map(|i| ((i as f32) * 0.11).cos()).collect();
        let w = [0.25f32, -1.5];
        for v in Variant::tested("mix") {
            for bf16 in [false, true] {
                let mut out = start.clone();
                if bf16 {
                    add_head_scaled_bf16_on(v, &mut out, &bits, &w, d);
                } else {
                    add_head_scaled_f32_on(v, &mut out, &x, &w, d);
                }
                for c in 0..n {
                    let xc = if bf16 { from_bf16(bits[c]) } else { x[c] };
                    let want = f64::from(start[c]) + f64::from(w[c / d % heads]) * f64::from(xc);
                    assert!(
                        (f64::from(out[c]) - want).abs() <= 1e-6,
                        "{v:?} bf16 {bf16}, value {c}: {} vs {want}",
                        out[c]
                    );
                }
            }
        }
    }

    #[allow(clippy::too_many_arguments)]
    fn reference(
        a: &[f32],
        rows: usize,
        layers: usize,
        x: &[f32],
        x_stride: usize,
        width: usize,
        rot: Option<(&[f32], &[f32])>,
    ) -> Vec<f64> {
        let mut y = vec![0.0f64; rows * width];
        for i in 0..rows {
            let s: Vec<f64> = (0..width)
                .map(|c| {
                    (0..layers)
                        .map(|l| f64::from(a[i * layers + l]) * f64::from(x[l * x_stride + c]))
                        .sum()
                })
                .collect();
            for c in 0..width {
                y[i * width + c] = match rot {
                    Some((cos, sin)) => s[c] * f64::from(cos[c]) + s[c ^ 1] * f64::from(sin[c]),
                    None => s[c],
                };
            }
        }
        y
    }

    /// The (f32, bf16) kernel pairs this CPU runs: every f32 variant with the widening bf16
    /// family of the same name, and the `VDPBF16PS` kernel with the best f32 variant.
    fn kernel_pairs() -> Vec<(Variant, Bf16Variant)> {
        let mut pairs: Vec<(Variant, Bf16Variant)> = Variant::available_all()
            .map(|v| match v {
                Variant::Portable => (v, Bf16Variant::Portable),
                Variant::Avx2 | Variant::Avx512 => (v, Bf16Variant::Avx2),
            })
            .collect();
        if Bf16Variant::Avx512Bf16.available() {
            let best = Variant::available_all().last().unwrap();
            pairs.push((best, Bf16Variant::Avx512Bf16));
        }
        pairs
    }

    /// Against f64 loops: every row count up to two groups, widths with a tail, odd and even
    /// layer counts, with and without the rotation, streamed and not, out rows at a padded
    /// stride (left untouched between the rows), x in f32 and in bf16 (the reference reads the
    /// same values, widened), coefficients in f32 and in bf16 (the reference reads their
    /// values), out in f32 and in bf16 (each value exactly the f32 sum's rounding where the
    /// kernel wrote both), on every kernel pair this CPU runs, the portable loop too.
    #[test]
    fn matches_f64_loops() {
        for bf16 in [false, true] {
            for bf16_weights in [false, true] {
                check_against_f64(bf16, bf16_weights);
            }
        }
    }

    fn check_against_f64(bf16: bool, bf16_weights: bool) {
        for &(rows, layers, width) in &[
            (1, 1, 2),
            (3, 5, 18),
            (24, 30, 64),
            (25, 7, 40),
            (48, 3, 16),
            (13, 30, 130),
            (12, 4, 22),
        ] {
            let a: Vec<f32> = (0..rows * layers)
                .map(|v| (v as f32 * 0.37).sin())
                .collect();
            let a_bits: Vec<u16> = a.iter().map(|&v| to_bf16(v)).collect();
            let weights = if bf16_weights {
                MixWeights::bf16(&a_bits, rows, layers)
            } else {
                MixWeights::f32(a.clone(), rows, layers)
            };
            let x_stride = width + 3;
            let x: Vec<f32> = (0..layers * x_stride)
                .map(|v| (v as f32 * 0.11).cos())
                .collect();
            let bits: Vec<u16> = x.iter().map(|&v| to_bf16(v)).collect();
            let widened: Vec<f32> = bits.iter().map(|&b| from_bf16(b)).collect();
            let (x, xv) = if bf16 {
                (&widened[..], KvValues::Bf16(&bits))
            } else {
                (&x[..], KvValues::F32(&x))
            };
            let cos: Vec<f32> = (0..width).map(|c| ((c / 2) as f32 * 0.3).cos()).collect();
            let sin: Vec<f32> = (0..width)
                .map(|c| ((c / 2) as f32 * 0.3).sin() * if c % 2 == 0 { 1.0 } else { -1.0 })
                .collect();
            for with_rot in [false, true] {
                #[rustfmt::skip]
                let want = reference(weights.values(), rows, layers, x, x_stride, width, with_rot.then_some((&cos[..], &sin[..])));
                let rot = with_rot.then_some(PairRotation {
                    cos: &cos,
                    sin: &sin,
                });
                // out rows 16 apart past the width, so that streamed rows can be aligned.
                let out_stride = width.next_multiple_of(16) + 16;
                let cases = kernel_pairs()
                    .into_iter()
                    .flat_map(|k| [(k, false), (k, true)]);
                for (kernels, stream) in cases {
                    let what = format!("{kernels:?} x bf16 {bf16} A bf16 {bf16_weights} stream {stream} rot {with_rot} {rows}x{layers}x{width}");
                    // Rows start on 64-byte boundaries, so that the streamed stores run.
                    let mut buf = vec![7.0f32; rows * out_stride + 32 + 16];
                    let off = buf.as_ptr().align_offset(64).min(15);
                    let out = &mut buf[off..off + rows * out_stride + 32];
                    #[rustfmt::skip]
                    mix_rows_on(kernels, &weights, xv, x_stride, width, rot, MixOut::F32(out), out_stride, stream);
                    let mut buf16 = vec![7u16; rows * out_stride + 64 + 32];
                    let off = buf16.as_ptr().align_offset(64).min(31);
                    let out16 = &mut buf16[off..off + rows * out_stride + 64];
                    #[rustfmt::skip]
                    mix_rows_on(kernels, &weights, xv, x_stride, width, rot, MixOut::Bf16(out16), out_stride, stream);
                    for i in 0..rows {
                        for c in 0..out_stride {
                            let (o, o16) = (out[i * out_stride + c], out16[i * out_stride + c]);
                            if c < width {
                                let e = want[i * width + c];
                                assert!(
                                    (f64::from(o) - e).abs() <= 1e-5 * (layers as f64).sqrt(),
                                    "{what} [{i}, {c}]: {o} vs {e}"
                                );
                                assert_eq!(o16, to_bf16(o), "{what}: bf16 out [{i}, {c}] of {o}");
                            } else {
                                assert_eq!(o, 7.0, "{what}: wrote past the row at [{i}, {c}]");
                                assert_eq!(o16, 7, "{what}: wrote bf16 past the row at [{i}, {c}]");
                            }
                        }
                    }
                    assert!(out[rows * out_stride..].iter().all(|&v| v == 7.0));
                    assert!(out16[rows * out_stride..].iter().all(|&v| v == 7));
                }
            }
        }
    }
}
