"""Fails when wam_client.embodiments drifts from the authors' LIBERO and RoboTwin evaluation
(docs/design.md §13), as re-derived here independently of the module: rotation by index loops,
tiling by slicing, the resize by Pillow called directly with the authors' arguments (the reference
filter), the axis-angle from the textbook formula in float64, the gripper map row by row; and that
every bad input raises WamClientError.

Usage: python check_embodiments.py (exits 1 on a failure; needs only the package's dependencies)
"""

import math
import sys

import numpy as np
from PIL import Image

from wam_client import WamClientError
from wam_client.embodiments import libero, robotwin

# The authors pass `Image.BILINEAR`; Pillow 9.1-9.5 warn on that name, so its enum value.
BILINEAR = Image.Resampling.BILINEAR

FAILURES = []


def check(ok, what):
    if not ok:
        FAILURES.append(what)
        print("FAIL:", what)


def equal(got, want, what):
    got, want = np.asarray(got), np.asarray(want)
    same = got.shape == want.shape and got.dtype == want.dtype and np.array_equal(got, want)
    if not same:
        detail = f"{got.dtype}{got.shape} vs {want.dtype}{want.shape}"
        if got.shape == want.shape:
            diff = np.argwhere(got != want)
            detail += f", {len(diff)} values differ, first at {tuple(diff[0]) if len(diff) else None}"
        what = f"{what}: {detail}"
    check(same, what)


def raises(fn, needle, what):
    """`fn()` raises WamClientError whose message contains `needle` (case-insensitive)."""
    try:
        fn()
    except WamClientError as e:
        check(needle.lower() in str(e).lower(), f"{what}: message {str(e)!r} lacks {needle!r}")
        return
    except Exception as e:  # any other exception is a failure of the contract
        check(False, f"{what}: raised {type(e).__name__} ({e}), not WamClientError")
        return
    check(False, f"{what}: did not raise")


# ---- fixtures: asymmetric images (every pixel distinct in some channel, corners marked) ----


def gradient(h, w, seed):
    img = np.zeros((h, w, 3), dtype=np.uint8)
    for i in range(h):
        for j in range(w):
            img[i, j, 0] = (i * 255) // max(h - 1, 1)
            img[i, j, 1] = (j * 255) // max(w - 1, 1)
            img[i, j, 2] = (i * 7 + j * 13 + seed) % 256
    img[0, 0] = (255, 0, 0)
    img[0, w - 1] = (0, 255, 0)
    img[h - 1, 0] = (0, 0, 255)
    img[h - 1, w - 1] = (255, 255, 255)
    return img


def rgb(r, g, b):
    return np.array([r, g, b], dtype=np.uint8)


# ---- independent references ----


def rotate180_loops(img):
    h, w, _ = img.shape
    out = np.zeros_like(img)
    for i in range(h):
        for j in range(w):
            out[i, j] = img[h - 1 - i, w - 1 - j]
    return out


def cover_crop_reference(img, side):
    """LIBERO's per-view resize: scale to cover side × side (Python round of each scaled size),
    Pillow BILINEAR, centre crop by slicing."""
    h, w, _ = img.shape
    s = max(side / w, side / h)
    new_w, new_h = round(w * s), round(h * s)
    resized = np.asarray(Image.fromarray(img).resize((new_w, new_h), resample=BILINEAR))
    top, left = (new_h - side) // 2, (new_w - side) // 2
    return resized[top : top + side, left : left + side]


def libero_frame_reference(agent, wrist):
    out = np.zeros((224, 448, 3), dtype=np.uint8)
    out[:, 0:224] = cover_crop_reference(rotate180_loops(agent), 224)
    out[:, 224:448] = cover_crop_reference(rotate180_loops(wrist), 224)
    return out


def axis_angle_textbook(x, y, z, w):
    """Rotation angle θ = 2·acos(w), axis = (x, y, z) / sin(θ/2), sin(θ/2) = sqrt(1 − w²): θ·axis,
    in float64; the zero rotation for |w| >= 1 (w clipped to [-1, 1])."""
    w = min(1.0, max(-1.0, w))
    half_sin = math.sqrt(1.0 - w * w)
    if half_sin == 0.0:
        return np.zeros(3)
    theta = 2.0 * math.acos(w)
    return np.array([x / half_sin * theta, y / half_sin * theta, z / half_sin * theta])


def libero_gripper_reference(chunk):
    out = np.array(chunk, dtype=np.float32)
    for r in range(out.shape[0]):
        g = np.float32(out[r, 6])
        g = np.float32(np.float32(2.0) * g - np.float32(1.0))
        g = np.float32(-g)
        out[r, 6] = np.float32(1.0) if g > 0 else (np.float32(-1.0) if g < 0 else np.float32(0.0))
    return out


