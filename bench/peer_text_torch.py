#!/usr/bin/env python3
"""PyTorch peer for `wamctl bench text`: transformers' `UMT5EncoderModel` at umt5-xxl's width
(dim 4096, d_ff 10240, 64 heads of 64, 32 buckets, max distance 128) with one layer, on a
20-token instruction, in f32 and in bf16, on 2 CPU threads; timed in rounds alternating with
`wamctl bench text` (the same layer, seeded weights) so that both sides see the same machine.

Not part of CI or the tests. Run from the repository root:

    python3 -m venv /tmp/torch && /tmp/torch/bin/pip install torch numpy "transformers<5"
    cargo build --release
    /tmp/torch/bin/python bench/peer_text_torch.py --wamctl target/release/wamctl --rounds 3

It prints each side's median per round and ours as a ratio to PyTorch in its faster dtype.
"""
import argparse
import json
import statistics
import subprocess
import tempfile
import time

import torch
from transformers import UMT5Config, UMT5EncoderModel

TOKENS = 20


def torch_layer_ms(dtype, iters=10):
    cfg = UMT5Config(
        vocab_size=1024,
        d_model=4096,
        d_kv=64,
        d_ff=10240,
        num_layers=1,
        num_heads=64,
        relative_attention_num_buckets=32,
        relative_attention_max_distance=128,
        feed_forward_proj="gated-gelu",
        dropout_rate=0.0,
    )
    model = UMT5EncoderModel(cfg).to(dtype).eval()
    ids = torch.tensor([[(i * 37 + 5) % 1000 + 2 for i in range(TOKENS)]])
    mask = torch.ones_like(ids)
    times = []
    with torch.inference_mode():
        for _ in range(2):
            model(input_ids=ids, attention_mask=mask)
        for _ in range(iters):
            t = time.perf_counter()
            model(input_ids=ids, attention_mask=mask)
            times.append((time.perf_counter() - t) * 1e3)
    return statistics.median(times)


def ours_ms(wamctl):
    with tempfile.TemporaryDirectory() as d:
        out = f"{d}/text.json"
        subprocess.run([wamctl, "bench", "text", "--out", out], check=True, capture_output=True)
        rows = json.load(open(out))["rows"]
    return {r["precision"]: r["timing"]["median_ms"] for r in rows}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--wamctl", default="target/release/wamctl")
    ap.add_argument("--rounds", type=int, default=3)
    args = ap.parse_args()
    torch.set_num_threads(2)
    print(f"torch {torch.__version__}, 2 threads; one umt5-xxl layer, {TOKENS} tokens")
    rounds = []
    for r in range(args.rounds):
        t32, t16 = torch_layer_ms(torch.float32), torch_layer_ms(torch.bfloat16)
        ours = ours_ms(args.wamctl)
        rounds.append((t32, t16, ours["f32"], ours["bf16"]))
        print(f"round {r + 1}: torch f32 {t32:.1f} ms, bf16 {t16:.1f} ms; ours f32 {ours['f32']:.1f} ms, bf16 {ours['bf16']:.1f} ms")
    med = [statistics.median(x) for x in zip(*rounds)]
    best_torch = min(med[0], med[1])
    print(
        f"medians: torch f32 {med[0]:.1f}, bf16 {med[1]:.1f} ms; ours f32 {med[2]:.1f}, bf16 {med[3]:.1f} ms; "
        f"ours f32 is {best_torch / med[2]:.2f}x and ours bf16 {best_torch / med[3]:.2f}x as fast as torch's faster dtype"
    )


if __name__ == "__main__":
    main()
