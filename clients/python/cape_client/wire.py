"""The CAPE service wire contract: every request, answer and error body, as pydantic models.

The server validates requests with these very classes, so the contract is written once (docs/design.md §7).
Field names are fixed by the service issue: add fields freely, rename none.

- Images are base64 strings of PNG or JPEG bytes; a `data:image/...;base64,` prefix is accepted.
- Actions are nested lists in the checkpoint's raw units (see `InfoResponse.action_names`).
- Requests reject unknown fields (a typo must not be silently ignored); answers ignore unknown fields,
  so an older client keeps working against a newer server that adds fields.
"""

from __future__ import annotations

from typing import Annotated, Literal, get_args

from pydantic import BaseModel, ConfigDict, Field

# Non-finite numbers are client mistakes: JSON `NaN`/`Infinity` literals parse, then fail here (422).
Finite = Annotated[float, Field(allow_inf_nan=False)]
_IMAGE_NOTE = "base64 PNG or JPEG bytes; a data:image/...;base64, prefix is accepted"


class ImageField:
    """Marks the fields that carry an image: a multipart form (POST /v1/plan/form) sends them as files."""


def _image_note(schema: dict[str, object]) -> None:
    """The encoding rule after a field's own description ("the goal image: base64 PNG ..."), or alone."""
    schema["description"] = f"{schema['description']}: {_IMAGE_NOTE}" if "description" in schema else _IMAGE_NOTE


Image = Annotated[str, Field(min_length=1, json_schema_extra=_image_note), ImageField]
Positive = Annotated[int, Field(ge=1)]
# A served model's name (CAPE_CHECKPOINTS="pusht=PATH,arm=PATH"): a short identifier, so it fits a URL query,
# a Prometheus label and a shell variable as it is. The server's settings check names with this pattern too.
MODEL_NAME_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9_-]{0,31}$"
ModelName = Annotated[str, Field(pattern=MODEL_NAME_PATTERN, description="which served model answers (GET "
                                 "/v1/models); default: the server's first")]
# The cost modes and spaces /v1/plan serves: the names of cape.plan.costs' registries (the service checks at
# import that the two agree; this package cannot import cape). "state": models with a state head only.
CostMode = Literal["final", "all"]
CostSpace = Literal["latent", "projected", "state", "dynamics", "keypoints", "pixels"]
COST_MODE_NAMES: tuple[str, ...] = get_args(CostMode)
COST_SPACE_NAMES: tuple[str, ...] = get_args(CostSpace)
# "cem": CEM over the decoder's predictions in a cost space; "inverse": the inverse dynamics head's proposal
PlannerName = Literal["cem", "inverse"]
PLANNER_NAMES: tuple[str, ...] = get_args(PlannerName)

# A real 4x4 grey PNG, so the /docs examples can be sent as they are.
EXAMPLE_PNG = "iVBORw0KGgoAAAANSUhEUgAAAAQAAAAECAIAAAAmkwkpAAAAFElEQVR4nGNsaGhggAEmBiSAmwMATAQBiKsEou0AAAAASUVORK5CYII="


class _Request(BaseModel):
    model_config = ConfigDict(extra="forbid")


class _Response(BaseModel):
    # allow_inf_nan=False: JSON has no NaN or Infinity, so an answer can never carry one (the server refuses
    # to build it, service.engine, and a client refuses to read it).
    model_config = ConfigDict(extra="ignore", allow_inf_nan=False)


class ActionBounds(_Request):
    """Per-dimension action limits in raw units; candidates are clipped to them."""

    low: list[Finite] = Field(min_length=1, description="(A,) lower limits")
    high: list[Finite] = Field(min_length=1, description="(A,) upper limits")