def robotwin_frame_reference(head, left, right):
    def stretch(img, w, h):
        return np.asarray(Image.fromarray(img).resize((w, h), resample=BILINEAR))

    out = np.zeros((384, 320, 3), dtype=np.uint8)
    out[0:256, 0:320] = stretch(head, 320, 256)
    out[256:384, 0:160] = stretch(left, 160, 128)
    out[256:384, 160:320] = stretch(right, 160, 128)
    return out


# ---- LIBERO ----


def check_libero_frame():
    agent, wrist = gradient(256, 256, 1), gradient(256, 256, 2)
    agent_before, wrist_before = agent.copy(), wrist.copy()
    got = libero.frame(agent, wrist)
    equal(got, libero_frame_reference(agent, wrist), "libero.frame at 2 x 256^2")
    equal(agent, agent_before, "libero.frame leaves the agentview image as it was")
    equal(wrist, wrist_before, "libero.frame leaves the wrist image as it was")

    # 224 x 224 renders pass the resize unchanged (Pillow returns a copy at the same size), so the
    # rotation and the tiling show pixel for pixel: the agentview's bottom-right corner (white) is
    # the frame's top-left, the wrist's top-left corner (red) the frame's bottom-right.
    a224, w224 = gradient(224, 224, 3), gradient(224, 224, 4)
    got = libero.frame(a224, w224)
    want = np.zeros((224, 448, 3), dtype=np.uint8)
    want[:, :224] = rotate180_loops(a224)
    want[:, 224:] = rotate180_loops(w224)
    equal(got, want, "libero.frame at 224^2: rotation by 180 deg, [agentview | wrist]")
    equal(got[0, 0], rgb(255, 255, 255), "libero.frame: agentview bottom-right -> frame top-left")
    equal(got[223, 0], rgb(0, 255, 0), "libero.frame: agentview top-right -> frame bottom-left")
    equal(got[0, 224], rgb(255, 255, 255), "libero.frame: wrist bottom-right -> right half top-left")
    equal(got[223, 447], rgb(255, 0, 0), "libero.frame: wrist top-left -> frame bottom-right")
    equal(got[0, 447], rgb(0, 0, 255), "libero.frame: wrist bottom-left -> right half top-right")

    # A non-square render: the cover scale, the rounding of the other side and the centre crop.
    for h, w in ((240, 320), (320, 240), (255, 301), (100, 100)):
        a, b = gradient(h, w, 5), gradient(h, w, 6)
        equal(libero.frame(a, b), libero_frame_reference(a, b), f"libero.frame at {h}x{w} (cover + crop)")

    # Non-contiguous inputs (a view with strides) give the same frame.
    big = gradient(256, 512, 7)
    left_half = big[:, :256]
    equal(libero.frame(left_half, big[:, 256:]), libero_frame_reference(left_half.copy(), big[:, 256:].copy()), "libero.frame of strided views")

    obs = {"agentview_image": agent, "robot0_eye_in_hand_image": wrist}
    equal(libero.frame_from_obs(obs), libero_frame_reference(agent, wrist), "libero.frame_from_obs")


