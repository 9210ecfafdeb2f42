"""Reads the hub's KV cache in place while sending N frames, and checks every value of it.

Usage: python read_kv.py NAMESPACE N DTYPE HEAD [raw]   (a `source = "synthetic"` hub, latent 4,1,4,4;
`raw`: the hub publishes the raw keys section, `[hub] raw_keys = true`)
The synthetic source writes the integrity pattern of shm-types/src/pattern.rs (rounded to bf16
for a bf16 cache); this script recomputes it with numpy and compares every value's bits with
the shared-memory view, then checks the float32 conversion against the same values.
Prints one line per check; exits non-zero on the first mismatch.
"""

import sys

import numpy as np

from wam_client import WamClient

M64 = (1 << 64) - 1


def seed_for(seq: int) -> int:
    z = (seq + 0x9E3779B97F4A7C15) & M64
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & M64
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & M64
    return (z ^ (z >> 31)) & 0xFFFFFFFF


def pattern(seq: int, n: int) -> np.ndarray:
    """The f32 pattern of frame `seq` for `n` values (n < 2^32)."""
    with np.errstate(over="ignore"):
        x = np.arange(n, dtype=np.uint32) ^ np.uint32(seed_for(seq))
        x = x * np.uint32(0x9E3779B1)
        x ^= x >> np.uint32(15)
        x = x * np.uint32(0x85EBCA77)
        x ^= x >> np.uint32(13)
    return (np.uint32(0x3F800000) | (x >> np.uint32(9))).view(np.float32) - np.float32(1.5)


def to_bf16_bits(f: np.ndarray) -> np.ndarray:
    """Round to nearest even (the pattern has no NaN)."""
    b = f.view(np.uint32)
    return ((b + np.uint32(0x7FFF) + ((b >> np.uint32(16)) & np.uint32(1))) >> np.uint32(16)).astype(np.uint16)


def main() -> int:
    ns, n, dtype, head = sys.argv[1], int(sys.argv[2]), sys.argv[3], sys.argv[4]
    raw = sys.argv[5:] == ["raw"]
    client = WamClient(ns, heads=[head], lossless=True, connect_timeout_s=60, kv=True)
    rng = np.random.default_rng(0)
    for k in range(n):
        latent = rng.standard_normal((4, 1, 4, 4), dtype=np.float32)
        seq = client.send(latent=latent, proprio=[0.1, 0.2, 0.3], prompt="read the cache")
        kv = client.receive_kv(timeout=10.0)
        if kv is None or kv.seq != seq:
            print(f"frame {seq}: no KV cache ({kv and kv.seq})")
            return 1
        if kv.header.frame_flags != 0:
            print(f"frame {seq}: the hub rejected the frame (flags {kv.header.frame_flags})")
            return 1
        if kv.dtype != dtype:
            print(f"frame {seq}: a {kv.dtype} cache, expected {dtype}")
            return 1
        want = pattern(seq, kv.payload.size)
        if dtype == "bf16":
            bits = kv.bits(kv.payload)
            if bits.dtype != np.uint16:
                print(f"frame {seq}: bf16 bits of dtype {bits.dtype}")
                return 1
            want_bits = to_bf16_bits(want)
            want_f32 = (want_bits.astype(np.uint32) << 16).view(np.float32)
        else:
            bits, want_bits, want_f32 = kv.payload.view(np.uint32), want.view(np.uint32), want
        bad = np.flatnonzero(bits != want_bits)
        if bad.size:
            print(f"frame {seq}: {bad.size} values differ from the pattern, the first at {bad[0]}")
            return 1
        # The views are shaped and in place; the conversion is exact.
        k0, ctx = kv.k(0), kv.context()
        if k0.shape != (kv.num_tokens, kv.kv_dim) or ctx.shape != (kv.context_rows, kv.text_dim):
            print(f"frame {seq}: views of shape {k0.shape}, {ctx.shape}")
            return 1
        if not np.shares_memory(k0, kv.payload):
            print(f"frame {seq}: k(0) is a copy, not a view")
            return 1
        full = kv.to_float32()
        if full.dtype != np.float32 or not np.array_equal(full.view(np.uint32), want_f32.view(np.uint32)):
            print(f"frame {seq}: to_float32 differs from the pattern's values")
            return 1
        if not np.array_equal(kv.to_float32(kv.v(1)), full[kv.num_tokens * kv.kv_dim * 3 : kv.num_tokens * kv.kv_dim * 4].reshape(kv.num_tokens, kv.kv_dim)):
            print(f"frame {seq}: v(1) is not the layout's section 3")
            return 1
        if kv.raw_keys != raw:
            print(f"frame {seq}: raw keys section {kv.raw_keys}, expected {raw}")
            return 1
        if raw:
            # After the K/V of every layer and the context: one [S_v, D'_v] block per layer.
            sec = kv.num_tokens * kv.kv_dim
            start = 2 * kv.num_layers * sec + kv.context_rows * kv.text_dim + sec
            r1 = kv.raw_k(1)
            if r1.shape != (kv.num_tokens, kv.kv_dim) or not np.shares_memory(r1, kv.payload):
                print(f"frame {seq}: raw_k(1) of shape {r1.shape} is not a view")
                return 1
            if not np.array_equal(kv.to_float32(r1), full[start : start + sec].reshape(kv.num_tokens, kv.kv_dim)):
                print(f"frame {seq}: raw_k(1) is not the layout's raw keys of layer 1")
                return 1
        out = client.receive(head, timeout=10.0)
        if out is None or out.seq != seq or out.status != "ok":
            print(f"frame {seq}: head {head} answered {out and (out.seq, out.status)}")
            return 1
    print(f"read {n} {dtype} caches of {kv.payload.size} values in place{' with raw keys' if raw else ''}, every value as the pattern")
    client.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
