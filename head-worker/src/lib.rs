//! Docked heads: processes that read the hub's KV cache in place from shared memory and publish
//! their outputs.
//!
//! - [`head`]: the [`head::DockedHead`] trait every head implements, and its types;
//! - [`construct`]: the one construction path (table → weights at the head's precision → head);
//! - [`registry`]: the one table of head kinds, which builds a head from its `[heads.NAME]` table.
//! - [`heads`]: the heads themselves, one file each;
//! - [`dock_process`]: the process that docks beside the hub for a `dock_at = "hub"` head;
//! - [`serve`]: the head process's loop, with the dock check ([`serve::DockCheck`] refuses a
//!   cache of another shape or dtype before a byte is read).
//! - [`paper`]: the paper-shape case the benchmarks run;
//! - [`once`]: `head-worker once`, one KV file in, one output file out.
//!
//! The process plumbing (docking check, transport, timing, configuration) is shared by all heads
//! and lives in the `head-worker` binary.

pub mod construct;
pub mod dock_process;
pub mod head;
pub mod heads;
pub mod once;
pub mod paper;
pub mod registry;
pub mod serve;
