"""The client's value types: reasons, decisions, the gate state a device reads, errors,
TLS, backoff, stats and the route (see :mod:`exogate_client.client` for the client itself)."""

from __future__ import annotations

import enum
import math
import pathlib
import queue
import random
import time
from dataclasses import dataclass
from typing import Optional, Tuple

import grpc

from ._pb.exogate.v1 import gate_pb2 as pb


class Reason(str, enum.Enum):
    """Why the gate is (dis)engaged: the server's reasons and the client's own (local)."""

    IN_DISTRIBUTION = "in_distribution"
    OUT_OF_DISTRIBUTION = "out_of_distribution"
    WARM_UP = "warm_up"
    SENSOR_FAULT = "sensor_fault"
    INVALID_INPUT = "invalid_input"
    DEADLINE = "deadline"
    MODEL_ERROR = "model_error"
    DRAINING = "draining"
    HOLD = "hold"
    OVERLOAD = "overload"
    UNSPECIFIED = "unspecified"
    # Local: no stream yet, or no decision on the new stream yet.
    CONNECTING = "connecting"
    # Local: the stream was lost; reconnecting.
    DISCONNECTED = "disconnected"
    # Local: the decision for the latest window is overdue (or the last one is stale).
    WATCHDOG = "watchdog"
    # Local: samples were dropped because the push queue was full.
    QUEUE_FULL = "queue_full"
    # Local: the server refused the stream for good.
    REFUSED = "refused"
    # Local: the client is closed or gave up.
    CLOSED = "closed"

    @property
    def is_local(self) -> bool:
        return self in _LOCAL


_LOCAL = frozenset(
    {
        Reason.CONNECTING,
        Reason.DISCONNECTED,
        Reason.WATCHDOG,
        Reason.QUEUE_FULL,
        Reason.REFUSED,
        Reason.CLOSED,
    }
)

_FROM_PB = {
    pb.REASON_IN_DISTRIBUTION: Reason.IN_DISTRIBUTION,
    pb.REASON_OUT_OF_DISTRIBUTION: Reason.OUT_OF_DISTRIBUTION,
    pb.REASON_WARM_UP: Reason.WARM_UP,
    pb.REASON_SENSOR_FAULT: Reason.SENSOR_FAULT,
    pb.REASON_INVALID_INPUT: Reason.INVALID_INPUT,
    pb.REASON_DEADLINE: Reason.DEADLINE,
    pb.REASON_MODEL_ERROR: Reason.MODEL_ERROR,
    pb.REASON_DRAINING: Reason.DRAINING,
    pb.REASON_HOLD: Reason.HOLD,
    pb.REASON_OVERLOAD: Reason.OVERLOAD,
}

# After these the next window comes `hop` samples later; after a fault the server refills a window.
_EXPECTS_NEXT_WINDOW = frozenset(
    {
        Reason.IN_DISTRIBUTION,
        Reason.OUT_OF_DISTRIBUTION,
        Reason.WARM_UP,
        Reason.DEADLINE,
        Reason.MODEL_ERROR,
        Reason.HOLD,
        Reason.UNSPECIFIED,
    }
)

#: The gRPC metadata key a device's token travels in (a server with ``--device-tokens``).
DEVICE_TOKEN_METADATA_KEY = "x-exogate-device-token"

#: Status codes that refuse a stream for good: retrying the same ``Open`` cannot succeed.
#: UNAUTHENTICATED and PERMISSION_DENIED also answer a missing or wrong device token (and, with
#: mTLS, a certificate that does not name the device).
PERMANENT_CODES = frozenset(
    {
        grpc.StatusCode.NOT_FOUND,
        grpc.StatusCode.FAILED_PRECONDITION,
        grpc.StatusCode.INVALID_ARGUMENT,
        grpc.StatusCode.UNIMPLEMENTED,
        grpc.StatusCode.UNAUTHENTICATED,
        grpc.StatusCode.PERMISSION_DENIED,
    }
)


class ClientError(Exception):
    """Base of the client's errors."""


class StreamRefused(ClientError):
    """The server refused the stream permanently (unknown model or version, wrong channels or
    rate, bad open; no device token: UNAUTHENTICATED; another device's token or certificate:
    PERMISSION_DENIED). Not retried."""

    def __init__(self, code: grpc.StatusCode, details: str, model: str, version: int):
        self.code = code
        self.details = details
        self.model = model
        self.version = version
        super().__init__(
            f"the server refused the gate stream for model {model!r} v{version} "
            f"({code.name}): {details}"
        )


