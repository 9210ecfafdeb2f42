//! Headers that travel in front of every payload (docs/design.md §2).
//!
//! All timestamps are CLOCK_MONOTONIC nanoseconds, comparable across processes on one host.
//! A header carries every stage timestamp seen so far, so the process at the end of a hop can
//! compute that hop without asking anyone. Field order is chosen so that no header has padding:
//! the unit tests pin every size and offset, and the Python client's ctypes mirrors them.

use iceoryx2::prelude::ZeroCopySend;

/// Bumped whenever a header's layout or meaning changes. Readers refuse other versions.
pub const ABI_VERSION: u32 = 4;
/// Proprio values a frame header can carry (LIBERO uses 8, RoboTwin 14).
pub const MAX_PROPRIO: usize = 32;
/// Prompt text bytes a frame header carries beside the prompt's sha256: room for the 128 UMT5
/// tokens Fast-WAM keeps of a prompt (about 4 to 6 bytes a token in English), so that the hub's
/// text encoder gets the whole of what it encodes (`text_encoder::online`).
pub const PROMPT_TEXT_MAX: usize = 1023;

/// How the bytes of a frame payload are to be read.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u32)]
pub enum FrameEncoding {
    /// A latent `[C_in, F, H_l, W_l]` as little-endian f32 bytes.
    LatentF32 = 0,
    /// Camera images `[H, W, 3]` u8 (needs the hub's VAE encoder).
    Rgb8 = 1,
}

impl FrameEncoding {
    pub fn from_u32(v: u32) -> Option<Self> {
        match v {
            0 => Some(Self::LatentF32),
            1 => Some(Self::Rgb8),
            _ => None,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Self::LatentF32 => "latent_f32",
            Self::Rgb8 => "rgb8",
        }
    }
}

/// Header of `<ns>/frames`: one observation from the producer to the hub.
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[repr(C)]
#[type_name("wam::FrameHeader")]
pub struct FrameHeader {
    pub abi_version: u32,
    /// A [`FrameEncoding`] as u32.
    pub encoding: u32,
    /// Consecutive per producer start, from 0.
    pub seq: u64,
    /// The caller's own id for this observation (the producer uses the seq).
    pub frame_id: u64,
    /// When the fixed-rate schedule intended this frame to be sent (the e2e origin).
    pub t_intended_ns: u64,
    /// When the producer published it.
    pub t_publish_ns: u64,
    /// Payload shape, `ndim` entries used (latent: C, F, H, W; rgb8: H, W, 3).
    pub shape: [u32; 4],
    pub ndim: u32,
    pub proprio_len: u32,
    pub proprio: [f32; MAX_PROPRIO],
    /// Length of the payload in bytes; must equal the product of `shape` times the element size.
    pub payload_bytes: u64,
    /// sha256 of the full prompt string (the key of a prompt-embedding file).
    pub prompt_sha256: [u8; 32],
    /// Bytes of `prompt_text` in use.
    pub prompt_len: u32,
    /// 1 when the prompt was longer than [`PROMPT_TEXT_MAX`] bytes and the text is cut.
    pub prompt_truncated: u32,
    /// The prompt's first bytes, UTF-8; the last byte is always 0.
    pub prompt_text: [u8; PROMPT_TEXT_MAX + 1],
}

impl Default for FrameHeader {
    fn default() -> Self {
        Self {
            abi_version: ABI_VERSION,
            encoding: FrameEncoding::LatentF32 as u32,
            seq: 0,
            frame_id: 0,
            t_intended_ns: 0,
            t_publish_ns: 0,
            shape: [0; 4],
            ndim: 0,
            proprio_len: 0,
            proprio: [0.0; MAX_PROPRIO],
            payload_bytes: 0,
            prompt_sha256: [0; 32],
            prompt_len: 0,
            prompt_truncated: 0,
            prompt_text: [0; PROMPT_TEXT_MAX + 1],
        }
    }
}

impl FrameHeader {
    /// The shape entries in use.
    pub fn dims(&self) -> &[u32] {
        &self.shape[..(self.ndim as usize).min(4)]
    }

    pub fn proprio(&self) -> &[f32] {
        &self.proprio[..(self.proprio_len as usize).min(MAX_PROPRIO)]
    }

