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

use faer::Par;
use rayon::prelude::*;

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

/// One call of [`Tile::avx2`]: the rows from `r0` of a tile of `rows` rows, the panel's
/// 16-feature `half`, and the share of the next chunk it prefetches.
#[derive(Clone, Copy)]
struct Avx2Group<'a> {
    r0: usize,
    rows: usize,
    half: usize,
    prefetch: &'a [f32],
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

    /// The tile on the AVX2 + FMA micro-kernel ([`Tile::avx2`]): its rows in even groups of at
    /// most [`AVX2_ROWS`], each group over one 16-feature half of the panel at a time; the next
    /// chunk's prefetches are shared out over the passes.
    ///
    /// # Safety
    /// As [`Tile::run`]; the CPU has AVX2 and FMA.
    #[cfg(target_arch = "x86_64")]
    unsafe fn avx2_tile<const STRIDED: bool>(&self, rows: usize) {
        let groups = rows.div_ceil(AVX2_ROWS);
        let halves = self.cols.div_ceil(16);
        let passes = groups * halves;
        let lines = self.prefetch.len() / 16;
        for (g, (r0, r)) in crate::even_runs(rows, AVX2_ROWS).enumerate() {
            for half in 0..halves {
                let pass = g * halves + half;
                let prefetch = &self.prefetch[lines * pass / passes * 16..]
                    [..(lines * (pass + 1) / passes - lines * pass / passes) * 16];
                let group = Avx2Group {
                    r0,
                    rows,
                    half,
                    prefetch,
                };
                // SAFETY: rows r0..r0 + r of the tile, one half of its panel: the caller's
                // guarantees are the kernel's; the CPU has AVX2 and FMA (the caller's).
                unsafe {
                    match r {
                        1 => self.avx2::<1, STRIDED>(group),
                        2 => self.avx2::<2, STRIDED>(group),
                        3 => self.avx2::<3, STRIDED>(group),
                        4 => self.avx2::<4, STRIDED>(group),
                        5 => self.avx2::<5, STRIDED>(group),
                        _ => self.avx2::<6, STRIDED>(group),
                    }
                }
            }
        }
    }

    /// `R` rows (from the group's `r0`) × 16 features (the group's half of the panel) over the
    /// chunk, in 2·R accumulators of 8 f32: BLIS's 6 × 16 shape for AVX2, where 12 accumulators,
    /// the two weight registers and a broadcast fit the 16 ymm registers and 12 independent FMAs
    /// a step cover two FMA pipes of 4-5 cycles' latency. `STRIDED` as in [`Tile::avx512`].
    ///
    /// # Safety
    /// The CPU must have AVX2 and FMA; `out` as [`Tile::run`]; rows `r0..r0 + R` lie in the tile.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn avx2<const R: usize, const STRIDED: bool>(&self, group: Avx2Group<'_>) {
        use std::arch::x86_64::*;
        let Avx2Group {
            r0,
            rows,
            half,
            prefetch,
        } = group;
        let c0 = half * 16;
        let valid = (self.cols - c0).min(16);
        // Lane masks of the half's two registers: only its valid columns are read or written.
        let m0 = crate::simd::lanes_below(valid);
        let m1 = crate::simd::lanes_below(valid.saturating_sub(8));
        let out = self.out.wrapping_add(r0 * self.out_stride + c0);
        let mut acc = [[_mm256_setzero_ps(); 2]; R];
        match self.start {
            Start::Bias(Some(b)) => {
                // SAFETY: `b` holds `cols` values; masked-off lanes are not read.
                let (b0, b1) = unsafe {
                    (
                        _mm256_maskload_ps(b.as_ptr().wrapping_add(c0), m0),
                        _mm256_maskload_ps(b.as_ptr().wrapping_add(c0 + 8), m1),
                    )
                };
                for a in acc.iter_mut() {
                    *a = [b0, b1];
                }
            }
            Start::Bias(None) => {}
            Start::Accumulate => {
                for (i, a) in acc.iter_mut().enumerate() {
                    let row = out.wrapping_add(i * self.out_stride);
                    // SAFETY: row r0 + i of the tile, its valid columns only (masks).
                    *a = unsafe {
                        [
                            _mm256_maskload_ps(row, m0),
                            _mm256_maskload_ps(row.wrapping_add(8), m1),
                        ]
                    };
                }
            }
        }
        let (kc, s) = (self.kc, self.x_stride);
        assert!(self.w.len() >= kc * PANEL && r0 + R <= rows);
        if STRIDED {
            assert!(self.x.len() >= (r0 + R - 1) * s + kc);
        } else {
            assert!(self.x.len() >= rows * kc);
        }
        // Row i of step kk: `xp + i·s + kk` (strided) or `xp + kk·rows + i` (re-laid).
        let xp = if STRIDED {
            self.x.as_ptr().wrapping_add(r0 * s)
        } else {
            self.x.as_ptr().wrapping_add(r0)
        };
        let wq = self.w.as_ptr().wrapping_add(c0);
        let lines = prefetch.len() / 16;
        let pp = prefetch.as_ptr();
        const U: usize = 4;
        let iters = kc / U;
        let (mut line, mut credit) = (0usize, 0usize);
        let step = |kk: usize, acc: &mut [[__m256; 2]; R]| {
            // SAFETY: step kk < kc lies inside the panel chunk, and rows below R inside x
            // (asserted above).
            unsafe {
                let w0 = _mm256_loadu_ps(wq.add(kk * PANEL));
                let w1 = _mm256_loadu_ps(wq.add(kk * PANEL + 8));
                for (i, a) in acc.iter_mut().enumerate() {
                    let xv = _mm256_broadcast_ss(&*if STRIDED {
                        xp.add(i * s + kk)
                    } else {
                        xp.add(kk * rows + i)
                    });
                    a[0] = _mm256_fmadd_ps(xv, w0, a[0]);
                    a[1] = _mm256_fmadd_ps(xv, w1, a[1]);
                }
            }
        };
        for it in 0..iters {
            // The prefetches spread evenly over the iterations, as in `Tile::avx512`.
            credit += lines;
            while credit >= iters && line < lines {
                credit -= iters;
                // SAFETY: line < lines lies inside `prefetch`; a prefetch reads nothing into
                // registers.
                unsafe { _mm_prefetch::<_MM_HINT_T1>(pp.add(line * 16).cast()) };
                line += 1;
            }
            let kk = it * U;
            step(kk, &mut acc);
            step(kk + 1, &mut acc);
            step(kk + 2, &mut acc);
            step(kk + 3, &mut acc);
        }
        for kk in iters * U..kc {
            step(kk, &mut acc);
        }
        for (i, a) in acc.iter().enumerate() {
            let row = out.wrapping_add(i * self.out_stride);
            // SAFETY: row r0 + i of the tile, its valid columns only (masks).
            unsafe {
                _mm256_maskstore_ps(row, m0, a[0]);
                _mm256_maskstore_ps(row.wrapping_add(8), m1, a[1]);
            }
        }
    }

    /// The same sums in plain loops (CPUs without AVX2, and the test of the kernels).
    ///
    /// # Safety
    /// As [`Tile::run`].
    #[inline(always)]
    unsafe fn portable(&self, rows: usize) {
        let mut acc = [[0.0f32; PANEL]; MAX_ROWS];
        for (i, a) in acc.iter_mut().enumerate().take(rows) {
            for (j, v) in a.iter_mut().enumerate().take(self.cols) {
                *v = match self.start {
                    Start::Bias(b) => b.map_or(0.0, |b| b[j]),
                    // SAFETY: inside the tile (caller's guarantee).
                    Start::Accumulate => unsafe { *self.out.add(i * self.out_stride + j) },
                };
            }
        }
        for kk in 0..self.kc {
            let wk = &self.w[kk * PANEL..(kk + 1) * PANEL];
            for (i, a) in acc.iter_mut().enumerate().take(rows) {
                let xv = if self.x_stride == 0 {
                    self.x[kk * rows + i]
                } else {
                    self.x[i * self.x_stride + kk]
                };
                for (v, &wv) in a.iter_mut().zip(wk) {
                    *v += xv * wv;
                }
            }
        }
        for (i, a) in acc.iter().enumerate().take(rows) {
            for (j, &v) in a.iter().enumerate().take(self.cols) {
                // SAFETY: inside the tile (caller's guarantee).
                unsafe { *self.out.add(i * self.out_stride + j) = v };
            }
        }
    }

    /// One monomorphized kernel per row count (its accumulators live in registers).
    ///
    /// # Safety
    /// As [`Tile::avx512`].
    #[cfg(target_arch = "x86_64")]
    unsafe fn avx512_rows<const STRIDED: bool>(&self, rows: usize) {
        // SAFETY: the caller's guarantees are the kernel's.
        unsafe {
            match rows {
                1 => self.avx512::<1, STRIDED>(),
                2 => self.avx512::<2, STRIDED>(),
                3 => self.avx512::<3, STRIDED>(),
                4 => self.avx512::<4, STRIDED>(),
                5 => self.avx512::<5, STRIDED>(),
                6 => self.avx512::<6, STRIDED>(),
                7 => self.avx512::<7, STRIDED>(),
                8 => self.avx512::<8, STRIDED>(),
                9 => self.avx512::<9, STRIDED>(),
                10 => self.avx512::<10, STRIDED>(),
                11 => self.avx512::<11, STRIDED>(),
                12 => self.avx512::<12, STRIDED>(),
                13 => self.avx512::<13, STRIDED>(),
                _ => self.avx512::<14, STRIDED>(),
            }
        }
    }

    /// `STRIDED`: x rows `x_stride` apart, else re-laid `[kc, R]`. The `in_dim` loop is unrolled
    /// four steps deep and every row is spelled out (`each_row!`), so that the accumulators stay
    /// in registers at every R (a loop over the rows inside the unrolled steps is past LLVM's
    /// unroll budget at 14 rows, which then keeps them on the stack), and the loop and prefetch
    /// bookkeeping runs once per four steps instead of every step.
    /// Measured side by side (one thread, weights in L2): 0.65-0.72 -> 0.70-0.86 of the FMA peak;
    /// a denoising step's six products 0.93-0.955x the time, the hub block's 0.92x.
    ///
    /// # Safety
    /// The CPU must have AVX-512F; `out` as [`Tile::run`].
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f")]
    unsafe fn avx512<const R: usize, const STRIDED: bool>(&self) {
        use std::arch::x86_64::*;
        /// `$m!(i)` for every row index a tile can have (those at or past R compile to nothing).
        const _: () = assert!(MAX_ROWS == 14, "each_row! spells out rows 0..14");
        macro_rules! each_row {
            ($m:ident) => {
                $m!(0);
                $m!(1);
                $m!(2);
                $m!(3);
                $m!(4);
                $m!(5);
                $m!(6);
                $m!(7);
                $m!(8);
                $m!(9);
                $m!(10);
                $m!(11);
                $m!(12);
                $m!(13);
            };
        }
        // Masks for the two 16-feature halves: only the panel's valid columns are read or
        // written, so the last panel never touches memory past `out_dim`.
        let full = |c: usize| -> __mmask16 {
            if c >= 16 {
                0xFFFF
            } else {
                ((1u32 << c) - 1) as __mmask16
            }
        };
        let m0 = full(self.cols);
        let m1 = full(self.cols.saturating_sub(16));
        let mut acc = [[_mm512_setzero_ps(); 2]; MAX_ROWS];
        match self.start {
            Start::Bias(Some(b)) => {
                // SAFETY: `b` holds `cols` values; masked-off lanes are not read.
                let (b0, b1) = unsafe {
                    (
                        _mm512_maskz_loadu_ps(m0, b.as_ptr()),
                        _mm512_maskz_loadu_ps(m1, b.as_ptr().wrapping_add(16)),
                    )
                };
                macro_rules! init {
                    ($i:literal) => {
                        if $i < R {
                            acc[$i] = [b0, b1];
                        }
                    };
                }
                each_row!(init);
            }
            Start::Bias(None) => {}
            Start::Accumulate => {
                macro_rules! load {
                    ($i:literal) => {
                        if $i < R {
                            let row = self.out.wrapping_add($i * self.out_stride);
                            // SAFETY: row i of the tile, its valid columns only (masks).
                            acc[$i] = unsafe {
                                [
                                    _mm512_maskz_loadu_ps(m0, row),
                                    _mm512_maskz_loadu_ps(m1, row.wrapping_add(16)),
                                ]
                            };
                        }
                    };
                }
                each_row!(load);
            }
        }
        let (kc, s) = (self.kc, self.x_stride);
        assert!(self.w.len() >= kc * PANEL);
        if STRIDED {
            assert!(self.x.len() >= (R - 1) * s + kc);
        } else {
            assert!(self.x.len() >= R * kc);
        }
        const U: usize = 4;
        let iters = kc / U;
        // Row i of step kk: `base[i / 3] + (i % 3)·s + kk` (strided: one moving pointer per
        // three rows, addressing them as base, base + s, base + 2s), or `base[0] + kk·R + i`.
        let xp = self.x.as_ptr();
        let mut base: [*const f32; MAX_ROWS.div_ceil(3)] =
            std::array::from_fn(|j| xp.wrapping_add(3 * j * s));
        let mut wq = self.w.as_ptr();
        let lines = self.prefetch.len() / 16;
        let pp = self.prefetch.as_ptr();
        let (mut line, mut credit) = (0usize, 0usize);
        // One `in_dim` step `u` ahead of `base` / `wq`.
        macro_rules! step {
            ($u:expr) => {{
                let u: usize = $u;
                // SAFETY: the step lies below kc, inside the panel chunk (asserted above).
                let (w0, w1) = unsafe {
                    (
                        _mm512_loadu_ps(wq.add(u * PANEL)),
                        _mm512_loadu_ps(wq.add(u * PANEL + 16)),
                    )
                };
                macro_rules! fma {
                    ($i:literal) => {
                        if $i < R {
                            // SAFETY: row i < R at a step below kc: inside `x` (asserted above).
                            let xv = _mm512_set1_ps(unsafe {
                                if STRIDED {
                                    *base[$i / 3].add(($i % 3) * s + u)
                                } else {
                                    *base[0].add(u * R + $i)
                                }
                            });
                            acc[$i][0] = _mm512_fmadd_ps(xv, w0, acc[$i][0]);
                            acc[$i][1] = _mm512_fmadd_ps(xv, w1, acc[$i][1]);
                        }
                    };
                }
                each_row!(fma);
            }};
        }
        macro_rules! advance {
            ($n:expr) => {{
                wq = wq.wrapping_add($n * PANEL);
                if STRIDED {
                    for b in base.iter_mut() {
                        *b = b.wrapping_add($n);
                    }
                } else {
                    base[0] = base[0].wrapping_add($n * R);
                }
            }};
        }
        for _ in 0..iters {
            // The prefetches spread evenly over the iterations (Bresenham): a burst of them
            // would hold the line-fill buffers that the weight loads need.
            credit += lines;
            while credit >= iters && line < lines {
                credit -= iters;
                // SAFETY: line < lines, so the address lies inside `prefetch`; a prefetch
                // reads nothing into registers.
                unsafe { _mm_prefetch::<_MM_HINT_T1>(pp.add(line * 16).cast()) };
                line += 1;
            }
            step!(0);
            step!(1);
            step!(2);
            step!(3);
            advance!(U);
        }
        for _ in iters * U..kc {
            step!(0);
            advance!(1);
        }
        macro_rules! store {
            ($i:literal) => {
                if $i < R {
                    let row = self.out.wrapping_add($i * self.out_stride);
                    // SAFETY: row i of the tile, its valid columns only (masks).
                    unsafe {
                        _mm512_mask_storeu_ps(row, m0, acc[$i][0]);
                        _mm512_mask_storeu_ps(row.wrapping_add(16), m1, acc[$i][1]);
                    }
                }
            };
        }
        each_row!(store);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn reference(x: &[f32], rows: usize, w: &[f32], n: usize, _k: usize, b: &[f32]) -> Vec<f64> {
        use crate::reference::{f64s, linear};
        linear(&f64s(x), rows, &f64s(w), &f64s(b), n)
    }

    /// Filled row by row or column by column, a zero weight equals the packed matrix.
    #[test]
    fn set_row_set_rows_and_set_col_fill_the_packed_layout() {
        for &(n, k) in &[(1, 1), (33, 5), (130, 128), (128, 130), (40, 1100)] {
            let w: Vec<f32> = (0..n * k).map(|v| (v as f32 * 0.7).sin()).collect();
            let mut by_rows = PackedWeight::zeros(n, k);
            for o in 0..n {
                by_rows.set_row(o, &w[o * k..(o + 1) * k]);
            }
            // In two blocks of rows read from a padded source (the second starting mid-panel).
            let mut by_blocks = PackedWeight::zeros(n, k);
            let stride = k + 3;
            let mut src = vec![f32::NAN; n * stride];
            for o in 0..n {
                src[o * stride..o * stride + k].copy_from_slice(&w[o * k..(o + 1) * k]);
            }
            let half = n / 2 + 1;
            by_blocks.set_rows(0, half.min(n), &src, stride);
            by_blocks.set_rows(
                half.min(n),
                n - half.min(n),
                &src[half.min(n) * stride..],
                stride,
            );
            let mut by_cols = PackedWeight::zeros(n, k);
            for i in 0..k {
                let col: Vec<f32> = (0..n).map(|o| w[o * k + i]).collect();
                by_cols.set_col(i, &col);
            }
            // The panels as laid out, padding included (each buffer has its own alignment).
            let panels = |p: &PackedWeight| p.buf.to_vec();
            let packed = PackedWeight::pack(&w, n, k);
            assert_eq!(panels(&by_rows), panels(&packed), "{n}x{k} by rows");
            assert_eq!(panels(&by_cols), panels(&packed), "{n}x{k} by columns");
            assert_eq!(
                panels(&by_blocks),
                panels(&packed),
                "{n}x{k} by blocks of rows"
            );
        }
    }

    /// Every row-block size, partial panels, `in_dim` past one chunk, and both thread counts.
    #[test]
    fn matches_plain_loops_f64() {
        let _ = rayon::ThreadPoolBuilder::new()
            .num_threads(2)
            .build_global();
        // Every row-block size (each its own kernel) at k = 4·2 + 1 (unrolled steps and one
        // left over), then the shapes that split rows, panels and `in_dim` chunks.
        let every_block = (1..=MAX_ROWS).map(|rows| (rows, 9, 40));
        for (rows, k, n) in every_block.chain([
            (1, 3, 1),
            (5, 7, 3),
            (14, 16, 32),
            (15, 33, 47),
            (29, 600, 70),
            (98, 64, 96),
            (32, 1100, 130),
            (3, 0, 5),
        ]) {
            let x: Vec<f32> = (0..rows * k).map(|v| (v as f32 * 0.37).sin()).collect();
            let w: Vec<f32> = (0..n * k).map(|v| (v as f32 * 0.11).cos()).collect();
            let b: Vec<f32> = (0..n).map(|c| c as f32 * 0.25 - 1.0).collect();
            let want = reference(&x, rows, &w, n, k, &b);
            let packed = PackedWeight::pack(&w, n, k);
            assert_eq!(packed.to_row_major(), w);
            assert_eq!(packed.clone().to_row_major(), w);
            for (par, kernel) in [Par::Seq, Par::rayon(2)]
                .into_iter()
                .flat_map(|p| Kernel::available_all().map(move |k| (p, k)))
            {
                // x re-laid, and x read in place at a padded stride whose padding is NaN
                // (a read of it would show in every sum).
                let stride = k + 5;
                let mut strided = vec![f32::NAN; rows * stride];
                for r in 0..rows {
                    strided[r * stride..r * stride + k].copy_from_slice(&x[r * k..(r + 1) * k]);
                }
                for layout in ["relaid", "rows"] {
                    let mut out = vec![f32::NAN; rows * n];
                    let xin = match layout {
                        "relaid" => XIn::Relaid(&x),
                        _ => XIn::Rows {
                            x: &strided,
                            stride,
                        },
                    };
                    if k == 0 {
                        matmul_packed(&x, rows, &packed, Some(&b), &mut out, par);
                    } else {
                        product(xin, rows, &packed, Some(&b), (&mut out, n), par, kernel);
                    }
                    let scale = (k as f64).sqrt().max(1.0);
                    for (i, (&o, &e)) in out.iter().zip(&want).enumerate() {
                        let err = (f64::from(o) - e).abs();
                        assert!(
                            err <= 1e-5 * scale,
                            "{kernel:?} {layout} {rows}x{k}x{n} at {i}: {o} vs {e} (err {err:e})"
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn without_bias_and_leaves_the_rest_of_out_alone() {
        let (rows, k, n) = (3, 40, 20);
        let x: Vec<f32> = (0..rows * k).map(|v| v as f32 * 0.01).collect();
        let w: Vec<f32> = (0..n * k).map(|v| (v % 7) as f32 - 3.0).collect();
        let packed = PackedWeight::pack(&w, n, k);
        let mut out = vec![7.0; rows * n + 5];
        matmul_packed(&x, rows, &packed, None, &mut out, Par::Seq);
        let want = reference(&x, rows, &w, n, k, &vec![0.0; n]);
        for (o, e) in out.iter().zip(&want) {
            assert!((f64::from(*o) - e).abs() < 1e-4);
        }
        assert!(out[rows * n..].iter().all(|&v| v == 7.0));
        // The same through the in-place entry: x rows 3 values further apart, out rows 4
        // (the 4 columns between them, and what follows the last row, untouched).
        let (xs, os) = (k + 3, n + 4);
        let mut strided = vec![0.0; (rows - 1) * xs + k];
        for r in 0..rows {
            strided[r * xs..r * xs + k].copy_from_slice(&x[r * k..(r + 1) * k]);
        }
        let mut out2 = vec![7.0; rows * os + 5];
        matmul_packed_rows(&strided, xs, rows, &packed, None, &mut out2, os, Par::Seq);
        for r in 0..rows {
            assert_eq!(out2[r * os..r * os + n], out[r * n..(r + 1) * n]);
            assert!(out2[r * os + n..(r + 1) * os].iter().all(|&v| v == 7.0));
        }
        assert!(out2[rows * os..].iter().all(|&v| v == 7.0));
    }
}
