"""A closed loop in the LIBERO simulator: LIBERO's own environments driven by a WAM pipeline.

Each episode runs as the authors' evaluation runs one (docs/design.md §13): the task's init
state, `SETTLE_STEPS` no-op steps while the scene settles, then one observation sent every
`REPLAN_STEPS` steps and the first rows of the chunk that the action head answers executed through
`wam_client.embodiments.libero.actions()`, until the task is done (success) or the suite's step
budget runs out. It prints each episode's success and steps and, at the end, the pipeline's
per-hop latency report.

With `--config PIPELINE` the example starts `wamctl run PIPELINE` itself, sized to the episodes
(`--frames`), in its own run directory, and prints wamctl's report when the run ends; with `--ns NS`
alone it attaches to a pipeline started by hand (`wamctl run configs/libero.toml`), whose report
wamctl prints when it ends:

    python clients/python/examples/libero_eval.py --suite libero_spatial --episodes 3 \\
        --config configs/libero.toml
    python clients/python/examples/libero_eval.py --env robosuite-lift --episodes 2 \\
        --config configs/libero.toml

`--env robosuite-lift` runs the same loop on robosuite's own Panda `Lift` task (OSC_POSE, the 7-dim
action of LIBERO, with the same cameras), for an install with robosuite but no LIBERO assets.

Rendering is offscreen through MuJoCo: `MUJOCO_GL=egl` (Mesa's EGL, or a GPU's) unless
`--gl osmesa` or the environment says otherwise. The example is not run in CI.
"""

from __future__ import annotations

import argparse
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, List, Mapping, Optional, Tuple

import numpy as np

#: Policy steps per episode (after the settle steps) by suite, as the authors' evaluation budgets
#: them (`_get_max_steps` in `experiments/libero/eval_libero_single.py` at `a66d16e2`).
MAX_STEPS = {
    "libero_spatial": 400,
    "libero_object": 400,
    "libero_goal": 400,
    "libero_10": 700,
    "libero_90": 700,
}
#: Policy steps of a robosuite Lift episode: 10 s at 20 Hz.
LIFT_MAX_STEPS = 200
LIFT_TASK = "lift the red cube"
#: How long to wait for the pipeline's processes to come up (the hub loads its model first).
CONNECT_TIMEOUT_S = 120.0
#: How long one chunk may take: the first frame touches every pool page and on 2 cores the
#: simulator's renderer competes with the hub.
CHUNK_TIMEOUT_S = 60.0


@dataclass
class Episode:
    """One episode's outcome."""

    index: int
    task: str
    success: bool
    steps: int
    settle_steps: int
    chunks: int
    wall_s: float
    sim_s: float
    chunk_waits_s: List[float] = field(default_factory=list)


class Env:
    """One simulator task: `reset(episode)` gives the first observation, `step(action)` the next
    observation and whether the task is done (succeeded)."""

    task: str

    def reset(self, episode: int) -> Mapping[str, Any]:
        raise NotImplementedError

    def step(self, action: List[float]) -> Tuple[Mapping[str, Any], bool]:
        raise NotImplementedError

    def close(self) -> None:
        pass


class LiberoEnv(Env):
    """A LIBERO task as the authors' evaluation sets it up: `OffScreenRenderEnv` on the task's BDDL
    file, 256 × 256 cameras, seeded once, and episode k starting from the task's init state k."""

    def __init__(self, suite_name: str, task_id: int, seed: int, resolution: int):
        # Imported here: MUJOCO_GL must be set before robosuite (which LIBERO imports) loads MuJoCo.
        from libero.libero import benchmark, get_libero_path
        from libero.libero.envs import OffScreenRenderEnv

        suites = benchmark.get_benchmark_dict()
        if suite_name not in suites:
            raise SystemExit(f"suite {suite_name!r} is none of {', '.join(sorted(suites))}")
        suite = suites[suite_name]()
        if not 0 <= task_id < suite.get_num_tasks():
            raise SystemExit(f"{suite_name} has tasks 0..{suite.get_num_tasks() - 1}; got --task-id {task_id}")
        task = suite.get_task(task_id)
        self.task = task.language
        self.init_states = suite.get_task_init_states(task_id)
        bddl = Path(get_libero_path("bddl_files")) / task.problem_folder / task.bddl_file
        self.env = OffScreenRenderEnv(
            bddl_file_name=str(bddl), camera_heights=resolution, camera_widths=resolution
        )
        # The seed places objects even where the init state is fixed, so it is set once, as theirs.
        self.env.seed(seed)

    def reset(self, episode: int) -> Mapping[str, Any]:
        self.env.reset()
        return self.env.set_init_state(self.init_states[episode % len(self.init_states)])

    def step(self, action: List[float]) -> Tuple[Mapping[str, Any], bool]:
        obs, _reward, done, _info = self.env.step(action)
        return obs, bool(done)

    def close(self) -> None:
        self.env.close()


