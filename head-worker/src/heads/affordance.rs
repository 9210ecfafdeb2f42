//! `kind = "affordance"`: where to act ([`models::affordance::Affordance`] behind its table).
//! Each token of the frame scores its fused hub value (one docked layer): `s_t = score(Ṽ_t)`,
//! and a softmax over the (h, w) tokens of the newest frame gives a heatmap `[h, w]` that sums
//! to 1 (the grid comes from the KV header).

use crate::head::{DockedHead, HeadBuildError, HeadError, HeadOutcome};
use crate::heads::small::build_small;
use models::affordance::Affordance;
use shm_types::{KvCacheView, KvShape, OutputStatus};
use wam_runtime::config::HeadEntry;

/// The affordance head: the network and the hub's shape it was built for.
pub struct AffordanceHead {
    pub net: Affordance,
    shape: [u32; 2],
    kv: KvShape,
}

impl AffordanceHead {
    /// Builds the head from its `[heads.NAME]` table.
    pub fn from_entry(entry: &HeadEntry, kv: KvShape) -> Result<Self, HeadBuildError> {
        build_small(entry, kv, |w, cfg, kv, threads| {
            let net = Affordance::load(w, cfg.dock_config(), kv, threads)?;
            Ok(Self {
                shape: net.grid,
                net,
                kv,
            })
        })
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
        self.net.forward(kv, out);
        Ok(HeadOutcome {
            status: OutputStatus::Ok,
            kv_bytes_read: kv.kv_bytes(),
        })
    }

    crate::docks_at_hub!(net.fused, |h, _seq, out| h.net.heatmap(out));
}
