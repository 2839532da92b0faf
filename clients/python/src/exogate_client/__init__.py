"""Python client for the exogate gate server (see :mod:`exogate_client.client`)."""

from .client import (
    CHANNELS,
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
