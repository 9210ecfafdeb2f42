"""HubPublisher's own cost against a plain memcpy of the same bytes (issue 39's target: <= 1.5x).

Usage: python bench_hub_publisher.py WAMCTL CONFIG N   (a pipeline with [hub] and [producer]
external = true running: configs/external-hub.toml)

For each of N frames (sent by a WamClient in this process): the hub's whole publish of a cache
whose layers are CPU bf16 tensors (numpy uint16 bits; in the kv_dtype's own bits, as a torch
bf16 tensor is): `loan`, `write_layer` for every layer, the context, `publish`; and, alternating
with it, `np.copyto` of the same bytes into a preallocated array (the memcpy baseline).
"""

import sys
import time

import numpy as np

from wam_client import WamClient
from wam_client.hub import HubPublisher


def main() -> int:
    wamctl, config, n = sys.argv[1], sys.argv[2], int(sys.argv[3])
    hub = HubPublisher.from_config(config, wamctl=wamctl)
    head = "check"
    client = WamClient(hub.namespace, heads=[head], lossless=True, connect_timeout_s=60)
    rng = np.random.default_rng(0)
    dt = np.uint16 if hub.kv_dtype == "bf16" else np.float32
    layers = [
        (rng.integers(0x3C00, 0x3F80, size=(hub.num_tokens, hub.kv_dim)).astype(dt),
         rng.integers(0x3C00, 0x3F80, size=(hub.num_tokens, hub.kv_dim)).astype(dt))
        for _ in range(hub.num_layers)
    ]
    context = np.zeros((hub.context_rows, hub.text_dim), dt)
    src = np.concatenate([np.stack(p).ravel() for p in layers] + [context.ravel()])
    dst = np.empty_like(src)
    nbytes = src.nbytes
    shape = tuple(hub.frames_spec["latent"])
    proprio = [0.0] * int(hub.frames_spec["proprio_dim"])
    publish_ms, copy_ms = [], []
    for i in range(n):
        client.send(latent=np.zeros(shape, np.float32), proprio=proprio, prompt="a task")
        frame = hub.receive_frame(timeout=30)
        t0 = time.perf_counter()
        kv = hub.loan(frame)
        for layer, (k, v) in enumerate(layers):
            kv.write_layer(layer, k, v)
        kv.context()[...] = context
        kv.publish()
        t1 = time.perf_counter()
        np.copyto(dst, src)
        t2 = time.perf_counter()
        frame.release()
        out = client.receive(head, timeout=30)
        if out is None or out.status != "ok":
            print(f"frame {i}: the head answered {None if out is None else out.status}")
            return 1
        out.release()
        if i >= 3:  # warm-up: first touches of the pool's pages
            publish_ms.append((t1 - t0) * 1e3)
            copy_ms.append((t2 - t1) * 1e3)
    p, c = np.median(publish_ms), np.median(copy_ms)
    print(
        f"{hub.kv_dtype} cache of {nbytes / 1e6:.1f} MB, {len(publish_ms)} frames: HubPublisher {p:.2f} ms "
        f"(p90 {np.percentile(publish_ms, 90):.2f}), memcpy {c:.2f} ms (p90 {np.percentile(copy_ms, 90):.2f}): "
        f"{p / c:.2f}x; {head} answered every frame ok"
    )
    client.close()
    hub.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
