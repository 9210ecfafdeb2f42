//! The Wan2.2 VAE encoder on one conditioning frame (docs/design.md §5.6): RGB8 `[H, W, 3]` → the
//! normalized latent `[z_dim, 1, H/16, W/16]` that the DiT of §5.1 consumes.
//!
//! Activations are channels-last (`[pixels, channels]`, row-major): RMS_norm is then a
//! contiguous reduction per pixel, and every convolution is one GEMM — im2col rows of
//! `(ky, kx, c)` times the kernel permuted once at load to the same order — into buffers sized
//! at load for the configured frame size. Nothing is allocated per frame.
//!
//! Upstream: Wan2.2's `Encoder3d.forward` and `WanVAE_.encode` (`wan/modules/vae2_2.py`) on a
//! single frame (the first chunk of a video, so the temporal `time_conv`s are never reached).

use checkpoint::{Init, WeightError, WeightSource};
use kernels::act::silu_inplace;
use kernels::product::matmul_xwt;
use kernels::Par;
pub use model_config::vae::Config;
use rayon::prelude::*;

/// Wan2.2's per-channel latent statistics (docs/design.md §10), used unless the weights file has
/// `latents_mean` / `latents_std`.
pub const LATENT_MEAN: [f32; 48] = [
    -0.2289, -0.0052, -0.1323, -0.2339, -0.2799, 0.0174, 0.1838, 0.1557, -0.1382, 0.0542, 0.2813,
    0.0891, 0.1570, -0.0098, 0.0375, -0.1825, -0.2246, -0.1207, -0.0698, 0.5109, 0.2665, -0.2108,
    -0.2158, 0.2502, -0.2055, -0.0322, 0.1109, 0.1567, -0.0729, 0.0899, -0.2799, -0.1230, -0.0313,
    -0.1649, 0.0117, 0.0723, -0.2839, -0.2083, -0.0520, 0.3748, 0.0152, 0.1957, 0.1433, -0.2944,
    0.3573, -0.0548, -0.1681, -0.0667,
];
pub const LATENT_STD: [f32; 48] = [
    0.4765, 1.0364, 0.4514, 1.1677, 0.5313, 0.4990, 0.4818, 0.5013, 0.8158, 1.0344, 0.5894, 1.0901,
    0.6885, 0.6165, 0.8454, 0.4978, 0.5759, 0.3523, 0.7135, 0.6804, 0.5833, 1.4146, 0.8986, 0.5659,
    0.7069, 0.5338, 0.4889, 0.4917, 0.4069, 0.4999, 0.6866, 0.4093, 0.5709, 0.6065, 0.6415, 0.4944,
    0.5726, 1.2042, 0.5458, 1.6887, 0.3971, 1.0600, 0.3943, 0.5537, 0.5444, 0.4089, 0.7468, 0.7744,
];

/// `RMS_norm(x) = x / max(‖x‖₂, 1e-12) · sqrt(C) · γ`, per pixel of `[pixels, C]`.
pub fn rms_norm_channels(x: &[f32], out: &mut [f32], gamma: &[f32]) {
    let c = gamma.len();
    let scale = (c as f32).sqrt();
    // Pixels in runs of at least 256: a pixel's few channels are far too little work for a task.
    out.par_chunks_mut(c)
        .zip(x.par_chunks(c))
        .with_min_len(256)
        .for_each(|(o, xi)| {
            let norm = xi.iter().map(|v| v * v).sum::<f32>().sqrt().max(1e-12);
            let s = scale / norm;
            for ((o, &v), &g) in o.iter_mut().zip(xi).zip(gamma) {
                *o = v * s * g;
            }
        });
}

/// `x = rgb / 127.5 − 1`, patchified by 2: channel `c·4 + r·2 + q` of pixel (i, j) holds pixel
/// (2i + q, 2j + r) of channel c (q the row offset, r the column offset). `rgb` is `[H, W, 3]`;
/// `out` is `[(H/2)·(W/2), 12]`.
pub fn patchify_rgb(rgb: &[u8], h: usize, w: usize, out: &mut [f32]) {
    patchify_with(h, w, out, |c, y, x| {
        rgb[(y * w + x) * 3 + c] as f32 / 127.5 - 1.0
    });
}

/// Patchify by 2 (as [`patchify_rgb`]) from any source of `x[c][y][x]` in [−1, 1].
pub fn patchify_with(
    h: usize,
    w: usize,
    out: &mut [f32],
    pixel: impl Fn(usize, usize, usize) -> f32,
) {
    let (ho, wo) = (h / 2, w / 2);
    for i in 0..ho {
        for j in 0..wo {
            let o = &mut out[(i * wo + j) * 12..][..12];
            for c in 0..3 {
                for r in 0..2 {
                    for q in 0..2 {
                        o[c * 4 + r * 2 + q] = pixel(c, 2 * i + q, 2 * j + r);
                    }
                }
            }
        }
    }
}