    /// Stores the prompt's sha256 and as much of its text as fits (cut at a char boundary).
    pub fn set_prompt(&mut self, prompt: &str) {
        self.prompt_sha256 = prompt_sha256(prompt);
        let mut end = prompt.len().min(PROMPT_TEXT_MAX);
        while !prompt.is_char_boundary(end) {
            end -= 1;
        }
        self.prompt_text = [0; PROMPT_TEXT_MAX + 1];
        self.prompt_text[..end].copy_from_slice(&prompt.as_bytes()[..end]);
        self.prompt_len = end as u32;
        self.prompt_truncated = u32::from(end < prompt.len());
    }

    /// The stored prompt text (possibly cut, see `prompt_truncated`).
    pub fn prompt_text(&self) -> &str {
        let n = (self.prompt_len as usize).min(PROMPT_TEXT_MAX);
        std::str::from_utf8(&self.prompt_text[..n]).unwrap_or("<prompt is not UTF-8>")
    }

    pub fn prompt_sha256_hex(&self) -> String {
        sha256_hex(&self.prompt_sha256)
    }
}

/// The sha256 of a prompt's UTF-8 bytes: what a frame carries and what names its embedding in
/// the hub's prompts file and in Fast-WAM's cache.
pub fn prompt_sha256(prompt: &str) -> [u8; 32] {
    use sha2::Digest;
    sha2::Sha256::digest(prompt.as_bytes()).into()
}

/// A sha256 in lowercase hex.
pub fn sha256_hex(sha: &[u8; 32]) -> String {
    sha.iter().map(|b| format!("{b:02x}")).collect()
}

/// Header of `<ns>/kv`: the 30-layer KV cache of one frame, published once, read by every head.
#[derive(Debug, Clone, Copy, Default, ZeroCopySend)]
#[repr(C)]
#[type_name("wam::KvHeader")]
pub struct KvHeader {
    pub abi_version: u32,
    /// A [`crate::KvDtype`] as u32: 0 = f32, 1 = bf16 (two values a storage word).
    pub dtype: u32,
    /// The frame's sequence number.
    pub seq: u64,
    /// Consecutive per hub start: a reader's gaps in it are its drops.
    pub kv_seq: u64,
    pub frame_id: u64,
    pub t_intended_ns: u64,
    pub t_frame_publish_ns: u64,
    pub t_hub_receive_ns: u64,
    pub t_hub_start_ns: u64,
    pub t_kv_publish_ns: u64,
    /// [`crate::KvShape::fingerprint`] of the shape below.
    pub fingerprint: u64,
    pub rope_theta: f64,
    pub num_layers: u32,
    pub num_tokens: u32,
    /// Token grid (f, h, w); tokens are in (f, h, w) row-major order.
    pub grid: [u32; 3],
    /// D'_v = num_heads × head_dim.
    pub kv_dim: u32,
    pub num_heads: u32,
    pub head_dim: u32,
    /// Channels of each head rotated by t, h and w (3D RoPE, docs/design.md §4).
    pub rope_split: [u32; 3],
    /// L_t + 1 (prompt rows plus the proprio row; L_t when proprio_dim = 0).
    pub context_rows: u32,
    pub text_dim: u32,
    /// 0 = synthetic pattern, 1 = the Wan2.2 model.
    pub kv_source: u32,
    /// Bit 0 ([`FRAME_REJECTED`]): the frame was rejected and this KV must not be used (outputs
    /// are flagged). Bit 1 ([`FRAME_PROMPT_PENDING`]): the frame's own prompt was not encoded
    /// yet; this KV used the previous one.
    pub frame_flags: u32,
    /// The sha256 of the prompt this KV was computed with (the frame's own, unless
    /// [`FRAME_PROMPT_PENDING`]).
    pub prompt_sha256: [u8; 32],
    /// The payload's optional sections, as bits: [`KV_SECTION_RAW_KEYS`].
    pub sections: u32,
    /// Number of values (of `dtype`) in the payload; the sample holds
    /// [`crate::KvDtype::words`] of them as `[f32]` storage words.
    pub payload_len: u64,
    /// The number of the prompt this KV was computed with: the hub numbers its prompts 1, 2, ...
    /// in the order their contexts became ready in this hub start (0: none, a refused frame).
    pub prompt_seq: u64,
}

/// `KvHeader::sections` bit: after the context section the payload holds every layer's keys
/// before their norm and RoPE, `W_k h + b_k` `[L_v, S_v, D'_v]` (published when a docked head
/// mixes them: the released Faster-WAM's `fuse_then_norm_rope`, docs/design.md §13).
pub const KV_SECTION_RAW_KEYS: u32 = 1;

/// `KvHeader::frame_flags` bit: the frame was refused; the payload must not be read, and every
/// head answers with an [`OutputStatus::InputRejected`] output.
pub const FRAME_REJECTED: u32 = 1;

