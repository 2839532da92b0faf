"""Python client for the exogate gate server (see :mod:`exogate_client.client`)."""

from .client import (
    CHANNELS,
    DEVICE_TOKEN_METADATA_KEY,
    PERMANENT_CODES,
    Backoff,
    ClientClosed,
    ClientError,
    Decision,
    GateClient,
    GateState,
    GaveUp,
    Reason,
    ShadowResult,
    Stats,
    StreamRefused,
    Tls,
)

__all__ = [
    "CHANNELS",
    "DEVICE_TOKEN_METADATA_KEY",
    "PERMANENT_CODES",
    "Backoff",
    "ClientClosed",
    "ClientError",
    "Decision",
    "GateClient",
    "GateState",
    "GaveUp",
    "Reason",
    "ShadowResult",
    "Stats",
    "StreamRefused",
    "Tls",
]
