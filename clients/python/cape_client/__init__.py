"""Client of the CAPE planning service. `cape_client.wire` is the wire contract the server imports too.

This package never imports torch or cape, so a robot needs only httpx, numpy, pillow and pydantic.
"""

from cape_client.client import AsyncCapeClient, CapeClient
from cape_client.errors import CapeAPIError, CapeClientError, CapeConnectionError, CapeRequestError, CapeTimeoutError
from cape_client.images import image_b64, image_bytes
from cape_client.mpc import AsyncMPCController, MPCController, PlanLatency, play_chunks, shift_plan
from cape_client.results import PlanResult, PredictResult, RetrievalResult
from cape_client.transport import RetryPolicy
from cape_client.wire import (
    ActionBounds,
    ActionContract,
    Batching,
    EncodeRequest,
    EncodeResponse,
    ErrorBody,
    ErrorDetail,
    HealthResponse,
    ImageField,
    InfoResponse,
    ModelEntry,
    ModelsResponse,
    PlanDefaults,
    PlanRequest,
    PlanResponse,
    PredictRequest,
    PredictResponse,
    ReadyResponse,
    RetrieveRequest,
    RetrieveResponse,
    RetrieveResult,
    ServerLimits,
)

__all__ = [
    "ActionBounds",
    "ActionContract",
    "AsyncCapeClient",
    "AsyncMPCController",
    "Batching",
    "CapeAPIError",
    "CapeClient",
    "CapeClientError",
    "CapeConnectionError",
    "CapeRequestError",
    "CapeTimeoutError",
    "EncodeRequest",
    "EncodeResponse",
    "ErrorBody",
    "ErrorDetail",
    "HealthResponse",
    "ImageField",
    "InfoResponse",
    "MPCController",
    "ModelEntry",
    "ModelsResponse",
    "PlanDefaults",
    "PlanLatency",
    "PlanRequest",
    "PlanResponse",
    "PlanResult",
    "PredictRequest",
    "PredictResponse",
    "PredictResult",
    "ReadyResponse",
    "RetrievalResult",
    "RetrieveRequest",
    "RetrieveResponse",
    "RetrieveResult",
    "RetryPolicy",
    "ServerLimits",
    "image_b64",
    "image_bytes",
    "play_chunks",
    "shift_plan",
]
__version__ = "0.1.0"
