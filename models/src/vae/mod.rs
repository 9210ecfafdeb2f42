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
use conv::{load_conv, tensor_of_shapes};
pub use conv::{Conv2d, SHIFTED_MAX_IN};
use kernels::act::silu_inplace;
use kernels::product::matmul_xwt;
use kernels::Par;
pub use model_config::vae::Config;
use rayon::prelude::*;

mod conv;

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
            conv1: load_conv(w, &format!("{prefix}.residual.2"), in_c, out_c, 3, true, 1)?,
            norm2: gamma(w, &format!("{prefix}.residual.3.gamma"), out_c)?,
            conv2: load_conv(w, &format!("{prefix}.residual.6"), out_c, out_c, 3, true, 1)?,
            shortcut: if in_c != out_c {
                Some(load_conv(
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
        let conv_in = load_conv(w, "encoder.conv1", 12, cfg.dim, 3, true, 1)?;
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
                Some(load_conv(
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
                to_qkv: load_conv(w, "encoder.middle.1.to_qkv", c, 3 * c, 1, false, 1)?,
                proj: load_conv(w, "encoder.middle.1.proj", c, c, 1, false, 1)?,
            },
            ResBlock::load(w, "encoder.middle.2", c, c)?,
        );
        let z2 = 2 * cfg.z_dim;
        let head_norm = gamma(w, "encoder.head.0.gamma", c)?;
        let head_conv = load_conv(w, "encoder.head.2", c, z2, 3, true, 1)?;
        let quant_conv = load_conv(w, "conv1", z2, z2, 1, true, 1)?;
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
            if conv.uses_cols() {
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