class LiftEnv(Env):
    """robosuite's Panda `Lift` with LIBERO's cameras, resolution and OSC_POSE controller: the
    same observation keys and the same 7-dim delta action, so LIBERO's adapters apply as they are.
    Success is robosuite's own check (the cube above the table)."""

    def __init__(self, seed: int, resolution: int):
        import robosuite

        try:  # robosuite 1.4's API; 1.5 configures the arm's controller by robot part
            controller = robosuite.load_controller_config(default_controller="OSC_POSE")
        except AttributeError:
            controller = robosuite.load_composite_controller_config(controller="BASIC")
        self.task = LIFT_TASK
        self.seed = seed
        self.env = robosuite.make(
            "Lift",
            robots="Panda",
            controller_configs=controller,
            has_renderer=False,
            has_offscreen_renderer=True,
            use_camera_obs=True,
            camera_names=["agentview", "robot0_eye_in_hand"],
            camera_heights=resolution,
            camera_widths=resolution,
            control_freq=20,
            # The loop ends episodes itself; robosuite's horizon would end them at 1000 steps.
            ignore_done=True,
        )

    def reset(self, episode: int) -> Mapping[str, Any]:
        # robosuite places the cube with numpy's global generator: one seed per episode.
        np.random.seed(self.seed + episode)
        return self.env.reset()

    def step(self, action: List[float]) -> Tuple[Mapping[str, Any], bool]:
        obs, _reward, _done, _info = self.env.step(np.asarray(action, dtype=np.float64))
        return obs, bool(self.env._check_success())

    def close(self) -> None:
        self.env.close()


def run_episode(
    env: Env,
    index: int,
    max_steps: int,
    make_broker: Callable[[Callable[[], dict]], Any],
) -> Tuple[Episode, Mapping[str, Any]]:
    """Runs episode `index`: the broker's settle steps, then its actions (a new chunk every
    `REPLAN_STEPS`), until `env` says done or `max_steps` policy steps have run. Returns the
    episode and its last observation."""
    obs: Mapping[str, Any] = env.reset(index)

    def observe() -> dict:
        # The observation dict as LIBERO returns it: step() composes the two cameras and the state.
        return {"images": obs, "state": obs, "task": env.task}

    broker = make_broker(observe)
    t0 = time.monotonic()
    sim_s = 0.0
    waits: List[float] = []
    done = False
    steps = 0
    while not done and steps < broker.settle_steps + max_steps:
        before = broker.chunks
        t = time.monotonic()
        action = broker.step()
        if broker.chunks != before:
            waits.append(time.monotonic() - t)
        t = time.monotonic()
        obs, done = env.step(action.tolist())
        sim_s += time.monotonic() - t
        steps += 1
    episode = Episode(
        index=index,
        task=env.task,
        success=done,
        steps=steps,
        settle_steps=min(steps, broker.settle_steps),
        chunks=broker.chunks,
        wall_s=time.monotonic() - t0,
        sim_s=sim_s,
        chunk_waits_s=waits,
    )
    return episode, obs


def wamctl_path(given: Optional[str]) -> str:
    """`--wamctl`, else `$WAMCTL`, else the repository's `target/release/wamctl`, else the PATH's."""
    if given:
        return given
    if os.environ.get("WAMCTL"):
        return os.environ["WAMCTL"]
    built = Path(__file__).resolve().parents[3] / "target" / "release" / "wamctl"
    if built.is_file():
        return str(built)
    found = shutil.which("wamctl")
    if found is None:
        raise SystemExit("wamctl not found: build it (cargo build --release) or pass --wamctl PATH")
    return found


