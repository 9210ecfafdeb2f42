"""`WamClient`: a robot or simulator loop talking to a WAM pipeline over iceoryx2 shared memory.

Frames are written straight into a loaned shared-memory sample (one copy from the caller's array,
none with `loan_latent`); head outputs are numpy arrays that view the received sample in place.
Service names and channel settings mirror `shm-types/src/services.rs` and `qos.rs`.
"""

from __future__ import annotations

import ctypes
import hashlib
import inspect
import os
import time
from dataclasses import dataclass
from types import ModuleType
from typing import Any, Dict, Mapping, Optional, Sequence, Tuple, Union

import iceoryx2 as iox2
import numpy as np

from . import abi


#: Fast-WAM's prompt template (docs/design.md §10), the default of `[producer] prompt_template`.
PROMPT_TEMPLATE = "A video recorded from a robot's point of view executing the following instruction: {task}"

#: The environment variable that names the iceoryx2 domain of a host's processes (the runtime's
#: `wam_runtime::process::DOMAIN_ENV`).
DOMAIN_ENV = "WAM_IOX2_DOMAIN"


def domain_config(domain: str) -> "iox2.config.Config":
    """iceoryx2's default config in the domain `domain` (its `global.prefix`, as the runtime's
    `process::iox2_config` sets it). Raises WamClientError for a prefix iceoryx2 refuses."""
    config = iox2.config.default()
    try:
        config.global_cfg.prefix = iox2.FileName.new(domain)
    except Exception as e:  # iceoryx2 raises its own error types for a bad file name
        raise WamClientError(f"domain {domain!r} is not an iceoryx2 prefix: {e}") from e
    return config


class WamClientError(RuntimeError):
    """A pipeline is not there, or does not take what was sent; the message says what to do."""


@dataclass
class Output:
    """One head output: `values` views the shared-memory sample (valid while this object lives).

    `prompt_seq`: which of the hub's prompts it was computed with (numbered 1, 2, ... as they
    became ready); `prompt_pending`: the frame's own prompt was still being encoded by the
    pipeline's text encoder, so the hub used the previous frame's.
    """

    seq: int
    status: str
    values: np.ndarray
    timestamps: Dict[str, int]
    header: abi.HeadOutputHeader
    _sample: object = None

    @property
    def prompt_seq(self) -> int:
        return int(self.header.prompt_seq)

    @property
    def prompt_pending(self) -> bool:
        return bool(int(self.header.kv_flags) & abi.FRAME_PROMPT_PENDING)

    def release(self) -> None:
        """Hands the sample back to the head's pool; `values` is empty afterwards."""
        self.values = np.empty(0, dtype=np.float32)
        if self._sample is not None:
            self._sample.delete()
            self._sample = None


