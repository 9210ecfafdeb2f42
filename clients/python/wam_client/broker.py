"""One action per control step from chunked policy outputs, as openpi's `ActionChunkBroker` does."""

from __future__ import annotations

from typing import Callable, Optional

import numpy as np

from .client import WamClient, WamClientError


class ActionChunkBroker:
    """Hands out one action per `step()` and asks the pipeline for a new chunk every `replan_every`
    steps (LIBERO replans every 10 of the 32 actions a chunk holds).

    `observe()` returns the keyword arguments of `WamClient.send` for the current observation
    (`latent=`, `proprio=`, `prompt=`), or, for a client with an embodiment, of `WamClient.step`
    (`images=`, `state=`, `task=`); it is called only when a new chunk is needed. With dataset
    statistics the action head publishes `[2, H, action_dim]` (normalized, denormalized): the
    broker hands out the denormalized row; `normalized=True` picks the other.

    With the client's embodiment (`WamClient(..., embodiment=...)`), the broker executes the chunk
    as the authors' evaluation does: each action is `embodiment.actions(chunk)`'s row (LIBERO:
    the gripper mapped and binarized; RoboTwin: the qpos row), `replan_every` defaults to the
    embodiment's `REPLAN_STEPS` (LIBERO 10, RoboTwin 24), and an embodiment with `SETTLE_STEPS`
    (LIBERO: 30) hands out `SETTLE_ACTION` for the first steps of each episode without sending
    anything. `reset()` starts the next episode. A head without statistics publishes normalized
    actions only, which a robot cannot execute: the broker refuses them (WamClientError) unless
    `normalized=True` says to execute them as they are.
    """

    def __init__(
        self,
        client: WamClient,
        head: str,
        observe: Callable[[], dict],
        replan_every: Optional[int] = None,
        timeout: float = 5.0,
        normalized: bool = False,
    ):
        self.embodiment = client.embodiment
        if replan_every is None:
            replan_every = getattr(self.embodiment, "REPLAN_STEPS", 10)
        if replan_every < 1:
            raise ValueError("replan_every must be at least 1")
        self.client = client
        self.head = head
        self.observe = observe
        self.replan_every = replan_every
        self.timeout = timeout
        self.normalized = normalized
        self._chunk: Optional[np.ndarray] = None
        #: The last chunk as the head published it (denormalized, or normalized with
        #: `normalized=True`), before the embodiment's `actions()`.
        self.last_chunk: Optional[np.ndarray] = None
        self._index = 0
        self.chunks = 0
        self.settle_steps = getattr(self.embodiment, "SETTLE_STEPS", 0)
        self._settled = 0

    def reset(self) -> None:
        """A new episode: the settle steps again, and a fresh chunk at the next step."""
        self._chunk = None
        self.last_chunk = None
        self._index = 0
        self._settled = 0

    def _replan(self) -> None:
        emb = self.embodiment
        obs = self.observe()
        seq = self.client.step(**obs) if emb is not None else self.client.send(**obs)
        while True:
            out = self.client.receive(self.head, timeout=self.timeout)
            if out is None:
                raise WamClientError(
                    f"no chunk from head {self.head!r} for frame {seq} within {self.timeout} s"
                )
            if out.seq < seq:
                continue  # an answer to an older frame (latest mode): wait for ours
            if out.status != "ok":
                raise WamClientError(f"head {self.head!r} answered frame {seq} with {out.status}")
            chunk = out.values
            if chunk.ndim == 3:
                chunk = chunk[0] if self.normalized else chunk[1]
            elif emb is not None and not self.normalized:
                raise WamClientError(
                    f"head {self.head!r} publishes normalized actions only ({list(chunk.shape)}: no `stats` in its table), "
                    "which the robot cannot execute: give the head its dataset statistics, or pass normalized=True"
                )
            # A view into shared memory, valid until the next receive from this head: exactly
            # as long as this chunk is in use. An embodiment's actions are a new array.
            self.last_chunk = chunk
            self._chunk = chunk if emb is None else emb.actions(chunk)
            self._index = 0
            self.chunks += 1
            return

    def step(self) -> np.ndarray:
        """The action for this control step ([action_dim])."""
        if self._settled < self.settle_steps:
            self._settled += 1
            return self.embodiment.SETTLE_ACTION
        if self._chunk is None or self._index >= min(self.replan_every, len(self._chunk)):
            self._replan()
        action = self._chunk[self._index]
        self._index += 1
        return action