/// The average shortcut of a stage: pixel-unshuffle `x [h·w, c]` by `fs`, with a zero frame
/// before the frame when `ft = 2`; the `c·ft·fs²` channels, ordered (c, t, row offset, col offset),
/// averaged in consecutive groups of `c·ft·fs² / out_c`, added to `acc [(h/fs)·(w/fs), out_c]`.
#[allow(clippy::too_many_arguments)]
pub fn add_avg_shortcut(
    x: &[f32],
    h: usize,
    w: usize,
    c: usize,
    fs: usize,
    ft: usize,
    out_c: usize,
    acc: &mut [f32],
) {
    debug_assert_eq!(x.len(), h * w * c, "x is [h·w, c]");
    let wo = w / fs;
    let total = c * ft * fs * fs;
    let group = total / out_c;
    let inv = 1.0 / group as f32;
    acc.par_chunks_mut(out_c)
        .enumerate()
        .with_min_len(256)
        .for_each(|(p, a)| {
            let (i, j) = (p / wo, p % wo);
            for (g, slot) in a.iter_mut().enumerate() {
                let mut sum = 0.0f32;
                for k in g * group..(g + 1) * group {
                    let col = k % fs;
                    let row = (k / fs) % fs;
                    let t = (k / (fs * fs)) % ft;
                    let ch = k / (fs * fs * ft);
                    // The frame is the last of the ft time steps; the ones before it are zero.
                    if t == ft - 1 {
                        sum += x[((i * fs + row) * w + j * fs + col) * c + ch];
                    }
                }
                *slot += sum * inv;
            }
        });
}

/// `out [p, o] = x [p, k] · Wᵀ + b`, channels-last, as the product `outᵀ = W · xᵀ`: `outᵀ` is
/// `out` read column-major and `xᵀ` is `x` read column-major, so faer gets a column-major
/// destination and no transpose pass is needed (the bias is written first, the product added).
#[allow(clippy::too_many_arguments)]
fn gemm_channels_last(
    x: &[f32],
    p: usize,
    k: usize,
    w: &[f32],
    o: usize,
    bias: &[f32],
    out: &mut [f32],
    par: Par,
) {
    use kernels::faer::linalg::matmul::matmul;
    use kernels::faer::{Accum, MatMut, MatRef};
    let out = &mut out[..p * o];
    out.par_chunks_mut(o)
        .with_min_len(1024)
        .for_each(|px| px.copy_from_slice(bias));
    let dst = MatMut::from_column_major_slice_mut(out, o, p);
    let lhs = MatRef::from_row_major_slice(w, o, k);
    let rhs = MatRef::from_column_major_slice(&x[..p * k], k, p);
    matmul(dst, Accum::Add, lhs, rhs, 1.0f32, par);
    kernels::simd::clear_upper_state();
}

/// A convolution of a causal 3D conv (or a 2D conv) on one frame, as a GEMM.
#[derive(Debug, Clone)]
pub struct Conv2d {
    /// `[out, k·k·in]`, columns ordered (ky, kx, c) (empty when the convolution runs in bf16).
    pub weight: Vec<f32>,
    /// The same weight packed for the bf16 products, when the source's precision is bf16
    /// (docs/design.md §11): the convolution is then im2col and one bf16 product.
    pub packed: Option<kernels::bf16::PackedBf16>,
    pub bias: Vec<f32>,
    pub in_c: usize,
    pub out_c: usize,
    pub k: usize,
    pub stride: usize,
}

/// Up to this many input channels a stride-1 convolution skips im2col ([`Conv2d::forward`]).
pub const SHIFTED_MAX_IN: usize = 64;

/// Where the zero padding of a convolution goes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Pad {
    /// k div 2 on every side (stride 1: same size).
    Same,
    /// One row and column at the bottom and right (the stride-2 downsample).
    BottomRight,
}