class KvCache:
    """One frame's KV cache as the hub published it, viewed in shared memory (zero-copy).

    `dtype` is "f32" or "bf16" (the pipeline's `kv_dtype`). `payload` views every value in place:
    float32 for f32; for bf16 `ml_dtypes.bfloat16` where that package is installed, else uint16
    (the raw bits). `k(layer)`, `v(layer)` ([S_v, D'_v]), `context()` ([rows, text_dim]) and,
    where the hub publishes them, `raw_k(layer)` ([S_v, D'_v]) are views of it; `to_float32(a)` widens any of them into a new float32 array (for bf16, a shift of
    each value into the top half of a float32: exact). Valid until `release()` or the next
    `receive_kv()`; copy what you keep longer.
    """

    def __init__(self, sample, header: abi.KvHeader):
        self.header = header
        self.seq = int(header.seq)
        code = int(header.dtype)
        if code not in abi.KV_DTYPES:
            raise WamClientError(f"KV dtype code {code} is unknown to this client (knows {abi.KV_DTYPES})")
        self.dtype = abi.KV_DTYPES[code]
        self.num_layers = int(header.num_layers)
        self.num_tokens = int(header.num_tokens)
        self.kv_dim = int(header.kv_dim)
        self.context_rows = int(header.context_rows)
        self.text_dim = int(header.text_dim)
        self.raw_keys = bool(int(header.sections) & abi.KV_SECTION_RAW_KEYS)
        n = int(header.payload_len)
        section = self.num_tokens * self.kv_dim
        want = (
            2 * self.num_layers * section
            + self.context_rows * self.text_dim
            + (self.num_layers * section if self.raw_keys else 0)
        )
        if n != want:
            raise WamClientError(f"KV header says {n} values, its shape implies {want}")
        ctype = ctypes.c_float if self.dtype == "f32" else ctypes.c_uint16
        raw = np.ctypeslib.as_array((ctype * n).from_address(sample.payload_ptr))
        if self.dtype == "bf16" and _BFLOAT16 is not None:
            raw = raw.view(_BFLOAT16)
        self.payload = raw
        self._sample = sample

    def _section(self, index: int) -> np.ndarray:
        sec = self.num_tokens * self.kv_dim
        return self.payload[index * sec : (index + 1) * sec].reshape(self.num_tokens, self.kv_dim)

    def k(self, layer: int) -> np.ndarray:
        """Layer `layer`'s keys (normed, 3D-rotated), [S_v, D'_v], in place."""
        return self._section(2 * self._layer(layer))

    def v(self, layer: int) -> np.ndarray:
        """Layer `layer`'s values, [S_v, D'_v], in place."""
        return self._section(2 * self._layer(layer) + 1)

    def context(self) -> np.ndarray:
        """The raw context rows (prompt rows, then the proprio row), [rows, text_dim], in place."""
        start = 2 * self.num_layers * self.num_tokens * self.kv_dim
        end = start + self.context_rows * self.text_dim
        return self.payload[start:end].reshape(self.context_rows, self.text_dim)

    def raw_k(self, layer: int) -> np.ndarray:
        """Layer `layer`'s keys before their norm and RoPE, [S_v, D'_v], in place: only where the
        hub publishes them (`raw_keys`, a fuse_then_norm_rope head's pipeline)."""
        if not self.raw_keys:
            raise WamClientError("this cache has no raw keys section (the hub publishes it for a fuse_then_norm_rope head, or with [hub] raw_keys = true)")
        sec = self.num_tokens * self.kv_dim
        start = 2 * self.num_layers * sec + self.context_rows * self.text_dim + self._layer(layer) * sec
        return self.payload[start : start + sec].reshape(self.num_tokens, self.kv_dim)

    def _layer(self, layer: int) -> int:
        if not 0 <= layer < self.num_layers:
            raise WamClientError(f"layer {layer}: the cache has layers 0..{self.num_layers - 1}")
        return layer

    def bits(self, a: np.ndarray) -> np.ndarray:
        """A bf16 view `a` as its uint16 bits (in place); an f32 view as it is."""
        return a.view(np.uint16) if self.dtype == "bf16" else a

    def to_float32(self, a: Optional[np.ndarray] = None) -> np.ndarray:
        """`a` (default: the whole payload) as a new float32 array."""
        a = self.payload if a is None else a
        if self.dtype == "f32":
            return np.array(a, dtype=np.float32)
        return (a.view(np.uint16).astype(np.uint32) << 16).view(np.float32)

    def release(self) -> None:
        """Hands the sample back to the hub's pool; the views must not be used afterwards."""
        self.payload = np.empty(0, dtype=np.float32)
        if self._sample is not None:
            self._sample.delete()
            self._sample = None


try:  # the bfloat16 numpy dtype, where the package is installed
    import ml_dtypes as _ml_dtypes

    _BFLOAT16 = np.dtype(_ml_dtypes.bfloat16)
except ImportError:
    _BFLOAT16 = None


def _embodiment(embodiment: Union[str, ModuleType, None]) -> Optional[ModuleType]:
    """`"libero"` or `"robotwin"` as its module of `wam_client.embodiments` (imported here: the
    embodiments import this module), a module as it is, or None."""
    if embodiment is None or isinstance(embodiment, ModuleType):
        return embodiment
    from . import embodiments

    module = getattr(embodiments, str(embodiment), None) if embodiment in embodiments.__all__ else None
    if module is None:
        raise WamClientError(f"embodiment {embodiment!r} is none of {', '.join(embodiments.__all__)}")
    return module


def open_service(node, name: str, payload, header, deadline: float, hint: str):
    """The publish-subscribe service `name` of `Slice[payload]` with `header`, as the pipeline
    created it, waiting for it until `deadline`; `hint` says what to start otherwise."""
    last = None
    while True:
        try:
            return node.service_builder(_service(name)).publish_subscribe(iox2.Slice[payload]).user_header(header).open()
        except Exception as e:  # iceoryx2 raises its own error classes
            last = e
        if time.monotonic() > deadline:
            raise WamClientError(f"no pipeline serves {name!r} ({last}); {hint}")
        time.sleep(0.05)


