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
    Route,
    ShadowResult,
    Stats,
    StreamRefused,
    Tls,
)

from .fleet import endpoint_key, home_index, rendezvous_order, rendezvous_weight

__all__ = [
    "endpoint_key",
    "home_index",
    "rendezvous_order",
    "rendezvous_weight",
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
    "Route",
    "ShadowResult",
    "Stats",
    "StreamRefused",
    "Tls",
]