class GaveUp(ClientError):
    """``Backoff.max_retries`` consecutive connection attempts failed."""


class ClientClosed(ClientError):
    """The client is closed."""


#: :attr:`GateState.torque_reason` values.
TORQUE_ASSIST = "assist"
TORQUE_DISENGAGED = "disengaged"
TORQUE_NO_COMMAND = "no_command"
TORQUE_EXPIRED = "expired"


@dataclass(frozen=True)
class GateState:
    """What the control loop should do now."""

    assist: bool
    #: In [0, 1]; 0 whenever ``assist`` is false.
    torque_scale: float
    reason: Reason
    #: The sample this state refers to (decided window, overdue window, dropped samples).
    seq: int
    #: Seconds since this state began.
    age: float
    #: The ankle torque to apply now, N·m, ``(left, right)``: the last decision's command
    #: torques only while this state assists, that decision carried a command and the highest
    #: sample pushed is at most the command's ``valid_until_seq``; otherwise exactly
    #: ``(0.0, 0.0)``. Never negative, never NaN (a non-finite or negative torque from the wire
    #: reads 0.0).
    torque_nm: Tuple[float, float] = (0.0, 0.0)
    #: Why ``torque_nm`` is what it is: ``"assist"`` (the command's torques), ``"disengaged"``
    #: (the state does not assist: the server's decision, the watchdog, dropped samples, a lost
    #: or ended stream, a closed client), ``"no_command"`` (the decision carried no command:
    #: no profile opened) or ``"expired"`` (a sample past the command's ``valid_until_seq`` was
    #: pushed and no newer decision came).
    torque_reason: str = TORQUE_DISENGAGED
    #: The last server decision's command, for diagnostics (phase, limits), also while
    #: ``torque_nm`` is 0; None when it carried none or the state is local (connecting, lost,
    #: closed). Apply ``torque_nm``, not this.
    command: Optional["TorqueCommand"] = None


def _limit_names() -> dict:
    prefix = "TORQUE_LIMIT_"
    return {v: k[len(prefix):].lower() for k, v in pb.TorqueLimit.items()}


_LIMIT_NAMES = _limit_names()


@dataclass(frozen=True)
class LegCommand:
    """One leg's part of a :class:`TorqueCommand`, as received."""

    #: Gait phase in [0, 1) from heel strike (None without an estimate).
    phase: Optional[float]
    #: Circular standard deviation of the phase model's branches, strides (None when absent).
    phase_spread: Optional[float]
    #: Strides per second over the last half second (None when absent).
    stride_hz: Optional[float]
    #: The profile's torque at the phase, before the gate and the limits (N·m).
    profile_torque_nm: float
    #: The torque the server commands (N·m), as on the wire: apply
    #: :attr:`GateState.torque_nm`, which is checked, not this.
    torque_nm: float
    #: What bound the torque or why it is 0: "none", "disengaged", "no_phase", "phase_spread",
    #: "stride_period", "backwards", "profile_peak", "device_cap", "server_cap", "rise_rate"
    #: ("unspecified" for 0 or a value this client does not know).
    limit: str

    @classmethod
    def from_pb(cls, m) -> "LegCommand":
        return cls(
            phase=m.phase if m.HasField("phase") else None,
            phase_spread=m.phase_spread if m.HasField("phase_spread") else None,
            stride_hz=m.stride_hz if m.HasField("stride_hz") else None,
            profile_torque_nm=m.profile_torque_nm,
            torque_nm=m.torque_nm,
            limit=_LIMIT_NAMES.get(m.limit, "unspecified"),
        )


@dataclass(frozen=True)
class TorqueCommand:
    """The server controller's ankle torque command of a decision (a stream opened with a
    ``profile``). It holds for the device's samples up to and including ``valid_until_seq``."""

    valid_until_seq: int
    left: LegCommand
    right: LegCommand
    #: The profile (name and version) the torque came from.
    profile: str
    profile_version: int
    #: During a fade to ``profile_version``, the version it fades from (None outside a fade).
    fading_from_version: Optional[int]
    #: Weight of the new version in the curve, [0, 1]; 1 outside a fade.
    blend: float

    @classmethod
    def from_pb(cls, m) -> "TorqueCommand":
        return cls(
            valid_until_seq=m.valid_until_seq,
            left=LegCommand.from_pb(m.left),
            right=LegCommand.from_pb(m.right),
            profile=m.profile,
            profile_version=m.profile_version,
            fading_from_version=m.fading_from_version if m.HasField("fading_from_version") else None,
            blend=m.blend,
        )

    @property
    def torque_nm(self) -> Tuple[float, float]:
        """``(left, right)`` made safe: a non-finite or negative torque is 0.0."""
        return (_safe_torque(self.left.torque_nm), _safe_torque(self.right.torque_nm))


