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
