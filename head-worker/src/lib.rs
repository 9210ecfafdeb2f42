//! Docked heads: processes that read the hub's KV cache in place from shared memory and publish
//! their outputs.
//!
//! - [`head`]: the [`head::DockedHead`] trait every head implements, and its types;
//! - [`construct`]: the one construction path (table → weights at the head's precision → head);
//! - [`registry`]: the one table of head kinds, which builds a head from its `[heads.NAME]` table.
//! - [`heads`]: the heads themselves, one file each;
//! - [`fusion`] and [`lite_fusion`]: the docking math (the paper's KV-Fusion with RoPE
//!   realignment, and the released Lite KV-Fusion with its model options);
//! - [`docked_view`]: the fused K̃, Ṽ a dock process publishes for its head, written and read;
//! - [`dock_process`]: the process that docks beside the hub for a `dock_at = "hub"` head;
//! - [`serve`]: the head process's loop, with the dock check ([`serve::DockCheck`] refuses a
//!   cache of another shape or dtype before a byte is read).
//! - [`paper`]: the paper-shape case the benchmarks run.
//!
//! The process plumbing (docking check, transport, timing, configuration) is shared by all heads
//! and lives in the `head-worker` binary.

pub mod construct;
pub mod dock_process;
pub mod docked_view;
pub mod fusion;
pub mod head;
pub mod heads;
pub mod lite_fusion;
pub mod paper;
pub mod registry;
pub mod serve;
