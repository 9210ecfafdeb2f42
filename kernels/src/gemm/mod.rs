//! `out [rows, out_dim] = x [rows, in_dim] · Wᵀ + b` for the skinny products of the hub and the
//! heads (rows = tokens: 98 in the hub, 32 in the action head), with W packed once at load time.
//!
//! Why not faer for these: with the 98 rows as faer's M dimension its 96-row micro-kernel leaves a
//! 2-row tail that runs a 16-row kernel (perf on the paper block: 16 % of the time for 2 % of the
//! rows), and its fast destination is column-major, so a transpose pass follows every product.
//! Here rows are the broadcast side instead: the AVX-512 micro-kernel keeps 14 rows × 32 output
//! features in 28 accumulators, rows are split evenly into blocks of at most 14 (98 = 7 × 14,
//! 32 = 11 + 11 + 10), and results are stored row-major, bias included, with no transpose.
//!
//! Layout of a [`PackedWeight`]: 32-feature panels (panel `p` holds features `32p..32p+32`,
//! zero-padded past `out_dim`) cut along `in_dim` into chunks of [`K_CHUNK`]; one chunk of one
//! panel is `[kc, 32]` contiguous (64 KiB, so it stays in L2 while every row block reuses it), the
//! panels of one chunk follow each other, then the next chunk's: 64-byte aligned, and read as one
//! stream by each thread.
//!
//! With AVX2 + FMA and no AVX-512 (AMD Zen 1 to 3, many laptops) a 6-row × 16-feature
//! micro-kernel ([`Tile::avx2`], BLIS's AVX2 shape) computes the same sums over the same layout,
//! each 32-feature panel in two halves; elsewhere a portable loop does.
//!
//! The files: this one the layout, the entry points, the split over threads and `Tile::run`,
//! which picks the micro-kernel; `avx512.rs`, `avx2.rs` and `portable.rs` the micro-kernels.

use faer::Par;
use rayon::prelude::*;

mod portable;

#[cfg(target_arch = "x86_64")]
mod avx2;
#[cfg(target_arch = "x86_64")]
mod avx512;

/// Output features per panel (two AVX-512 registers of f32).
pub const PANEL: usize = 32;
/// Most rows one micro-kernel call handles (2 × 14 accumulators + 2 weight registers + 1
/// broadcast fit the 32 vector registers).
const MAX_ROWS: usize = 14;
/// Most rows one AVX2 micro-kernel call handles (2 × 6 accumulators + 2 weight registers + 1
/// broadcast fit the 16 ymm registers).
const AVX2_ROWS: usize = 6;
/// `in_dim` chunk: one chunk of a panel is 512 × 32 × 4 B = 64 KiB.
const K_CHUNK: usize = 512;
/// Products below this many FLOPs run on the calling thread (a parallel split costs more).
const PARALLEL_MIN_FLOPS: f64 = 4.0e6;

/// W `[out_dim, in_dim]` (PyTorch's layout) re-laid as 32-feature panels for [`matmul_packed`].
#[derive(Debug, Clone)]
pub struct PackedWeight {
    /// The panels, from a 64-byte boundary on (and on huge pages where granted).
    buf: crate::simd::HugePageBuf,
    in_dim: usize,
    out_dim: usize,
}

impl PackedWeight {
    /// Packs a row-major `w [out_dim, in_dim]`.
    pub fn pack(w: &[f32], out_dim: usize, in_dim: usize) -> Self {
        assert_eq!(
            w.len(),
            out_dim * in_dim,
            "weight is not [{out_dim}, {in_dim}]"
        );
        let mut packed = Self::zeroed(in_dim, out_dim);
        for k0 in (0..in_dim).step_by(K_CHUNK) {
            let kc = K_CHUNK.min(in_dim - k0);
            for p in 0..out_dim.div_ceil(PANEL) {
                let chunk = packed.chunk_mut(k0, p);
                for j in 0..PANEL.min(out_dim - p * PANEL) {
                    let row = &w[(p * PANEL + j) * in_dim + k0..(p * PANEL + j) * in_dim + k0 + kc];
                    for (kk, &v) in row.iter().enumerate() {
                        chunk[kk * PANEL + j] = v;
                    }
                }
            }
        }
        packed
    }

    /// All zeros.
    fn zeroed(in_dim: usize, out_dim: usize) -> Self {
        Self {
            buf: crate::simd::HugePageBuf::zeros(out_dim.div_ceil(PANEL) * in_dim * PANEL),
            in_dim,
            out_dim,
        }
    }

