//! `kind = "progress"`: task progress in [0, 1]. One learned query token attends over the fused
//! hub cache (one docked layer): `p = sigmoid(out(attn(query, K̃, Ṽ)))`. The query sits at
//! position 0, so its 1D rotation is the identity.

use crate::head::{DockedHead, HeadBuildError, HeadError, HeadOutcome};
use crate::heads::small::{build_small, load_dock};
use checkpoint::Init;
use kernels::attention::{attention, AttentionScratch, KvSegment};
use kernels::Par;
use models::fusion::full::Dock;
use models::Linear;
use shm_types::{KvCacheView, KvShape, OutputStatus};
use wam_runtime::config::HeadEntry;

pub struct ProgressHead {
    pub dock: Dock,
    /// `progress.query [D'_a]`.
    pub query: Vec<f32>,
    /// `progress.out`: Linear(D'_a → 1).
    pub out: Linear,
    pub fused_k: Vec<f32>,
    pub fused_v: Vec<f32>,
    attn: Vec<f32>,
    scratch: AttentionScratch,
    kv: KvShape,
}

impl ProgressHead {
    pub fn from_entry(entry: &HeadEntry, kv: KvShape) -> Result<Self, HeadBuildError> {
        build_small(entry, kv, |w, cfg, kv, threads| {
            let dock = load_dock(w, cfg, kv, threads)?;
            let width = cfg.num_heads * cfg.head_dim;
            let query = w.tensor("progress.query", &[width], Init::Normal(1.0))?;
            let out = Linear::load(w, "progress.out", width, 1, true)?;
            let n = dock.fused_len();
            Ok(Self {
                scratch: AttentionScratch::new(cfg.num_heads, cfg.head_dim, 1, dock.tokens()),
                dock,
                query,
                out,
                fused_k: vec![0.0; n],
                fused_v: vec![0.0; n],
                attn: vec![0.0; width],
                kv,
            })
        })
    }

    /// Progress from already fused K̃, Ṽ.
    pub fn score(&mut self) -> f32 {
        let width = self.query.len();
        let s = self.dock.tokens();
        let seg = [KvSegment {
            k: &self.fused_k,
            v: &self.fused_v,
            rows: s,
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
}

impl DockedHead for ProgressHead {
    fn kind(&self) -> &'static str {
        "progress"
    }

    fn expected_kv(&self) -> &KvShape {
        &self.kv
    }

    fn output_shape(&self) -> &[u32] {
        &[1]
    }

    fn forward(&mut self, kv: &KvCacheView<'_>, out: &mut [f32]) -> Result<HeadOutcome, HeadError> {
        self.dock.fuse(kv, &mut self.fused_k, &mut self.fused_v);
        out[0] = self.score();
        Ok(HeadOutcome {
            status: OutputStatus::Ok,
            kv_bytes_read: kv.kv_bytes(),
        })
    }

    crate::docks_at_hub!(|h, _seq, out| out[0] = h.score());
}