impl Conv2d {
    /// `<prefix>.weight` as `[out, in, kt, k, k]` (a causal 3D conv: its last temporal tap is the
    /// one a single frame sees) or `[out, in, k, k]` (a 2D conv), and `<prefix>.bias [out]`.
    pub fn load(
        w: &mut dyn WeightSource,
        prefix: &str,
        in_c: usize,
        out_c: usize,
        k: usize,
        temporal: bool,
        stride: usize,
    ) -> Result<Self, WeightError> {
        let name = format!("{prefix}.weight");
        let fan_in = in_c * k * k * if temporal { k } else { 1 };
        let bound = 1.0 / (fan_in as f32).sqrt();
        let kt = if temporal { k } else { 1 };
        let mut shapes = vec![vec![out_c, in_c, k, k]];
        if temporal {
            shapes.insert(0, vec![out_c, in_c, kt, k, k]);
        }
        let (raw, shape) = tensor_of_shapes(w, &name, &shapes, Init::Uniform(bound))?;
        let taps = if shape.len() == 5 { kt } else { 1 };
        let mut weight = vec![0.0; out_c * k * k * in_c];
        for o in 0..out_c {
            for c in 0..in_c {
                for ky in 0..k {
                    for kx in 0..k {
                        // [o][c][taps − 1][ky][kx]
                        let src = (((o * in_c + c) * taps + taps - 1) * k + ky) * k + kx;
                        weight[o * k * k * in_c + (ky * k + kx) * in_c + c] = raw[src];
                    }
                }
            }
        }
        let bias = w.tensor(&format!("{prefix}.bias"), &[out_c], Init::Uniform(bound))?;
        // A BF16 file's values come back exactly from f32, so rounding here keeps them as they are.
        let (weight, packed) = match w.precision() {
            crate::Precision::F32 => (weight, None),
            crate::Precision::Bf16 => (
                Vec::new(),
                Some(kernels::bf16::PackedBf16::from_f32(
                    &weight,
                    out_c,
                    k * k * in_c,
                )),
            ),
        };
        Ok(Self {
            weight,
            packed,
            bias,
            in_c,
            out_c,
            k,
            stride,
        })
    }

    /// Output size of an `h × w` input.
    pub fn out_size(&self, h: usize, w: usize) -> (usize, usize) {
        (h / self.stride, w / self.stride)
    }

    fn pad(&self) -> Pad {
        if self.stride == 2 {
            Pad::BottomRight
        } else {
            Pad::Same
        }
    }