def _safe_torque(x: float) -> float:
    x = float(x)
    return x if math.isfinite(x) and x > 0.0 else 0.0


@dataclass(frozen=True)
class Decision:
    """One decision: the server's, or a local one (``reason.is_local``)."""

    seq: int
    assist: bool
    torque_scale: float
    reason: Reason
    detail: str
    score: Optional[float]
    filtered_score: Optional[float]
    p_ood: Optional[float]
    threshold: float
    model: str
    version: int
    #: The server's window-complete-to-decision-sent latency (0 for local decisions).
    server_latency_s: float
    #: ``time.monotonic()`` when received (or made).
    received_at: float
    #: Number of the stream it came on (1 = the first).
    stream: int
    #: The routing group the stream opened ("" when it named a model).
    group: str = ""
    #: Shadow models' verdicts on windows up to this one (they never gate).
    shadows: Tuple["ShadowResult", ...] = ()
    #: The server (one of the client's targets) it came from; for a local decision the server it
    #: concerns (connecting to, lost, refusing).
    server: str = ""
    #: The controller's torque command (None without one: no profile opened, or a local
    #: decision).
    command: Optional[TorqueCommand] = None


@dataclass(frozen=True)
class ShadowResult:
    """A shadow model's verdict on a window the primary also scored."""

    model: str
    version: int
    #: Last sample of the window the shadow scored.
    seq: int
    score: Optional[float]
    filtered_score: Optional[float]
    p_ood: Optional[float]
    threshold: float
    would_assist: bool
    reason: Reason
    latency_s: float
    agrees_with_primary: bool


@dataclass(frozen=True)
class Tls:
    """TLS to the server: the CA that signed its certificate, and for mTLS this device's
    certificate chain and key (PEM bytes). The server checks that the certificate names the
    client's ``device_id``. ``server_name`` overrides the name checked in the server's
    certificate (e.g. ``localhost`` when connecting to 127.0.0.1)."""

    root_certificates: bytes
    certificate_chain: Optional[bytes] = None
    private_key: Optional[bytes] = None
    server_name: Optional[str] = None

    @classmethod
    def from_files(cls, ca: str, cert: Optional[str] = None, key: Optional[str] = None,
                   server_name: Optional[str] = None) -> "Tls":
        read = lambda p: None if p is None else pathlib.Path(p).read_bytes()  # noqa: E731
        return cls(read(ca), read(cert), read(key), server_name)

    def credentials(self) -> grpc.ChannelCredentials:
        return grpc.ssl_channel_credentials(
            root_certificates=self.root_certificates,
            private_key=self.private_key,
            certificate_chain=self.certificate_chain,
        )


@dataclass(frozen=True)
class Backoff:
    """Exponential reconnection delays, capped at ``max``; with jitter a uniform draw in
    ``[d/2, d]``, without it deterministic."""

    initial: float = 0.05
    max: float = 2.0
    multiplier: float = 2.0
    jitter: bool = True
    #: Consecutive failed attempts after which the client gives up; None = never.
    max_retries: Optional[int] = None

    def delay(self, attempt: int, rng: Optional[random.Random] = None) -> float:
        d = min(self.initial * self.multiplier ** min(attempt, 64), self.max)
        if self.jitter:
            d *= 0.5 + 0.5 * (rng or random).random()
        return d


@dataclass
class Stats:
    pushed_samples: int = 0
    dropped_samples: int = 0
    discarded_samples: int = 0
    sent_samples: int = 0
    decisions: int = 0
    connect_attempts: int = 0
    streams_opened: int = 0
    #: Streams opened on another server than the stream before (failing over, or back home).
    failovers: int = 0
    watchdog_trips: int = 0
    lagged_decisions: int = 0


@dataclass(frozen=True)
class Route:
    """Which server a client is on and which it used."""

    #: The server of the open stream; None while connecting, failing over or stopped.
    current: Optional[str]
    #: The servers streams opened on, in order; one appears again only when the device came back
    #: to it from another (reconnecting to the same server adds nothing).
    servers: Tuple[str, ...]
    #: Streams opened on another server than the stream before.
    failovers: int
