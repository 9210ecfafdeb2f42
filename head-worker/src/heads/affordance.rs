//! `kind = "affordance"`: where to act. Each token of the frame scores its fused hub value
//! (one docked layer): `s_t = score(Ṽ_t)`, and a softmax over the (h, w) tokens of the newest
//! frame gives a heatmap `[h, w]` that sums to 1 (the grid comes from the KV header).

use crate::head::{DockedHead, HeadBuildError, HeadError, HeadOutcome};
use crate::heads::small::{build_small, load_dock};
use kernels::Par;
use models::fusion::full::Dock;
use models::Linear;
use shm_types::{KvCacheView, KvShape, OutputStatus};
use wam_runtime::config::HeadEntry;

pub struct AffordanceHead {
    pub dock: Dock,
    /// `affordance.score`: Linear(D'_a → 1).
    pub score: Linear,
    pub fused_k: Vec<f32>,
    pub fused_v: Vec<f32>,
    scores: Vec<f32>,
    shape: [u32; 2],
    kv: KvShape,
}

impl AffordanceHead {
    pub fn from_entry(entry: &HeadEntry, kv: KvShape) -> Result<Self, HeadBuildError> {
        build_small(entry, kv, |w, cfg, kv, threads| {
            let dock = load_dock(w, cfg, kv, threads)?;
            let width = cfg.num_heads * cfg.head_dim;
            let score = Linear::load(w, "affordance.score", width, 1, true)?;
            let n = dock.fused_len();
            Ok(Self {
                scores: vec![0.0; dock.tokens()],
                dock,
                score,
                fused_k: vec![0.0; n],
                fused_v: vec![0.0; n],
                shape: [kv.grid[1], kv.grid[2]],
                kv,
            })
        })
    }

    /// The heatmap `[h, w]` of the newest frame from already fused values.
    pub fn heatmap(&mut self, out: &mut [f32]) {
        let s = self.dock.tokens();
        self.score
            .forward(&self.fused_v, s, &mut self.scores, Par::Seq);
        let hw = (self.shape[0] * self.shape[1]) as usize;
        out[..hw].copy_from_slice(&self.scores[s - hw..]);
        kernels::act::softmax_rows(&mut out[..hw], hw, 1.0);
    }
}

impl DockedHead for AffordanceHead {
    fn kind(&self) -> &'static str {
        "affordance"
    }

    fn expected_kv(&self) -> &KvShape {
        &self.kv
    }

    fn output_shape(&self) -> &[u32] {
        &self.shape
    }

    fn forward(&mut self, kv: &KvCacheView<'_>, out: &mut [f32]) -> Result<HeadOutcome, HeadError> {
        self.dock.fuse(kv, &mut self.fused_k, &mut self.fused_v);
        self.heatmap(out);
        Ok(HeadOutcome {
            status: OutputStatus::Ok,
            kv_bytes_read: kv.kv_bytes(),
        })
    }

    crate::docks_at_hub!(|h, _seq, out| h.heatmap(out));
}
