"""Drives a running pipeline as a LIBERO episode would, through `WamClient.step` and
`ActionChunkBroker` with the LIBERO embodiment, and checks what the robot is handed.

Usage: python drive_libero.py NAMESPACE CHUNKS HEAD RAW_HEAD
HEAD has dataset statistics (it publishes [2, H, 7]); RAW_HEAD has none (normalized [H, 7] only),
which the broker must refuse to execute. Prints one line per check; exits non-zero on the first
failure.
"""

import sys

import numpy as np

from wam_client import ActionChunkBroker, WamClient, WamClientError
from wam_client.embodiments import libero


def observation(rng: np.random.Generator) -> dict:
    """A LIBERO observation dict as its env returns one: two 256x256 renders and the state keys."""
    quat = rng.standard_normal(4)
    return {
        "agentview_image": rng.integers(0, 256, size=(256, 256, 3), dtype=np.uint8),
        "robot0_eye_in_hand_image": rng.integers(0, 256, size=(256, 256, 3), dtype=np.uint8),
        "robot0_eef_pos": rng.uniform(-0.5, 0.5, 3),
        "robot0_eef_quat": quat / np.linalg.norm(quat),
        "robot0_gripper_qpos": rng.uniform(-0.04, 0.04, 2),
    }


def executed(chunk_row: np.ndarray) -> np.ndarray:
    """What LIBERO executes from one denormalized row, written out: the first six channels as they
    are, the gripper g -> sign(-(2g - 1))."""
    out = np.array(chunk_row, dtype=np.float32)
    out[6] = np.sign(np.float32(-1.0) * (np.float32(2.0) * out[6] - np.float32(1.0)))
    return out


def main() -> int:
    ns, chunks, head, raw_head = sys.argv[1], int(sys.argv[2]), sys.argv[3], sys.argv[4]
    rng = np.random.default_rng(7)
    client = WamClient(ns, heads=[head, raw_head], lossless=True, connect_timeout_s=60, embodiment="libero")
    obs = observation(rng)

    def observe() -> dict:
        return {"images": obs, "state": obs, "task": "put the black bowl on the plate"}

    # Without statistics the chunk is normalized: the broker refuses to execute it.
    raw = ActionChunkBroker(client, raw_head, observe)
    for _ in range(libero.SETTLE_STEPS):
        raw.step()
    try:
        raw.step()
        print(f"head {raw_head}: a normalized chunk was executed")
        return 1
    except WamClientError as e:
        if "normalized" not in str(e):
            print(f"head {raw_head}: refused for another reason: {e}")
            return 1
    # Frame 0's answer from the head with statistics is older than the broker's first frame.
    client.receive(head, timeout=10.0)

    broker = ActionChunkBroker(client, head, observe)
    assert broker.replan_every == libero.REPLAN_STEPS, broker.replan_every
    for k in range(libero.SETTLE_STEPS):
        a = broker.step()
        if not np.array_equal(a, libero.SETTLE_ACTION):
            print(f"settle step {k}: {a}, not {libero.SETTLE_ACTION}")
            return 1
    steps = 0
    for c in range(chunks):
        obs = observation(rng)
        for i in range(libero.REPLAN_STEPS):
            a = broker.step()
            steps += 1
            if i == 0:
                # The other head answered the same frame: take its output so that it never waits.
                if client.receive(raw_head, timeout=10.0) is None:
                    print(f"head {raw_head}: no output for chunk {c}")
                    return 1
            row = broker.last_chunk[i]
            if a.shape != (7,) or not np.array_equal(a, executed(row)):
                print(f"chunk {c} step {i}: executed {a}, the chunk's row {row} gives {executed(row)}")
                return 1
            if a[6] not in (-1.0, 0.0, 1.0):
                print(f"chunk {c} step {i}: gripper {a[6]} is not binarized")
                return 1
    if broker.chunks != chunks:
        print(f"{broker.chunks} chunks for {chunks} replans")
        return 1
    try:
        client.step(images=[obs["agentview_image"]], state=obs)
        print("step() took one camera")
        return 1
    except WamClientError:
        pass
    try:
        client.step(images=obs, state=np.zeros(5))
        print("step() took a state of 5")
        return 1
    except WamClientError:
        pass
    client.close()
    print(f"libero loop: {libero.SETTLE_STEPS} settle steps, {chunks} chunks, {steps} executed actions")
    return 0


if __name__ == "__main__":
    sys.exit(main())