    /// `out [ho·wo, out_c] = conv(x [h·w, in_c])`; `cols` holds the im2col rows.
    pub fn forward(
        &self,
        x: &[f32],
        h: usize,
        w: usize,
        cols: &mut [f32],
        out: &mut [f32],
        par: Par,
    ) {
        let (ho, wo) = self.out_size(h, w);
        let (k, c) = (self.k, self.in_c);
        let n = ho * wo;
        let out = &mut out[..n * self.out_c];
        let row_len = k * k * c;
        if k == 1 && self.stride == 1 {
            match &self.packed {
                Some(p) => {
                    let o = self.out_c;
                    kernels::bf16::matmul_bf16(x, c, n, p, Some(&self.bias), out, o, par)
                }
                None => gemm_channels_last(x, n, c, &self.weight, self.out_c, &self.bias, out, par),
            }
            return;
        }
        if self.packed.is_none()
            && self.stride == 1
            && c <= SHIFTED_MAX_IN
            && self.forward_shifted(x, h, w, cols, out, par)
        {
            return;
        }
        let (pad, stride) = (self.pad(), self.stride);
        let off = if pad == Pad::Same { k / 2 } else { 0 };
        // The input pixel of tap (ky, kx) of output pixel p, or None in the zero padding.
        let source = |p: usize, ky: usize, kx: usize| -> Option<usize> {
            let (i, j) = (p / wo, p % wo);
            let y = (i * stride + ky) as isize - off as isize;
            let xx = (j * stride + kx) as isize - off as isize;
            (y >= 0 && xx >= 0 && y < h as isize && xx < w as isize)
                .then(|| y as usize * w + xx as usize)
        };
        if let Some(packed) = &self.packed {
            // im2col rows gathered from x straight into the bf16 product's tiles: no f32 copy.
            let fill = |rt: usize, tile: &mut kernels::bf16::RowTile<'_>| {
                for i in 0..16 {
                    let p = rt * 16 + i;
                    if p >= n {
                        break;
                    }
                    for ky in 0..k {
                        for kx in 0..k {
                            let at = (ky * k + kx) * c;
                            match source(p, ky, kx) {
                                Some(px) => tile.put(i, at, &x[px * c..(px + 1) * c]),
                                None => tile.put_zeros(i, at, c),
                            }
                        }
                    }
                }
            };
            let o = self.out_c;
            kernels::bf16::matmul_bf16_gather(n, fill, packed, Some(&self.bias), (out, o), par);
            return;
        }
        let cols = &mut cols[..n * row_len];
        cols.par_chunks_mut(row_len)
            .enumerate()
            .for_each(|(p, row)| {
                for ky in 0..k {
                    for kx in 0..k {
                        let dst = &mut row[(ky * k + kx) * c..][..c];
                        match source(p, ky, kx) {
                            Some(px) => dst.copy_from_slice(&x[px * c..(px + 1) * c]),
                            None => dst.fill(0.0),
                        }
                    }
                }
            });
        gemm_channels_last(
            cols,
            n,
            row_len,
            &self.weight,
            self.out_c,
            &self.bias,
            out,
            par,
        );
    }

    /// A stride-1 convolution without im2col: on a zero-padded copy of the input, the input rows
    /// of tap (ky, kx) for every output pixel of a `h × (w + 2k')` grid are one contiguous slice,
    /// so the convolution is k² GEMMs accumulating into that grid, which is then compacted to
    /// `h × w`. Returns false (nothing written) when `scratch` is too small.
    fn forward_shifted(
        &self,
        x: &[f32],
        h: usize,
        w: usize,
        scratch: &mut [f32],
        out: &mut [f32],
        par: Par,
    ) -> bool {
        use kernels::faer::linalg::matmul::matmul;
        use kernels::faer::{Accum, MatMut, MatRef};
        let (k, c, o) = (self.k, self.in_c, self.out_c);
        let pad = k / 2;
        let (hp, wp) = (h + 2 * pad, w + 2 * pad);
        // The last tap reads up to 2·pad pixels past the padded image: zero slack.
        let padded_len = (hp * wp + 2 * pad) * c;
        let grid = h * wp;
        if scratch.len() < padded_len + grid * o {
            return false;
        }
        let (padded, rest) = scratch.split_at_mut(padded_len);
        let wide = &mut rest[..grid * o];
        padded.fill(0.0);
        for y in 0..h {
            let dst = &mut padded[((y + pad) * wp + pad) * c..][..w * c];
            dst.copy_from_slice(&x[y * w * c..(y + 1) * w * c]);
        }
        for px in wide.chunks_exact_mut(o) {
            px.copy_from_slice(&self.bias);
        }
        let weight = MatRef::from_row_major_slice(&self.weight, o, k * k * c);
        for ky in 0..k {
            for kx in 0..k {
                let tap = ky * k + kx;
                let start = (ky * wp + kx) * c;
                let rhs =
                    MatRef::from_column_major_slice(&padded[start..start + grid * c], c, grid);
                let lhs = weight.subcols(tap * c, c);
                let dst = MatMut::from_column_major_slice_mut(wide, o, grid);
                matmul(dst, Accum::Add, lhs, rhs, 1.0f32, par);
            }
        }
        kernels::simd::clear_upper_state();
        for y in 0..h {
            out[y * w * o..(y + 1) * w * o].copy_from_slice(&wide[y * wp * o..][..w * o]);
        }
        true
    }

    pub fn flops(&self, h: usize, w: usize) -> f64 {
        let (ho, wo) = self.out_size(h, w);
        2.0 * (ho * wo * self.k * self.k * self.in_c * self.out_c) as f64
    }
}

/// The tensor `name` in the first of `shapes` the source has (seeded sources: the first).
fn tensor_of_shapes(
    w: &mut dyn WeightSource,
    name: &str,
    shapes: &[Vec<usize>],
    init: Init,
) -> Result<(Vec<f32>, Vec<usize>), WeightError> {
    let mut first = None;
    for s in shapes {
        match w.tensor(name, s, init) {
            Ok(t) => return Ok((t, s.clone())),
            Err(e @ WeightError::Shape { .. }) => {
                first.get_or_insert(e);
            }
            Err(e) => return Err(e),
        }
    }
    Err(first.unwrap_or_else(|| WeightError::Invalid {
        detail: format!("no shape given for {name}"),
    }))
}

/// An RMS_norm γ of `c` channels, stored `[c, 1, 1, 1]`, `[c, 1, 1]` or `[c]`.
fn gamma(w: &mut dyn WeightSource, name: &str, c: usize) -> Result<Vec<f32>, WeightError> {
    let shapes = [vec![c, 1, 1, 1], vec![c, 1, 1], vec![c]];
    Ok(tensor_of_shapes(w, name, &shapes, Init::Const(1.0))?.0)
}

/// `ResBlock(in→out)`: `conv3(SiLU(RMS_norm(conv3(SiLU(RMS_norm(x)))))) + shortcut(x)`.
#[derive(Debug, Clone)]
pub struct ResBlock {
    pub norm1: Vec<f32>,
    pub conv1: Conv2d,
    pub norm2: Vec<f32>,
    pub conv2: Conv2d,
    /// A 1×1 conv when in ≠ out, else identity.
    pub shortcut: Option<Conv2d>,
}

