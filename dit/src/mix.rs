//! Layer mixing, the docking's first step on its fast path (DESIGN §5.2): for one token,
//! `out[i] = undo(Σ_ℓ A[i, ℓ] · x_ℓ)` with A small and fixed (`[H_a·L_a, L_v]`), `x_ℓ` the token's
//! row in hub layer ℓ read where it lies in the KV cache (rows `x_stride` apart), and `undo` an
//! optional pairwise rotation (the 3D RoPE's undo) applied while the sums are in registers.
//!
//! Why a kernel of its own: the mix reads the whole cache (72 MB at the paper shape) and writes
//! 80 % of that, so it is bound by memory; faer's small-matrix GEMM wrote the rows through the
//! caches (each line read for ownership first) and the undo re-read them. Here the AVX-512
//! kernel keeps up to 24 output rows of 16 values in registers over all layers, undoes the
//! rotation there, and can stream the results to memory (non-temporal stores: no read for
//! ownership, no eviction of the cache that the next step reads).
//!
//! The layer rows are read in the cache's own dtype ([`KvValues`]): bf16 rows are widened to f32
//! in registers (a shift of each 16-bit value into the top half of its lane), so a bf16 cache is
//! mixed from half the bytes with the same f32 sums.
//!
//! With AVX2 and no AVX-512 a 6-row × 16-channel kernel computes the same sums (the rows in
//! groups over each 16 channels, the rotation undone in registers); elsewhere a portable loop
//! does.

use shm_types::dtype::{from_bf16, KvValues};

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

/// Most rows the AVX-512 kernel keeps in registers at once (24 accumulators, the layer row, the
/// two rotation factors and a temporary: 28 of the 32).
const MAX_ROWS: usize = 24;

/// Most rows the AVX2 kernel keeps in registers at once (12 accumulators of 8, the layer's two
/// registers of 8 and a broadcast: 15 of the 16 ymm registers).
const MAX_ROWS_AVX2: usize = 6;

/// One token's mix: `out[i·out_stride + c] = rot(Σ_ℓ a[i·layers + ℓ] · x[ℓ·x_stride + c])` for
/// `i < rows`, `c < width`, `x` f32 or bf16 (widened exactly). `stream`: write `out` with non-temporal stores where a row is 64-byte
/// aligned (the caller reads it back much later, from memory); the stores are fenced before
/// returning.
#[allow(clippy::too_many_arguments)]
pub fn mix_rows(
    a: &[f32],
    rows: usize,
    layers: usize,
    x: KvValues<'_>,
    x_stride: usize,
    width: usize,
    rot: Option<PairRotation<'_>>,
    out: &mut [f32],
    out_stride: usize,
    stream: bool,
) {
    let variant = crate::kernels::table().mix;
    #[rustfmt::skip]
    mix_rows_on(variant, a, rows, layers, x, x_stride, width, rot, out, out_stride, stream);
}

