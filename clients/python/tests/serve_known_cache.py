"""An external hub that answers every frame with one known cache, until it is killed.

Usage: python serve_known_cache.py WAMCTL CONFIG NAMESPACE KV_FILE SERVED_FILE

KV_FILE: a `hub-worker once` output (k, v [L, S, D'], context [rows, text_dim]). After each frame
it writes how many frames it has served into SERVED_FILE (for the test that kills it).
"""

import os
import sys

from external_hub import read_safetensors
from wam_client.hub import HubPublisher


def main() -> int:
    wamctl, config, ns, kv_file, served_file = sys.argv[1:6]
    known = read_safetensors(kv_file)
    hub = HubPublisher.from_config(config, namespace=ns, wamctl=wamctl)
    served = 0
    while True:
        frame = hub.receive_frame(timeout=0.5)
        if frame is None:
            continue
        kv = hub.loan(frame)
        for layer in range(hub.num_layers):
            kv.write_layer(layer, known["k"][layer], known["v"][layer])
        kv.context()[...] = known["context"]
        kv.publish()
        frame.release()
        served += 1
        tmp = served_file + ".tmp"
        with open(tmp, "w") as f:
            f.write(str(served))
        os.replace(tmp, served_file)


if __name__ == "__main__":
    sys.exit(main())
