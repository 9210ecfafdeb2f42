//! The hub: receives frames, computes the KV cache of every layer directly into the loaned
//! shared-memory sample, and publishes it once for every docked head.
//!
//! KV sources: [`synthetic`] (a deterministic pattern of any shape, for profiling and integrity
//! checks). The Wan2.2 model source is not built yet.

pub mod frame;
pub mod synthetic;
