//! UMT5's encoder, the prompt encoder of Wan2.2, Fast-WAM and Faster-WAM (Wan's
//! `wan/modules/t5.py`, `umt5_xxl(encoder_only=True)`), on the product kernels at the weight
//! source's precision:
//!
//! `x = token_embedding[ids]`; per layer `x += o(attn(norm1(x)))`, then
//! `x += fc2(fc1(h) ⊙ gelu_tanh(gate(h)))` with `h = norm2(x)`; finally `norm(x)`. The norms
//! are T5's (`x · rsqrt(mean(x²) + eps) · w`: no mean subtracted, no bias). The attention has
//! no `1/√d` scale and adds the layer's own relative-position bias
//! `pos_embedding[bucket(j − i)]` for query i and key j (umt5: one table per layer).
//!
//! Only the real tokens are computed. Upstream runs all `text_len` rows with the padded keys
//! masked out of every softmax, so a real row never reads a padded one: the norms and the FFN
//! work row by row, and the attention of a real query weighs only real keys. The real rows are
//! therefore the same with or without the padded rows beside them, and Fast-WAM zeroes the
//! padded rows of the result (its context holds zeros there). The padding costs nothing here.

use crate::linear::{forward_shared, load_table_in_place, Linear, Table};
use checkpoint::{Init, WeightError, WeightSource};
use kernels::norm::rms_norm_inplace;
use kernels::Par;
pub use model_config::umt5::Config;
use rayon::prelude::*;

/// Encoding a prompt's ids failed.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum EncodeError {
    /// No token at all (a tokenizer always appends `</s>`).
    #[error("no tokens to encode")]
    Empty,
    /// More tokens than `text_len` (the tokenizer cuts a prompt to it).
    #[error("{tokens} tokens, the encoder takes at most text_len = {text_len}")]
    TooLong { tokens: usize, text_len: usize },
    /// A token id past the embedding's rows (a tokenizer of another vocabulary).
    #[error("token id {id} at position {position}: the embedding has {vocab} rows (a tokenizer of another vocabulary?)")]
    Id {
        id: u32,
        position: usize,
        vocab: usize,
    },
}

/// The relative-position bucket of key j seen from query i (`rel = j − i`), bidirectional, as
/// `T5RelativeEmbedding._relative_position_bucket` computes it: half the buckets per sign (the
/// positive side offset by that half), the first half of each side exact distances, the rest
/// logarithmic up to `max_distance`, in f32 arithmetic as torch's `.float()` and truncation.
pub fn relative_bucket(rel: i64, num_buckets: usize, max_distance: usize) -> usize {
    let half = num_buckets / 2;
    let base = if rel > 0 { half } else { 0 };
    let n = rel.unsigned_abs() as usize;
    let max_exact = half / 2;
    if n < max_exact {
        return base + n;
    }
    let ratio = (n as f32 / max_exact as f32).ln()
        / ((max_distance as f64 / max_exact as f64).ln() as f32)
        * (half - max_exact) as f32;
    base + (max_exact + ratio as usize).min(half - 1)
}

/// One encoder layer.
struct Block {
    norm1: Vec<f32>,
    q: Linear,
    k: Linear,
    v: Linear,
    o: Linear,
    /// `pos_embedding.embedding.weight [num_buckets, num_heads]`.
    bias: Vec<f32>,
    norm2: Vec<f32>,
    gate: Linear,
    fc1: Linear,
    fc2: Linear,
}

impl Block {
    fn load(w: &mut dyn WeightSource, cfg: &Config, j: usize) -> Result<Self, WeightError> {
        let p = format!("blocks.{j}");
        let (d, da, df) = (cfg.dim, cfg.dim_attn, cfg.dim_ffn);
        let ones = Init::Const(1.0);
        let mut linear =
            |name: &str, i: usize, o: usize| Linear::load_in_place(w, &format!("{p}.{name}"), i, o);
        let (q, k, v, o) = (
            linear("attn.q", d, da)?,
            linear("attn.k", d, da)?,
            linear("attn.v", d, da)?,
            linear("attn.o", da, d)?,
        );
        let (gate, fc1, fc2) = (
            linear("ffn.gate.0", d, df)?,
            linear("ffn.fc1", d, df)?,
            linear("ffn.fc2", df, d)?,
        );
        Ok(Self {
            norm1: w.tensor(&format!("{p}.norm1.weight"), &[d], ones)?,
            q,
            k,
            v,
            o,
            bias: w.tensor(
                &format!("{p}.pos_embedding.embedding.weight"),
                &[cfg.num_buckets, cfg.num_heads],
                Init::Normal(1.0),
            )?,
            norm2: w.tensor(&format!("{p}.norm2.weight"), &[d], ones)?,
            gate,
            fc1,
            fc2,
        })
    }
}