def check_axis_angle():
    rng = np.random.default_rng(37)
    for n in range(200):
        q = rng.standard_normal(4)
        q /= np.linalg.norm(q)
        got = libero.axis_angle(q)
        want = axis_angle_textbook(*q)
        check(got.dtype == np.float64 and got.shape == (3,), f"axis_angle #{n}: float64 [3]")
        check(np.allclose(got, want, rtol=1e-12, atol=1e-12), f"axis_angle #{n} of {q}: {got} vs {want}")

    s = math.sqrt(0.5)
    for q, want, what in (
        ((0.0, 0.0, s, s), (0.0, 0.0, math.pi / 2), "90 deg about z"),
        ((1.0, 0.0, 0.0, 0.0), (math.pi, 0.0, 0.0), "180 deg about x (w = 0)"),
        ((0.0, -s, 0.0, -s), (0.0, -1.5 * math.pi, 0.0), "w < 0 keeps its sign: angle 3pi/2"),
    ):
        check(np.allclose(libero.axis_angle(q), want, rtol=0, atol=1e-12), f"axis_angle {what}: {libero.axis_angle(q)}")

    # The zero branch: exactly |w| = 1 after clipping, whatever x, y, z are.
    for q in ((0.0, 0.0, 0.0, 1.0), (0.0, 0.0, 0.0, -1.0), (0.3, -0.2, 0.1, 1.0), (0.0, 0.0, 0.0, 1.0 + 1e-9), (0.5, 0.5, 0.5, 1.5), (0.1, 0.0, 0.0, -3.0)):
        equal(libero.axis_angle(q), np.zeros(3), f"axis_angle zero branch at {q}")

    # cos(1e-8) rounds to 1.0 in float64: that quaternion is the zero branch too.
    equal(libero.axis_angle((math.sin(1e-8), 0.0, 0.0, math.cos(1e-8))), np.zeros(3), "axis_angle where w rounds to 1")
    # A small angle is not the zero branch (their isclose has abs_tol 0): the vector stays.
    for angle in (1e-3, 1e-6, 2e-7):
        q = (math.sin(angle / 2), 0.0, 0.0, math.cos(angle / 2))
        got = libero.axis_angle(q)
        check(got[0] > 0 and abs(got[0] - angle) / angle < 1e-6 and got[1] == 0 and got[2] == 0, f"axis_angle of {angle} rad about x: {got}")
    w = np.nextafter(1.0, 0.0)  # the largest float64 below 1: den = sqrt(1 - w^2) > 0
    q = (1e-8, 0.0, 0.0, w)
    equal(libero.axis_angle(q), np.array([1e-8 * 2.0 * math.acos(w) / math.sqrt(1.0 - w * w), 0.0, 0.0]), "axis_angle at w = 1 - 2^-53")

    # The caller's quaternion is not clipped in place (robosuite's version writes w back).
    q = np.array([0.0, 0.0, 0.0, 1.25])
    libero.axis_angle(q)
    equal(q, np.array([0.0, 0.0, 0.0, 1.25]), "axis_angle leaves the caller's quaternion as it was")


def check_libero_state():
    pos = np.array([0.1, -0.25, 1.125])
    quat = np.array([0.1, 0.2, 0.3, 0.9])  # not unit: kept as it is
    grip = np.array([0.039, -0.038])
    obs = {"robot0_eef_pos": pos, "robot0_eef_quat": quat, "robot0_gripper_qpos": grip, "other": 1}
    want = np.zeros(8, dtype=np.float64)
    want[0:3] = pos
    want[3:6] = axis_angle_textbook(*quat)
    want[6:8] = grip
    got = libero.state(obs)
    check(got.dtype == np.float32 and got.shape == (8,), f"libero.state is float32 [8]: {got.dtype} {got.shape}")
    check(np.allclose(got, want.astype(np.float32), rtol=0, atol=1e-6), f"libero.state: {got} vs {want}")
    equal(got[[0, 1, 2, 6, 7]], want[[0, 1, 2, 6, 7]].astype(np.float32), "libero.state: position and gripper exactly")
    # w > 1 (a renormalization overshoot): the zero branch, and the observation is not modified.
    obs_over = dict(obs, robot0_eef_quat=np.array([0.0, 0.0, 0.0, 1.0000001]))
    got = libero.state(obs_over)
    equal(got[3:6], np.zeros(3, dtype=np.float32), "libero.state: w > 1 clips to the zero rotation")
    equal(obs_over["robot0_eef_quat"], np.array([0.0, 0.0, 0.0, 1.0000001]), "libero.state leaves obs['robot0_eef_quat'] as it was")
    # Lists work as well as arrays.
    got = libero.state({"robot0_eef_pos": [1, 2, 3], "robot0_eef_quat": [0, 0, 0, 1], "robot0_gripper_qpos": [0.5, -0.5]})
    equal(got, np.array([1, 2, 3, 0, 0, 0, 0.5, -0.5], dtype=np.float32), "libero.state of lists")