def start_pipeline(wamctl: str, config: str, ns: str, frames: int, run_dir: Path) -> subprocess.Popen:
    """`wamctl run CONFIG` for exactly `frames` frames. Its output (the processes' log, and the
    report it prints when the run ends, while the last episode may still be stepping) goes to
    `<run_dir>.log`, so that the episodes' lines stay together; `print_report` shows the report."""
    run_dir.parent.mkdir(parents=True, exist_ok=True)
    cmd = [wamctl, "run", config, "--frames", str(frames), "--ns", ns, "--run-dir", str(run_dir)]
    print("starting:", " ".join(cmd), flush=True)
    with open(f"{run_dir}.log", "w") as log:  # the child keeps its own descriptor
        # Its own session: a Ctrl-C here reaches this script alone, which then ends the run in order.
        return subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)


def print_report(run_dir: Path) -> None:
    """The per-hop report wamctl wrote into the run directory (`report.txt`), else the end of its
    log (a run that failed before writing one)."""
    report = run_dir / "report.txt"
    if report.is_file():
        print(report.read_text(), end="", flush=True)
        return
    log = Path(f"{run_dir}.log")
    tail = log.read_text().splitlines()[-20:] if log.is_file() else []
    print("\n".join(["no report.txt; the end of wamctl's log:"] + tail), flush=True)


def stop_pipeline(proc: subprocess.Popen, timeout_s: float = 60.0) -> int:
    """Waits for wamctl to end its run (it drains the last outputs and writes the report); SIGTERM
    if it has not within `timeout_s` (it still writes the report of what it saw), then SIGKILL."""
    try:
        return proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.send_signal(signal.SIGTERM)
    try:
        return proc.wait(timeout=30.0)
    except subprocess.TimeoutExpired:
        proc.kill()
        return proc.wait()


def top_up(client: Any, head: str, obs: Mapping[str, Any], task: str, count: int) -> None:
    """Sends `count` more frames of `obs` and takes their chunks: `wamctl run` ends after the
    number of frames it was started with, which assumed every episode would use its whole step
    budget; an episode that succeeded early sent fewer."""
    for _ in range(count):
        seq = client.step(images=obs, state=obs, task=task)
        while True:
            out = client.receive(head, timeout=CHUNK_TIMEOUT_S)
            if out is None:
                raise RuntimeError(f"no chunk from head {head!r} for top-up frame {seq}")
            if out.seq >= seq:
                break


def summarize(episodes: List[Episode]) -> None:
    """One line for all the episodes: the success rate and the replans' wait."""
    waits = [w for e in episodes for w in e.chunk_waits_s]
    wins = sum(e.success for e in episodes)
    line = f"success {wins}/{len(episodes)}"
    if waits:
        line += (
            f"; {len(waits)} chunks, wait for a chunk p50 {np.median(waits) * 1e3:.0f} ms,"
            f" max {max(waits) * 1e3:.0f} ms (frame sent to chunk in hand, from Python)"
        )
    print(line, flush=True)