/// Buffers of one prompt, sized once for `text_len` rows.
struct Scratch {
    x: Vec<f32>,
    h: Vec<f32>,
    q: Vec<f32>,
    k: Vec<f32>,
    v: Vec<f32>,
    /// `[heads, text_len, head_dim]`: each head's attention output before it is gathered.
    heads: Vec<f32>,
    /// `[heads, text_len]`: one query row's logits per head.
    logits: Vec<f32>,
    attn: Vec<f32>,
    gate: Vec<f32>,
    fc1: Vec<f32>,
}

/// The UMT5 encoder.
pub struct Umt5Encoder {
    pub cfg: Config,
    /// `token_embedding.weight [vocab, dim]` at the source's precision (a BF16 file's in place).
    embedding: Table,
    blocks: Vec<Block>,
    norm: Vec<f32>,
    /// `bucket(j − i)` at `rel + text_len − 1`.
    buckets: Vec<usize>,
    sc: Scratch,
    par: Par,
    parallel_heads: bool,
}

impl Umt5Encoder {
    /// Loads the encoder's tensors (Wan-native names, `checkpoint::published::open_umt5`) at
    /// the source's precision.
    pub fn load(
        w: &mut dyn WeightSource,
        cfg: Config,
        threads: usize,
    ) -> Result<Self, WeightError> {
        cfg.check()
            .map_err(|detail| WeightError::Invalid { detail })?;
        let (d, l) = (cfg.dim, cfg.text_len);
        let embedding = load_table_in_place(
            w,
            "token_embedding.weight",
            (cfg.vocab, d),
            Init::Normal(1.0),
        )?;
        let blocks = (0..cfg.num_layers)
            .map(|j| Block::load(w, &cfg, j))
            .collect::<Result<Vec<_>, _>>()?;
        let norm = w.tensor("norm.weight", &[d], Init::Const(1.0))?;
        let buckets = (0..2 * l - 1)
            .map(|r| relative_bucket(r as i64 - (l as i64 - 1), cfg.num_buckets, cfg.max_distance))
            .collect();
        let (da, df, heads) = (cfg.dim_attn, cfg.dim_ffn, cfg.num_heads);
        let sc = Scratch {
            x: vec![0.0; l * d],
            h: vec![0.0; l * d],
            q: vec![0.0; l * da],
            k: vec![0.0; l * da],
            v: vec![0.0; l * da],
            heads: vec![0.0; l * da],
            logits: vec![0.0; heads * l],
            attn: vec![0.0; l * da],
            gate: vec![0.0; l * df],
            fc1: vec![0.0; l * df],
        };
        Ok(Self {
            cfg,
            embedding,
            blocks,
            norm,
            buckets,
            sc,
            par: kernels::par(threads),
            parallel_heads: threads > 1,
        })
    }

    /// FLOPs of encoding `n` tokens (multiply-adds count 2): the projections and FFN of every
    /// layer and its attention over the `n` tokens.
    pub fn flops(&self, n: usize) -> f64 {
        let c = &self.cfg;
        let (n, d, da, df) = (n as f64, c.dim as f64, c.dim_attn as f64, c.dim_ffn as f64);
        let per_layer = 2.0 * n * (4.0 * d * da + 3.0 * d * df) + 4.0 * n * n * da;
        c.num_layers as f64 * per_layer
    }

    /// Bytes of the layers' weights as the products stream them once per prompt (the embedding's
    /// rows are looked up, not streamed).
    pub fn weight_bytes(&self) -> usize {
        self.blocks
            .iter()
            .flat_map(|b| [&b.q, &b.k, &b.v, &b.o, &b.gate, &b.fc1, &b.fc2])
            .map(|l| l.weight.bytes())
            .sum()
    }

    /// Bytes of the weights held privately, and read in place from the file's memory map (page
    /// cache, shared: a BF16 file's tensors at bf16 precision, [`Linear::load_in_place`]).
    pub fn weight_memory(&self) -> (usize, usize) {
        let (mut private, mut mapped) = (0, 0);
        for l in self
            .blocks
            .iter()
            .flat_map(|b| [&b.q, &b.k, &b.v, &b.o, &b.gate, &b.fc1, &b.fc2])
        {
            match l.weight {
                kernels::Weight::Bf16InPlace(_) => mapped += l.weight.bytes(),
                _ => private += l.weight.bytes(),
            }
        }
        match &self.embedding {
            Table::InPlace(m) => mapped += m.bytes(),
            t => private += t.private_bytes(),
        }
        (private, mapped)
    }

    /// The encoder's output `[ids.len(), dim]` for a prompt's real tokens (`</s>` included,
    /// padding excluded: see the module's docs) into `out`. Allocates nothing.
    pub fn encode(&mut self, ids: &[u32], out: &mut [f32]) -> Result<(), EncodeError> {
        let (n, vocab) = (ids.len(), self.cfg.vocab);
        if n == 0 {
            return Err(EncodeError::Empty);
        }
        if n > self.cfg.text_len {
            return Err(EncodeError::TooLong {
                tokens: n,
                text_len: self.cfg.text_len,
            });
        }
        if let Some((position, &id)) = ids.iter().enumerate().find(|(_, &id)| id as usize >= vocab)
        {
            return Err(EncodeError::Id {
                id,
                position,
                vocab,
            });
        }
        kernels::on_pool(|| self.encode_on_pool(ids, out));
        Ok(())
    }

