//! The progress network (docs/design.md §5.5): task progress in [0, 1]. One learned query token
//! attends over the fused hub cache (one docked layer): `p = sigmoid(out(attn(query, K̃, Ṽ)))`.
//! The query sits at position 0, so its 1D rotation is the identity.

use crate::affordance::SmallLoadError;
use crate::fusion::{DockConfig, FusedDock};
use crate::Linear;
use checkpoint::{Init, WeightSource};
use kernels::attention::{attention, AttentionScratch, KvSegment};
use kernels::Par;
use kv_format::{KvCache, KvShape};

/// The docking, the query `progress.query [D'_a]` and the readout `progress.out [1, D'_a]`.
pub struct Progress {
    pub fused: FusedDock,
    pub query: Vec<f32>,
    pub out: Linear,
    attn: Vec<f32>,
    scratch: AttentionScratch,
}

impl Progress {
    pub fn load(
        w: &mut dyn WeightSource,
        dock: DockConfig,
        hub: KvShape,
        threads: usize,
    ) -> Result<Self, SmallLoadError> {
        let (heads, head_dim, width) = (dock.num_heads, dock.head_dim, dock.width());
        let fused = FusedDock::load(w, dock, hub, threads)?;
        Ok(Self {
            query: w.tensor("progress.query", &[width], Init::Normal(1.0))?,
            out: Linear::load(w, "progress.out", width, 1, true)?,
            scratch: AttentionScratch::new(heads, head_dim, 1, fused.tokens()),
            attn: vec![0.0; width],
            fused,
        })
    }

    /// The progress from the fused cache (already docked).
    pub fn score(&mut self) -> f32 {
        let width = self.query.len();
        let seg = [KvSegment {
            k: &self.fused.fused_k,
            v: &self.fused.fused_v,
            rows: self.fused.tokens(),
            stride: width,
        }];
        attention(
            &self.query,
            1,
            width,
            &seg,
            &mut self.attn,
            &mut self.scratch,
            false,
        );
        let mut logit = [0.0f32];
        self.out.forward(&self.attn, 1, &mut logit, Par::Seq);
        1.0 / (1.0 + kernels::act::exp(-logit[0]))
    }

    /// Docks `kv`, then the progress.
    pub fn forward(&mut self, kv: &KvCache<'_>) -> f32 {
        self.fused.fuse(kv);
        self.score()
    }
}
