//! bf16 products on W as a file holds it: `[out_dim, in_dim]` row-major bf16 bits, read where
//! they lie (a memory-mapped checkpoint's page cache), never copied or packed. For weights that
//! must stay shared memory rather than private: the text encoder's 11 GB beside the hub.
//!
//! `out[r, o] = Σ_i bf16(x[r, i]) · W[o, i] (+ b[o])`, the sums in f32: the rounding of x and the
//! precision of the sums are those of the packed products ([`super::matmul_bf16`]); only their
//! order differs. Each thread takes a run of output features; for each pair of them it walks
//! every block of up to four rows, so the pair's two rows of W (2 × 2 bytes × in_dim, 16 KiB at
//! in_dim 4096) stay in L1 while x (pre-rounded once a call) streams from L2: W is read from
//! memory once a product.

use super::to_bf16;
use crate::table::Bf16Variant;
use faer::Par;
use rayon::prelude::*;
use std::sync::Arc;

/// Where a weight's bf16 bits lie: a checkpoint's memory map (or, in tests, a vector).
pub trait Bf16Bits: Send + Sync + std::fmt::Debug {
    /// The bits, `[out_dim, in_dim]` row-major.
    fn bits(&self) -> &[u16];
}

impl Bf16Bits for Vec<u16> {
    fn bits(&self) -> &[u16] {
        self
    }
}

/// W `[out_dim, in_dim]` as bf16 bits in place.
#[derive(Debug, Clone)]
pub struct Bf16Rows {
    bits: Arc<dyn Bf16Bits>,
    out_dim: usize,
    in_dim: usize,
}

impl Bf16Rows {
    /// `None` when `bits` does not hold `out_dim × in_dim` values.
    pub fn new(bits: Arc<dyn Bf16Bits>, out_dim: usize, in_dim: usize) -> Option<Self> {
        (bits.bits().len() == out_dim * in_dim).then_some(Self {
            bits,
            out_dim,
            in_dim,
        })
    }

    pub fn out_dim(&self) -> usize {
        self.out_dim
    }

    pub fn in_dim(&self) -> usize {
        self.in_dim
    }

    pub fn bits(&self) -> &[u16] {
        self.bits.bits()
    }

    /// `W[o, i]`.
    pub fn get(&self, o: usize, i: usize) -> f32 {
        super::from_bf16(self.bits()[o * self.in_dim + i])
    }

    /// Bytes one product streams.
    pub fn bytes(&self) -> usize {
        self.out_dim * self.in_dim * 2
    }
}

/// Rows of x a register block holds.
const ROWS: usize = 4;
/// Output features a thread's task takes at least (each a row of W).
const MIN_TASK: usize = 16;

thread_local! {
    /// x rounded to bf16 and widened back, `[rows, in_dim]`: grown once to the largest product.
    static ROUNDED: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
}

/// `out [rows, out_dim] = x [rows, in_dim] · Wᵀ (+ b)` on the table's bf16 variant; x rows
/// `x_stride` apart, out rows `out_stride` apart (out's other columns untouched).
#[allow(clippy::too_many_arguments)]
pub fn matmul_bf16_rows(
    x: &[f32],
    x_stride: usize,
    rows: usize,
    w: &Bf16Rows,
    bias: Option<&[f32]>,
    out: &mut [f32],
    out_stride: usize,
    par: Par,
) {
    let variant = crate::table::table().products_bf16;
    #[rustfmt::skip]
    matmul_bf16_rows_on(variant, x, x_stride, rows, w, bias, out, out_stride, par);
}

/// A pointer to `out` that the tasks share: each writes only its own output columns.
#[derive(Clone, Copy)]
struct OutPtr(*mut f32);
// SAFETY: the tasks write disjoint columns of `out` (their own runs of output features), and
// `matmul_bf16_rows_on` waits for every task before `out`'s borrow ends.
unsafe impl Send for OutPtr {}
// SAFETY: as above; no task reads what another writes.
unsafe impl Sync for OutPtr {}

impl OutPtr {
    /// Writes `v` at `at`.
    ///
    /// # Safety
    /// `at` lies inside `out`, and no other task writes it.
    unsafe fn write(self, at: usize, v: f32) {
        // SAFETY: as the caller guarantees.
        unsafe { *self.0.add(at) = v }
    }
}

