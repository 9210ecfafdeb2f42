//! The KV cache's format as plain data, without the transport: the element type of a payload
//! (f32 or bf16 bits, and typed views of them), where each layer's K and V, the context and the
//! raw keys lie, the cache's shape and its fingerprint, a cache read in place ([`KvCache`]), and
//! the 3D RoPE's split of a head's channels.
//!
//! The kernels read and write the cache through these types, the models write it, and
//! `shm-types` puts them behind the shared-memory headers; none of them depends on iceoryx2.

pub mod dtype;
pub mod layout;
pub mod shape;

pub use dtype::{KvBuffer, KvDtype, KvValues, KvValuesMut};
pub use layout::{rope3d_split, KvLayout, KvPart, RopeSplitError};
pub use shape::{KvCache, KvShape};
