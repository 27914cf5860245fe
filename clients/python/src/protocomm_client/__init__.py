"""A Python client for the protocomm study service (``pip install ./clients/python``).

    >>> from protocomm_client import Client
    >>> rows = Client("http://127.0.0.1:8000", key=ADMIN_TOKEN).responses(3)  # doctest: +SKIP

needs only httpx: no torch, numpy or pandas.
"""

from protocomm_client.client import Client, PredictItem
from protocomm_client.errors import (
    ApiError,
    BadRequest,
    ClientError,
    Conflict,
    Forbidden,
    InvalidRequest,
    NotFound,
    ProtocommError,
    RateLimited,
    ServerError,
    ServiceUnavailable,
    Unauthorized,
    Unreachable,
)
from protocomm_client.models import (
    ApiKey,
    CaptionEvaluation,
    Condition,
    Embedding,
    GroupCounts,
    Image,
    PersonalToken,
    Prediction,
    SpeakerMap,
    Study,
    StudyCounts,
    Team,
)

__all__ = [
    "ApiError",
    "ApiKey",
    "BadRequest",
    "CaptionEvaluation",
    "Client",
    "ClientError",
    "Condition",
    "Conflict",
    "Embedding",
    "Forbidden",
    "GroupCounts",
    "Image",
    "InvalidRequest",
    "NotFound",
    "PersonalToken",
    "Prediction",
    "PredictItem",
    "ProtocommError",
    "RateLimited",
    "ServerError",
    "ServiceUnavailable",
    "SpeakerMap",
    "Study",
    "StudyCounts",
    "Team",
    "Unauthorized",
    "Unreachable",
]