    /// W = 0 `[out_dim, in_dim]`, to be filled by [`PackedWeight::set_row`] and
    /// [`PackedWeight::set_col`] (a matrix that changes at run time: attention's keys and values).
    pub fn zeros(out_dim: usize, in_dim: usize) -> Self {
        Self::zeroed(in_dim, out_dim)
    }

    /// `W[o, :] = row` (`in_dim` values).
    pub fn set_row(&mut self, o: usize, row: &[f32]) {
        assert!(
            o < self.out_dim && row.len() == self.in_dim,
            "set_row {o} of {} values in a [{}, {}] weight",
            row.len(),
            self.out_dim,
            self.in_dim
        );
        self.set_rows(o, 1, row, self.in_dim);
    }

    /// `W[first + r, :] = src[r·stride..r·stride + in_dim]` for `r < rows`, written panel row by
    /// panel row (each write run contiguous, the reads strided: a head's 32 keys of the step,
    /// rewritten in place).
    pub fn set_rows(&mut self, first: usize, rows: usize, src: &[f32], stride: usize) {
        let k = self.in_dim;
        assert!(
            first + rows <= self.out_dim
                && (rows == 0 || (stride >= k && src.len() >= (rows - 1) * stride + k)),
            "set_rows {first}..{} of a [{}, {k}] weight from {} values at stride {stride}",
            first + rows,
            self.out_dim,
            src.len()
        );
        for k0 in (0..k).step_by(K_CHUNK) {
            let kc = K_CHUNK.min(k - k0);
            let mut o = first;
            while o < first + rows {
                let p = o / PANEL;
                let end = ((p + 1) * PANEL).min(first + rows);
                let chunk = self.chunk_mut(k0, p);
                for kk in 0..kc {
                    let line = &mut chunk[kk * PANEL..(kk + 1) * PANEL];
                    for oo in o..end {
                        line[oo % PANEL] = src[(oo - first) * stride + k0 + kk];
                    }
                }
                o = end;
            }
        }
    }

    /// `W[:, i] = col` (`out_dim` values): one contiguous run of 32 per panel.
    pub fn set_col(&mut self, i: usize, col: &[f32]) {
        assert!(
            i < self.in_dim && col.len() == self.out_dim,
            "set_col {i} of {} values in a [{}, {}] weight",
            col.len(),
            self.out_dim,
            self.in_dim
        );
        let k0 = i / K_CHUNK * K_CHUNK;
        for (p, part) in col.chunks(PANEL).enumerate() {
            let at = (i - k0) * PANEL;
            self.chunk_mut(k0, p)[at..at + part.len()].copy_from_slice(part);
        }
    }

    pub fn in_dim(&self) -> usize {
        self.in_dim
    }

    pub fn out_dim(&self) -> usize {
        self.out_dim
    }

    /// `W[o, i]`.
    pub fn get(&self, o: usize, i: usize) -> f32 {
        assert!(o < self.out_dim && i < self.in_dim);
        let k0 = i / K_CHUNK * K_CHUNK;
        self.chunk(k0, o / PANEL)[(i - k0) * PANEL + o % PANEL]
    }

    /// W back in its `[out_dim, in_dim]` row-major layout.
    pub fn to_row_major(&self) -> Vec<f32> {
        let mut w = vec![0.0; self.out_dim * self.in_dim];
        for o in 0..self.out_dim {
            for i in 0..self.in_dim {
                w[o * self.in_dim + i] = self.get(o, i);
            }
        }
        w
    }

    /// Bytes of the weights (without the panel padding): what one product streams.
    pub fn bytes(&self) -> usize {
        self.out_dim * self.in_dim * std::mem::size_of::<f32>()
    }

    /// The `[kc, PANEL]` values of panel `p` for `in_dim` steps `k0..k0 + kc` (`k0` a multiple of
    /// [`K_CHUNK`]). Chunks lie one after the other, and inside a chunk the panels do, so that a
    /// thread working through its panels chunk by chunk reads one stream (what the hardware
    /// prefetchers follow best).
    fn chunk(&self, k0: usize, p: usize) -> &[f32] {
        let (at, len) = self.chunk_span(k0, p);
        &self.buf[at..at + len]
    }

    fn chunk_mut(&mut self, k0: usize, p: usize) -> &mut [f32] {
        let (at, len) = self.chunk_span(k0, p);
        &mut self.buf[at..at + len]
    }

    fn chunk_span(&self, k0: usize, p: usize) -> (usize, usize) {
        let kc = K_CHUNK.min(self.in_dim - k0);
        let panels = self.out_dim.div_ceil(PANEL);
        ((k0 * panels + p * kc) * PANEL, kc * PANEL)
    }
}

