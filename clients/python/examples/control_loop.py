"""A robot control loop driven by a WAM pipeline from Python, at a fixed control rate.

Start a pipeline whose producer is external, then this loop:

    ./target/release/wamctl run configs/python-client.toml &
    .venv/bin/python clients/python/examples/control_loop.py --ns wam-py --steps 100

Every 10 control steps (LIBERO's replanning interval) the broker sends the current observation
and takes a fresh 32-step action chunk from the action head; in between it hands out one action
per step from the chunk, which stays in shared memory (no copy).
"""

import argparse
import time

import numpy as np

from wam_client import ActionChunkBroker, WamClient


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--ns", default="wam-py", help="the pipeline's namespace")
    ap.add_argument("--head", default="action")
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--hz", type=float, default=20.0, help="control rate")
    ap.add_argument("--latent", default="48,1,14,28", help="C_in,F,H_l,W_l of the latent frames")
    ap.add_argument("--replan-every", type=int, default=10)
    args = ap.parse_args()
    shape = tuple(int(d) for d in args.latent.split(","))

    client = WamClient(args.ns, heads=[args.head], lossless=False)
    rng = np.random.default_rng(0)
    state = np.zeros(8, dtype=np.float32)  # stands in for the robot's proprioception

    def observe() -> dict:
        # A simulator or camera pipeline would encode the current view here.
        return {"latent": rng.standard_normal(shape, dtype=np.float32), "proprio": state, "prompt": "put the black bowl on the plate"}

    broker = ActionChunkBroker(client, args.head, observe, replan_every=args.replan_every)
    period = 1.0 / args.hz
    next_t = time.monotonic()
    for step in range(args.steps):
        action = broker.step()
        state[: min(len(state), len(action))] += 0.01 * action[: len(state)]  # "apply" it
        next_t += period
        time.sleep(max(0.0, next_t - time.monotonic()))
    print(f"{args.steps} control steps, {broker.chunks} action chunks; last action {np.round(action, 3)}")
    client.close()


if __name__ == "__main__":
    main()
