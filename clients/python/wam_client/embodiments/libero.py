"""LIBERO as the released Faster-WAM was evaluated on it: the camera frame, the proprio state and
the executed actions, exactly as the authors' evaluation computes them (docs/design.md §13).

Facts, from `TeamFasterwam/FasterWAM` at `a66d16e2` (PolyForm Noncommercial: the facts are taken,
none of the code):

- `experiments/libero/libero_utils.py`: the environment renders at `LIBERO_ENV_RESOLUTION = 256`
  (`camera_heights` = `camera_widths` = 256); `get_libero_image` reads `obs["agentview_image"]`
  and `obs["robot0_eye_in_hand_image"]` and rotates each by 180° as `img[::-1, ::-1]` (both axes
  reversed) "to match train preprocessing"; `get_libero_dummy_action` is `[0, 0, 0, 0, 0, 0, -1]`;
  `quat2axisangle` (copied there from robosuite's `transform_utils.py`) takes an (x, y, z, w)
  quaternion, clips w into [-1, 1] (writing the clipped w back into the caller's array), returns
  zeros where `math.isclose(sqrt(1 - w*w), 0.0)` and otherwise `(q[:3] * 2.0 * acos(w)) / den`.
- `experiments/libero/eval_libero_single.py`: `_center_crop_resize(image, width, height)` makes a
  PIL image of the array, `scale = max(width / src_w, height / src_h)`, resizes to
  `(round(src_w * scale), round(src_h * scale))` with `resample=Image.BILINEAR`, and crops the box
  `(left, top, left + width, top + height)` with `left = max((rw - width) // 2, 0)`,
  `top = max((rh - height) // 2, 0)`. `_obs_to_model_input` applies it to each rotated view and,
  with `concat_multi_camera: horizontal`, concatenates `[image, wrist_image]` along the width.
  `_extract_sim_state` concatenates `robot0_eef_pos`, `quat2axisangle(robot0_eef_quat)` and
  `robot0_gripper_qpos`, then casts to float32. `_predict_action_chunk` denormalizes the chunk,
  maps the gripper channel `g ← g * 2 - 1`, negates it (`invert_gripper_action`) and, with
  `binarize_gripper`, takes `np.sign` of it; `run_single_episode` steps the dummy action for the
  first `num_steps_wait` steps, then executes `action_chunk[:replan_steps]` before replanning.
- `configs/data/libero_2cam.yaml`: both views 3 × 224 × 224, `video_size [224, 448]`,
  `concat_multi_camera: horizontal`, state 8, action 7, `num_frames: 33` (a chunk of
  `num_frames - 1 = 32` actions, `eval_libero_batch.py`).
- `configs/sim_libero.yaml`: `num_steps_wait: 30`, `replan_steps: 10`, `binarize_gripper: true`.

The state and the chunk here are the raw (unnormalized) values: the runtime normalizes the state
and denormalizes the actions with the checkpoint's dataset statistics.
"""

from __future__ import annotations

import math
from typing import Any, Mapping

import numpy as np
from PIL import Image

from . import _checks
from ..client import WamClientError

#: The side of each view fed to the model (`configs/data/libero_2cam.yaml`).
VIEW_SIZE = 224
#: The composed frame, `[agentview | wrist]` (`video_size [224, 448]`), as uint8 H × W × 3.
FRAME_SHAPE = (VIEW_SIZE, 2 * VIEW_SIZE, 3)
#: The side of LIBERO's renders in the evaluation (`LIBERO_ENV_RESOLUTION`).
RENDER_SIZE = 256
#: The observation keys of the two cameras and of the state, as LIBERO's env names them.
AGENTVIEW_KEY = "agentview_image"
WRIST_KEY = "robot0_eye_in_hand_image"
EEF_POS_KEY = "robot0_eef_pos"
EEF_QUAT_KEY = "robot0_eef_quat"
GRIPPER_QPOS_KEY = "robot0_gripper_qpos"
#: End-effector position (3) + axis-angle (3) + gripper joint positions (2).
STATE_DIM = 8
#: Delta position (3), delta rotation (3), gripper (1).
ACTION_DIM = 7
#: Actions per chunk (`num_frames - 1`).
ACTION_HORIZON = 32
#: Actions executed from each chunk before the next observation is sent (`replan_steps`).
REPLAN_STEPS = 10
#: Steps at the start of an episode that send `SETTLE_ACTION` while the scene settles
#: (`num_steps_wait`); no observation is sent to the model meanwhile.
SETTLE_STEPS = 30
#: The no-op of those steps: no motion, gripper open (-1).
SETTLE_ACTION = np.array([0, 0, 0, 0, 0, 0, -1], dtype=np.float32)
SETTLE_ACTION.setflags(write=False)