def check_libero_actions():
    chunk = np.zeros((32, 7), dtype=np.float32)
    rng = np.random.default_rng(7)
    chunk[:, :6] = rng.standard_normal((32, 6)).astype(np.float32)
    grips = [0.0, 1.0, 0.5, 0.49, 0.51, -0.3, 1.7, 0.25, 0.75, np.float32(0.5) + np.float32(6e-8)]
    for r in range(32):
        chunk[r, 6] = grips[r] if r < len(grips) else rng.uniform(-0.5, 1.5)
    before = chunk.copy()
    got = libero.actions(chunk)
    equal(got, libero_gripper_reference(chunk), "libero.actions: 2g - 1, negated, sign")
    equal(chunk, before, "libero.actions leaves the chunk as it was")
    equal(got[:6, 6], np.array([1, -1, 0, 1, -1, 1], dtype=np.float32), "libero.actions: g = 0 closes (+1), 1 opens (-1), 0.5 is 0")
    # Without binarizing: the continuous value.
    raw = libero.actions(chunk, binarize=False)
    equal(raw[:, 6], np.float32(-1.0) * (chunk[:, 6] * np.float32(2) - np.float32(1)), "libero.actions(binarize=False)")
    equal(raw[:, :6], chunk[:, :6], "libero.actions keeps the six motion channels")
    # A float64 chunk is computed in float32, as the head publishes it.
    equal(libero.actions(chunk.astype(np.float64)), got, "libero.actions of a float64 chunk")

    check(libero.SETTLE_STEPS == 30, "libero.SETTLE_STEPS == 30")
    equal(libero.SETTLE_ACTION, np.array([0, 0, 0, 0, 0, 0, -1], dtype=np.float32), "libero.SETTLE_ACTION")
    check(not libero.SETTLE_ACTION.flags.writeable, "libero.SETTLE_ACTION is read-only")
    check(libero.REPLAN_STEPS == 10 and libero.ACTION_HORIZON == 32, "libero: replan every 10 of 32")
    check(libero.FRAME_SHAPE == (224, 448, 3) and libero.STATE_DIM == 8 and libero.ACTION_DIM == 7, "libero shapes")


# ---- RoboTwin ----


def check_robotwin():
    head, left, right = gradient(240, 320, 11), gradient(240, 320, 12), gradient(240, 320, 13)
    got = robotwin.frame(head, left, right)
    equal(got, robotwin_frame_reference(head, left, right), "robotwin.frame at 3 x 240x320")
    for shape in ((480, 640), (256, 256), (100, 50)):
        h, l, r = gradient(*shape, 21), gradient(*shape, 22), gradient(*shape, 23)
        equal(robotwin.frame(h, l, r), robotwin_frame_reference(h, l, r), f"robotwin.frame at {shape}")

    # Which camera goes where, with one flat colour each (a bilinear resize keeps a flat image).
    flat = lambda v: np.full((240, 320, 3), v, dtype=np.uint8)  # noqa: E731
    got = robotwin.frame(flat(10), flat(20), flat(30))
    check(got.shape == (384, 320, 3) and got.dtype == np.uint8, f"robotwin.frame is uint8 [384, 320, 3]: {got.dtype} {got.shape}")
    check((got[:256] == 10).all(), "robotwin.frame: the head view fills rows 0..255")
    check((got[256:, :160] == 20).all(), "robotwin.frame: the left wrist is bottom-left")
    check((got[256:, 160:] == 30).all(), "robotwin.frame: the right wrist is bottom-right")
    # The head's corners stay at their corners (a stretch, no flip).
    g = robotwin.frame(gradient(256, 320, 0), flat(0), flat(0))
    equal(g[0, 0], rgb(255, 0, 0), "robotwin.frame: head top-left stays top-left")
    equal(g[255, 319], rgb(255, 255, 255), "robotwin.frame: head bottom-right stays")

    obs = {"observation": {"head_camera": {"rgb": head}, "left_camera": {"rgb": left}, "right_camera": {"rgb": right}}}
    equal(robotwin.frame_from_obs(obs), robotwin_frame_reference(head, left, right), "robotwin.frame_from_obs")

    vec = np.linspace(-1.5, 1.5, 14)
    got = robotwin.state({"joint_action": {"vector": vec, "left_arm": vec[:6]}})
    equal(got, vec.astype(np.float32), "robotwin.state is joint_action.vector as float32")
    got = robotwin.state({"joint_action": {"vector": list(vec)}})
    equal(got, vec.astype(np.float32), "robotwin.state of a list")

    chunk = np.arange(32 * 14, dtype=np.float64).reshape(32, 14) / 7.0
    before = chunk.copy()
    got = robotwin.actions(chunk)
    equal(got, chunk.astype(np.float32), "robotwin.actions: the rows as qpos, float32")
    equal(chunk, before, "robotwin.actions leaves the chunk as it was")
    check(not np.shares_memory(got, chunk), "robotwin.actions returns a new array")
    check(robotwin.REPLAN_STEPS == 24 and robotwin.ACTION_HORIZON == 32, "robotwin: replan every 24 of 32")
    check(robotwin.FRAME_SHAPE == (384, 320, 3) and robotwin.STATE_DIM == 14 == robotwin.ACTION_DIM, "robotwin shapes")


# ---- bad inputs ----