impl ResBlock {
    pub fn load(
        w: &mut dyn WeightSource,
        prefix: &str,
        in_c: usize,
        out_c: usize,
    ) -> Result<Self, WeightError> {
        Ok(Self {
            norm1: gamma(w, &format!("{prefix}.residual.0.gamma"), in_c)?,
            conv1: Conv2d::load(w, &format!("{prefix}.residual.2"), in_c, out_c, 3, true, 1)?,
            norm2: gamma(w, &format!("{prefix}.residual.3.gamma"), out_c)?,
            conv2: Conv2d::load(w, &format!("{prefix}.residual.6"), out_c, out_c, 3, true, 1)?,
            shortcut: if in_c != out_c {
                Some(Conv2d::load(
                    w,
                    &format!("{prefix}.shortcut"),
                    in_c,
                    out_c,
                    1,
                    true,
                    1,
                )?)
            } else {
                None
            },
        })
    }

    /// `out [p, out_c] = ResBlock(x [p, in_c])`; `t` and `u` are scratch of `p · max(in, out)`.
    #[allow(clippy::too_many_arguments)]
    fn forward(
        &self,
        x: &[f32],
        h: usize,
        w: usize,
        t: &mut [f32],
        u: &mut [f32],
        cols: &mut [f32],
        out: &mut [f32],
        par: Par,
    ) {
        let p = h * w;
        let (cin, cout) = (self.conv1.in_c, self.conv1.out_c);
        rms_norm_channels(&x[..p * cin], &mut t[..p * cin], &self.norm1);
        silu_inplace(&mut t[..p * cin]);
        self.conv1.forward(t, h, w, cols, u, par);
        rms_norm_channels(&u[..p * cout], &mut t[..p * cout], &self.norm2);
        silu_inplace(&mut t[..p * cout]);
        self.conv2.forward(t, h, w, cols, out, par);
        match &self.shortcut {
            Some(s) => {
                s.forward(x, h, w, cols, u, par);
                add(&mut out[..p * cout], &u[..p * cout]);
            }
            None => add(&mut out[..p * cout], &x[..p * cout]),
        }
    }

    fn flops(&self, h: usize, w: usize) -> f64 {
        self.conv1.flops(h, w)
            + self.conv2.flops(h, w)
            + self.shortcut.as_ref().map_or(0.0, |s| s.flops(h, w))
    }
}

fn add(acc: &mut [f32], x: &[f32]) {
    acc.par_iter_mut()
        .zip(x.par_iter())
        .for_each(|(a, &b)| *a += b);
}

/// The middle's single-head attention over the pixels.
#[derive(Debug, Clone)]
pub struct AttentionBlock {
    pub norm: Vec<f32>,
    /// 1×1, C → 3C (q | k | v).
    pub to_qkv: Conv2d,
    pub proj: Conv2d,
}

/// One stage: `num_res_blocks` ResBlocks, a downsample (all but the last), the average shortcut.
#[derive(Debug, Clone)]
pub struct Stage {
    pub blocks: Vec<ResBlock>,
    pub downsample: Option<Conv2d>,
    pub in_c: usize,
    pub out_c: usize,
    /// Spatial and temporal factors of the average shortcut.
    pub fs: usize,
    pub ft: usize,
}

/// The encoder, with its scratch sized for one frame size.
pub struct VaeEncoder {
    pub cfg: Config,
    pub conv_in: Conv2d,
    pub stages: Vec<Stage>,
    pub middle: (ResBlock, AttentionBlock, ResBlock),
    pub head_norm: Vec<f32>,
    pub head_conv: Conv2d,
    /// The 1×1 `conv1` after the encoder (2·z_dim → 2·z_dim).
    pub quant_conv: Conv2d,
    pub mean: Vec<f32>,
    pub std: Vec<f32>,
    /// Frame size the scratch is for.
    pub image: (usize, usize),
    par: Par,
    bufs: [Vec<f32>; 5],
    cols: Vec<f32>,
    attn: Vec<f32>,
}

