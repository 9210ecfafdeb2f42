//! The shared-memory ABI of the WAM runtime (docs/design.md §2).
//!
//! Everything two processes must agree on lives here and nowhere else:
//! - [`abi`]: the `#[repr(C)]` headers that travel in front of every payload,
//! - [`layout`]: where layer ℓ's K or V of token j, channel c lies in a KV payload, and the
//!   model fingerprint that a docked head checks before it reads a byte,
//! - [`dtype`]: the KV payload's element type (f32 or bf16) and typed views of it (from the
//!   `kv-format` crate, which the kernels and models use without the transport),
//! - [`prompt`]: the headers of the text encoder's channels (a prompt asked for, its context),
//! - [`services`]: the iceoryx2 service names under a namespace,
//! - [`qos`]: the delivery modes (`latest`, `lossless`) and the one function that turns them
//!   into iceoryx2 service and port settings, plus typed helpers that open the channels.

pub mod abi;
/// The payload's element type and its views ([`kv_format::dtype`]).
pub use kv_format::dtype;
pub mod layout;
pub mod pattern;
pub mod prompt;
pub mod qos;
pub mod services;

pub use abi::{
    FrameEncoding, FrameHeader, HeadOutputHeader, KvHeader, OutputStatus, SwapMessage, ABI_VERSION,
    FRAME_PROMPT_PENDING, FRAME_REJECTED, MAX_PROPRIO, PROMPT_TEXT_MAX, SWAP_READY, SWAP_TAKEOVER,
};
pub use dtype::{KvBuffer, KvDtype, KvValues, KvValuesMut};
pub use layout::{
    rope3d_split, DockError, KvCache, KvCacheView, KvLayout, KvPart, KvShape, RopeSplitError,
};
pub use qos::{ChannelError, ChannelQos, Delivery};
pub use services::{ServiceNameError, ServiceNames};