/// `KvHeader::frame_flags` bit: the frame's prompt is being encoded (`[text_encoder]`), and the
/// hub went on with the prompt of its previous frame (`prompt_sha256`, `prompt_seq` say which).
pub const FRAME_PROMPT_PENDING: u32 = 2;

/// What a head says about one output.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u32)]
pub enum OutputStatus {
    Ok = 0,
    /// The checksum head found bytes that differ from the expected pattern.
    Mismatch = 1,
    /// The input frame was rejected upstream: the values must not be used.
    InputRejected = 2,
}

impl OutputStatus {
    pub fn from_u32(v: u32) -> Option<Self> {
        match v {
            0 => Some(Self::Ok),
            1 => Some(Self::Mismatch),
            2 => Some(Self::InputRejected),
            _ => None,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Self::Ok => "ok",
            Self::Mismatch => "mismatch",
            Self::InputRejected => "input_rejected",
        }
    }
}

/// Header of `<ns>/heads/<name>/out`: one head's output for one frame.
#[derive(Debug, Clone, Copy, Default, ZeroCopySend)]
#[repr(C)]
#[type_name("wam::HeadOutputHeader")]
pub struct HeadOutputHeader {
    pub abi_version: u32,
    /// An [`OutputStatus`] as u32.
    pub status: u32,
    pub seq: u64,
    /// Consecutive per head start: a reader's gaps in it are its drops.
    pub out_seq: u64,
    pub frame_id: u64,
    pub t_intended_ns: u64,
    pub t_frame_publish_ns: u64,
    pub t_hub_receive_ns: u64,
    pub t_hub_start_ns: u64,
    pub t_kv_publish_ns: u64,
    pub t_head_receive_ns: u64,
    pub t_head_publish_ns: u64,
    /// The fingerprint of the KV this output was computed from.
    pub hub_fingerprint: u64,
    /// Bytes of shared-memory KV the head read for this output.
    pub kv_bytes_read: u64,
    /// Output shape, `ndim` entries used.
    pub shape: [u32; 4],
    pub ndim: u32,
    /// The KV's `frame_flags` ([`FRAME_REJECTED`], [`FRAME_PROMPT_PENDING`]).
    pub kv_flags: u32,
    /// Number of f32 values in the payload.
    pub payload_len: u64,
    /// The KV's `prompt_seq`: which of the hub's prompts this output was computed with.
    pub prompt_seq: u64,
}

impl HeadOutputHeader {
    pub fn dims(&self) -> &[u32] {
        &self.shape[..(self.ndim as usize).min(4)]
    }
}

/// One field of a header, for other languages' mirrors of the ABI (`wamctl abi`).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FieldLayout {
    pub name: &'static str,
    pub offset: usize,
    pub size: usize,
}

/// One header's layout: what the Python client's ctypes structures are checked against.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct StructLayout {
    pub name: &'static str,
    pub type_name: &'static str,
    pub size: usize,
    pub align: usize,
    pub fields: Vec<FieldLayout>,
}

macro_rules! layout {
    ($t:ty, $type_name:expr, [$($f:ident),* $(,)?]) => {{
        let d = <$t>::default();
        StructLayout {
            name: stringify!($t),
            type_name: $type_name,
            size: std::mem::size_of::<$t>(),
            align: std::mem::align_of::<$t>(),
            fields: vec![$(FieldLayout {
                name: stringify!($f),
                offset: std::mem::offset_of!($t, $f),
                size: std::mem::size_of_val(&d.$f),
            }),*],
        }
    }};
}

/// Every header of the ABI with every field, in declaration order (a test checks that the fields
/// tile each struct exactly, so none can be missing here).
pub fn layouts() -> Vec<StructLayout> {
    vec![
        layout!(
            FrameHeader,
            "wam::FrameHeader",
            [
                abi_version,
                encoding,
                seq,
                frame_id,
                t_intended_ns,
                t_publish_ns,
                shape,
                ndim,
                proprio_len,
                proprio,
                payload_bytes,
                prompt_sha256,
                prompt_len,
                prompt_truncated,
                prompt_text,
            ]
        ),
        layout!(
            KvHeader,
            "wam::KvHeader",
            [
                abi_version,
                dtype,
                seq,
                kv_seq,
                frame_id,
                t_intended_ns,
                t_frame_publish_ns,
                t_hub_receive_ns,
                t_hub_start_ns,
                t_kv_publish_ns,
                fingerprint,
                rope_theta,
                num_layers,
                num_tokens,
                grid,
                kv_dim,
                num_heads,
                head_dim,
                rope_split,
                context_rows,
                text_dim,
                kv_source,
                frame_flags,
                prompt_sha256,
                sections,
                payload_len,
                prompt_seq,
            ]
        ),
        layout!(
            HeadOutputHeader,
            "wam::HeadOutputHeader",
            [
                abi_version,
                status,
                seq,
                out_seq,
                frame_id,
                t_intended_ns,
                t_frame_publish_ns,
                t_hub_receive_ns,
                t_hub_start_ns,
                t_kv_publish_ns,
                t_head_receive_ns,
                t_head_publish_ns,
                hub_fingerprint,
                kv_bytes_read,
                shape,
                ndim,
                kv_flags,
                payload_len,
                prompt_seq,
            ]
        ),
    ]
}

