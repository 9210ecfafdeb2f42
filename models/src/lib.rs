//! The networks, each loaded once from a weight source and run into preallocated buffers on the
//! kernels (docs/design.md §5): the hub's Wan2.2-TI2V-5B DiT over the conditioning frame and the Wan2.2
//! VAE encoder, and the layers they and the heads are built of.
//!
//! - [`linear`]: `Linear(x) = x·Wᵀ + b`, W of either precision behind one type;
//! - [`modules`]: the time and text embeddings, the attention projections, the FFN;
//! - [`block`]: the one Wan2.2 DiT block forward of the hub, MoT and the action head;
//! - [`wan`]: the hub's DiT, writing every layer's K and V straight into the KV payload;
//! - [`vae`]: the Wan2.2 VAE encoder;
//! - [`action`]: the Faster-WAM action expert; [`expert`]: what the action experts share;
//! - [`mot`]: Fast-WAM's MoT expert, the baseline;
//! - [`affordance`], [`progress`]: the small docked networks;
//! - [`fusion`]: the docking math, the paper's KV-Fusion and the released Lite KV-Fusion;
//! - [`flow`]: the flow-matching sampler of the action experts, and PyTorch's `randn`;
//! - [`text_context`]: a head's cross-attention context from the cache's context section.
//! - [`umt5`]: UMT5's encoder, the prompt encoder (instructions as text).

pub mod action;
pub mod affordance;
pub mod block;
pub mod expert;
pub mod flow;
pub mod fusion;
pub mod linear;
pub mod modules;
pub mod mot;
pub mod progress;
pub mod text_context;
pub mod umt5;
pub mod vae;
pub mod wan;

pub use linear::{Linear, Precision};
