//! The context side of a sampling head's cross-attention (docs/design.md §5.4): `text_embedding(C)` of
//! the cache's context section, then every block's cross-attention K (RMS-normed) and V of it,
//! once per frame. The MoT head always has it; the action head with `action_text_cross_attn`.

use crate::block::{ContextKv, DitBlock};
use crate::modules::TextEmbedding;
use checkpoint::{WeightError, WeightSource};
use kernels::Par;
use kv_format::{KvCache, KvShape};

pub struct TextContext {
    pub text_embedding: TextEmbedding,
    /// Per block `[rows, width]`.
    cross_k: Vec<Vec<f32>>,
    cross_v: Vec<Vec<f32>>,
    /// `text_embedding(C)` `[rows, dim]` and its hidden layer.
    ctx: Vec<f32>,
    ctx_tmp: Vec<f32>,
    /// The context rows widened to f32 (a bf16 cache; an f32 one is read where it lies).
    context_raw: Vec<f32>,
    rows: usize,
}

impl TextContext {
    /// `text_embedding.*` from `w` and the scratch for `hub`'s context section, at the head's
    /// `dim` and attention `width`, for `layers` blocks.
    pub fn load(
        w: &mut dyn WeightSource,
        hub: &KvShape,
        dim: usize,
        width: usize,
        layers: usize,
    ) -> Result<Self, WeightError> {
        let (rows, text_dim) = (hub.context_rows as usize, hub.text_dim as usize);
        Ok(Self {
            text_embedding: TextEmbedding::load(w, text_dim, dim)?,
            cross_k: vec![vec![0.0; rows * width]; layers],
            cross_v: vec![vec![0.0; rows * width]; layers],
            ctx: vec![0.0; rows * dim],
            ctx_tmp: vec![0.0; rows * dim],
            context_raw: vec![0.0; rows * text_dim],
            rows,
        })
    }

    /// Recomputes every block's context K and V from `kv`'s context section through `blocks`'
    /// cross-attention (each block must have one).
    pub fn prepare(&mut self, kv: &KvCache<'_>, blocks: &[DitBlock], eps: f64, par: Par) {
        let context = kv.context().as_f32_or_widen(&mut self.context_raw);
        self.text_embedding
            .forward(context, self.rows, &mut self.ctx_tmp, &mut self.ctx, par);
        let cross = self.cross_k.iter_mut().zip(self.cross_v.iter_mut());
        for (b, (k, v)) in blocks.iter().zip(cross) {
            let ca = b
                .cross
                .as_ref()
                .expect("blocks read with a text context load their cross-attention");
            ca.context_kv(&self.ctx, self.rows, eps, (k, v), par);
        }
    }

    /// Block `j`'s context K and V.
    pub fn block(&self, j: usize) -> ContextKv<'_> {
        ContextKv {
            k: &self.cross_k[j],
            v: &self.cross_v[j],
            rows: self.rows,
        }
    }
}