/// Why a frame or a config cannot be encoded.
#[derive(Debug, thiserror::Error)]
pub enum VaeError {
    #[error(transparent)]
    Weights(#[from] WeightError),
    #[error("[hub.vae]: {0}")]
    Config(String),
    #[error("frame {h}x{w}: {what}")]
    Frame { h: usize, w: usize, what: String },
}

impl VaeEncoder {
    /// Loads the encoder for `image` = (H, W) frames; `file_stats`: read `latents_mean` /
    /// `latents_std` from the source when it has them (false for seeded init).
    pub fn load(
        w: &mut dyn WeightSource,
        cfg: &Config,
        image: (usize, usize),
        file_stats: bool,
        threads: usize,
    ) -> Result<Self, VaeError> {
        let stages_n = cfg.dim_mult.len();
        if stages_n == 0 || cfg.dim == 0 || cfg.z_dim == 0 || cfg.num_res_blocks == 0 {
            return Err(VaeError::Config(
                "dim, z_dim, num_res_blocks and dim_mult must be non-empty and positive".into(),
            ));
        }
        if cfg.temporal_downsample.len() + 1 != stages_n {
            return Err(VaeError::Config(format!(
                "temporal_downsample has {} entries; dim_mult's {} stages need {}",
                cfg.temporal_downsample.len(),
                stages_n,
                stages_n - 1
            )));
        }
        let factor = 2usize << (stages_n - 1);
        if image.0 == 0
            || image.1 == 0
            || !image.0.is_multiple_of(factor)
            || !image.1.is_multiple_of(factor)
        {
            return Err(VaeError::Frame {
                h: image.0,
                w: image.1,
                what: format!("H and W must be positive multiples of {factor}"),
            });
        }
        let dims: Vec<usize> = std::iter::once(cfg.dim)
            .chain(cfg.dim_mult.iter().map(|m| cfg.dim * m))
            .collect();
        let conv_in = Conv2d::load(w, "encoder.conv1", 12, cfg.dim, 3, true, 1)?;
        let mut stages = Vec::new();
        for i in 0..stages_n {
            let (in_c, out_c) = (dims[i], dims[i + 1]);
            let prefix = format!("encoder.downsamples.{i}.downsamples");
            let mut blocks = Vec::new();
            for j in 0..cfg.num_res_blocks {
                let cin = if j == 0 { in_c } else { out_c };
                blocks.push(ResBlock::load(w, &format!("{prefix}.{j}"), cin, out_c)?);
            }
            let down = i + 1 < stages_n;
            let downsample = if down {
                Some(Conv2d::load(
                    w,
                    &format!("{prefix}.{}.resample.1", cfg.num_res_blocks),
                    out_c,
                    out_c,
                    3,
                    false,
                    2,
                )?)
            } else {
                None
            };
            let ft = if cfg.temporal_downsample.get(i).copied().unwrap_or(false) {
                2
            } else {
                1
            };
            let fs = if down { 2 } else { 1 };
            if !(in_c * ft * fs * fs).is_multiple_of(out_c) {
                return Err(VaeError::Config(format!(
                    "stage {i}: the average shortcut needs {in_c}·{ft}·{fs}² divisible by {out_c}"
                )));
            }
            stages.push(Stage {
                blocks,
                downsample,
                in_c,
                out_c,
                fs,
                ft,
            });
        }
        let c = dims[stages_n];
        let middle = (
            ResBlock::load(w, "encoder.middle.0", c, c)?,
            AttentionBlock {
                norm: gamma(w, "encoder.middle.1.norm.gamma", c)?,
                to_qkv: Conv2d::load(w, "encoder.middle.1.to_qkv", c, 3 * c, 1, false, 1)?,
                proj: Conv2d::load(w, "encoder.middle.1.proj", c, c, 1, false, 1)?,
            },
            ResBlock::load(w, "encoder.middle.2", c, c)?,
        );
        let z2 = 2 * cfg.z_dim;
        let head_norm = gamma(w, "encoder.head.0.gamma", c)?;
        let head_conv = Conv2d::load(w, "encoder.head.2", c, z2, 3, true, 1)?;
        let quant_conv = Conv2d::load(w, "conv1", z2, z2, 1, true, 1)?;
        let builtin = |v: &[f32; 48], what: &str| -> Result<Vec<f32>, VaeError> {
            if cfg.z_dim == 48 {
                Ok(v.to_vec())
            } else if what == "mean" {
                Ok(vec![0.0; cfg.z_dim])
            } else {
                Ok(vec![1.0; cfg.z_dim])
            }
        };
        let (mean, std) = if file_stats && w.contains("latents_mean") && w.contains("latents_std") {
            (
                w.tensor("latents_mean", &[cfg.z_dim], Init::Const(0.0))?,
                w.tensor("latents_std", &[cfg.z_dim], Init::Const(1.0))?,
            )
        } else {
            (builtin(&LATENT_MEAN, "mean")?, builtin(&LATENT_STD, "std")?)
        };
        if let Some(bad) = std.iter().position(|s| !(s.is_finite() && *s > 0.0)) {
            return Err(VaeError::Config(format!(
                "latents_std[{bad}] = {} is not a positive number",
                std[bad]
            )));
        }
        // Scratch for the largest activation and im2col of any layer at this frame size
        // (`widest(conv_in)` covers the first convolution's im2col).
        let (mut h, mut wd) = (image.0 / 2, image.1 / 2);
        let mut act = h * wd * 12;
        let mut cols = 0;
        let widest = |h: usize, w: usize, conv: &Conv2d, act: &mut usize, cols: &mut usize| {
            let (ho, wo) = conv.out_size(h, w);
            *act = (*act).max(h * w * conv.in_c).max(ho * wo * conv.out_c);
            // Only an f32 convolution uses the im2col scratch; bf16 ones gather into the
            // product's own tiles.
            if conv.k > 1 && conv.packed.is_none() {
                *cols = (*cols).max(ho * wo * conv.k * conv.k * conv.in_c);
            }
        };
        widest(h, wd, &conv_in, &mut act, &mut cols);
        for s in &stages {
            for b in &s.blocks {
                widest(h, wd, &b.conv1, &mut act, &mut cols);
                widest(h, wd, &b.conv2, &mut act, &mut cols);
            }
            if let Some(d) = &s.downsample {
                widest(h, wd, d, &mut act, &mut cols);
                (h, wd) = d.out_size(h, wd);
            }
        }
        widest(h, wd, &middle.0.conv1, &mut act, &mut cols);
        widest(h, wd, &middle.1.to_qkv, &mut act, &mut cols);
        widest(h, wd, &head_conv, &mut act, &mut cols);
        let pixels = h * wd;
        Ok(Self {
            cfg: cfg.clone(),
            conv_in,
            stages,
            middle,
            head_norm,
            head_conv,
            quant_conv,
            mean,
            std,
            image,
            par: kernels::par(threads),
            bufs: std::array::from_fn(|_| vec![0.0; act]),
            cols: vec![0.0; cols],
            // q, k, v and vᵀ (each pixels × c) and the scores (pixels²).
            attn: vec![0.0; 4 * pixels * c + pixels * pixels],
        })
    }

