//! The hub: receives frames, computes the KV cache of every layer directly into the loaned
//! shared-memory sample, and publishes it once for every docked head.
//!
//! KV sources: [`models::wan`] (the Wan2.2-TI2V-5B DiT over the conditioning frame, docs/design.md §5.1) and
//! [`synthetic`] (a deterministic pattern of any shape, for profiling and integrity checks).
//! [`models::vae`]: the Wan2.2 VAE encoder that turns an RGB8 camera frame into the latent (docs/design.md
//! §5.6). Both models live in `dit` beside their configs (`[hub.model]`, `[hub.vae]`).

pub mod engine;
pub mod frame;
pub mod handoff;
pub mod prompts;
pub mod receive;
pub mod synthetic;