/// `out [rows, out_dim] = x [rows, in_dim] · Wᵀ (+ b)`, spreading the panels over `par`'s threads.
pub fn matmul_packed(
    x: &[f32],
    rows: usize,
    w: &PackedWeight,
    bias: Option<&[f32]>,
    out: &mut [f32],
    par: Par,
) {
    let (k, n) = (w.in_dim, w.out_dim);
    assert!(
        x.len() >= rows * k && out.len() >= rows * n,
        "matmul_packed: x holds {} of {rows}x{k}, out {} of {rows}x{n}",
        x.len(),
        out.len()
    );
    let x = if relay_pays(rows, k) {
        XIn::Relaid(x)
    } else {
        XIn::Rows { x, stride: k }
    };
    dispatch(x, rows, w, bias, (out, n), par);
}

/// Whether [`matmul_packed`] re-lays x ([`pack_rows`]) rather than reading its rows in place:
/// only for more than three row blocks whose rows lie a multiple of 1024 floats apart (one L1 set).
/// Measured side by side (alternating runs, 2 threads, 2026-12): 98 rows at stride 3072 run 3-7 %
/// faster re-laid; 32 rows at stride 3072 or 4096 run 20 % faster in place (the re-lay runs on
/// the calling thread while the other waits, and three row blocks' rows still fit the L1's ways);
/// any stride that is not a multiple of 1024 is as fast or faster in place.
fn relay_pays(rows: usize, k: usize) -> bool {
    rows > 3 * MAX_ROWS && k.is_multiple_of(1024)
}

/// [`matmul_packed`] with x and out read and written where they lie, rows `x_stride` and
/// `out_stride` values apart (out's other columns untouched): for an x written by the caller
/// with a padded row stride (not a multiple of 1024 floats, which would put the rows of a block
/// in one L1 set), as the docking's mixed matrices are, and an out that is one head's columns of
/// a wider matrix. The re-lay of x is what costs at few panels (4 for a 128-wide head).
#[allow(clippy::too_many_arguments)]
pub fn matmul_packed_rows(
    x: &[f32],
    x_stride: usize,
    rows: usize,
    w: &PackedWeight,
    bias: Option<&[f32]>,
    out: &mut [f32],
    out_stride: usize,
    par: Par,
) {
    let (k, n) = (w.in_dim, w.out_dim);
    assert!(
        x_stride >= k && (rows == 0 || x.len() >= (rows - 1) * x_stride + k),
        "matmul_packed_rows: x holds {} values, not {rows} rows of {k} at stride {x_stride}",
        x.len()
    );
    assert!(
        out_stride >= n && (rows == 0 || out.len() >= (rows - 1) * out_stride + n),
        "matmul_packed_rows: out holds {} values, not {rows} rows of {n} at stride {out_stride}",
        out.len()
    );
    let x = XIn::Rows {
        x,
        stride: x_stride,
    };
    dispatch(x, rows, w, bias, (out, out_stride), par);
}

/// What both entries share once x and out are checked: the bias check, the empty products, and
/// the product on the best kernel.
fn dispatch(
    x: XIn<'_>,
    rows: usize,
    w: &PackedWeight,
    bias: Option<&[f32]>,
    (out, out_stride): (&mut [f32], usize),
    par: Par,
) {
    let (k, n) = (w.in_dim, w.out_dim);
    assert!(bias.is_none_or(|b| b.len() == n), "bias is not [{n}]");
    if rows == 0 || n == 0 {
        return;
    }
    if k == 0 {
        for r in 0..rows {
            let row = &mut out[r * out_stride..r * out_stride + n];
            match bias {
                Some(b) => row.copy_from_slice(b),
                None => row.fill(0.0),
            }
        }
        return;
    }
    product(
        x,
        rows,
        w,
        bias,
        (out, out_stride),
        par,
        crate::table::table().products,
    );
}