/// [`matmul_bf16_rows`] on one variant (the portable loop where the CPU lacks it). The AVX2 body
/// serves the AVX512-BF16 and AMX variants too: a dot product along rows of W has no tile form.
#[allow(clippy::too_many_arguments)]
pub fn matmul_bf16_rows_on(
    variant: Bf16Variant,
    x: &[f32],
    x_stride: usize,
    rows: usize,
    w: &Bf16Rows,
    bias: Option<&[f32]>,
    out: &mut [f32],
    out_stride: usize,
    par: Par,
) {
    let (k, n) = (w.in_dim, w.out_dim);
    if rows == 0 || n == 0 {
        return;
    }
    assert!(x_stride >= k && x.len() >= (rows - 1) * x_stride + k);
    assert!(out_stride >= n && out.len() >= (rows - 1) * out_stride + n);
    assert!(bias.is_none_or(|b| b.len() == n));
    let simd = variant != Bf16Variant::Portable && variant.available();
    ROUNDED.with(|cell| {
        let mut rounded = cell.borrow_mut();
        if rounded.len() < rows * k {
            rounded.resize(rows * k, 0.0);
        }
        for r in 0..rows {
            let (src, dst) = (
                &x[r * x_stride..r * x_stride + k],
                &mut rounded[r * k..][..k],
            );
            for (d, &s) in dst.iter_mut().zip(src) {
                *d = super::from_bf16(to_bf16(s));
            }
        }
        let xr = &rounded[..rows * k];
        let ptr = OutPtr(out.as_mut_ptr());
        let task = |(first, len): (usize, usize)| {
            // SAFETY: `ptr` covers `out`, whose rows hold columns 0..n at `out_stride` apart (the
            // asserts above); this task writes columns first..first+len only.
            let store = |r: usize, o: usize, v: f32| unsafe {
                ptr.write(r * out_stride + o, v + bias.map_or(0.0, |b| b[o]));
            };
            features(simd, xr, rows, k, w.bits(), first, len, store);
        };
        let threads = match par {
            Par::Seq => 1,
            Par::Rayon(t) => t.get(),
        };
        let runs = threads.min(n.div_ceil(MIN_TASK)).max(1);
        if runs == 1 {
            task((0, n));
        } else {
            let parts: Vec<(usize, usize)> = crate::par::even_runs(n, n.div_ceil(runs)).collect();
            parts.into_par_iter().for_each(task);
        }
    });
}

/// Output features `first..first + len` of every row: pairs of them, then the last one alone.
#[allow(clippy::too_many_arguments)]
fn features(
    simd: bool,
    x: &[f32],
    rows: usize,
    k: usize,
    w: &[u16],
    first: usize,
    len: usize,
    store: impl Fn(usize, usize, f32),
) {
    let mut o = first;
    while o < first + len {
        let pair = usize::from(o + 1 < first + len) + 1;
        let mut r0 = 0;
        while r0 < rows {
            let rs = (rows - r0).min(ROWS);
            let mut acc = [[0.0f32; 2]; ROWS];
            let xs = &x[r0 * k..(r0 + rs) * k];
            let w0 = &w[o * k..(o + 1) * k];
            let w1 = &w[(o + pair - 1) * k..(o + pair) * k];
            #[cfg(target_arch = "x86_64")]
            if simd {
                // SAFETY: `simd` is set only where the CPU has AVX2 and FMA.
                unsafe { dots_avx2(xs, rs, k, w0, w1, &mut acc) };
            } else {
                dots_portable(xs, rs, k, w0, w1, &mut acc);
            }
            #[cfg(not(target_arch = "x86_64"))]
            {
                let _ = simd;
                dots_portable(xs, rs, k, w0, w1, &mut acc);
            }
            for (r, a) in acc.iter().enumerate().take(rs) {
                store(r0 + r, o, a[0]);
                if pair == 2 {
                    store(r0 + r, o + 1, a[1]);
                }
            }
            r0 += rs;
        }
        o += pair;
    }
}

/// `acc[r] = (x_r · w0, x_r · w1)` for the `rs` rows of `x` (`k` values a row).
fn dots_portable(x: &[f32], rs: usize, k: usize, w0: &[u16], w1: &[u16], acc: &mut [[f32; 2]]) {
    for (r, a) in acc.iter_mut().enumerate().take(rs) {
        let xr = &x[r * k..(r + 1) * k];
        for i in 0..k {
            a[0] += xr[i] * super::from_bf16(w0[i]);
            a[1] += xr[i] * super::from_bf16(w1[i]);
        }
    }
}

/// Eight bf16 at `p` widened exactly to f32 (zero-extended, shifted into the top half).
///
/// # Safety
/// The CPU has AVX2; 8 values lie at `p`.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
unsafe fn widen8(p: *const u16) -> std::arch::x86_64::__m256 {
    use std::arch::x86_64::*;
    // SAFETY: as the caller guarantees.
    unsafe {
        let h = _mm_loadu_si128(p.cast());
        _mm256_castsi256_ps(_mm256_slli_epi32::<16>(_mm256_cvtepu16_epi32(h)))
    }
}