def check_bad_inputs():
    ok = np.zeros((256, 256, 3), dtype=np.uint8)
    bad_images = (
        (np.zeros((256, 256, 4), dtype=np.uint8), "shape"),
        (np.zeros((256, 256), dtype=np.uint8), "shape"),
        (np.zeros((3, 256, 256), dtype=np.uint8), "shape"),
        (np.zeros((0, 256, 3), dtype=np.uint8), "shape"),
        (np.zeros((256, 256, 3), dtype=np.float32), "uint8"),
        (np.zeros((256, 256, 3), dtype=np.uint16), "uint8"),
        ([[[0, 0, 0]]], "numpy array"),
    )
    for img, needle in bad_images:
        label = f"{getattr(img, 'dtype', type(img).__name__)} {getattr(img, 'shape', '')}"
        raises(lambda: libero.frame(img, ok), needle, f"libero.frame(agentview={label})")
        raises(lambda: libero.frame(img, ok), "agentview", f"libero.frame(agentview={label}) names the input")
        raises(lambda: libero.frame(ok, img), "wrist", f"libero.frame(wrist={label}) names the input")
        raises(lambda: robotwin.frame(img, ok, ok), "head", f"robotwin.frame(head={label})")
        raises(lambda: robotwin.frame(ok, img, ok), "left_wrist", f"robotwin.frame(left_wrist={label})")
        raises(lambda: robotwin.frame(ok, ok, img), "right_wrist", f"robotwin.frame(right_wrist={label})")
        raises(lambda: robotwin.frame(ok, ok, img), needle, f"robotwin.frame(right_wrist={label}) says why")

    raises(lambda: libero.frame_from_obs({"agentview_image": ok}), "robot0_eye_in_hand_image", "libero.frame_from_obs without the wrist")
    raises(lambda: robotwin.frame_from_obs({}), "observation", "robotwin.frame_from_obs without observation")
    raises(
        lambda: robotwin.frame_from_obs({"observation": {"head_camera": {"rgb": ok}, "left_camera": {"rgb": ok}, "right_camera": {}}}),
        "rgb",
        "robotwin.frame_from_obs without right_camera.rgb",
    )
    raises(lambda: robotwin.frame_from_obs({"observation": {"head_camera": {"rgb": ok}}}), "left_camera", "robotwin.frame_from_obs without left_camera")

    good = {"robot0_eef_pos": np.zeros(3), "robot0_eef_quat": np.array([0, 0, 0, 1.0]), "robot0_gripper_qpos": np.zeros(2)}
    for k in good:
        obs = {kk: v for kk, v in good.items() if kk != k}
        raises(lambda: libero.state(obs), k, f"libero.state without {k}")
    for k, width in (("robot0_eef_pos", 4), ("robot0_eef_quat", 3), ("robot0_gripper_qpos", 1), ("robot0_eef_quat", 7)):
        obs = dict(good, **{k: np.zeros(width)})
        raises(lambda: libero.state(obs), k, f"libero.state with {k} of width {width}")
    raises(lambda: libero.state(dict(good, robot0_eef_pos="abc")), "robot0_eef_pos", "libero.state with a string position")
    raises(lambda: libero.state([1, 2, 3]), "dict", "libero.state of a list")
    raises(lambda: libero.axis_angle([0, 0, 1]), "4 values", "axis_angle of 3 numbers")

    raises(lambda: robotwin.state({}), "joint_action", "robotwin.state without joint_action")
    raises(lambda: robotwin.state({"joint_action": {}}), "vector", "robotwin.state without vector")
    raises(lambda: robotwin.state({"joint_action": {"vector": np.zeros(13)}}), "14", "robotwin.state of width 13")
    raises(lambda: robotwin.state({"joint_action": {"vector": np.zeros((2, 14))}}), "14", "robotwin.state of shape (2, 14)")

    for chunk, what in ((np.zeros((32, 6)), "width 6"), (np.zeros((32, 8)), "width 8"), (np.zeros(7), "a single row"), (np.zeros((0, 7)), "no rows"), (np.zeros((2, 32, 7)), "3 dims")):
        raises(lambda: libero.actions(chunk), "[H, 7]", f"libero.actions of {what}")
    raises(lambda: libero.actions([["a"] * 7]), "[H, 7]", "libero.actions of strings")
    for chunk, what in ((np.zeros((32, 7)), "width 7"), (np.zeros((32, 16)), "width 16"), (np.zeros(14), "a single row")):
        raises(lambda: robotwin.actions(chunk), "[H, 14]", f"robotwin.actions of {what}")


def main() -> int:
    check_libero_frame()
    check_axis_angle()
    check_libero_state()
    check_libero_actions()
    check_robotwin()
    check_bad_inputs()
    if FAILURES:
        print(f"{len(FAILURES)} embodiment checks failed")
        return 1
    print("embodiments match the authors' evaluation: libero and robotwin frames, states and actions, and every bad input")
    return 0


if __name__ == "__main__":
    sys.exit(main())
