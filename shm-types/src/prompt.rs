//! The text encoder's two channels (docs/design.md §2): the hub asks for a prompt's text context
//! on `<ns>/text/requests` ([`PromptRequest`] + the prompt's UTF-8 bytes) and the text encoder
//! answers on `<ns>/text/embeddings` ([`PromptEmbeddingHeader`] + `[tokens, dim]` f32 rows).
//! Both are keyed by the prompt's sha256, so an answer is matched to its request whoever asked,
//! and a request sent again (the hub re-sends what is pending once a second) costs nothing twice.

use crate::abi::{sha256_hex, ABI_VERSION};
use iceoryx2::prelude::ZeroCopySend;

/// Bytes of the refusal message a [`PromptEmbeddingHeader`] carries.
pub const PROMPT_MESSAGE_MAX: usize = 256;

/// Header of `<ns>/text/requests`: encode this prompt. The payload is the prompt's text as the
/// frame carried it (UTF-8, at most [`crate::PROMPT_TEXT_MAX`] bytes).
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[repr(C)]
#[type_name("wam::PromptRequest")]
pub struct PromptRequest {
    pub abi_version: u32,
    /// 1 when the frame's text was cut ([`crate::FrameHeader::prompt_truncated`]): the encoder
    /// then encodes it only where the cut cannot change the tokens it keeps.
    pub text_truncated: u32,
    /// Consecutive per hub start.
    pub request_seq: u64,
    /// When the hub first asked for this prompt.
    pub t_request_ns: u64,
    /// The sha256 of the whole prompt (the frame's `prompt_sha256`).
    pub prompt_sha256: [u8; 32],
}

impl Default for PromptRequest {
    fn default() -> Self {
        Self {
            abi_version: ABI_VERSION,
            text_truncated: 0,
            request_seq: 0,
            t_request_ns: 0,
            prompt_sha256: [0; 32],
        }
    }
}

/// [`PromptEmbeddingHeader::status`]: the payload holds the prompt's rows.
pub const PROMPT_ENCODED: u32 = 0;
/// [`PromptEmbeddingHeader::status`]: the encoder refused the prompt; `message` says why.
pub const PROMPT_REFUSED: u32 = 1;

/// Header of `<ns>/text/embeddings`: one prompt's text context, the real tokens' rows
/// `[tokens, dim]` f32 (rounded to bf16, as Fast-WAM's prompt cache stores them); the hub pads
/// them with zero rows to its `text_len`.
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[repr(C)]
#[type_name("wam::PromptEmbedding")]
pub struct PromptEmbeddingHeader {
    pub abi_version: u32,
    /// [`PROMPT_ENCODED`] or [`PROMPT_REFUSED`].
    pub status: u32,
    /// The request answered (its `request_seq`).
    pub request_seq: u64,
    /// The request's `t_request_ns`.
    pub t_request_ns: u64,
    /// When the encoder started and finished this prompt (tokenizer and encoder).
    pub t_encode_start_ns: u64,
    pub t_encode_end_ns: u64,
    pub prompt_sha256: [u8; 32],
    /// Rows in the payload: the real tokens, `</s>` included.
    pub tokens: u32,
    /// Tokens of the whole prompt before it was cut to `text_len` (more than `tokens` then).
    pub total_tokens: u32,
    /// Values per row (the encoder's `dim`, the hub's `text_dim`).
    pub dim: u32,
    /// Bytes of `message` in use.
    pub message_len: u32,
    /// Why the prompt was refused (UTF-8), with [`PROMPT_REFUSED`].
    pub message: [u8; PROMPT_MESSAGE_MAX],
}

impl Default for PromptEmbeddingHeader {
    fn default() -> Self {
        Self {
            abi_version: ABI_VERSION,
            status: PROMPT_ENCODED,
            request_seq: 0,
            t_request_ns: 0,
            t_encode_start_ns: 0,
            t_encode_end_ns: 0,
            prompt_sha256: [0; 32],
            tokens: 0,
            total_tokens: 0,
            dim: 0,
            message_len: 0,
            message: [0; PROMPT_MESSAGE_MAX],
        }
    }
}

impl PromptEmbeddingHeader {
    /// Stores a refusal's message, cut at a char boundary to what fits.
    pub fn set_message(&mut self, message: &str) {
        let mut end = message.len().min(PROMPT_MESSAGE_MAX);
        while !message.is_char_boundary(end) {
            end -= 1;
        }
        self.message = [0; PROMPT_MESSAGE_MAX];
        self.message[..end].copy_from_slice(&message.as_bytes()[..end]);
        self.message_len = end as u32;
    }

    pub fn message(&self) -> &str {
        let n = (self.message_len as usize).min(PROMPT_MESSAGE_MAX);
        std::str::from_utf8(&self.message[..n]).unwrap_or("<message is not UTF-8>")
    }

    pub fn prompt_sha256_hex(&self) -> String {
        sha256_hex(&self.prompt_sha256)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::mem::{offset_of, size_of};

    #[test]
    fn layouts_have_no_padding() {
        assert_eq!(size_of::<PromptRequest>(), 56);
        assert_eq!(offset_of!(PromptRequest, prompt_sha256), 24);
        assert_eq!(size_of::<PromptEmbeddingHeader>(), 344);
        assert_eq!(offset_of!(PromptEmbeddingHeader, prompt_sha256), 40);
        assert_eq!(offset_of!(PromptEmbeddingHeader, message), 88);
    }

    #[test]
    fn a_message_is_cut_at_a_char_boundary() {
        let mut h = PromptEmbeddingHeader::default();
        h.set_message(&"é".repeat(200));
        assert_eq!(h.message(), "é".repeat(128));
        h.set_message("empty task");
        assert_eq!(h.message(), "empty task");
    }
}