def _cover_crop(pil: Image.Image, width: int, height: int) -> np.ndarray:
    """Resize to cover `width` × `height` and crop the centre: the authors' order of operations,
    Pillow's own bilinear filter, Python's `round` of the scaled size, and Pillow's crop."""
    src_w, src_h = pil.size
    scale = max(width / src_w, height / src_h)
    resized = pil.resize((round(src_w * scale), round(src_h * scale)), resample=_checks.BILINEAR)
    rw, rh = resized.size
    if (rw, rh) != (width, height):  # a crop of the whole image would be a copy of it
        left = max((rw - width) // 2, 0)
        top = max((rh - height) // 2, 0)
        resized = resized.crop((left, top, left + width, top + height))
    return np.asarray(resized, dtype=np.uint8)


def view(image: np.ndarray, name: str = "image") -> np.ndarray:
    """One camera image (uint8 [H, W, 3], as LIBERO renders it) as the model sees it: rotated by
    180° (both axes reversed), resized to cover 224 × 224 and centre-cropped, uint8 [224, 224, 3]."""
    image = _checks.rgb_image("libero.view", name, image)
    # Pillow's ROTATE_180 moves pixel (i, j) to (H-1-i, W-1-j): the same pixels as their
    # `np.ascontiguousarray(img[::-1, ::-1])`, in a tenth of numpy's time for a strided copy.
    rotated = Image.fromarray(image).transpose(Image.Transpose.ROTATE_180)
    return _cover_crop(rotated, VIEW_SIZE, VIEW_SIZE)


def frame(agentview: np.ndarray, wrist: np.ndarray) -> np.ndarray:
    """The model's camera frame from the two renders of one step: `agentview`
    (`obs["agentview_image"]`) and `wrist` (`obs["robot0_eye_in_hand_image"]`), each uint8
    [H, W, 3] (256 × 256 in the evaluation). Each goes through `view`; the result is
    `[agentview | wrist]`, uint8 [224, 448, 3], ready for `WamClient.send(images=...)`.

    Raises WamClientError for an input that is not a uint8 [H, W, 3] numpy array.
    """
    out = np.empty(FRAME_SHAPE, dtype=np.uint8)
    out[:, :VIEW_SIZE] = view(_checks.rgb_image("libero.frame", "agentview", agentview), "agentview")
    out[:, VIEW_SIZE:] = view(_checks.rgb_image("libero.frame", "wrist", wrist), "wrist")
    return out


def frame_from_obs(obs: Mapping[str, Any]) -> np.ndarray:
    """`frame(obs["agentview_image"], obs["robot0_eye_in_hand_image"])`, from a LIBERO
    observation dict; a WamClientError names a missing key."""
    return frame(
        _checks.key("libero.frame_from_obs", obs, AGENTVIEW_KEY),
        _checks.key("libero.frame_from_obs", obs, WRIST_KEY),
    )


def axis_angle(quat: Any) -> np.ndarray:
    """The axis-angle (exponential coordinates, float64 [3]) of a quaternion in robosuite's order
    (x, y, z, w), as robosuite's `quat2axisangle` computes it in float64:

    - w is clipped into [-1, 1] (on a copy: the caller's array is left as it is);
    - where `sqrt(1 - w²)` is zero, a zero rotation: zeros. Their test is `math.isclose(den, 0.0)`
      with the default tolerances (`rel_tol = 1e-9`, `abs_tol = 0`), which is true only for
      `den == 0.0`, i.e. |w| = 1 after clipping; a rotation however small otherwise keeps its
      vector;
    - else `(xyz * 2.0 * acos(w)) / sqrt(1 - w²)`, in that order of operations. The quaternion is
      not normalized and its sign is kept (w < 0 gives an angle above π).

    LIBERO's quaternions are float64 (MuJoCo's data), so float64 throughout is their arithmetic;
    other inputs are widened to float64 first.

    Raises WamClientError where `quat` is not 4 numbers.
    """
    q = _checks.vector("libero.axis_angle", "the quaternion (x, y, z, w)", quat, 4)
    w = float(q[3])
    if w > 1.0:
        w = 1.0
    elif w < -1.0:
        w = -1.0
    den = math.sqrt(1.0 - w * w)
    if den == 0.0:
        return np.zeros(3)
    return (q[:3] * 2.0 * math.acos(w)) / den


def state(obs: Mapping[str, Any]) -> np.ndarray:
    """The proprio state (raw, float32 [8]) of a LIBERO observation dict: `robot0_eef_pos` (3),
    `axis_angle(robot0_eef_quat)` (3), `robot0_gripper_qpos` (2), concatenated in float64 and
    cast to float32 as the authors' `_extract_sim_state` does.

    Raises WamClientError for a missing key or a value of the wrong width.
    """
    where = "libero.state"
    pos = _checks.vector(where, f"obs[{EEF_POS_KEY!r}]", _checks.key(where, obs, EEF_POS_KEY), 3)
    quat = _checks.key(where, obs, EEF_QUAT_KEY)
    try:
        rot = axis_angle(quat)
    except WamClientError as e:
        raise WamClientError(f"{where}: obs[{EEF_QUAT_KEY!r}] must be a quaternion (x, y, z, w): {e}") from e
    grip = _checks.vector(where, f"obs[{GRIPPER_QPOS_KEY!r}]", _checks.key(where, obs, GRIPPER_QPOS_KEY), 2)
    return np.concatenate((pos, rot, grip)).astype(np.float32)


def actions(chunk: Any, binarize: bool = True) -> np.ndarray:
    """What LIBERO executes from a denormalized chunk [H, 7] (the action head's denormalized
    output): a new float32 [H, 7] whose first six channels are the chunk's and whose gripper
    channel is `g ← 2g − 1`, then negated, then (`binarize`, as the evaluation runs) `sign()`:
    +1 closes, −1 opens (0 where g is exactly 0.5). The arithmetic is float32, as theirs on the
    chunk torch returns. The chunk itself is not modified (it may view shared memory).

    The runner executes the first `REPLAN_STEPS` rows, then sends the next observation (e.g.
    `ActionChunkBroker(..., replan_every=REPLAN_STEPS)`).

    Raises WamClientError for a chunk that is not [H, 7] numbers.
    """
    a = _checks.chunk("libero.actions", chunk, ACTION_DIM)
    g = a[:, -1] * 2 - 1
    g = g * -1.0
    if binarize:
        g = np.sign(g)
    a[:, -1] = g
    return a
