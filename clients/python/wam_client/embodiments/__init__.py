"""The observations and actions of the robots the released Faster-WAM checkpoints were evaluated
on, computed exactly as the authors' evaluation does (docs/design.md §13): `libero` and
`robotwin`, each with `frame` (the composed uint8 camera frame for `WamClient.send(images=...)`),
`state` (the raw proprio vector) and `actions` (what the robot executes from a denormalized
chunk). Bad inputs raise `wam_client.WamClientError`.
"""

from . import libero, robotwin

__all__ = ["libero", "robotwin"]