/// How the kernel reads x.
#[derive(Clone, Copy)]
enum XIn<'a> {
    /// Row-major `[rows, in_dim]`, re-laid by [`pack_rows`] before the product.
    Relaid(&'a [f32]),
    /// Read in place, rows `stride` apart.
    Rows { x: &'a [f32], stride: usize },
}

/// Which micro-kernel computes the tiles: the table's `products` family.
type Kernel = crate::table::Variant;

/// [`matmul_packed`] for `rows, in_dim, out_dim > 0` with a chosen kernel; `out` with its row
/// stride (at least `rows - 1` strides and `out_dim` values, checked by the callers).
fn product(
    x: XIn<'_>,
    rows: usize,
    w: &PackedWeight,
    bias: Option<&[f32]>,
    (out, out_stride): (&mut [f32], usize),
    par: Par,
    kernel: Kernel,
) {
    let (k, n) = (w.in_dim, w.out_dim);
    let panels = n.div_ceil(PANEL);
    let threads = crate::threads(par);
    let flops = 2.0 * (rows * k * n) as f64;
    let threads = if flops < PARALLEL_MIN_FLOPS {
        1
    } else {
        threads.min(panels)
    };
    let dst = OutPtr(out.as_mut_ptr());
    let spread = |x: XRows<'_>| {
        let run = |range: std::ops::Range<usize>| {
            // SAFETY: `out` holds `rows` rows of n values `out_stride` apart (asserted by the
            // caller) and outlives this call; each thread writes only the columns of its own
            // panels, so no two threads touch one value.
            unsafe { panels_product(x, rows, w, bias, (dst, out_stride), range, kernel) }
        };
        if threads <= 1 {
            run(0..panels);
        } else {
            let per = panels.div_ceil(threads);
            (0..threads)
                .into_par_iter()
                .for_each(|t| run(t * per..((t + 1) * per).min(panels)));
        }
    };
    match x {
        XIn::Relaid(x) => PACKED_X.with(|cell| {
            let mut xp = cell.borrow_mut();
            if xp.len() < rows * k {
                xp.resize(rows * k, 0.0);
            }
            pack_rows(&x[..rows * k], rows, k, &mut xp[..rows * k]);
            spread(XRows {
                x: &xp[..rows * k],
                stride: 0,
            });
        }),
        XIn::Rows { x, stride } => spread(XRows { x, stride }),
    }
    crate::simd::clear_upper_state();
}

thread_local! {
    /// x re-laid by [`pack_rows`], reused across calls on this thread (grown to the largest x
    /// once: no allocation per frame).
    static PACKED_X: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
}

/// The row blocks of [`panels_product`]: blocks of at most 14 rows, split evenly; yields (first
/// row, rows).
fn row_blocks(rows: usize) -> impl Iterator<Item = (usize, usize)> {
    crate::even_runs(rows, MAX_ROWS)
}

/// x `[rows, k]` re-laid block by block as `[k, r]` (a block of r rows starts at `r0 · k`), so
/// that one `in_dim` step of the kernel reads its r broadcasts from one cache line. Read in place,
/// x's rows lie `k` floats apart, which for k a multiple of 1024 puts every row of a block in one
/// L1 set (4 KiB aliasing).
fn pack_rows(x: &[f32], rows: usize, k: usize, xp: &mut [f32]) {
    for (r0, r) in row_blocks(rows) {
        let block = &mut xp[r0 * k..(r0 + r) * k];
        for i in 0..r {
            for (kk, &v) in x[(r0 + i) * k..(r0 + i + 1) * k].iter().enumerate() {
                block[kk * r + i] = v;
            }
        }
    }
}

/// x as the tiles read it: re-laid by [`pack_rows`] (`stride` 0) or rows `stride` apart.
#[derive(Clone, Copy)]
struct XRows<'a> {
    x: &'a [f32],
    stride: usize,
}

impl<'a> XRows<'a> {
    /// The x of row block (r0, r) from `in_dim` step k0 on.
    fn block(&self, r0: usize, r: usize, k: usize, k0: usize) -> &'a [f32] {
        if self.stride == 0 {
            &self.x[r0 * k + k0 * r..(r0 + r) * k]
        } else {
            &self.x[r0 * self.stride + k0..(r0 + r - 1) * self.stride + k]
        }
    }
}

/// The output pointer, shared by the threads that write disjoint columns of it.
#[derive(Clone, Copy)]
struct OutPtr(*mut f32);
// SAFETY: the threads of one `matmul_packed` write disjoint panels' columns (see its comment).
unsafe impl Send for OutPtr {}
// SAFETY: as above; the pointer itself is only copied.
unsafe impl Sync for OutPtr {}