def parse_args(argv: Optional[List[str]] = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--env", choices=["libero", "robosuite-lift"], default="libero")
    ap.add_argument("--suite", default="libero_spatial", help="LIBERO suite (libero_spatial, _object, _goal, _10, _90)")
    ap.add_argument("--task-id", type=int, default=0, help="the suite's task; episode k starts from its init state k")
    ap.add_argument("--episodes", type=int, default=3)
    ap.add_argument("--max-steps", type=int, default=None, help="policy steps per episode (default: the suite's budget)")
    ap.add_argument("--seed", type=int, default=7, help="the environment's seed")
    ap.add_argument("--config", default=None, help="start `wamctl run CONFIG` for the episodes (else attach to --ns)")
    ap.add_argument("--ns", default="wam-libero", help="the pipeline's namespace")
    ap.add_argument("--head", default="action", help="the action head's name in the pipeline")
    ap.add_argument("--run-dir", default=None, help="wamctl's run directory (default runs/libero-<time>)")
    ap.add_argument("--wamctl", default=None, help="the wamctl binary (default: target/release/wamctl)")
    ap.add_argument("--gl", choices=["egl", "osmesa"], default=None, help="MuJoCo's offscreen GL (default $MUJOCO_GL, else egl)")
    ap.add_argument("--resolution", type=int, default=256, help="camera side (the evaluation renders 256)")
    args = ap.parse_args(argv)
    if args.episodes < 1:
        ap.error("--episodes must be at least 1")
    if args.max_steps is not None and args.max_steps < 1:
        ap.error("--max-steps must be at least 1")
    return args


def main(argv: Optional[List[str]] = None) -> int:
    args = parse_args(argv)
    gl = args.gl or os.environ.get("MUJOCO_GL") or "egl"
    # PyOpenGL must pick the same platform as MuJoCo's context, or robosuite's renderer fails.
    os.environ["MUJOCO_GL"] = gl
    os.environ["PYOPENGL_PLATFORM"] = gl

    from wam_client import ActionChunkBroker, WamClient
    from wam_client.embodiments import libero

    if args.env == "libero":
        max_steps = args.max_steps or MAX_STEPS.get(args.suite, 400)
    else:
        max_steps = args.max_steps or LIFT_MAX_STEPS
    # One frame per REPLAN_STEPS policy steps: what an episode that runs out its budget sends.
    frames_per_episode = math.ceil(max_steps / libero.REPLAN_STEPS)
    planned = args.episodes * frames_per_episode

    t = time.monotonic()
    env: Env
    if args.env == "libero":
        env = LiberoEnv(args.suite, args.task_id, args.seed, args.resolution)
        where = f"{args.suite} task {args.task_id}"
    else:
        env = LiftEnv(args.seed, args.resolution)
        where = "robosuite Lift (Panda, OSC_POSE)"
    print(f"{where}: {env.task!r}; environment made in {time.monotonic() - t:.1f} s (MUJOCO_GL={gl})", flush=True)

    proc: Optional[subprocess.Popen] = None
    run_dir: Optional[Path] = None
    if args.config:
        stamp = time.strftime("%Y%m%d-%H%M%S")
        run_dir = Path(args.run_dir or f"runs/libero-{stamp}")
        proc = start_pipeline(wamctl_path(args.wamctl), args.config, args.ns, planned, run_dir)

    episodes: List[Episode] = []
    status = 0
    client = None
    try:
        # Lossless: the simulator waits for every chunk, so no observation may be replaced.
        client = WamClient(
            args.ns, heads=[args.head], lossless=True, connect_timeout_s=CONNECT_TIMEOUT_S, embodiment="libero"
        )

        def make_broker(observe: Callable[[], dict]) -> ActionChunkBroker:
            return ActionChunkBroker(client, args.head, observe, timeout=CHUNK_TIMEOUT_S)

        print(
            f"{args.episodes} episodes of {libero.SETTLE_STEPS} settle + up to {max_steps} policy steps,"
            f" a chunk every {libero.REPLAN_STEPS} steps ({planned} frames at most)",
            flush=True,
        )
        last_obs: Mapping[str, Any] = {}
        for k in range(args.episodes):
            e, last_obs = run_episode(env, k, max_steps, make_broker)
            episodes.append(e)
            wait = f"{np.median(e.chunk_waits_s) * 1e3:.0f} ms" if e.chunk_waits_s else "-"
            print(
                f"episode {k + 1}/{args.episodes}: success {e.success}, steps {e.steps}"
                f" ({e.settle_steps} settle + {e.steps - e.settle_steps} policy), chunks {e.chunks},"
                f" chunk wait p50 {wait}, sim {e.sim_s / max(e.steps, 1) * 1e3:.0f} ms/step, wall {e.wall_s:.1f} s",
                flush=True,
            )
        summarize(episodes)
        sent = sum(e.chunks for e in episodes)
        if proc is not None and sent < planned:
            print(f"{planned - sent} top-up frames (the last observation again) so that wamctl's run of {planned} frames ends", flush=True)
            top_up(client, args.head, last_obs, env.task, planned - sent)
    except KeyboardInterrupt:
        status = 130
        if proc is not None and proc.poll() is None:
            proc.send_signal(signal.SIGTERM)  # wamctl stops every process and reports what it saw
    except Exception as e:  # a pipeline that stopped answering, a simulator error: report, then stop wamctl
        print(f"error: {type(e).__name__}: {e}", file=sys.stderr, flush=True)
        status = 1
        if proc is not None and proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
    finally:
        if client is not None:
            client.close()
        env.close()
        if proc is not None:
            rc = stop_pipeline(proc)
            print_report(run_dir)
            print(f"wamctl exited {rc}; run directory {run_dir} (re-print: wamctl report {run_dir}; its log: {run_dir}.log)", flush=True)
            if rc != 0 and status == 0:
                status = rc
        else:
            print(f"the pipeline in namespace {args.ns!r} prints its report when its run ends (or on Ctrl-C)", flush=True)
    return status


if __name__ == "__main__":
    sys.exit(main())
