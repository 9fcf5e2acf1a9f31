"""Service settings from the environment (prefix CAPE_), through pydantic-settings.

    CAPE_CHECKPOINT=model.safetensors CAPE_API_KEYS=key1,key2 CAPE_MAX_BATCH=8 cape serve --port 8000
    CAPE_CHECKPOINTS=pusht=pusht.safetensors,arm=arm.safetensors cape serve     # several models, one server

`model_paths` is what is served: CAPE_CHECKPOINTS by name; else CAPE_CHECKPOINT as the one model "default";
else the bundled models (cape.BUNDLED_MODELS).
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from pathlib import Path
from typing import Annotated, Self

from cape_client.wire import COST_MODE_NAMES, COST_SPACE_NAMES, MODEL_NAME_PATTERN, CostSpace
from pydantic import Field, PrivateAttr, field_validator, model_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

from cape import BUNDLED_MODELS, PUSHT_CHECKPOINT
from cape.allocator import DEFAULT_KERNEL_CACHE
from cape.config import CapeConfig
from cape.device import DeviceError, check_device
from cape.dtype import DEFAULT_DTYPE, DTYPE_REQUESTS, DtypeChoice, DtypeRequest, choose_dtype
from cape.plan.cem import COST_MODES, COST_SPACES, DEFAULTS, model_default_space
from cape.plan.costs import check_declared
from cape.threads import DEFAULT_THREADS, ThreadSetting, parse_threads

# The wire types the cost names the client may send; the planner registers the functions behind them.
check_declared("cape_client.wire.CostMode", COST_MODE_NAMES, COST_MODES)
check_declared("cape_client.wire.CostSpace", COST_SPACE_NAMES, COST_SPACES)

MiB = 1024 * 1024
DEFAULT_MODEL_NAME = "default"  # the name of CAPE_CHECKPOINT's model: stable whatever the file is called
_CHECKPOINTS_EXAMPLE = "CAPE_CHECKPOINTS=pusht=/models/pusht.safetensors,arm=/models/arm.safetensors"


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="CAPE_", extra="ignore")

    checkpoint: Path = PUSHT_CHECKPOINT
    # Several models: "name=path,name=path", in the order /v1/models lists them; the first is the default.
    # Exclusive with CAPE_CHECKPOINT (one model, named "default").
    checkpoints: Annotated[dict[str, Path], NoDecode] = Field(default_factory=dict)
    device: str = "cpu"
    # auto: bf16 on CUDA and on CPUs with native bf16 matmul, fp32 elsewhere (cape/dtype.py); see dtype_choice.
    dtype: DtypeRequest = DEFAULT_DTYPE
    # torch intra-op threads of the worker: auto = a count chosen per CEM iteration from measured speed, so a
    # busy neighbour on a shared CPU does not stall every OpenMP barrier (cape/threads.py, docs/benchmarks.md);
    # a number fixes it (bit-exact replays across runs); None = torch's default.
    threads: ThreadSetting | None = DEFAULT_THREADS
    # The predictor's forward through inductor, frozen, for each model's default plan shapes (cape/compiled.py):
    # latent and projected plans 1.03-1.33x faster by A/B on two EPYC cores (the demo width's bf16 the most); the
    # first start compiles for about 40 s a model, later ones load its graphs in about 18 s (~/.cache/cape/inductor;
    # docs/benchmarks.md, "Session 24"). Off: the bundled models' default plans (keypoints, the inverse planner) do
    # not run the predictor, and a fresh container pays the compile.
    compile: bool = False
    # Loopback by default: exposing the server is a deliberate choice (--host 0.0.0.0).
    host: str = "127.0.0.1"
    port: int = Field(8000, ge=0, le=65535)
    # Comma-separated in the environment; empty = open server. repr=False keeps keys out of logs.
    api_keys: Annotated[list[str], NoDecode] = Field(default_factory=list, repr=False)

    # Batching: the worker waits up to max_wait_ms for more requests of the same kind, up to max_batch.
    max_batch: int = Field(8, ge=1, le=256)
    max_wait_ms: float = Field(5.0, ge=0, le=10_000)
    queue_size: int = Field(64, ge=1)
    request_timeout_s: float = Field(30.0, gt=0)
    # A 503 for a full queue or a wait beyond the deadline is answered after this (its Retry-After is the rest
    # of the estimated wait): clients that retry at once are paced to one try per this, per connection.
    refusal_delay_s: float = Field(1.0, ge=0, le=30)
    # The estimated work (seconds) one client — its API key, else its address — may have queued or running at
    # once; more is refused 429 with Retry-After, so one client's heavy plans cannot hold everyone's deadline.
    client_share_s: float = Field(10.0, gt=0)

    # Limits: every one is checked before any work is done, and answered 4xx naming the limit.
    max_body_bytes: int = Field(32 * MiB, ge=1)
    max_image_bytes: int = Field(4 * MiB, ge=1)
    max_image_pixels: int = Field(2048 * 2048, ge=1)
    # Decoded pixels of all the images of one request (from their headers): bounds its decoding time.
    max_request_pixels: int = Field(32 * 2048 * 2048, ge=1)
    max_samples: int = Field(2000, ge=2)
    max_iterations: int = Field(100, ge=1)
    max_candidates: int = Field(1024, ge=1)
    max_images: int = Field(64, ge=1)
    goal_cache_size: int = Field(256, ge=0)
    # Entries in each of torch's shape-keyed CPU kernel caches (cape.allocator.bound_kernel_caches): what keeps
    # the server's memory flat across request sizes. Read once, before the first matmul.
    kernel_cache: int = Field(DEFAULT_KERNEL_CACHE, ge=1)
    # After a batch leaves the process above this x its resident size when ready (a rare big request), the worker
    # hands the free heap back to the OS (cape.allocator.release_free_memory); below it freed memory is reused.
    trim_above: float = Field(1.25, ge=1.0)

    # Connections (enforced by service.connections, below the app): what a client can hold without sending a
    # complete request. Header bytes: request line + headers (h11's incomplete-event limit; 431 above it).
    max_header_bytes: int = Field(16 * 1024, ge=1024, le=1 * MiB)
    header_timeout_s: float = Field(10.0, gt=0)  # connect (or the previous answer) -> the whole head received
    body_timeout_s: float = Field(30.0, gt=0)  # the head -> the whole body received
    keep_alive_s: float = Field(5.0, gt=0)  # a connection that sends nothing, before or between requests
    # Open connections; above it the oldest one without a request in progress is closed (clamped to the
    # process's file-handle limit at start).
    max_connections: int = Field(256, ge=2)
    # openpi websockets (WS /v1/openpi, service.routers.openpi): open at once (more are refused 503 at the
    # handshake), and how long one may send nothing before it is closed. A message is bounded by max_body_bytes.
    max_websockets: int = Field(64, ge=1)
    websocket_idle_s: float = Field(300.0, gt=0)

    # CEM defaults for knobs a request leaves out: the planner's own (cape.plan.cem.DEFAULTS).
    default_horizon: int = Field(DEFAULTS.horizon, ge=1)
    default_samples: int = Field(DEFAULTS.samples, ge=2)
    default_iterations: int = Field(DEFAULTS.iterations, ge=1)
    default_elites: int = Field(DEFAULTS.elites, ge=2)
    # The cost space of a request that names none (cape.plan.costs); unset: each model's own
    # (`cape.plan.cem.model_default_space`: "dynamics" for a model with a dynamics head, else "latent").
    default_space: CostSpace | None = None

    def space_for(self, config: CapeConfig) -> str:
        """The cost space of a request naming none, for a model of `config`: this setting, else the model's."""
        return self.default_space or model_default_space(config)

    access_log: bool = True
    log_level: str = "info"

    # Decided once, at construction: reading /proc/cpuinfo can take milliseconds on a many-core machine.
    _dtype_choice: DtypeChoice = PrivateAttr()

    def model_post_init(self, context: object, /) -> None:
        self._dtype_choice = choose_dtype(self.dtype, self.device)

    @property
    def model_paths(self) -> dict[str, Path]:
        """The served models by name, the default first (see the module docstring)."""
        if self.checkpoints:
            return dict(self.checkpoints)
        if "checkpoint" in self.model_fields_set:
            return {DEFAULT_MODEL_NAME: self.checkpoint}
        return dict(BUNDLED_MODELS)

    def for_model(self, name: str) -> Self:
        """These settings as a one-model server of `name`'s checkpoint: what a loader reads it from."""
        return self.model_copy(update={"checkpoint": self.model_paths[name], "checkpoints": {}})

    @model_validator(mode="after")
    def _one_way_to_name_models(self) -> Self:
        if self.checkpoints and "checkpoint" in self.model_fields_set:
            raise ValueError(f"CAPE_CHECKPOINT={str(self.checkpoint)!r} and CAPE_CHECKPOINTS are both set (fix: "
                             f"unset CAPE_CHECKPOINT and name its file in the list, e.g. "
                             f"CAPE_CHECKPOINTS=default={self.checkpoint},arm=/models/arm.safetensors)")
        return self

    @field_validator("checkpoints", mode="before")
    @classmethod
    def _named_checkpoints(cls, value: object) -> object:
        """"pusht=a.safetensors, arm=b.safetensors" -> {"pusht": ..., "arm": ...}, names checked."""
        if isinstance(value, str):
            return parse_checkpoints(value)
        if isinstance(value, Mapping):
            for name in value:
                check_model_name(name)
        return value

    @property
    def dtype_choice(self) -> DtypeChoice:
        """The dtype the model runs in (CAPE_DTYPE, with auto resolved for this device and CPU) and why."""
        return self._dtype_choice

    @field_validator("dtype", mode="before")
    @classmethod
    def _known_dtype(cls, value: object) -> object:
        """A clear message with the fix, instead of pydantic's generic literal error."""
        if isinstance(value, str) and value.strip().lower() in DTYPE_REQUESTS:
            return value.strip().lower()
        raise ValueError(f"CAPE_DTYPE={value!r} is not one of {', '.join(DTYPE_REQUESTS)} (fix: unset it for auto, "
                         "which picks bf16 on CUDA and on CPUs with native bf16 matmul, fp32 elsewhere)")

    @field_validator("threads", mode="before")
    @classmethod
    def _known_threads(cls, value: object) -> object:
        """'auto' or a count >= 1, refused with the choices otherwise."""
        return parse_threads(value.strip().lower() if isinstance(value, str) else value,  # type: ignore[arg-type]
                             "CAPE_THREADS")

    @field_validator("api_keys", mode="before")
    @classmethod
    def _split_keys(cls, value: object) -> object:
        """"a, b,,c" -> ["a", "b", "c"]: the environment holds one comma-separated string.

        Only an unset or empty value means an open server: " , ," names keys but holds none, a slip that
        would otherwise expose the server without a word."""
        items = value.split(",") if isinstance(value, str) else value
        if not isinstance(items, list | tuple) or not all(isinstance(k, str) for k in items):
            return value  # pydantic reports the wrong type
        keys = [k.strip() for k in items if k.strip()]
        if not keys and value:  # "" and [] are an open server on purpose
            raise ValueError(f"CAPE_API_KEYS={value!r} holds only blank keys (fix: unset it or set it empty for an "
                             "open server, or give comma-separated keys, e.g. CAPE_API_KEYS=key1,key2)")
        return keys

    @field_validator("device", mode="before")
    @classmethod
    def _known_device(cls, value: object) -> object:
        """Refused at start: a device this machine lacks would keep the server up but never ready."""
        if not isinstance(value, str):
            return value
        try:
            return check_device(value)
        except DeviceError as exc:
            raise ValueError(f"CAPE_DEVICE: {exc}") from exc


