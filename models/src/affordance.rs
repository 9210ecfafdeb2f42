//! The affordance network (docs/design.md §5.5): where to act. Each token of the frame scores
//! its fused hub value (one docked layer): `s_t = score(Ṽ_t)`, and a softmax over the (h, w)
//! tokens of the newest frame gives a heatmap `[h, w]` that sums to 1.

use crate::fusion::{DockBuildError, DockConfig, FusedDock};
use crate::Linear;
use checkpoint::{WeightError, WeightSource};
use kernels::Par;
use kv_format::{KvCache, KvShape};

/// The docking and the per-token score `affordance.score [1, D'_a]`.
pub struct Affordance {
    pub fused: FusedDock,
    pub score: Linear,
    scores: Vec<f32>,
    /// The heatmap's grid (h, w): the hub's token grid without its frames.
    pub grid: [u32; 2],
}

/// Loading a small network failed.
#[derive(Debug, thiserror::Error)]
pub enum SmallLoadError {
    /// Its docking does not fit the hub.
    #[error(transparent)]
    Dock(#[from] DockBuildError),
    /// A tensor is missing, of the wrong shape or of an unsupported dtype.
    #[error(transparent)]
    Weights(#[from] WeightError),
}

impl Affordance {
    pub fn load(
        w: &mut dyn WeightSource,
        dock: DockConfig,
        hub: KvShape,
        threads: usize,
    ) -> Result<Self, SmallLoadError> {
        let width = dock.width();
        let fused = FusedDock::load(w, dock, hub, threads)?;
        Ok(Self {
            score: Linear::load(w, "affordance.score", width, 1, true)?,
            scores: vec![0.0; fused.tokens()],
            fused,
            grid: [hub.grid[1], hub.grid[2]],
        })
    }

    /// The heatmap `[h, w]` from the fused values (already docked).
    pub fn heatmap(&mut self, out: &mut [f32]) {
        let s = self.fused.tokens();
        self.score
            .forward(&self.fused.fused_v, s, &mut self.scores, Par::Seq);
        let hw = (self.grid[0] * self.grid[1]) as usize;
        out[..hw].copy_from_slice(&self.scores[s - hw..]);
        kernels::act::softmax_rows(&mut out[..hw], hw, 1.0);
    }

    /// Docks `kv`, then the heatmap.
    pub fn forward(&mut self, kv: &KvCache<'_>, out: &mut [f32]) {
        self.fused.fuse(kv);
        self.heatmap(out);
    }
}
