"""Sends N latent frames through a running pipeline and receives every output of the given heads.

Usage: python drive_pipeline.py NAMESPACE N HEAD [HEAD...]   (latent shape from WAM_LATENT, "4,1,4,4")
Prints one line per check; exits non-zero on the first missing or malformed output.
"""

import os
import sys
import time

import numpy as np

from wam_client import WamClient, WamClientError


def main() -> int:
    ns, n, heads = sys.argv[1], int(sys.argv[2]), sys.argv[3:]
    shape = tuple(int(d) for d in os.environ.get("WAM_LATENT", "4,1,4,4").split(","))
    # WAM_IMAGES=H,W: send RGB8 camera frames (for a hub with [hub.vae]) instead of latents.
    images = os.environ.get("WAM_IMAGES")
    image_shape = tuple(int(d) for d in images.split(",")) + (3,) if images else None
    t = time.monotonic()
    # WAM_CLIENT_DOMAIN: the pipeline's iceoryx2 domain, passed as the `domain` argument.
    client = WamClient(
        ns, heads=heads, lossless=True, connect_timeout_s=60, domain=os.environ.get("WAM_CLIENT_DOMAIN")
    )
    print(f"connected after {time.monotonic() - t:.2f} s", flush=True)
    if client.domain:
        print(f"client domain {client.domain}", flush=True)
    got = {h: [] for h in heads}
    rng = np.random.default_rng(0)
    try:
        client.send(latent=np.zeros((1, 1, 1, 1), np.float32), prompt="a prompt", task="a task")
        print("send() took both prompt= and task=")
        return 1
    except WamClientError:
        pass
    for k in range(n):
        if image_shape is not None:
            rgb = rng.integers(0, 256, size=image_shape, dtype=np.uint8)
            seq = client.send(images=rgb, proprio=[0.1, 0.2, 0.3], prompt="pick up the bowl")
        elif k % 2 == 0:
            seq = client.send(latent=rng.standard_normal(shape, dtype=np.float32), proprio=[0.1, 0.2, 0.3], prompt="pick up the bowl")
        else:
            # Zero-copy: write the latent straight into the loaned shared-memory sample.
            frame = client.loan_latent(shape)
            frame.latent[...] = 0.5
            # The task alone, put into Fast-WAM's prompt template (as [producer] task).
            seq = client.send(frame=frame, proprio=[0.1, 0.2, 0.3], task="pick up the bowl")
        assert seq == k, (seq, k)
        for h in heads:
            out = client.receive(h, timeout=10.0)
            if out is None:
                print(f"head {h}: no output for frame {seq} within 10 s")
                return 1
            if out.seq != seq or out.status != "ok":
                print(f"head {h}: frame {seq} answered as seq {out.seq} status {out.status}")
                return 1
            if not np.all(np.isfinite(out.values)):
                print(f"head {h}: non-finite output for frame {seq}")
                return 1
            stamps = out.timestamps
            if not (stamps["t_intended_ns"] <= stamps["t_frame_publish_ns"] <= stamps["t_hub_receive_ns"]
                    <= stamps["t_kv_publish_ns"] <= stamps["t_head_receive_ns"] <= stamps["t_head_publish_ns"]):
                print(f"head {h}: timestamps out of order for frame {seq}: {stamps}")
                return 1
            got[h].append(out.values.shape)
    for h in heads:
        print(f"head {h}: received {len(got[h])} outputs of shape {got[h][0]}")
    client.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