def open_ready_event(node, service: str, deadline: float):
    """The wake-up event `<service>/ready`, waiting for it until `deadline`."""
    name = f"{service}/ready"
    while True:
        try:
            return node.service_builder(_service(name)).event().open_or_create()
        except Exception as e:
            if time.monotonic() > deadline:
                raise WamClientError(f"cannot open event service {name!r}: {e}")
            time.sleep(0.05)


def _service(name: str) -> "iox2.ServiceName":
    return iox2.ServiceName.new(name)


class LoanedFrame:
    """A frame sample loaned from the frames publisher: fill `latent` in place, then `publish`."""

    def __init__(self, client: "WamClient", sample, shape: Tuple[int, ...]):
        self._client = client
        self._sample = sample
        n = int(np.prod(shape))
        buf = (ctypes.c_float * n).from_address(sample.payload_ptr)
        self.latent = np.ctypeslib.as_array(buf).reshape(shape)
        self.shape = shape


class WamClient:
    """Connects to the pipeline in `namespace` (the `[pipeline] namespace` or `wamctl run --ns`).

    `heads`: the head names whose outputs this client receives. `lossless`: use the pipeline's
    `delivery = "lossless"` (the publisher waits for the hub instead of replacing a queued frame).
    `connect_timeout_s`: how long to wait for the pipeline to come up; a client may start first.
    `wait_for_sink`: also wait for the sink of `wamctl run` ([producer] external = true), so that
    the latency report sees the first frame too; False for pipelines started some other way.
    `kv`: also read the hub's KV cache (`receive_kv`); the KV channel keeps one spare reader slot
    for this. In a `lossless` pipeline the hub then waits for this client too: call `receive_kv`
    for every frame.
    `domain`: the iceoryx2 domain (its `global.prefix`) of the host's pipeline: a config with
    `[pipeline.link.hosts.NAME] domain = "..."` runs each host's processes in that domain. Default:
    the `WAM_IOX2_DOMAIN` environment variable (what `wamctl run --host NAME` gives the processes
    it starts), else iceoryx2's default domain.
    `embodiment`: the robot whose observations `step()` sends and whose actions
    `ActionChunkBroker` executes: `"libero"`, `"robotwin"` (the modules of
    `wam_client.embodiments`) or a module with the same functions; None: `send()` only.
    """

    def __init__(
        self,
        namespace: str,
        heads: Sequence[str] = (),
        lossless: bool = False,
        connect_timeout_s: float = 60.0,
        node_name: str = "python-client",
        wait_for_sink: bool = True,
        kv: bool = False,
        domain: Optional[str] = None,
        embodiment: Union[str, ModuleType, None] = None,
    ):
        self.embodiment = _embodiment(embodiment)
        iox2.set_log_level_from_env_or(iox2.LogLevel.Error)
        self.namespace = namespace
        self.heads = list(heads)
        self.lossless = lossless
        self._seq = 0
        self._t0 = None
        builder = (
            iox2.NodeBuilder.new()
            .name(iox2.NodeName.new(node_name))
            .signal_handling_mode(iox2.SignalHandlingMode.Disabled)
        )
        domain = os.environ.get(DOMAIN_ENV) if domain is None else domain
        if domain:
            builder = builder.config(domain_config(domain))
        self.domain = domain or None
        self._node = builder.create(iox2.ServiceType.Ipc)
        deadline = time.monotonic() + connect_timeout_s
        self._frames = self._open(f"{namespace}/frames", ctypes.c_uint8, abi.FrameHeader, deadline)
        pub = self._frames.publisher_builder().initial_max_slice_len(1 << 20)
        pub = pub.allocation_strategy(iox2.AllocationStrategy.PowerOfTwo)
        if lossless:
            pub = pub.backpressure_strategy(iox2.BackpressureStrategy.RetryUntilDelivered)
        self._frame_pub = pub.create()
        self._frame_notifier = self._event(f"{namespace}/frames", deadline).notifier_builder().create()
        self._outs = {}
        self._listeners = {}
        self._held = {}
        factories = {}
        for h in self.heads:
            service = f"{namespace}/heads/{h}/out"
            factories[h] = self._open(service, ctypes.c_float, abi.HeadOutputHeader, deadline)
            self._outs[h] = factories[h].subscriber_builder().create()
            self._listeners[h] = self._event(service, deadline).listener_builder().create()
        self._kv_sub = None
        self._kv_held = None
        if kv:
            service = f"{namespace}/kv"
            self._kv = self._open(service, ctypes.c_float, abi.KvHeader, deadline)
            self._kv_sub = self._kv.subscriber_builder().create()
            self._kv_listener = self._event(service, deadline).listener_builder().create()
        # The pipeline is up once the hub reads frames and every head publishes its outputs.
        self._wait_for(
            deadline, lambda: self._frames.dynamic_config.number_of_subscribers >= 1, "the hub"
        )
        for h, f in factories.items():
            self._wait_for(
                deadline, lambda f=f: f.dynamic_config.number_of_publishers >= 1, f"head {h!r}"
            )
        if wait_for_sink:
            # `wamctl run` with [producer] external = true starts its sink (which records the
            # output hops) after the hub and heads; it opens `<ns>/pipeline/ready` when subscribed.
            self._ready_beacon = self._open_event(f"{namespace}/pipeline/ready", deadline)
        self._frame_pub.update_connections()

    # -- connection ---------------------------------------------------------------------------

    def _open(self, name, payload, header, deadline):
        return open_service(
            self._node, name, payload, header, deadline,
            f"start it with `wamctl run CONFIG --ns {self.namespace}` (with [producer] external = true "
            f"when this client is the producer), or check the namespace",
        )

    def _event(self, service, deadline):
        return open_ready_event(self._node, service, deadline)

    def _open_event(self, name, deadline):
        while True:
            try:
                return self._node.service_builder(_service(name)).event().open()
            except Exception as e:
                if time.monotonic() > deadline:
                    raise WamClientError(
                        f"the pipeline's sink ({name!r}) did not come up: is `[producer] external = true` "
                        f"set in the pipeline file? ({e}); or pass wait_for_sink=False"
                    )
                time.sleep(0.05)

    def _wait_for(self, deadline, ready, what):
        while not ready():
            if time.monotonic() > deadline:
                raise WamClientError(f"{what} did not come up in namespace {self.namespace!r}")
            time.sleep(0.05)

    # -- frames -------------------------------------------------------------------------------

    def loan_latent(self, shape: Sequence[int]) -> LoanedFrame:
        """A frame sample of latent `shape` ([C_in, F, H_l, W_l]) to fill in place (zero-copy)."""
        shape = tuple(int(d) for d in shape)
        if len(shape) != 4:
            raise WamClientError(f"a latent is [C_in, F, H_l, W_l]; got shape {shape}")
        nbytes = int(np.prod(shape)) * 4
        sample = self._frame_pub.loan_slice_uninit(nbytes)
        return LoanedFrame(self, sample, shape)

    def send(
        self,
        latent: Optional[np.ndarray] = None,
        images: Optional[np.ndarray] = None,
        proprio: Optional[Sequence[float]] = None,
        prompt: str = "",
        frame: Optional[LoanedFrame] = None,
        t_intended_ns: Optional[int] = None,
        task: Optional[str] = None,
        prompt_template: str = PROMPT_TEMPLATE,
    ) -> int:
        """Publishes one observation and returns its sequence number.

        `latent`: float32 [C_in, F, H_l, W_l] (copied once into shared memory), or `frame` from
        `loan_latent` (already in place). `images`: one uint8 RGB frame [H, W, 3] with the cameras
        already composed (LIBERO: two 224x224 views side by side), for a hub with `[hub.vae]`.
        `t_intended_ns`: the control loop's intended send time (CLOCK_MONOTONIC; the e2e
        origin), default now. `task`: the instruction alone, put into `prompt_template`
        (Fast-WAM's, as `[producer] prompt_template`) so that the prompt hashes like Fast-WAM's
        cache names; give `prompt` (the whole string) or `task`, not both.
        """
        if task is not None:
            if prompt:
                raise WamClientError("send() takes prompt= (the whole string) or task=, not both")
            if not task.strip():
                raise WamClientError("send(task=...): the task is empty; give the instruction the robot follows")
            if "{task}" not in prompt_template:
                raise WamClientError(f"prompt_template {prompt_template!r} has no {{task}}")
            prompt = prompt_template.replace("{task}", task)
        if images is not None:
            if latent is not None or frame is not None:
                raise WamClientError("send() takes images= or latent= (or frame=), not both")
            images = np.ascontiguousarray(images)
            if images.dtype != np.uint8 or images.ndim != 3 or images.shape[2] != 3:
                raise WamClientError(
                    f"images must be uint8 [H, W, 3] (cameras composed); got {images.dtype} {images.shape}"
                )
            sample = self._frame_pub.loan_slice_uninit(images.nbytes)
            ctypes.memmove(sample.payload_ptr, images.ctypes.data, images.nbytes)
            frame = LoanedFrame.__new__(LoanedFrame)
            frame._client, frame._sample, frame.shape = self, sample, tuple(images.shape)
            frame.latent = None
        if frame is None:
            if latent is None:
                raise WamClientError("send() needs latent=... (or frame= from loan_latent)")
            latent = np.ascontiguousarray(latent, dtype=np.float32)
            frame = self.loan_latent(latent.shape)
            frame.latent[...] = latent
        sample = frame._sample
        h = sample.user_header().contents
        ctypes.memset(ctypes.addressof(h), 0, ctypes.sizeof(h))
        h.abi_version = abi.ABI_VERSION
        rgb = images is not None
        h.encoding = abi.ENCODING_RGB8 if rgb else abi.ENCODING_LATENT_F32
        h.seq = self._seq
        h.frame_id = self._seq
        for i, d in enumerate(frame.shape):
            h.shape[i] = d
        h.ndim = len(frame.shape)
        p = [] if proprio is None else [float(v) for v in np.asarray(proprio).ravel()]
        if len(p) > abi.MAX_PROPRIO:
            raise WamClientError(f"{len(p)} proprio values; a frame carries at most {abi.MAX_PROPRIO}")
        h.proprio_len = len(p)
        for i, v in enumerate(p):
            h.proprio[i] = float(v)
        h.payload_bytes = int(np.prod(frame.shape)) * (1 if rgb else 4)
        raw = prompt.encode("utf-8")
        digest = hashlib.sha256(raw).digest()
        ctypes.memmove(h.prompt_sha256, digest, 32)
        cut = raw[: abi.PROMPT_TEXT_MAX]
        while cut and len(cut) < len(raw):
            try:
                cut.decode("utf-8")
                break
            except UnicodeDecodeError:
                cut = cut[:-1]
        ctypes.memmove(h.prompt_text, cut, len(cut))
        h.prompt_len = len(cut)
        h.prompt_truncated = int(len(cut) < len(raw))
        now = time.monotonic_ns()
        h.t_intended_ns = now if t_intended_ns is None else int(t_intended_ns)
        h.t_publish_ns = time.monotonic_ns()
        sample.assume_init().send()
        self._frame_notifier.notify()
        frame._sample = None
        seq = self._seq
        self._seq += 1
        return seq

    def step(
        self,
        images: Union[Sequence[np.ndarray], Mapping[str, Any]],
        state: Union[Sequence[float], np.ndarray, Mapping[str, Any]],
        task: Optional[str] = None,
        prompt: str = "",
        t_intended_ns: Optional[int] = None,
    ) -> int:
        """Sends one observation of the client's `embodiment` and returns its sequence number.

        `images`: the cameras in the embodiment's order (LIBERO: agent view, wrist; RoboTwin:
        head, left wrist, right wrist), or the simulator's observation dict; they are composed
        into one frame exactly as the authors' evaluation does (`embodiment.frame`). `state`: the
        raw proprio vector (`embodiment.STATE_DIM` values) or the observation dict
        (`embodiment.state`). Nothing is normalized here: the hub normalizes the state with its
        `[hub] stats`. `task` goes into the prompt template as in `send()`.

        Raises WamClientError without an embodiment, or for images or a state it cannot take.
        """
        emb = self.embodiment
        if emb is None:
            raise WamClientError(
                "step() needs WamClient(..., embodiment=\"libero\" | \"robotwin\"); send() takes a ready frame"
            )
        name = emb.__name__.rsplit(".", 1)[-1]
        if isinstance(images, Mapping):
            frame = emb.frame_from_obs(images)
        elif isinstance(images, (list, tuple)):
            cameras = len(inspect.signature(emb.frame).parameters)
            if len(images) != cameras:
                raise WamClientError(f"step(): a {name} frame is {cameras} cameras; got {len(images)}")
            frame = emb.frame(*images)
        else:
            raise WamClientError(
                f"step(): images must be the {name} cameras as a list or tuple, or the observation dict; got {type(images).__name__}"
            )
        if isinstance(state, Mapping):
            proprio = emb.state(state)
        else:
            proprio = np.asarray(state, dtype=np.float32).ravel()
            if proprio.shape != (emb.STATE_DIM,) or not np.all(np.isfinite(proprio)):
                raise WamClientError(
                    f"step(): a {name} state is {emb.STATE_DIM} finite numbers; got {np.shape(state)}"
                )
        return self.send(images=frame, proprio=proprio, task=task, prompt=prompt, t_intended_ns=t_intended_ns)

    # -- outputs ------------------------------------------------------------------------------

    def receive(self, head: str, timeout: float = 1.0) -> Optional[Output]:
        """The next output of `head`, waiting at most `timeout` seconds; None on timeout.

        `values` is a float32 numpy array of the output's shape viewing the shared-memory sample
        in place. It stays valid until the next `receive` from the same head, which hands the
        sample back to the head's pool (a reader may borrow one sample at a time); copy what you
        need longer (`values.copy()`).
        """
        if head not in self._outs:
            raise WamClientError(f"head {head!r} was not given to WamClient(heads=...): {self.heads}")
        held = self._held.pop(head, None)
        if held is not None:
            held.release()
        sub = self._outs[head]
        deadline = time.monotonic() + timeout
        while True:
            sample = sub.receive()
            if sample is not None:
                out = self._output(sample)
                self._held[head] = out
                return out
            left = deadline - time.monotonic()
            if left <= 0:
                return None
            self._listeners[head].timed_wait(iox2.Duration.from_secs_f64(min(left, 0.1)))

    def receive_kv(self, timeout: float = 1.0) -> Optional[KvCache]:
        """The next KV cache the hub published, waiting at most `timeout` seconds; None on
        timeout. Needs `WamClient(kv=True)`. Hands the previous one back to the hub's pool."""
        if self._kv_sub is None:
            raise WamClientError("receive_kv() needs WamClient(..., kv=True)")
        if self._kv_held is not None:
            self._kv_held.release()
            self._kv_held = None
        deadline = time.monotonic() + timeout
        while True:
            sample = self._kv_sub.receive()
            if sample is not None:
                h = sample.user_header().contents
                if int(h.abi_version) != abi.ABI_VERSION:
                    sample.delete()
                    raise WamClientError(
                        f"the hub speaks ABI version {h.abi_version}, this client {abi.ABI_VERSION}"
                    )
                self._kv_held = KvCache(sample, h)
                return self._kv_held
            left = deadline - time.monotonic()
            if left <= 0:
                return None
            self._kv_listener.timed_wait(iox2.Duration.from_secs_f64(min(left, 0.1)))

    @staticmethod
    def _output(sample) -> Output:
        h = sample.user_header().contents
        dims = tuple(h.shape[i] for i in range(min(h.ndim, 4)))
        n = int(h.payload_len)
        buf = (ctypes.c_float * n).from_address(sample.payload_ptr)
        values = np.ctypeslib.as_array(buf)
        if int(np.prod(dims)) == n:
            values = values.reshape(dims)
        stamps = {
            k: int(getattr(h, k))
            for k in (
                "t_intended_ns",
                "t_frame_publish_ns",
                "t_hub_receive_ns",
                "t_hub_start_ns",
                "t_kv_publish_ns",
                "t_head_receive_ns",
                "t_head_publish_ns",
            )
        }
        return Output(
            seq=int(h.seq),
            status=abi.STATUS_NAMES.get(int(h.status), f"#{h.status}"),
            values=values,
            timestamps=stamps,
            header=h,
            _sample=sample,
        )

    def close(self) -> None:
        for out in self._held.values():
            out.release()
        self._held.clear()
        if self._kv_held is not None:
            self._kv_held.release()
            self._kv_held = None
        self._kv_sub = None
        self._outs.clear()
        self._listeners.clear()
        self._frame_pub = None
        self._frames = None
        self._node = None

    def __enter__(self) -> "WamClient":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
