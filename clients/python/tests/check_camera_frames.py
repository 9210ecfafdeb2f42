"""The producer's camera frames (`[producer] camera_layout`) against the Python client's, byte for
byte: for each layout directory under ROOT (`libero`, `robotwin`), its camera subdirectories'
PNGs composed by `wam_client.embodiments` must equal the producer's frames in `ROOT/<layout>.rgb`
(every frame's uint8 [H, W, 3], one after the other).

Usage: python check_camera_frames.py ROOT
"""

import sys
from pathlib import Path

import numpy as np
from PIL import Image

from wam_client.embodiments import libero, robotwin


def cameras(root: Path) -> list:
    """Each camera's PNG files, cameras and files sorted by name (as the producer reads them)."""
    dirs = sorted(p for p in root.iterdir() if p.is_dir())
    return [sorted(d.glob("*.png")) for d in dirs]


def main() -> int:
    root = Path(sys.argv[1])
    checked = 0
    for name, module in (("libero", libero), ("robotwin", robotwin)):
        cams = cameras(root / name)
        n = max(len(c) for c in cams)
        shape = module.FRAME_SHAPE
        rust = np.fromfile(root / f"{name}.rgb", dtype=np.uint8)
        if rust.size != n * int(np.prod(shape)):
            print(f"{name}: {rust.size} bytes from the producer, {n} frames of {shape} expected")
            return 1
        rust = rust.reshape((n,) + shape)
        for k in range(n):
            images = [np.asarray(Image.open(c[k % len(c)]).convert("RGB")) for c in cams]
            ours = module.frame(*images)
            if not np.array_equal(ours, rust[k]):
                diff = np.argwhere(ours != rust[k])
                y, x, ch = diff[0]
                print(
                    f"{name} frame {k}: {len(diff)} bytes differ; first at (y={y}, x={x}, c={ch}): "
                    f"python {ours[y, x, ch]}, producer {rust[k][y, x, ch]}"
                )
                return 1
            checked += 1
    print(f"camera frames match: {checked} frames")
    return 0


if __name__ == "__main__":
    sys.exit(main())