    /// The latent grid of a frame: `(H/16, W/16)` for Wan2.2's four stages.
    pub fn latent_size(&self) -> (usize, usize) {
        let f = 2usize << (self.stages.len() - 1);
        (self.image.0 / f, self.image.1 / f)
    }

    /// Encodes `rgb [H, W, 3]` into `latent [z_dim, 1, H/16, W/16]` (normalized).
    pub fn encode(&mut self, rgb: &[u8], latent: &mut [f32]) -> Result<(), VaeError> {
        let (h0, w0) = self.image;
        if rgb.len() != h0 * w0 * 3 {
            return Err(VaeError::Frame {
                h: h0,
                w: w0,
                what: format!(
                    "{} bytes; an RGB8 frame of this size has {}",
                    rgb.len(),
                    h0 * w0 * 3
                ),
            });
        }
        self.encode_from(latent, |c, y, x| {
            rgb[(y * w0 + x) * 3 + c] as f32 / 127.5 - 1.0
        })
    }

    /// Encodes an image `[3, H, W]` already in [−1, 1] (`hub-worker once`'s `image` tensor).
    pub fn encode_image(&mut self, chw: &[f32], latent: &mut [f32]) -> Result<(), VaeError> {
        let (h0, w0) = self.image;
        if chw.len() != 3 * h0 * w0 {
            return Err(VaeError::Frame {
                h: h0,
                w: w0,
                what: format!(
                    "{} values; an image [3, H, W] has {}",
                    chw.len(),
                    3 * h0 * w0
                ),
            });
        }
        self.encode_from(latent, |c, y, x| chw[(c * h0 + y) * w0 + x])
    }