/// Computes the panels `range` of the product into `out` (`rows × out_dim`, rows `out_stride`
/// apart).
///
/// # Safety
/// `out` must point at `rows` rows of `w.out_dim` writable values, `out_stride` apart, that no
/// other thread reads or writes in the columns of these panels during the call.
unsafe fn panels_product(
    x: XRows<'_>,
    rows: usize,
    w: &PackedWeight,
    bias: Option<&[f32]>,
    (out, out_stride): (OutPtr, usize),
    range: std::ops::Range<usize>,
    kernel: Kernel,
) {
    let (k, n) = (w.in_dim, w.out_dim);
    // k-chunks outside, panels inside: one chunk of x (rows × 512, 200 KB at 98 rows) stays in
    // L2 while every panel of this thread uses it; panel-outer order would stream all of x from
    // L3 once per panel (5.6 MB per panel for the FFN's down projection).
    let chunks = k.div_ceil(K_CHUNK);
    let order = (0..chunks).flat_map(|c| range.clone().map(move |p| (c * K_CHUNK, p)));
    let mut next_order = order.clone().skip(1);
    for (k0, p) in order {
        let cols = PANEL.min(n - p * PANEL);
        let bias = bias.map(|b| &b[p * PANEL..p * PANEL + cols]);
        let wp = w.chunk(k0, p);
        let kc = wp.len() / PANEL;
        // The chunk this thread takes next, fetched into L2 while the first row block runs: the
        // first touch of a chunk (from L3 or DRAM) is what stalls the kernel.
        let next: &[f32] = match next_order.next() {
            // No more of it than this chunk's own size: its steps are what spread the prefetches.
            Some((nk0, np)) => {
                let next = w.chunk(nk0, np);
                &next[..next.len().min(kc * PANEL)]
            }
            None => &[],
        };
        for (r0, r) in row_blocks(rows) {
            let tile = Tile {
                x: x.block(r0, r, k, k0),
                x_stride: x.stride,
                w: wp,
                kc,
                // Each row block fetches its share of the next chunk's cache lines.
                prefetch: {
                    let lines = next.len() / 16;
                    let (a, b) = (lines * r0 / rows, lines * (r0 + r) / rows);
                    &next[a * 16..b * 16]
                },
                // SAFETY: row r0 + r - 1 < rows and column p·PANEL + cols ≤ n, inside `out`.
                out: unsafe { out.0.add(r0 * out_stride + p * PANEL) },
                out_stride,
                cols,
                start: if k0 == 0 {
                    Start::Bias(bias)
                } else {
                    Start::Accumulate
                },
                kernel,
            };
            // SAFETY: the tile's rows and columns lie inside `out` (above), which the
            // caller gives this thread alone for these panels.
            unsafe { tile.run(r) };
        }
    }
}

/// Where a tile's sums start: the bias (or zero) on the first `in_dim` chunk, else what `out`
/// already holds.
#[derive(Clone, Copy)]
enum Start<'a> {
    Bias(Option<&'a [f32]>),
    Accumulate,
}

/// Up to 14 rows × one panel over one `in_dim` chunk.
struct Tile<'a> {
    /// The block's x from `in_dim` step k0 on: re-laid `[kc.., rows]` (`x_stride` 0), or
    /// `rows` rows `x_stride` apart.
    x: &'a [f32],
    x_stride: usize,
    /// The panel chunk `[kc, PANEL]`.
    w: &'a [f32],
    kc: usize,
    /// Weights to fetch into L2 meanwhile, `PANEL` values per step (empty: none).
    prefetch: &'a [f32],
    /// `out[r0, 32p]`, rows `out_stride` apart.
    out: *mut f32,
    out_stride: usize,
    /// Valid columns of this panel (32, or fewer in the last one).
    cols: usize,
    start: Start<'a>,
    kernel: Kernel,
}

impl Tile<'_> {
    /// # Safety
    /// `out` must point at `rows` rows of `cols` values, `out_stride` apart, that only this call
    /// reads and writes.
    unsafe fn run(&self, rows: usize) {
        debug_assert!((1..=MAX_ROWS).contains(&rows));
        debug_assert!(self.x.len() >= rows * self.kc);
        #[cfg(target_arch = "x86_64")]
        {
            if self.kernel == Kernel::Avx512 && self.kernel.available() {
                // SAFETY: the CPU has AVX-512F (`available` checked it just above), and the
                // caller's guarantee on `out` is the kernel's.
                unsafe {
                    if self.x_stride == 0 {
                        self.avx512_rows::<false>(rows)
                    } else {
                        self.avx512_rows::<true>(rows)
                    }
                }
                return;
            }
            if self.kernel == Kernel::Avx2 && self.kernel.available() {
                // SAFETY: the CPU has AVX2 and FMA (`available` checked it just above), and the
                // caller's guarantee on `out` is the kernel's.
                unsafe {
                    if self.x_stride == 0 {
                        self.avx2_tile::<false>(rows)
                    } else {
                        self.avx2_tile::<true>(rows)
                    }
                }
                return;
            }
        }
        // SAFETY: the caller's guarantee on `out` is the portable kernel's.
        unsafe { self.portable(rows) }
    }
}

#[cfg(test)]
mod tests;