/// [`mix_rows`] on variant `variant` of the `mix` family (the portable loop where the CPU lacks
/// it).
#[allow(clippy::too_many_arguments)]
pub fn mix_rows_on(
    variant: crate::kernels::Variant,
    a: &[f32],
    rows: usize,
    layers: usize,
    x: KvValues<'_>,
    x_stride: usize,
    width: usize,
    rot: Option<PairRotation<'_>>,
    out: &mut [f32],
    out_stride: usize,
    stream: bool,
) {
    assert!(
        a.len() >= rows * layers,
        "mix: A holds {} of {rows}x{layers}",
        a.len()
    );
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
        a,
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
        if variant == crate::kernels::Variant::Avx512 && variant.available() {
            for (r0, r) in crate::even_runs(rows, MAX_ROWS) {
                let group = Mix {
                    a: &a[r0 * layers..],
                    ..m
                };
                // SAFETY: AVX-512F is present (`available` checked it just above); rows
                // r0..r0 + r of A and out lie inside the slices (asserted above), and x's layer
                // rows do.
                unsafe { group.avx512(r, &mut out[r0 * out_stride..]) };
            }
            crate::simd::clear_upper_state();
            return;
        }
        if variant == crate::kernels::Variant::Avx2 && variant.available() {
            // SAFETY: AVX2 and FMA are present (`available` checked it just above); A, x and out
            // as asserted above.
            unsafe { m.avx2(rows, out) };
            crate::simd::clear_upper_state();
            return;
        }
    }
    m.portable(rows, out);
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
    fn portable(&self, rows: usize, out: &mut [f32]) {
        match self.x {
            KvValues::F32(x) => self.portable_over(rows, out, |i| x[i]),
            KvValues::Bf16(x) => self.portable_over(rows, out, |i| from_bf16(x[i])),
        }
    }

    /// [`Mix::portable`] with x's value `i` read by `x`.
    #[inline(always)]
    fn portable_over(&self, rows: usize, out: &mut [f32], x: impl Fn(usize) -> f32) {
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
                let o = &mut out[i * self.out_stride + c0..i * self.out_stride + c0 + n];
                match self.rot {
                    Some(r) => {
                        for c in 0..n {
                            o[c] = sums[c] * r.cos[c0 + c] + sums[c ^ 1] * r.sin[c0 + c];
                        }
                    }
                    None => o.copy_from_slice(&sums[..n]),
                }
            }
        }
    }

    /// Rows `0..rows` (at most [`MAX_ROWS`]) on the kernel of that many accumulators.
    ///
    /// # Safety
    /// The CPU must have AVX-512F; A, x and `out` as asserted by [`mix_rows`].
    #[cfg(target_arch = "x86_64")]
    unsafe fn avx512(&self, rows: usize, out: &mut [f32]) {
        let out = out.as_mut_ptr();
        let bf16 = matches!(self.x, KvValues::Bf16(_));
        macro_rules! by_rows {
            ($($r:literal)*) => {
                match (rows, bf16) {
                    // SAFETY: the caller's guarantees are the kernel's.
                    $(($r, false) => unsafe { self.run::<$r, false>(out) },
                      ($r, true) => unsafe { self.run::<$r, true>(out) },)*
                    _ => unreachable!("row groups hold 1 to {MAX_ROWS} rows"),
                }
            };
        }
        by_rows!(1 2 3 4 5 6 7 8 9 10 11 12 13 14 15 16 17 18 19 20 21 22 23 24);
    }

    /// `BF16`: x holds bf16 bits (`KvValues::Bf16`), else f32.
    ///
    /// # Safety
    /// The CPU must have AVX-512F; `out` holds `R` rows of `width` values `out_stride` apart, `a`
    /// `R · layers` values, x `layers` rows (asserted by [`mix_rows`]).
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f")]
    unsafe fn run<const R: usize, const BF16: bool>(&self, out: *mut f32) {
        use std::arch::x86_64::*;
        assert!(self.a.len() >= R * self.layers);
        assert_eq!(BF16, matches!(self.x, KvValues::Bf16(_)));
        let (xb, size): (*const u8, usize) = match self.x {
            KvValues::F32(x) => (x.as_ptr().cast(), 4),
            KvValues::Bf16(x) => (x.as_ptr().cast(), 2),
        };
        let ap = self.a.as_ptr();
        // The 16 values of x from value `at`, n of them (the lanes past n are zero). A macro,
        // not a closure, so that the intrinsics sit in this AVX-512 function's own body.
        macro_rules! load {
            ($at:expr, $n:expr, $m:expr) => {{
                let (at, n, m): (usize, usize, __mmask16) = ($at, $n, $m);
                // SAFETY (of every read here): values at..at + n lie inside x (the caller
                // checked the rows), and only those are read.
                if BF16 {
                    let p = xb.wrapping_add(at * 2);
                    let half = if n == 16 {
                        unsafe { _mm256_loadu_si256(p.cast()) }
                    } else {
                        let mut tail = [0u16; 16];
                        unsafe {
                            std::ptr::copy_nonoverlapping(p.cast::<u16>(), tail.as_mut_ptr(), n)
                        };
                        unsafe { _mm256_loadu_si256(tail.as_ptr().cast()) }
                    };
                    // bf16 bits to f32: each 16-bit value shifted into the top half of its lane.
                    _mm512_castsi512_ps(_mm512_slli_epi32::<16>(_mm512_cvtepu16_epi32(half)))
                } else {
                    unsafe { _mm512_maskz_loadu_ps(m, xb.wrapping_add(at * 4).cast()) }
                }
            }};
        }
        // Each output row streams only if it starts on a 64-byte boundary (then every full
        // 16-value chunk of it does).
        let aligned: [bool; R] = std::array::from_fn(|i| {
            self.stream && (out.wrapping_add(i * self.out_stride) as usize).is_multiple_of(64)
        });
        for c in (0..self.width).step_by(16) {
            let n = (self.width - c).min(16);
            let m: __mmask16 = if n == 16 {
                0xFFFF
            } else {
                ((1u32 << n) - 1) as __mmask16
            };
            let mut acc = [_mm512_setzero_ps(); R];
            for l in 0..self.layers {
                // The layers' rows are 30 streams at once (more than the hardware prefetchers
                // follow well): each fetched PREFETCH_LINES ahead. A prefetch never faults, so
                // the address past the end of x needs no check.
                _mm_prefetch::<_MM_HINT_T0>(
                    xb.wrapping_add((l * self.x_stride + c) * size + PREFETCH_LINES * 64)
                        .cast(),
                );
                // c + n <= width and layer l < layers: inside x (asserted by the caller).
                let xv = load!(l * self.x_stride + c, n, m);
                for (i, s) in acc.iter_mut().enumerate() {
                    // SAFETY: i < R and l < layers: inside a (asserted above).
                    let coef = _mm512_set1_ps(unsafe { *ap.add(i * self.layers + l) });
                    *s = _mm512_fmadd_ps(coef, xv, *s);
                }
            }
            if let Some(r) = self.rot {
                // SAFETY: c + n <= width <= the factors' length (asserted by the caller).
                let (cv, sv) = unsafe {
                    (
                        _mm512_maskz_loadu_ps(m, r.cos.as_ptr().add(c)),
                        _mm512_maskz_loadu_ps(m, r.sin.as_ptr().add(c)),
                    )
                };
                for s in acc.iter_mut() {
                    // Each pair's two values swapped: (s1, s0, s3, s2, ...).
                    let swapped = _mm512_permute_ps::<0b10_11_00_01>(*s);
                    *s = _mm512_fmadd_ps(swapped, sv, _mm512_mul_ps(*s, cv));
                }
            }
            for (i, s) in acc.iter().enumerate() {
                let dst = out.wrapping_add(i * self.out_stride + c);
                // SAFETY: row i < R, columns c..c + n inside out (caller's guarantee); a
                // streamed store is a full aligned chunk (row aligned, c a multiple of 16).
                unsafe {
                    if aligned[i] && n == 16 {
                        _mm512_stream_ps(dst, *s);
                    } else {
                        _mm512_mask_storeu_ps(dst, m, *s);
                    }
                }
            }
        }
        if self.stream {
            // Streamed stores are weakly ordered: fence them before another thread reads.
            _mm_sfence();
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
    unsafe fn avx2(&self, rows: usize, out: &mut [f32]) {
        let out = out.as_mut_ptr();
        let bf16 = matches!(self.x, KvValues::Bf16(_));
        for c in (0..self.width).step_by(16) {
            for (r0, r) in crate::even_runs(rows, MAX_ROWS_AVX2) {
                macro_rules! by_rows {
                    ($($r:literal)*) => {
                        match (r, bf16) {
                            // SAFETY: rows r0..r0 + r < rows and channels c.. lie inside A, x
                            // and out (the caller's guarantees).
                            $(($r, false) => unsafe { self.block_avx2::<$r, false>(c, r0, out) },
                              ($r, true) => unsafe { self.block_avx2::<$r, true>(c, r0, out) },)*
                            _ => unreachable!("row groups hold 1 to {MAX_ROWS_AVX2} rows"),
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
        out: *mut f32,
    ) {
        use std::arch::x86_64::*;
        assert!(self.a.len() >= (r0 + R) * self.layers);
        assert_eq!(BF16, matches!(self.x, KvValues::Bf16(_)));
        let (xb, size): (*const u8, usize) = match self.x {
            KvValues::F32(x) => (x.as_ptr().cast(), 4),
            KvValues::Bf16(x) => (x.as_ptr().cast(), 2),
        };
        let ap = self.a.as_ptr().wrapping_add(r0 * self.layers);
        let out = out.wrapping_add(r0 * self.out_stride);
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
            // SAFETY (of the reads): values at..at + n lie inside x (the caller checked the
            // rows), and only those are read.
            let (x0, x1) = if BF16 {
                let p = xb.wrapping_add(at * 2);
                let v = if n == 16 {
                    unsafe { _mm256_loadu_si256(p.cast()) }
                } else {
                    let mut tail = [0u16; 16];
                    unsafe { std::ptr::copy_nonoverlapping(p.cast::<u16>(), tail.as_mut_ptr(), n) };
                    unsafe { _mm256_loadu_si256(tail.as_ptr().cast()) }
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
            let row = out.wrapping_add(i * self.out_stride);
            let stream = self.stream && n == 16 && (row as usize).is_multiple_of(64);
            for (h, m) in [m0, m1].into_iter().enumerate() {
                let dst = row.wrapping_add(c + 8 * h);
                // SAFETY: row i < R, columns c..c + n inside out (caller's guarantee); a
                // streamed store is a full chunk, 32-byte aligned (row 64-byte aligned, c a
                // multiple of 16).
                unsafe {
                    if stream {
                        _mm256_stream_ps(dst, s[h]);
                    } else {
                        _mm256_maskstore_ps(dst, m, s[h]);
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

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

    /// Against f64 loops: every row count up to two groups, widths with a tail, with and
    /// without the rotation, streamed and not, out rows at a padded stride (left untouched
    /// between the rows), x in f32 and in bf16 (the reference reads the same values, widened),
    /// and the portable loop too.
    #[test]
    fn matches_f64_loops() {
        for bf16 in [false, true] {
            check_against_f64(bf16);
        }
    }

    fn check_against_f64(bf16: bool) {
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
            let x_stride = width + 3;
            let x: Vec<f32> = (0..layers * x_stride)
                .map(|v| (v as f32 * 0.11).cos())
                .collect();
            let bits: Vec<u16> = x.iter().map(|&v| shm_types::dtype::to_bf16(v)).collect();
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
                let want = reference(
                    &a,
                    rows,
                    layers,
                    x,
                    x_stride,
                    width,
                    with_rot.then_some((&cos[..], &sin[..])),
                );
                let rot = with_rot.then_some(PairRotation {
                    cos: &cos,
                    sin: &sin,
                });
                // out rows 16 apart past the width, so that streamed rows can be aligned.
                let out_stride = width.next_multiple_of(16) + 16;
                let variants = crate::kernels::Variant::available_all();
                for (variant, stream) in variants.flat_map(|v| [(v, false), (v, true)]) {
                    // Rows start on 64-byte boundaries, so that the streamed stores run.
                    let mut buf = vec![7.0f32; rows * out_stride + 32 + 16];
                    let off = buf.as_ptr().align_offset(64).min(15);
                    let out = &mut buf[off..off + rows * out_stride + 32];
                    #[rustfmt::skip]
                    mix_rows_on(variant, &a, rows, layers, xv, x_stride, width, rot, out, out_stride, stream);
                    for i in 0..rows {
                        for c in 0..out_stride {
                            let o = out[i * out_stride + c];
                            if c < width {
                                let e = want[i * width + c];
                                assert!(
                                    (f64::from(o) - e).abs() <= 1e-5 * (layers as f64).sqrt(),
                                    "{variant} bf16 {bf16} stream {stream} rot {with_rot} {rows}x{layers}x{width} [{i}, {c}]: {o} vs {e}"
                                );
                            } else {
                                assert_eq!(
                                    o, 7.0,
                                    "{variant} stream {stream}: wrote past the row at [{i}, {c}]"
                                );
                            }
                        }
                    }
                    assert!(out[rows * out_stride..].iter().all(|&v| v == 7.0));
                }
            }
        }
    }
}
