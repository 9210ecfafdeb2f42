"""One action per control step from chunked policy outputs, as openpi's `ActionChunkBroker` does."""

from __future__ import annotations

from typing import Callable, Optional

import numpy as np

from .client import WamClient, WamClientError


class ActionChunkBroker:
    """Hands out one action per `step()` and asks the pipeline for a new chunk every `replan_every`
    steps (LIBERO replans every 10 of the 32 actions a chunk holds).

    `observe()` returns the keyword arguments of `WamClient.send` for the current observation
    (`latent=`, `proprio=`, `prompt=`); it is called only when a new chunk is needed. With dataset
    statistics the action head publishes `[2, H, action_dim]` (normalized, denormalized): the
    broker hands out the denormalized row; `normalized=True` picks the other.
    """

    def __init__(
        self,
        client: WamClient,
        head: str,
        observe: Callable[[], dict],
        replan_every: int = 10,
        timeout: float = 5.0,
        normalized: bool = False,
    ):
        if replan_every < 1:
            raise ValueError("replan_every must be at least 1")
        self.client = client
        self.head = head
        self.observe = observe
        self.replan_every = replan_every
        self.timeout = timeout
        self.normalized = normalized
        self._chunk: Optional[np.ndarray] = None
        self._index = 0
        self.chunks = 0

    def _replan(self) -> None:
        seq = self.client.send(**self.observe())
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
            # A view into shared memory, valid until the next receive from this head: exactly
            # as long as this chunk is in use.
            self._chunk = chunk
            self._index = 0
            self.chunks += 1
            return

    def step(self) -> np.ndarray:
        """The action for this control step ([action_dim])."""
        if self._chunk is None or self._index >= min(self.replan_every, len(self._chunk)):
            self._replan()
        action = self._chunk[self._index]
        self._index += 1
        return action