    fn encode_from(
        &mut self,
        latent: &mut [f32],
        pixel: impl Fn(usize, usize, usize) -> f32,
    ) -> Result<(), VaeError> {
        let (h0, w0) = self.image;
        let (lh, lw) = self.latent_size();
        let z = self.cfg.z_dim;
        if latent.len() != z * lh * lw {
            return Err(VaeError::Frame {
                h: h0,
                w: w0,
                what: format!(
                    "latent buffer of {} values; [z_dim, 1, H/16, W/16] needs {}",
                    latent.len(),
                    z * lh * lw
                ),
            });
        }
        let par = self.par;
        // The buffers are moved out and back (no allocation): `cur` holds the activation between
        // steps, `keep` a stage's input for its average shortcut.
        let [mut cur, mut nxt, mut keep, mut t, mut u] = std::mem::take(&mut self.bufs);
        let mut cols = std::mem::take(&mut self.cols);
        let (mut h, mut w) = (h0 / 2, w0 / 2);
        patchify_with(h0, w0, &mut t, pixel);
        self.conv_in.forward(&t, h, w, &mut cols, &mut cur, par);
        for s in &self.stages {
            let (hin, win) = (h, w);
            keep[..h * w * s.in_c].copy_from_slice(&cur[..h * w * s.in_c]);
            for blk in &s.blocks {
                blk.forward(&cur, h, w, &mut t, &mut u, &mut cols, &mut nxt, par);
                std::mem::swap(&mut cur, &mut nxt);
            }
            if let Some(d) = &s.downsample {
                d.forward(&cur, h, w, &mut cols, &mut nxt, par);
                std::mem::swap(&mut cur, &mut nxt);
                (h, w) = d.out_size(h, w);
            }
            add_avg_shortcut(
                &keep[..hin * win * s.in_c],
                hin,
                win,
                s.in_c,
                s.fs,
                s.ft,
                s.out_c,
                &mut cur[..h * w * s.out_c],
            );
        }
        let (first, attn, last) = &self.middle;
        first.forward(&cur, h, w, &mut t, &mut u, &mut cols, &mut nxt, par);
        std::mem::swap(&mut cur, &mut nxt);
        attn.forward(&cur, h, w, &mut t, &mut u, &mut self.attn, &mut nxt, par);
        std::mem::swap(&mut cur, &mut nxt);
        last.forward(&cur, h, w, &mut t, &mut u, &mut cols, &mut nxt, par);
        std::mem::swap(&mut cur, &mut nxt);
        let p = h * w;
        rms_norm_channels(
            &cur[..p * attn.proj.out_c],
            &mut t[..p * attn.proj.out_c],
            &self.head_norm,
        );
        silu_inplace(&mut t[..p * attn.proj.out_c]);
        self.head_conv.forward(&t, h, w, &mut cols, &mut u, par);
        self.quant_conv.forward(&u, h, w, &mut cols, &mut t, par);
        // The mean is the first z_dim channels; normalized per channel, written [z, 1, h, w].
        let z2 = 2 * z;
        for c in 0..z {
            let (m, sd) = (self.mean[c], self.std[c]);
            for px in 0..p {
                latent[c * p + px] = (t[px * z2 + c] - m) / sd;
            }
        }
        self.bufs = [cur, nxt, keep, t, u];
        self.cols = cols;
        Ok(())
    }

    /// FLOPs of one encode (convolutions and the middle attention).
    pub fn flops(&self) -> f64 {
        let (mut h, mut w) = (self.image.0 / 2, self.image.1 / 2);
        let mut f = self.conv_in.flops(h, w);
        for s in &self.stages {
            f += s.blocks.iter().map(|b| b.flops(h, w)).sum::<f64>();
            if let Some(d) = &s.downsample {
                f += d.flops(h, w);
                (h, w) = d.out_size(h, w);
            }
        }
        let (first, attn, last) = &self.middle;
        let p = (h * w) as f64;
        let c = attn.proj.out_c as f64;
        f += first.flops(h, w) + last.flops(h, w);
        f += attn.to_qkv.flops(h, w) + attn.proj.flops(h, w) + 4.0 * p * p * c;
        f + self.head_conv.flops(h, w) + self.quant_conv.flops(h, w)
    }
}

impl AttentionBlock {
    /// `out = x + proj(softmax(q·kᵀ / sqrt(C))·v)`, q | k | v = to_qkv(RMS_norm(x)), over the pixels.
    #[allow(clippy::too_many_arguments)]
    fn forward(
        &self,
        x: &[f32],
        h: usize,
        w: usize,
        t: &mut [f32],
        u: &mut [f32],
        scratch: &mut [f32],
        out: &mut [f32],
        par: Par,
    ) {
        let p = h * w;
        let c = self.proj.out_c;
        rms_norm_channels(&x[..p * c], &mut t[..p * c], &self.norm);
        self.to_qkv.forward(t, h, w, &mut [], u, par);
        let (q, rest) = scratch.split_at_mut(p * c);
        let (k, rest) = rest.split_at_mut(p * c);
        let (vt, rest) = rest.split_at_mut(p * c);
        let scores = &mut rest[..p * p];
        for i in 0..p {
            let row = &u[i * 3 * c..(i + 1) * 3 * c];
            q[i * c..(i + 1) * c].copy_from_slice(&row[..c]);
            k[i * c..(i + 1) * c].copy_from_slice(&row[c..2 * c]);
            for (ch, &v) in row[2 * c..].iter().enumerate() {
                vt[ch * p + i] = v;
            }
        }
        matmul_xwt(q, p, k, c, p, None, scores, par);
        let scale = 1.0 / (c as f32).sqrt();
        scores
            .par_chunks_mut(p)
            .for_each(|row| kernels::act::softmax_rows(row, p, scale));
        matmul_xwt(scores, p, vt, p, c, None, &mut t[..p * c], par);
        self.proj.forward(t, h, w, &mut [], out, par);
        add(&mut out[..p * c], &x[..p * c]);
    }
}