/// The sum of the eight lanes of `v`.
///
/// # Safety
/// The CPU has AVX.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
unsafe fn hsum8(v: std::arch::x86_64::__m256) -> f32 {
    use std::arch::x86_64::*;
    // SAFETY: as the caller guarantees.
    unsafe {
        let q = _mm_add_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps::<1>(v));
        let q = _mm_add_ps(q, _mm_movehl_ps(q, q));
        _mm_cvtss_f32(_mm_add_ss(q, _mm_shuffle_ps::<1>(q, q)))
    }
}

/// [`dots_portable`] with AVX2 + FMA: eight steps of `in_dim` a register, the rest one by one.
///
/// # Safety
/// The CPU has AVX2 and FMA; `x` holds `rs` rows of `k`, `w0` and `w1` hold `k` values each.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn dots_avx2(x: &[f32], rs: usize, k: usize, w0: &[u16], w1: &[u16], acc: &mut [[f32; 2]]) {
    use std::arch::x86_64::*;
    debug_assert!(x.len() >= rs * k && w0.len() >= k && w1.len() >= k && rs <= ROWS);
    let mut sums = [[_mm256_setzero_ps(); 2]; ROWS];
    let body = k / 8 * 8;
    let mut i = 0;
    while i < body {
        // SAFETY: i + 8 <= k, so 8 values lie at w0[i], w1[i] and every row's x[r·k + i].
        unsafe {
            let (a, b) = (widen8(w0.as_ptr().add(i)), widen8(w1.as_ptr().add(i)));
            for (r, s) in sums.iter_mut().enumerate().take(rs) {
                let xv = _mm256_loadu_ps(x.as_ptr().add(r * k + i));
                s[0] = _mm256_fmadd_ps(xv, a, s[0]);
                s[1] = _mm256_fmadd_ps(xv, b, s[1]);
            }
        }
        i += 8;
    }
    for r in 0..rs {
        // SAFETY: the CPU has AVX (the caller's guarantee).
        let (mut a0, mut a1) = unsafe { (hsum8(sums[r][0]), hsum8(sums[r][1])) };
        for j in body..k {
            let xv = x[r * k + j];
            a0 += xv * super::from_bf16(w0[j]);
            a1 += xv * super::from_bf16(w1[j]);
        }
        acc[r] = [a0, a1];
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every variant against an f64 loop over x rounded to bf16 (as the product rounds it):
    /// row counts 1 to 9 (register blocks of 4 and their remainders), odd dims (tails of the
    /// 8-wide steps, an odd feature left alone), strided input and output, bias, 1 and 3 threads.
    #[test]
    fn in_place_bf16_products_match_the_f64_loop() {
        for v in Bf16Variant::tested("in-place bf16 products") {
            for (rows, k, n) in [
                (1, 8, 1),
                (3, 13, 5),
                (4, 64, 16),
                (5, 37, 33),
                (9, 130, 47),
            ] {
                let w: Vec<u16> = (0..n * k)
                    .map(|i| to_bf16(((i * 7919 % 101) as f32 - 50.0) / 37.0))
                    .collect();
                let (xs, os) = (k + 3, n + 2);
                let x: Vec<f32> = (0..rows * xs)
                    .map(|i| ((i * 104_729 % 89) as f32 - 44.0) / 23.0)
                    .collect();
                let bias: Vec<f32> = (0..n).map(|o| o as f32 * 0.25 - 1.0).collect();
                let wr = Bf16Rows::new(Arc::new(w.clone()), n, k).unwrap();
                for threads in [1, 3] {
                    let mut out = vec![f32::NAN; rows * os];
                    let par = crate::par(threads);
                    matmul_bf16_rows_on(v, &x, xs, rows, &wr, Some(&bias), &mut out, os, par);
                    for r in 0..rows {
                        for o in 0..n {
                            let want: f64 = (0..k)
                                .map(|i| {
                                    let xv = super::super::from_bf16(to_bf16(x[r * xs + i]));
                                    f64::from(xv) * f64::from(super::super::from_bf16(w[o * k + i]))
                                })
                                .sum::<f64>()
                                + f64::from(bias[o]);
                            let got = f64::from(out[r * os + o]);
                            assert!(
                                (got - want).abs() <= 1e-4 * (1.0 + want.abs()),
                                "{v}: rows {rows} k {k} n {n} threads {threads}: [{r}, {o}] {got} vs {want}"
                            );
                        }
                        // The columns past out_dim are untouched.
                        assert!(out[r * os + n..r * os + os].iter().all(|v| v.is_nan()));
                    }
                }
            }
        }
        assert!(Bf16Rows::new(Arc::new(vec![0u16; 5]), 2, 3).is_none());
    }
}