/// Views little-endian f32 bytes in place. `None` when the slice is misaligned or its length is
/// not a multiple of 4 (frame payloads start 8-aligned behind their 8-aligned header, so this holds).
pub fn bytes_as_f32(bytes: &[u8]) -> Option<&[f32]> {
    // SAFETY: every bit pattern is a valid f32, and `align_to` only puts correctly aligned,
    // fully contained elements into the middle slice; we reject anything left over.
    let (head, body, tail) = unsafe { bytes.align_to::<f32>() };
    (head.is_empty() && tail.is_empty()).then_some(body)
}

/// `SwapMessage::kind`: a new process of a head has docked and computes every frame from `seq` on.
pub const SWAP_READY: u32 = 1;
/// `SwapMessage::kind`: the head's serving process stops before frame `seq`; the new one
/// (`to_pid`) publishes from `seq` on, continuing `out_seq`.
pub const SWAP_TAKEOVER: u32 = 2;

/// Payload of `<ns>/heads/<name>/swap`: the two processes of one head agreeing on the frame
/// between which the new one takes over (`wamctl head swap`).
#[derive(Debug, Clone, Copy, Default, ZeroCopySend)]
#[repr(C)]
#[type_name("wam::SwapMessage")]
pub struct SwapMessage {
    /// [`SWAP_READY`] or [`SWAP_TAKEOVER`].
    pub kind: u32,
    pub from_pid: u32,
    /// The process a takeover is for (0 in a ready message).
    pub to_pid: u32,
    pub reserved: u32,
    pub seq: u64,
    /// The next output sequence number (a takeover continues the old process's).
    pub out_seq: u64,
}

