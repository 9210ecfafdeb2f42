//! The hub: receives frames, computes the KV cache of every layer directly into the loaned
//! shared-memory sample, and publishes it once for every docked head.
//!
//! KV sources: [`models::wan`] (the Wan2.2-TI2V-5B DiT over the conditioning frame, docs/design.md §5.1) and
//! [`synthetic`] (a deterministic pattern of any shape, for profiling and integrity checks).
//! [`models::vae`]: the Wan2.2 VAE encoder that turns an RGB8 camera frame into the latent (docs/design.md
//! §5.6). Both models live in `models`, their configs (`[hub.model]`, `[hub.vae]`) in `model-config`.
//!
//! The processes: [`serve`] (`hub-worker serve`, the pipeline's hub: [`receive`] and
//! [`handoff`] take its frames, [`frame`] checks them, [`engine`] fills their KV with the prompt
//! [`prompt_cache`] picks, asking the text encoder through [`text`] for new ones) and [`once`]
//! (`hub-worker once`, one observation file in, one KV file out).

pub mod engine;
pub mod frame;
pub mod handoff;
pub mod once;
pub mod prompt_cache;
pub mod prompts;
pub mod receive;
pub mod serve;
pub mod synthetic;
pub mod text;