class PlanRequest(_Request):
    """Plan actions from the current image towards the goal image with CEM. Unset knobs take server defaults."""

    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [
        {"image": EXAMPLE_PNG, "goal": EXAMPLE_PNG, "horizon": 5, "steps": 1, "seed": 0},
    ]})

    image: Image = Field(description="the current camera frame")
    goal: Image = Field(description="the goal image")
    horizon: Positive | None = Field(None, description="H, planned steps; at most the model's horizon in the cost "
                                     "space (/v1/info `space_horizons`)")
    samples: Positive | None = Field(None, description="N candidate sequences per CEM iteration")
    iterations: Positive | None = Field(None, description="J CEM iterations")
    elites: Annotated[int, Field(ge=2)] | None = Field(None, description="K elites refitted per iteration")
    steps: Positive | None = Field(None, description="m actions returned for execution (default: all H)")
    seed: Annotated[int, Field(ge=0, lt=2**63)] | None = Field(None, description="same seed, same plan")
    warm_start: list[list[Finite]] | None = Field(None, description="H x A initial mean in raw units, e.g. "
                                                                    "the previous plan shifted by the executed steps")
    prefix: list[list[Finite]] | None = Field(
        None, min_length=1, description="P x A raw-unit actions the robot will execute from `image` before the "
        "plan's first action (the rest of the chunk it is executing): predicted, kept fixed, and not returned; "
        "the answer's `actions` and `plan` start after them. P + H at most the model's horizon in the cost "
        "space (/v1/info `space_horizons`)")
    bounds: ActionBounds | None = Field(None, description='{"low": [...], "high": [...]}, per-dimension action '
                                                          "limits in raw units (default: the action contract's)")
    cost: CostMode | None = Field(None, description="'final': cost of the last predicted step (paper); 'all': "
                                                    "mean over every step; default: the server's (/v1/info)")
    space: CostSpace | None = Field(
        None, description="cosine of the decoder's outputs ('latent'), in the projection head's space "
                          "('projected', the paper's), distance of the state head's features ('state', models "
                          "trained with a state head), of the state rolled out by the dynamics head ('dynamics'), "
                          "of the keypoint net's points rolled out by the keypoint dynamics head ('keypoints'), "
                          "or of the frames the frame decoder redraws ('pixels'); default: the server's "
                          "CAPE_DEFAULT_SPACE, else the model's (/v1/info `default_space`)")
    planner: PlannerName | None = Field(
        None, description="'cem': CEM over the decoder's predictions in `space`; 'inverse': the inverse dynamics "
                          "head's proposal from the image to the goal in `horizon` steps, no search (models with "
                          "one: /v1/info `planners`; the CEM fields are then unused); default: the model's "
                          "(/v1/info `default_planner`)")
    model: ModelName | None = None


class PlanResponse(_Response):
    actions: list[list[float]] = Field(description="steps x A, raw units: execute these")
    plan: list[list[float]] = Field(description="H x A, the whole planned sequence (mu^J), raw units")
    cost: float = Field(description="1 - cos(prediction, goal) of the plan")
    costs: list[float] = Field(description="best candidate cost of each CEM iteration")
    timing_ms: dict[str, float] = Field(description="decode, queue, encode, plan, total (server side)")
    seed: int | None = Field(None, description="the seed used (drawn by the server when not given)")
    horizon: int | None = None
    batch_size: int | None = Field(None, description="requests planned together in lockstep with this one")


class EncodeRequest(_Request):
    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [{"images": [EXAMPLE_PNG]}]})

    images: list[Image] = Field(min_length=1)
    model: ModelName | None = None


class EncodeResponse(_Response):
    embeddings: list[list[float]] = Field(description="one projected state token (unit vector) per image")


class PredictRequest(_Request):
    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [
        {"image": EXAMPLE_PNG, "actions": [[[10.0, 0.0], [10.0, 0.0]], [[0.0, -5.0], [0.0, -5.0]]],
         "goal": EXAMPLE_PNG},
    ]})

    image: Image
    actions: list[list[list[Finite]]] = Field(description="N x H x A action sequences, raw units")
    goal: Image | None = None
    model: ModelName | None = None


class PredictResponse(_Response):
    predictions: list[list[list[float]]] = Field(description="N x H x D projected predictions (unit vectors)")
    costs: list[float] | None = Field(None, description="N costs 1 - cos(final prediction, goal), with a goal")


class RetrieveRequest(_Request):
    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [
        {"image": EXAMPLE_PNG, "actions": [[10.0, 0.0], [10.0, 0.0]], "candidates": [EXAMPLE_PNG, EXAMPLE_PNG],
         "k": 1},
    ]})

    image: Image
    actions: list[list[Finite]] = Field(description="H x A, raw units")
    candidates: list[Image] = Field(min_length=1)
    k: Positive = Field(5, description="how many ranked candidates to return (at most len(candidates))")
    model: ModelName | None = None


class RetrieveResult(_Response):
    index: int = Field(description="position in the request's candidates")
    score: float = Field(description="cosine similarity of the prediction and the candidate's state token")


class RetrieveResponse(_Response):
    results: list[RetrieveResult]


class ActionContract(_Response):
    """How the model's actions drive the robot, recorded from the training data's metadata.

    A plan's actions are in these units; a user converts them to the robot's command with these facts
    (PushT demo: relative pusher moves in px, each held for 5 simulator steps, within +-80 px)."""

    names: list[str] = Field(description="one name per action dimension")
    units: str | None = Field(None, description="the actions' unit, e.g. 'px' or 'm'")
    relative: bool | None = Field(None, description="true: each action is a move from the current position; "
                                                    "false: an absolute target")
    hold_steps: int | None = Field(None, description="simulator/control steps each action is held for "
                                                     "(the frame stride of the training data)")
    fps: float | None = Field(None, description="control rate of the recorded data, per second")
    low: list[float] | None = Field(None, description="per-dimension lower bound of the training actions "
                                                      "(raw units; the default CEM bounds)")
    high: list[float] | None = Field(None, description="per-dimension upper bound (raw units)")
    frame_size: list[int] | None = Field(None, description="(height, width) of the training frames before they "
                                                           "were resized to `image_size`")
    env: str | None = Field(None, description="the CAPE environment the training data came from (`cape data ENV`, "
                                              "e.g. 'pusht'); null for imported data")


