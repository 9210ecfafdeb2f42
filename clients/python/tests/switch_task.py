"""Switches the task of a running pipeline twice and records which prompt every output used.

Usage: python switch_task.py NAMESPACE HEAD OUT_DIR N_A N_B N_C TASK_A TASK_B TASK_C
(latent shape from WAM_LATENT, default "4,1,4,4"; proprio values from WAM_PROPRIO, default 3)

Sends N_A frames with TASK_A, N_B with TASK_B, then writes OUT_DIR/before-c and waits for
OUT_DIR/go (the test kills the text encoder meanwhile) before N_C frames with TASK_C. Every frame's
output and KV are received (lossless), and OUT_DIR/outputs.json gets one record per frame:
its phase, seq, status and the output's and the KV's prompt_seq and prompt_pending flag.
OUT_DIR/context_b.f32 holds the raw context rows of the last frame computed with TASK_B.
Exits non-zero on a missing or malformed output.
"""

import json
import os
import sys
import time

import numpy as np

from wam_client import WamClient, WamClientError, abi


def main() -> int:
    ns, head, out_dir = sys.argv[1], sys.argv[2], sys.argv[3]
    counts = [int(n) for n in sys.argv[4:7]]
    tasks = sys.argv[7:10]
    shape = tuple(int(d) for d in os.environ.get("WAM_LATENT", "4,1,4,4").split(","))
    proprio = [0.1 * (i + 1) for i in range(int(os.environ.get("WAM_PROPRIO", "3")))]
    client = WamClient(ns, heads=[head], lossless=True, kv=True, connect_timeout_s=60)
    try:
        client.send(latent=np.zeros(shape, np.float32), task="  ")
        print("send() took an empty task")
        return 1
    except WamClientError as e:
        print(f"an empty task is refused: {e}", flush=True)
    records = []
    seq = 0
    for phase, (task, n) in enumerate(zip(tasks, counts)):
        if phase == 2:
            open(os.path.join(out_dir, "before-c"), "w").close()
            deadline = time.monotonic() + 60
            while not os.path.exists(os.path.join(out_dir, "go")):
                if time.monotonic() > deadline:
                    print("no go within 60 s")
                    return 1
                time.sleep(0.01)
        for _ in range(n):
            latent = np.full(shape, 0.01 * (seq % 7), np.float32)
            sent = client.send(latent=latent, proprio=proprio, task=task)
            out = client.receive(head, timeout=30.0)
            kv = client.receive_kv(timeout=30.0)
            if out is None or kv is None:
                print(f"frame {sent}: no output or KV within 30 s")
                return 1
            if out.seq != sent or int(kv.header.seq) != sent or out.status != "ok":
                print(f"frame {sent}: answered as seq {out.seq} (KV {kv.header.seq}), status {out.status}")
                return 1
            kv_pending = bool(int(kv.header.frame_flags) & abi.FRAME_PROMPT_PENDING)
            records.append(
                {
                    "phase": phase,
                    "seq": sent,
                    "prompt_seq": out.prompt_seq,
                    "pending": out.prompt_pending,
                    "kv_prompt_seq": int(kv.header.prompt_seq),
                    "kv_pending": kv_pending,
                    "t_publish_ns": out.timestamps["t_frame_publish_ns"],
                }
            )
            if phase == 1 and not out.prompt_pending:
                rows = kv.to_float32(kv.context())
                rows.astype("<f4").tofile(os.path.join(out_dir, "context_b.f32"))
            out.release()
            seq += 1
            time.sleep(0.01)
    with open(os.path.join(out_dir, "outputs.json"), "w") as f:
        json.dump(records, f)
    print(f"sent {seq} frames over 3 tasks", flush=True)
    # The switch as the robot sees it: the first frame with the new task -> the first frame
    # computed with its prompt, against the frame period of this loop.
    periods = np.diff([r["t_publish_ns"] for r in records]) / 1e6
    for phase in (1, 2):
        mine = [r for r in records if r["phase"] == phase]
        own = next((r for r in mine if not r["pending"]), None)
        if own is not None:
            waited = sum(1 for r in mine if r["pending"])
            print(
                f"switch to task {phase + 1}: its prompt first used {(own['t_publish_ns'] - mine[0]['t_publish_ns']) / 1e6:.1f} ms "
                f"after the first frame that asked for it ({waited} frames on the previous prompt; frame period p50 {np.median(periods):.1f} ms)",
                flush=True,
            )
    client.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