/// The bytes of `values` (little-endian on every target this runs on), for writing them out.
pub fn f32_as_bytes(values: &[f32]) -> &[u8] {
    // SAFETY: f32 has no padding and no invalid bit patterns as bytes; u8's alignment is 1 and
    // the byte length is exactly the slice's, so the view covers the same memory, borrowed.
    unsafe {
        std::slice::from_raw_parts(values.as_ptr().cast::<u8>(), std::mem::size_of_val(values))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use iceoryx2::prelude::ZeroCopySend;
    use std::mem::{align_of, offset_of, size_of};

    #[test]
    fn frame_header_layout_is_pinned() {
        assert_eq!(size_of::<FrameHeader>(), 1264);
        assert_eq!(align_of::<FrameHeader>(), 8);
        assert_eq!(offset_of!(FrameHeader, seq), 8);
        assert_eq!(offset_of!(FrameHeader, t_intended_ns), 24);
        assert_eq!(offset_of!(FrameHeader, t_publish_ns), 32);
        assert_eq!(offset_of!(FrameHeader, shape), 40);
        assert_eq!(offset_of!(FrameHeader, ndim), 56);
        assert_eq!(offset_of!(FrameHeader, proprio_len), 60);
        assert_eq!(offset_of!(FrameHeader, proprio), 64);
        assert_eq!(offset_of!(FrameHeader, payload_bytes), 192);
        assert_eq!(offset_of!(FrameHeader, prompt_sha256), 200);
        assert_eq!(offset_of!(FrameHeader, prompt_len), 232);
        assert_eq!(offset_of!(FrameHeader, prompt_truncated), 236);
        assert_eq!(offset_of!(FrameHeader, prompt_text), 240);
    }

    #[test]
    fn kv_header_layout_is_pinned() {
        assert_eq!(size_of::<KvHeader>(), 200);
        assert_eq!(align_of::<KvHeader>(), 8);
        assert_eq!(offset_of!(KvHeader, seq), 8);
        assert_eq!(offset_of!(KvHeader, kv_seq), 16);
        assert_eq!(offset_of!(KvHeader, t_intended_ns), 32);
        assert_eq!(offset_of!(KvHeader, t_kv_publish_ns), 64);
        assert_eq!(offset_of!(KvHeader, fingerprint), 72);
        assert_eq!(offset_of!(KvHeader, rope_theta), 80);
        assert_eq!(offset_of!(KvHeader, num_layers), 88);
        assert_eq!(offset_of!(KvHeader, grid), 96);
        assert_eq!(offset_of!(KvHeader, kv_dim), 108);
        assert_eq!(offset_of!(KvHeader, rope_split), 120);
        assert_eq!(offset_of!(KvHeader, context_rows), 132);
        assert_eq!(offset_of!(KvHeader, frame_flags), 144);
        assert_eq!(offset_of!(KvHeader, prompt_sha256), 148);
        assert_eq!(offset_of!(KvHeader, payload_len), 184);
        assert_eq!(offset_of!(KvHeader, prompt_seq), 192);
    }

    #[test]
    fn head_output_header_layout_is_pinned() {
        assert_eq!(size_of::<HeadOutputHeader>(), 144);
        assert_eq!(align_of::<HeadOutputHeader>(), 8);
        assert_eq!(offset_of!(HeadOutputHeader, out_seq), 16);
        assert_eq!(offset_of!(HeadOutputHeader, t_head_publish_ns), 80);
        assert_eq!(offset_of!(HeadOutputHeader, hub_fingerprint), 88);
        assert_eq!(offset_of!(HeadOutputHeader, kv_bytes_read), 96);
        assert_eq!(offset_of!(HeadOutputHeader, shape), 104);
        assert_eq!(offset_of!(HeadOutputHeader, kv_flags), 124);
        assert_eq!(offset_of!(HeadOutputHeader, payload_len), 128);
        assert_eq!(offset_of!(HeadOutputHeader, prompt_seq), 136);
    }

    #[test]
    fn layouts_list_every_field_without_gaps() {
        for l in layouts() {
            let mut end = 0;
            for f in &l.fields {
                assert_eq!(
                    f.offset, end,
                    "{}.{} does not follow its predecessor",
                    l.name, f.name
                );
                end = f.offset + f.size;
            }
            assert_eq!(
                end, l.size,
                "{}: the fields do not cover the struct",
                l.name
            );
        }
        // SAFETY: `type_name` has no preconditions (see below).
        let names = unsafe {
            [
                FrameHeader::type_name(),
                KvHeader::type_name(),
                HeadOutputHeader::type_name(),
            ]
        };
        let listed: Vec<&str> = layouts().iter().map(|l| l.type_name).collect();
        assert_eq!(listed, names);
    }

    #[test]
    fn type_names_are_stable() {
        // SAFETY: `type_name` is unsafe only because implementors must return a stable name;
        // calling it has no preconditions.
        unsafe {
            assert_eq!(FrameHeader::type_name(), "wam::FrameHeader");
            assert_eq!(KvHeader::type_name(), "wam::KvHeader");
            assert_eq!(HeadOutputHeader::type_name(), "wam::HeadOutputHeader");
        }
    }

    #[test]
    fn prompt_is_hashed_and_cut_at_a_char_boundary() {
        let mut h = FrameHeader::default();
        h.set_prompt("pick up the bowl");
        assert_eq!(h.prompt_text(), "pick up the bowl");
        assert_eq!(h.prompt_truncated, 0);
        // sha256("pick up the bowl"), computed independently with Python's hashlib.
        assert_eq!(
            h.prompt_sha256_hex(),
            "5fa570536d60e4cc8315878710eb151720910ba165eda3ac2d8ef985df7ed2c3"
        );
        let long = "é".repeat(600); // 1200 bytes, 2 bytes per char
        h.set_prompt(&long);
        assert_eq!(h.prompt_len, 1022);
        assert_eq!(h.prompt_truncated, 1);
        assert_eq!(h.prompt_text(), "é".repeat(511));
    }

    #[test]
    fn f32_view_refuses_misaligned_bytes() {
        let v = [1.0f32, 2.0, 3.0];
        // SAFETY: viewing initialized f32s as bytes is always valid.
        let bytes = unsafe { std::slice::from_raw_parts(v.as_ptr().cast::<u8>(), 12) };
        assert_eq!(bytes_as_f32(bytes), Some(&v[..]));
        assert_eq!(bytes_as_f32(&bytes[1..5]), None);
        assert_eq!(bytes_as_f32(&bytes[..6]), None);
    }
}