def parse_checkpoints(text: str) -> dict[str, str]:
    """CAPE_CHECKPOINTS' "NAME=PATH,NAME=PATH" -> {NAME: PATH}, in order; "" -> {} (unset)."""
    entries = [e.strip() for e in text.split(",") if e.strip()]
    if not entries and text:
        raise ValueError(f"CAPE_CHECKPOINTS={text!r} names no model (fix: unset it, or {_CHECKPOINTS_EXAMPLE})")
    paths: dict[str, str] = {}
    for entry in entries:
        name, sep, path = (part.strip() for part in entry.partition("="))
        if not sep or not path:
            raise ValueError(f"CAPE_CHECKPOINTS entry {entry!r} is not NAME=PATH (fix: {_CHECKPOINTS_EXAMPLE})")
        if name in paths:
            raise ValueError(f"CAPE_CHECKPOINTS names {name!r} twice (fix: one entry per name)")
        paths[check_model_name(name)] = path
    return paths


def check_model_name(name: object) -> str:
    if not isinstance(name, str) or not re.match(MODEL_NAME_PATTERN, name):
        raise ValueError(f"CAPE_CHECKPOINTS model name {name!r} is not a short identifier (fix: 1 to 32 letters, "
                         "digits, '_' or '-', starting with a letter or digit, e.g. pusht or arm_v2)")
    return name
