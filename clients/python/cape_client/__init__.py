"""Client of the CAPE planning service. `cape_client.wire` is the wire contract the server imports too.

This package never imports torch or cape, so a robot needs only httpx, numpy, pillow and pydantic.
"""

from cape_client.wire import (
    ActionBounds,
    EncodeRequest,
    EncodeResponse,
    ErrorBody,
    ErrorDetail,
    HealthResponse,
    InfoResponse,
    PlanRequest,
    PlanResponse,
    PredictRequest,
    PredictResponse,
    ReadyResponse,
    RetrieveRequest,
    RetrieveResponse,
    RetrieveResult,
)

__all__ = [
    "ActionBounds",
    "EncodeRequest",
    "EncodeResponse",
    "ErrorBody",
    "ErrorDetail",
    "HealthResponse",
    "InfoResponse",
    "PlanRequest",
    "PlanResponse",
    "PredictRequest",
    "PredictResponse",
    "ReadyResponse",
    "RetrieveRequest",
    "RetrieveResponse",
    "RetrieveResult",
]
__version__ = "0.1.0"
