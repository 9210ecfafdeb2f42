"""ctypes mirrors of the shared-memory headers of `shm-types/src/abi.rs` (docs/design.md §2).

`tests/check_abi.py` compares every size, alignment, field offset and type name with what the Rust
side reports (`wamctl abi`): the test fails when the two drift. Keep the field order identical.
"""

import ctypes

ABI_VERSION = 4
# KvHeader.sections bit: after the context the payload holds every layer's keys before their
# norm and RoPE, [L_v, S_v, D'_v] (a hub serving a fuse_then_norm_rope head).
KV_SECTION_RAW_KEYS = 1
# KvHeader.frame_flags (HeadOutputHeader.kv_flags) bits: the frame was refused; the frame's own
# prompt was still being encoded and the hub used the previous frame's (prompt_seq says which).
FRAME_REJECTED = 1
FRAME_PROMPT_PENDING = 2
MAX_PROPRIO = 32
PROMPT_TEXT_MAX = 1023

ENCODING_LATENT_F32 = 0
ENCODING_RGB8 = 1

STATUS_NAMES = {0: "ok", 1: "mismatch", 2: "input_rejected"}

# `KvHeader.dtype` (shm-types `KvDtype`): how the KV payload's values are stored. A bf16 payload
# packs two values per 4-byte storage word; `payload_len` counts values.
KV_DTYPES = {0: "f32", 1: "bf16"}


class FrameHeader(ctypes.Structure):
    """Header of `<ns>/frames`: one observation from the producer to the hub."""

    _fields_ = [
        ("abi_version", ctypes.c_uint32),
        ("encoding", ctypes.c_uint32),
        ("seq", ctypes.c_uint64),
        ("frame_id", ctypes.c_uint64),
        ("t_intended_ns", ctypes.c_uint64),
        ("t_publish_ns", ctypes.c_uint64),
        ("shape", ctypes.c_uint32 * 4),
        ("ndim", ctypes.c_uint32),
        ("proprio_len", ctypes.c_uint32),
        ("proprio", ctypes.c_float * MAX_PROPRIO),
        ("payload_bytes", ctypes.c_uint64),
        ("prompt_sha256", ctypes.c_uint8 * 32),
        ("prompt_len", ctypes.c_uint32),
        ("prompt_truncated", ctypes.c_uint32),
        ("prompt_text", ctypes.c_uint8 * (PROMPT_TEXT_MAX + 1)),
    ]

    @staticmethod
    def type_name() -> str:
        return "wam::FrameHeader"


class KvHeader(ctypes.Structure):
    """Header of `<ns>/kv`: the KV cache of one frame."""

    _fields_ = [
        ("abi_version", ctypes.c_uint32),
        ("dtype", ctypes.c_uint32),
        ("seq", ctypes.c_uint64),
        ("kv_seq", ctypes.c_uint64),
        ("frame_id", ctypes.c_uint64),
        ("t_intended_ns", ctypes.c_uint64),
        ("t_frame_publish_ns", ctypes.c_uint64),
        ("t_hub_receive_ns", ctypes.c_uint64),
        ("t_hub_start_ns", ctypes.c_uint64),
        ("t_kv_publish_ns", ctypes.c_uint64),
        ("fingerprint", ctypes.c_uint64),
        ("rope_theta", ctypes.c_double),
        ("num_layers", ctypes.c_uint32),
        ("num_tokens", ctypes.c_uint32),
        ("grid", ctypes.c_uint32 * 3),
        ("kv_dim", ctypes.c_uint32),
        ("num_heads", ctypes.c_uint32),
        ("head_dim", ctypes.c_uint32),
        ("rope_split", ctypes.c_uint32 * 3),
        ("context_rows", ctypes.c_uint32),
        ("text_dim", ctypes.c_uint32),
        ("kv_source", ctypes.c_uint32),
        ("frame_flags", ctypes.c_uint32),
        ("prompt_sha256", ctypes.c_uint8 * 32),
        ("sections", ctypes.c_uint32),
        ("payload_len", ctypes.c_uint64),
        ("prompt_seq", ctypes.c_uint64),
    ]

    @staticmethod
    def type_name() -> str:
        return "wam::KvHeader"


class HeadOutputHeader(ctypes.Structure):
    """Header of `<ns>/heads/<name>/out`: one head's output for one frame."""

    _fields_ = [
        ("abi_version", ctypes.c_uint32),
        ("status", ctypes.c_uint32),
        ("seq", ctypes.c_uint64),
        ("out_seq", ctypes.c_uint64),
        ("frame_id", ctypes.c_uint64),
        ("t_intended_ns", ctypes.c_uint64),
        ("t_frame_publish_ns", ctypes.c_uint64),
        ("t_hub_receive_ns", ctypes.c_uint64),
        ("t_hub_start_ns", ctypes.c_uint64),
        ("t_kv_publish_ns", ctypes.c_uint64),
        ("t_head_receive_ns", ctypes.c_uint64),
        ("t_head_publish_ns", ctypes.c_uint64),
        ("hub_fingerprint", ctypes.c_uint64),
        ("kv_bytes_read", ctypes.c_uint64),
        ("shape", ctypes.c_uint32 * 4),
        ("ndim", ctypes.c_uint32),
        ("kv_flags", ctypes.c_uint32),
        ("payload_len", ctypes.c_uint64),
        ("prompt_seq", ctypes.c_uint64),
    ]

    @staticmethod
    def type_name() -> str:
        return "wam::HeadOutputHeader"


HEADERS = [FrameHeader, KvHeader, HeadOutputHeader]
