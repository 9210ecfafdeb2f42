//! `kind = "progress"`: task progress in [0, 1] ([`models::progress::Progress`] behind its
//! table). One learned query token attends over the fused hub cache (one docked layer):
//! `p = sigmoid(out(attn(query, K̃, Ṽ)))`.

use crate::head::{DockedHead, HeadBuildError, HeadError, HeadOutcome};
use crate::heads::small::build_small;
use models::progress::Progress;
use shm_types::{KvCacheView, KvShape, OutputStatus};
use wam_runtime::config::HeadEntry;

/// The progress head: the network and the hub's shape it was built for.
pub struct ProgressHead {
    pub net: Progress,
    kv: KvShape,
}

impl ProgressHead {
    /// Builds the head from its `[heads.NAME]` table.
    pub fn from_entry(entry: &HeadEntry, kv: KvShape) -> Result<Self, HeadBuildError> {
        build_small(entry, kv, |w, cfg, kv, threads| {
            Ok(Self {
                net: Progress::load(w, cfg.dock_config(), kv, threads)?,
                kv,
            })
        })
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
        out[0] = self.net.forward(kv);
        Ok(HeadOutcome {
            status: OutputStatus::Ok,
            kv_bytes_read: kv.kv_bytes(),
        })
    }

    crate::docks_at_hub!(net.fused, |h, _seq, out| out[0] = h.net.score());
}
