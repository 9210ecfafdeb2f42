//! The docking math (docs/design.md §5.2, §13): how a head reads the hub's cache into its own
//! feature space, on the cache as it lies (f32 or bf16).
//!
//! - [`full`]: the paper's KV-Fusion (channel projections, a learned layer mix per head, key
//!   norm) with video–action RoPE realignment;
//! - [`lite`]: the released Lite KV-Fusion (a per-head softmax over the hub's layers, no
//!   projection), the released model's options and position interfaces, and [`ActionDock`],
//!   either docking behind one type;
//! - [`docked`]: the docked view, a fused cache of `L_a` layers that a dock process publishes
//!   for its head (`dock_at = "hub"`), written and read back.

pub mod docked;
pub mod full;
pub mod lite;

pub use docked::{docked_shape_of, read_docked, write_docked, DockedViewError};
pub use full::{Dock, DockBuildError, DockConfig, Fusion};
pub use lite::ActionDock;

use checkpoint::WeightSource;
use kv_format::{KvCache, KvShape};

/// A network whose docking can run in a process of its own beside the hub (`dock_at = "hub"`):
/// the dock process fuses and publishes the docked view, the head reads it back and computes
/// the rest, the same output bit for bit as docking in the head.
pub trait SplitDocking {
    /// The docked view's shape: `L_a` layers of fused K̃ and Ṽ on the hub's token grid.
    fn docked_shape(&self) -> KvShape;

    /// The dock process's half: docks `kv` and writes the docked view into `docked`.
    fn fuse_docked(&mut self, kv: &KvCache<'_>, docked: &mut [f32]);

    /// The head's half: reads a docked view back into the network's fused K̃, Ṽ.
    fn read_docked(&mut self, docked: &KvCache<'_>) -> Result<(), DockedViewError>;
}

/// The paper's KV-Fusion with the fused K̃, Ṽ it docks into (`[L_a, S_v, D'_a]` each, sized
/// once): the docking of the small heads.
pub struct FusedDock {
    pub dock: Dock,
    pub fused_k: Vec<f32>,
    pub fused_v: Vec<f32>,
}

impl FusedDock {
    /// Loads the dock's weights (`dock.*`) for `hub`.
    pub fn load(
        w: &mut dyn WeightSource,
        cfg: DockConfig,
        hub: KvShape,
        threads: usize,
    ) -> Result<Self, DockBuildError> {
        let dock = Dock::load(w, cfg, hub, threads)?;
        let n = dock.fused_len();
        Ok(Self {
            dock,
            fused_k: vec![0.0; n],
            fused_v: vec![0.0; n],
        })
    }

    /// Docks `kv` into the fused K̃, Ṽ.
    pub fn fuse(&mut self, kv: &KvCache<'_>) {
        self.dock.fuse(kv, &mut self.fused_k, &mut self.fused_v);
    }

    /// Tokens of the fused cache.
    pub fn tokens(&self) -> usize {
        self.dock.tokens()
    }
}

impl SplitDocking for FusedDock {
    fn docked_shape(&self) -> KvShape {
        self.dock.docked_shape()
    }

    fn fuse_docked(&mut self, kv: &KvCache<'_>, docked: &mut [f32]) {
        self.dock
            .fuse_docked(kv, &mut self.fused_k, &mut self.fused_v, docked);
    }

    fn read_docked(&mut self, docked: &KvCache<'_>) -> Result<(), DockedViewError> {
        read_docked(docked, &mut self.fused_k, &mut self.fused_v)
    }
}
