"""RoboTwin 2.0 as the released Faster-WAM was evaluated on it: the camera frame, the proprio
state and the executed actions, exactly as the authors' evaluation computes them
(docs/design.md §13).

Facts, from `TeamFasterwam/FasterWAM` at `a66d16e2` (PolyForm Noncommercial: the facts are taken,
none of the code):

- `experiments/robotwin/fasterwam_policy/deploy_policy.py`: `_build_robotwin_image_tensor` reads
  `observation["observation"][cam]["rgb"]` for `cam` in `head_camera`, `left_camera`,
  `right_camera`; `_resize_rgb(image, size_wh)` is `Image.fromarray(image).resize(size_wh,
  resample=Image.BILINEAR)` with no crop (the aspect ratio is not kept), with `size_wh` (320, 256)
  for the head and (160, 128) for each wrist; the wrists are concatenated along the width as
  `[left, right]`, and that row under the head view along the height: [384, 320, 3].
  `_infer_action_chunk` takes the state as `np.asarray(observation["joint_action"]["vector"],
  dtype=np.float32)`, and the denormalized chunk; `_fill_action_queue` queues the first
  `min(replan_steps, H)` rows as float32, and `step` executes each with
  `task_env.take_action(action, action_type="qpos")`.
- `third_party/RoboTwin/envs/_base_task.py`: `get_obs` sets `joint_action["vector"]` to
  `left_jointstate + right_jointstate`, each arm's joint positions followed by its gripper;
  `take_action(..., "qpos")` splits an action row the same way (arm dims `len(jointstate) - 1`).
  The 14 values of the data config are thus 2 × (6 + 1): left arm (6), left gripper (1), right
  arm (6), right gripper (1).
- `configs/data/robotwin.yaml`: state 14, action 14 (z-score statistics), `video_size [384, 320]`,
  `concat_multi_camera: robotwin`, `num_frames: 33` (a chunk of 32 actions);
  `configs/sim_robotwin.yaml`: `replan_steps: 24`.

The state and the chunk here are the raw (unnormalized) joint positions: the runtime normalizes
the state and denormalizes the actions with the checkpoint's dataset statistics.
"""

from __future__ import annotations

from typing import Any, Mapping, Tuple

import numpy as np
from PIL import Image

from . import _checks

#: Pillow sizes (width, height) of the head view and of each wrist view.
HEAD_SIZE_WH: Tuple[int, int] = (320, 256)
WRIST_SIZE_WH: Tuple[int, int] = (160, 128)
#: The composed frame, the head view over `[left wrist | right wrist]`, as uint8 H × W × 3.
FRAME_SHAPE = (HEAD_SIZE_WH[1] + WRIST_SIZE_WH[1], HEAD_SIZE_WH[0], 3)
#: The cameras' keys under `obs["observation"]`, each holding its image as `["rgb"]`.
HEAD_KEY = "head_camera"
LEFT_WRIST_KEY = "left_camera"
RIGHT_WRIST_KEY = "right_camera"
#: Joint positions: left arm (6), left gripper, right arm (6), right gripper.
STATE_DIM = 14
ACTION_DIM = 14
#: Actions per chunk (`num_frames - 1`).
ACTION_HORIZON = 32
#: Actions executed from each chunk before the next observation is sent (`replan_steps`).
REPLAN_STEPS = 24


def _stretch(image: np.ndarray, size_wh: Tuple[int, int]) -> np.ndarray:
    """Resize to exactly `size_wh` (no crop) with Pillow's bilinear filter, as the authors do."""
    return np.asarray(Image.fromarray(image).resize(size_wh, resample=_checks.BILINEAR), dtype=np.uint8)


def frame(head: np.ndarray, left_wrist: np.ndarray, right_wrist: np.ndarray) -> np.ndarray:
    """The model's camera frame from the three cameras of one step (each uint8 [H, W, 3]): the
    head view stretched to 256 × 320 (H × W), each wrist view to 128 × 160, the wrists side by
    side (left wrist on the left) under the head view: uint8 [384, 320, 3], ready for
    `WamClient.send(images=...)`.

    Raises WamClientError for an input that is not a uint8 [H, W, 3] numpy array.
    """
    where = "robotwin.frame"
    head = _checks.rgb_image(where, "head", head)
    left_wrist = _checks.rgb_image(where, "left_wrist", left_wrist)
    right_wrist = _checks.rgb_image(where, "right_wrist", right_wrist)
    hw, hh = HEAD_SIZE_WH
    ww, wh = WRIST_SIZE_WH
    out = np.empty(FRAME_SHAPE, dtype=np.uint8)
    out[:hh] = _stretch(head, HEAD_SIZE_WH)
    out[hh:, :ww] = _stretch(left_wrist, WRIST_SIZE_WH)
    out[hh:, ww:] = _stretch(right_wrist, WRIST_SIZE_WH)
    return out


def frame_from_obs(obs: Mapping[str, Any]) -> np.ndarray:
    """`frame` of a RoboTwin observation dict (`obs["observation"][camera]["rgb"]` for
    `head_camera`, `left_camera`, `right_camera`); a WamClientError names a missing key."""
    where = "robotwin.frame_from_obs"
    cams = _checks.key(where, obs, "observation")
    images = []
    for cam in (HEAD_KEY, LEFT_WRIST_KEY, RIGHT_WRIST_KEY):
        c = _checks.key(where, cams, cam, "['observation']")
        images.append(_checks.key(where, c, "rgb", f"['observation'][{cam!r}]"))
    return frame(*images)


def state(obs: Mapping[str, Any]) -> np.ndarray:
    """The proprio state (raw joint positions, float32 [14]) of a RoboTwin observation dict:
    `obs["joint_action"]["vector"]`.

    Raises WamClientError for a missing key or a vector of another width.
    """
    where = "robotwin.state"
    joints = _checks.key(where, obs, "joint_action")
    v = _checks.key(where, joints, "vector", "['joint_action']")
    return _checks.vector(where, "obs['joint_action']['vector']", v, STATE_DIM).astype(np.float32)


def actions(chunk: Any) -> np.ndarray:
    """What RoboTwin executes from a denormalized chunk [H, 14] (the action head's denormalized
    output): the rows as they are, a new float32 [H, 14], each a `qpos` target
    (`task_env.take_action(row, action_type="qpos")`). The chunk itself is not modified (it may
    view shared memory).

    The runner executes the first `REPLAN_STEPS` rows, then sends the next observation.

    Raises WamClientError for a chunk that is not [H, 14] numbers.
    """
    return _checks.chunk("robotwin.actions", chunk, ACTION_DIM)