class PlanDefaults(_Response):
    """The CEM knobs /v1/plan uses where a request leaves them out (CAPE_DEFAULT_*; horizon capped by the model's)."""

    horizon: int
    samples: int
    iterations: int
    elites: int


class ServerLimits(_Response):
    """The server's limits (CAPE_<NAME>): a request above one is answered 4xx naming it. Sizes in bytes or pixels,
    times in seconds; the connection limits (max_header_bytes to max_connections) are enforced below the app."""

    max_body_bytes: int
    max_image_bytes: int
    max_image_pixels: int
    max_request_pixels: int = Field(description="decoded pixels of all the images of one request")
    max_samples: int = Field(description="N of /v1/plan, and candidate sequences of /v1/predict")
    max_iterations: int
    max_candidates: int = Field(description="candidates of /v1/retrieve")
    max_images: int = Field(description="images of /v1/encode")
    request_timeout_s: float
    max_header_bytes: int
    header_timeout_s: float
    body_timeout_s: float
    keep_alive_s: float
    max_connections: int


class Batching(_Response):
    """How the worker batches: up to `max_batch` requests of one kind, waiting at most `max_wait_ms` for more."""

    max_batch: int
    max_wait_ms: float
    queue_size: int = Field(description="requests queued or on their way before 503 queue_full")


class InfoResponse(_Response):
    encoder: str
    image_size: int
    action_dim: int
    action_names: list[str]
    horizon: int = Field(description="the model's max horizon (its decoder's)")
    space_horizons: dict[str, int] | None = Field(None, description="the max horizon of each cost space the "
                                                  "model plans in: the dynamics space rolls out past `horizon`")
    checkpoint_sha256: str
    model: str | None = None
    embedding_dim: int | None = None
    parameters: int | None = None
    device: str | None = None
    dtype: str | None = None
    threads: str | None = Field(None, description="torch threads of the planner: 'auto (now N)' with CAPE_THREADS="
                                                  "auto (a count chosen per CEM iteration) or the fixed count")
    dtype_reason: str | None = Field(None, description="why the server runs in `dtype`: CAPE_DTYPE as "
                                     "requested, or auto's pick (bf16 on CUDA and on CPUs with native bf16 "
                                     "matmul, fp32 elsewhere)")
    version: str | None = None
    defaults: PlanDefaults | None = None  # None only from a server that does not send them
    default_space: str | None = Field(None, description="the CEM cost space /v1/plan uses when a request "
                                                        "names none (e.g. 'latent', or 'dynamics' for a "
                                                        "model with a dynamics head)")
    default_cost: str | None = Field(None, description="the CEM cost mode /v1/plan uses when a request names "
                                                       "none: 'final' or 'all'")
    default_planner: str | None = Field(None, description="the planner /v1/plan uses when a request names none: "
                                                          "'inverse' for a model with an inverse dynamics head "
                                                          "and no dynamics head, else 'cem'")
    planners: list[str] | None = Field(None, description="the planners this model can run")
    limits: ServerLimits | None = None
    batching: Batching | None = None
    action_mean: list[float] | None = Field(default=None, description="raw-unit mean of the training actions "
                                            "(the CEM prior's centre; pad warm starts with it)")
    action_std: list[float] | None = Field(default=None, description="raw-unit std of the training actions")
    action_contract: ActionContract | None = Field(default=None, description="units, relative or absolute, "
                                                   "hold, bounds and frame size of the model's actions")
    recent_plan_ms: dict[str, float] = Field(default_factory=dict, description="the server's last plans (up "
                                             "to 100): count, p50, p95 and last, in ms of queue wait + "
                                             "encoding + CEM; lower `iterations`/`samples` when they are high")
    name: str | None = Field(None, description="the name the server serves this model under: the `model` field "
                                               "of requests (GET /v1/models lists them)")


class ModelEntry(_Response):
    """One served model: its name (a request's `model`), whether requests without one get it, and its card."""

    name: str
    default: bool = Field(description="true for the model requests without a `model` field get (the first)")
    info: InfoResponse = Field(description="what GET /v1/info?model=NAME answers: image size, action dim and "
                                           "names, horizon, checkpoint sha256, dtype, action_contract, ...")


class ModelsResponse(_Response):
    """GET /v1/models: every model this server serves, in CAPE_CHECKPOINTS order (the first is the default)."""

    models: list[ModelEntry]
    default: str = Field(description="the name of the model requests without a `model` field get")


class HealthResponse(_Response):
    status: str


class ReadyResponse(_Response):
    status: str
    detail: str | None = None


class ErrorDetail(_Response):
    code: str = Field(description="machine-readable: invalid_request, invalid_image, limit_exceeded, ...")
    message: str = Field(description="what is wrong and the limit it broke")
    field: str | None = Field(None, description="dotted path of the offending field, e.g. actions.0.1")
    request_id: str | None = None


class ErrorBody(_Response):
    error: ErrorDetail
