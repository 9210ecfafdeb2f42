"""The client's added work per LIBERO step: `libero.frame` of two 256 x 256 renders plus
`libero.state`, the median over N calls in ms (target: at most 2 ms). RoboTwin's `frame` of three
240 x 320 cameras is timed too. With `--ns NS` (a running pipeline with camera frames, e.g.
`wamctl run configs/libero.toml`), also `WamClient.step` (frame + state + send) side by side
with `send` of the frame already built (the send alone), alternating call by call.

Usage: python bench_embodiments.py [N] [--ns NS]   (default 200)
"""

import statistics
import sys
import time

import platform

import numpy as np
import PIL
from PIL import Image

from wam_client.embodiments import libero, robotwin


def median_ms(fn, n):
    for _ in range(10):  # warm-up: imports, allocator, caches
        fn()
    times = []
    for _ in range(n):
        t0 = time.perf_counter_ns()
        fn()
        times.append(time.perf_counter_ns() - t0)
    return statistics.median(times) / 1e6, max(times) / 1e6


def cpu_name():
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def bench_send(ns, obs, n):
    """`step(obs)` against `send(images=frame, proprio=state)` on one connection, alternating so
    that both see the same machine; the difference is the client's added work."""
    from wam_client import WamClient

    client = WamClient(ns, heads=[], embodiment="libero", wait_for_sink=False)
    frame, state = libero.frame_from_obs(obs), libero.state(obs)
    steps, sends = [], []
    for i in range(n + 10):
        t0 = time.perf_counter_ns()
        client.step(obs, obs, task="put the black bowl on the plate")
        t1 = time.perf_counter_ns()
        client.send(images=frame, proprio=state, task="put the black bowl on the plate")
        t2 = time.perf_counter_ns()
        if i >= 10:
            steps.append(t1 - t0)
            sends.append(t2 - t1)
    client.close()
    step, send = statistics.median(steps) / 1e6, statistics.median(sends) / 1e6
    print(f"libero step (frame + state + send): median {step:.3f} ms; send alone {send:.3f} ms; added work {step - send:.3f} ms over {n} pairs")


def main() -> int:
    args = [a for a in sys.argv[1:]]
    ns = None
    if "--ns" in args:
        i = args.index("--ns")
        ns = args[i + 1]
        del args[i : i + 2]
    n = int(args[0]) if args else 200
    print(f"CPU {cpu_name()}; Python {platform.python_version()}, numpy {np.__version__}, Pillow {PIL.__version__} (blocks cached: {Image.core.get_blocks_max()})")
    rng = np.random.default_rng(0)
    agent = rng.integers(0, 256, (256, 256, 3), dtype=np.uint8)
    wrist = rng.integers(0, 256, (256, 256, 3), dtype=np.uint8)
    obs = {
        "agentview_image": agent,
        "robot0_eye_in_hand_image": wrist,
        "robot0_eef_pos": np.array([-0.2, 0.1, 1.1]),
        "robot0_eef_quat": np.array([0.99, 0.05, -0.1, 0.02]),
        "robot0_gripper_qpos": np.array([0.039, -0.039]),
    }

    def libero_step():
        libero.frame(obs["agentview_image"], obs["robot0_eye_in_hand_image"])
        libero.state(obs)

    cams = [rng.integers(0, 256, (240, 320, 3), dtype=np.uint8) for _ in range(3)]
    joints = {"joint_action": {"vector": rng.standard_normal(14)}}

    def robotwin_step():
        robotwin.frame(*cams)
        robotwin.state(joints)

    for name, fn, what in (
        ("libero", libero_step, "frame (2 x 256x256 -> 224x448) + state"),
        ("libero", lambda: libero.frame(agent, wrist), "frame alone"),
        ("libero", lambda: libero.state(obs), "state alone"),
        ("robotwin", robotwin_step, "frame (3 x 240x320 -> 384x320) + state"),
    ):
        med, worst = median_ms(fn, n)
        print(f"{name} {what}: median {med:.3f} ms, max {worst:.3f} ms over {n} calls")
    if ns is not None:
        bench_send(ns, obs, n)
    return 0


if __name__ == "__main__":
    sys.exit(main())
