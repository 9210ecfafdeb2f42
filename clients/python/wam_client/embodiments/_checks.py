"""Input checks shared by the embodiments: each failure is a `WamClientError` naming the input."""

from __future__ import annotations

import os
from typing import Any, Mapping

import numpy as np
from PIL import Image

from ..client import WamClientError

#: Pillow's bilinear filter, the one the authors' evaluation passes to `Image.resize`
#: (`Image.BILINEAR`, the same value as `Image.Resampling.BILINEAR`).
BILINEAR = Image.Resampling.BILINEAR

#: Freed Pillow image blocks kept for reuse. Pillow's default keeps none, so every intermediate
#: image of a step (array → image, rotation, the resize's two passes) is fresh memory whose first
#: touch faults page by page: at 2 × 256² views that was 2.7 ms a LIBERO frame against 1.8 ms
#: with 4 blocks cached (3 are in use at once). A block is at most Pillow's block size (16 MiB by
#: default), so this holds at most 64 MiB; a `PILLOW_BLOCKS_MAX` set by the user is left as it is.
PILLOW_BLOCKS_MAX = 4
if "PILLOW_BLOCKS_MAX" not in os.environ and Image.core.get_blocks_max() < PILLOW_BLOCKS_MAX:
    Image.core.set_blocks_max(PILLOW_BLOCKS_MAX)


def rgb_image(where: str, name: str, image: Any) -> np.ndarray:
    """`image` as a uint8 [H, W, 3] array (not copied); a WamClientError where it is not one."""
    if not isinstance(image, np.ndarray):
        raise WamClientError(f"{where}: {name} must be a numpy array (uint8 [H, W, 3]); got {type(image).__name__}")
    if image.ndim != 3 or image.shape[2] != 3 or image.shape[0] == 0 or image.shape[1] == 0:
        raise WamClientError(f"{where}: {name} must be an RGB image [H, W, 3] with H, W >= 1; got shape {image.shape}")
    if image.dtype != np.uint8:
        raise WamClientError(f"{where}: {name} must be uint8 (RGB 0..255); got dtype {image.dtype}")
    return image


def key(where: str, obs: Any, name: str, path: str = "") -> Any:
    """`obs[name]`; a WamClientError naming the key (and its path in a nested observation) where
    `obs` is not a mapping or lacks it."""
    full = f"{path}[{name!r}]" if path else repr(name)
    if not isinstance(obs, Mapping):
        raise WamClientError(f"{where}: the observation{' ' + path if path else ''} must be a dict; got {type(obs).__name__}")
    if name not in obs:
        raise WamClientError(f"{where}: the observation has no key {full} (keys: {sorted(map(str, obs))})")
    return obs[name]


def vector(where: str, name: str, value: Any, width: int) -> np.ndarray:
    """`value` as a new float64 vector of `width` numbers; a WamClientError where it is not
    numeric or has another shape."""
    try:
        a = np.array(value, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise WamClientError(f"{where}: {name} must be {width} numbers; got {value!r} ({e})") from e
    if a.shape != (width,):
        raise WamClientError(f"{where}: {name} must have {width} values; got shape {a.shape}")
    return a


def chunk(where: str, value: Any, width: int) -> np.ndarray:
    """`value` as a new float32 [H, width] array (H >= 1); a WamClientError where it is not one."""
    try:
        a = np.array(value, dtype=np.float32)
    except (TypeError, ValueError) as e:
        raise WamClientError(f"{where}: the chunk must be numbers [H, {width}]; got {type(value).__name__} ({e})") from e
    if a.ndim != 2 or a.shape[1] != width or a.shape[0] == 0:
        raise WamClientError(f"{where}: the chunk must be [H, {width}] with H >= 1 (one row per action); got shape {a.shape}")
    return a
