//! Docked heads: processes that read the hub's KV cache in place from shared memory and publish
//! their outputs.
//!
//! - [`head`]: the [`head::DockedHead`] trait every head implements, and its types;
//! - [`construct`]: the one construction path (table → weights at the head's precision → head);
//! - [`registry`]: the one table of head kinds, which builds a head from its `[heads.NAME]` table.
//! - [`heads`]: the heads themselves, one file each.
//! - [`paper`]: the paper-shape case the benchmarks run.
//!
//! The process plumbing (docking check, transport, timing, configuration) is shared by all heads
//! and lives in the `head-worker` binary.

pub mod construct;
pub mod dock;
pub mod docking;
pub mod head;
pub mod heads;
pub mod lite;
pub mod paper;
pub mod registry;
pub mod serve;