    fn encode_on_pool(&mut self, ids: &[u32], out: &mut [f32]) {
        let (n, d) = (ids.len(), self.cfg.dim);
        let table = self.embedding.values();
        for (row, &id) in self.sc.x.chunks_exact_mut(d).zip(ids) {
            let at = id as usize * d;
            table.slice(at..at + d).to_f32_into(row);
        }
        for j in 0..self.blocks.len() {
            self.attention_half(j, n);
            self.ffn_half(j, n);
        }
        let out = &mut out[..n * d];
        out.copy_from_slice(&self.sc.x[..n * d]);
        rms_norm_inplace(out, d, self.cfg.eps, &self.norm);
    }

    /// `x += o(attn(norm1(x)))` over the first `n` rows.
    fn attention_half(&mut self, j: usize, n: usize) {
        let (d, da, heads, hd) = (
            self.cfg.dim,
            self.cfg.dim_attn,
            self.cfg.num_heads,
            self.cfg.head_dim(),
        );
        let (b, sc, par) = (&self.blocks[j], &mut self.sc, self.par);
        let h = &mut sc.h[..n * d];
        h.copy_from_slice(&sc.x[..n * d]);
        rms_norm_inplace(h, d, self.cfg.eps, &b.norm1);
        forward_shared(
            h,
            n,
            [
                (&b.q, &mut sc.q[..n * da]),
                (&b.k, &mut sc.k[..n * da]),
                (&b.v, &mut sc.v[..n * da]),
            ],
            par,
        );
        let (q, k, v) = (&sc.q[..n * da], &sc.k[..n * da], &sc.v[..n * da]);
        let (l, buckets, bias) = (self.cfg.text_len, &self.buckets, &b.bias);
        let head = |(hh, (o, logits)): (usize, (&mut [f32], &mut [f32]))| {
            for i in 0..n {
                let qi = &q[i * da + hh * hd..][..hd];
                let logits = &mut logits[..n];
                for (jj, lg) in logits.iter_mut().enumerate() {
                    let kj = &k[jj * da + hh * hd..][..hd];
                    let dot: f32 = qi.iter().zip(kj).map(|(a, b)| a * b).sum();
                    *lg = dot + bias[buckets[jj + l - 1 - i] * heads + hh];
                }
                kernels::act::softmax_rows(logits, n, 1.0);
                let oi = &mut o[i * hd..(i + 1) * hd];
                oi.fill(0.0);
                for (jj, &p) in logits.iter().enumerate() {
                    for (acc, &vv) in oi.iter_mut().zip(&v[jj * da + hh * hd..][..hd]) {
                        *acc += p * vv;
                    }
                }
            }
        };
        let per_head = &mut sc.heads[..heads * n * hd];
        if self.parallel_heads {
            per_head
                .par_chunks_mut(n * hd)
                .zip(sc.logits.par_chunks_mut(l))
                .enumerate()
                .for_each(head);
        } else {
            per_head
                .chunks_mut(n * hd)
                .zip(sc.logits.chunks_mut(l))
                .enumerate()
                .for_each(head);
        }
        for i in 0..n {
            for hh in 0..heads {
                sc.attn[i * da + hh * hd..][..hd]
                    .copy_from_slice(&sc.heads[(hh * n + i) * hd..][..hd]);
            }
        }
        b.o.forward(&sc.attn[..n * da], n, &mut sc.h[..n * d], par);
        for (x, y) in sc.x[..n * d].iter_mut().zip(&sc.h[..n * d]) {
            *x += y;
        }
    }

    /// `x += fc2(fc1(h) ⊙ gelu_tanh(gate(h)))`, `h = norm2(x)`, over the first `n` rows.
    fn ffn_half(&mut self, j: usize, n: usize) {
        let (d, df) = (self.cfg.dim, self.cfg.dim_ffn);
        let (b, sc, par) = (&self.blocks[j], &mut self.sc, self.par);
        let h = &mut sc.h[..n * d];
        h.copy_from_slice(&sc.x[..n * d]);
        rms_norm_inplace(h, d, self.cfg.eps, &b.norm2);
        forward_shared(
            h,
            n,
            [
                (&b.gate, &mut sc.gate[..n * df]),
                (&b.fc1, &mut sc.fc1[..n * df]),
            ],
            par,
        );
        for (g, f) in sc.gate[..n * df].iter_mut().zip(&sc.fc1[..n * df]) {
            *g = kernels::act::gelu_tanh(*g) * f;
        }
        b.fc2
            .forward(&sc.gate[..n * df], n, &mut sc.h[..n * d], par);
        for (x, y) in sc.x[..n * d].iter_mut().zip(&sc.h[..n * d]) {
            *x += y;
        }
    }
}
