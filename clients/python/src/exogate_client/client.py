"""One device's gate stream, safe for a control loop.

A background thread connects, opens the stream and sends the pushed samples; the control loop
only calls :meth:`GateClient.push_samples` (never waits) and :meth:`GateClient.current` (never
blocks: no lock, a few attribute reads). Safe means disengaged: ``current()`` assists only while
the latest server decision assists and it is fresh.

The watchdog is evaluated inside ``current()`` from the samples' push times: the decision for the
window after the last decided one is due ``deadline`` after that window's last sample was pushed
(default: one control period, ``hop / sample_rate_hz``), and a decision older than one period plus
the deadline is stale. So it holds even when the client's threads are starved.

With a torque ``profile``, ``current().torque_nm`` is the ankle torque to apply now: the last
decision's command while the state assists and no sample past the command's ``valid_until_seq``
has been pushed, otherwise exactly ``(0.0, 0.0)`` (``torque_reason`` says why).

Several servers (a fleet of boxes): pass a list of targets. The device streams to its home box,
picked by a stable rendezvous hash of its device id over the list (:mod:`exogate_client.fleet`,
the same as the Rust client's), and on a lost stream fails over at once to the next box of its
order, opening a fresh stream there; it backs off only once every box has failed in a row. The
client is disengaged through the gap (``DISCONNECTED``, then ``CONNECTING`` until the new box's
first decision), and the new box warms the fresh stream up (a full filter, then the hold) before
it assists. A working stream is not moved back when the home box returns (no fail-back: that
would cost the wearer a second gap and warm-up); after a loss the attempt order puts the box
just lost last, so the device goes home at its next reconnection. :meth:`GateClient.route` says
which box the client is on, the boxes it used in order and how often it failed over.
"""

from __future__ import annotations

import enum
import logging
import pathlib
import queue
import random
import threading
import time
from dataclasses import dataclass, field
from typing import Iterator, List, Optional, Sequence, Tuple, Union

import grpc

from . import fleet
from ._pb.exogate.v1 import gate_pb2 as pb
from ._pb.exogate.v1 import gate_pb2_grpc as pb_grpc

log = logging.getLogger("exogate_client")

#: The 16 channels of the bundled models, in order.
CHANNELS = [
    f"{side}_{k}"
    for side in ("l", "r")
    for k in (
        "accel_x",
        "accel_y",
        "accel_z",
        "gyro_x",
        "gyro_y",
        "gyro_z",
        "ankle_angle",
        "ankle_velocity",
    )
]

# Push times of recent samples: 23 s at 175 Hz.
_RING = 4096

from .values import (  # noqa: F401
    Reason,
    _LOCAL,
    _FROM_PB,
    _EXPECTS_NEXT_WINDOW,
    DEVICE_TOKEN_METADATA_KEY,
    PERMANENT_CODES,
    ClientError,
    StreamRefused,
    GaveUp,
    ClientClosed,
    GateState,
    Decision,
    ShadowResult,
    LegCommand,
    TorqueCommand,
    TORQUE_ASSIST,
    TORQUE_DISENGAGED,
    TORQUE_NO_COMMAND,
    TORQUE_EXPIRED,
    Tls,
    Backoff,
    Stats,
    Route,
)


@dataclass(frozen=True)
class _Published:
    assist: bool
    torque_scale: float
    reason: Reason
    seq: int
    at: float
    #: The decision's command and its checked torques (left, right).
    command: Optional[TorqueCommand] = None
    torque_nm: Tuple[float, float] = (0.0, 0.0)


class _Permanent(Exception):
    def __init__(self, code, details):
        self.code = code
        self.details = details


class _Transient(Exception):
    pass


@dataclass
class _Conn:
    """One open stream's shared flags."""

    stop: threading.Event = field(default_factory=threading.Event)
    ended: threading.Event = field(default_factory=threading.Event)
    end: str = ""
    quiet_since: float = 0.0
    sent_since_decision: bool = False


_CLOSED = object()


class GateClient:
    """One exoskeleton's connection to the gate server.

    ``target`` is ``host:port`` (e.g. ``127.0.0.1:50051``), or a list of them for a fleet of
    servers (see the module's documentation). Call :meth:`start` (or use it as a
    context manager), then :meth:`push_samples` every tick and read :meth:`current`.

    ``device_token``: this device's token for a server started with ``--device-tokens``, sent as
    the metadata ``x-exogate-device-token`` on every stream open (reconnections included). It is
    never logged. Without it such a server refuses the stream (UNAUTHENTICATED), with another
    device's token too (PERMISSION_DENIED): both raise :class:`StreamRefused`. Use it with
    ``tls``: in plaintext the token crosses the network in the clear.

    ``profile``: the torque profile the server's controller assists with, ``"name"`` (its newest
    version, newer ones faded in) or ``"name@version"`` (pinned), sent in ``Open.profile``;
    empty (the default): no controller, decisions carry no command. With a profile every server
    decision carries a :class:`TorqueCommand` and :meth:`current` gives the torque to apply now
    (``GateState.torque_nm``, 0 whenever it is not safe to apply the command). A profile the
    server does not publish, does not list this device for, or cannot run is refused for good
    (NOT_FOUND, PERMISSION_DENIED, FAILED_PRECONDITION: :class:`StreamRefused`).
    """

    def __init__(
        self,
        target: Union[str, Sequence[str]],
        device_id: str,
        model: str,
        channels: Sequence[str],
        sample_rate_hz: float,
        *,
        version: int = 0,
        hop: int = 1,
        deadline: Optional[float] = None,
        silence_timeout: float = 5.0,
        queue_capacity: int = 1024,
        max_frame_samples: int = 256,
        connect_timeout: float = 3.0,
        backoff: Optional[Backoff] = None,
        decision_buffer: int = 1024,
        tls: Optional["Tls"] = None,
        device_token: Optional[str] = None,
        profile: str = "",
    ):
        if not isinstance(profile, str):
            raise ValueError(f"profile must be a str, not {type(profile).__name__}")
        if not device_id.strip():
            raise ValueError("device_id is empty")
        if not model.strip():
            raise ValueError("model is empty")
        if not channels:
            raise ValueError("no channels")
        if not sample_rate_hz > 0:
            raise ValueError(f"sample rate {sample_rate_hz} Hz is not positive")
        if queue_capacity < 1 or max_frame_samples < 1 or decision_buffer < 1:
            raise ValueError("queue_capacity, max_frame_samples and decision_buffer must be >= 1")
        self._metadata: Tuple[Tuple[str, str], ...] = ()
        if device_token is not None:
            # gRPC ASCII metadata; HTTP/2 peers strip spaces at the ends, which would change the
            # token's hash on the server. The message never includes the token.
            if (
                not isinstance(device_token, str)
                or not device_token
                or device_token.strip() != device_token
                or not all(0x20 <= ord(ch) <= 0x7E for ch in device_token)
            ):
                raise ValueError(
                    "device_token must be a non-empty str of printable ASCII without spaces at its ends"
                )
            self._metadata = ((DEVICE_TOKEN_METADATA_KEY, device_token),)
        targets = [target] if isinstance(target, str) else list(target)
        if not targets or not all(isinstance(t, str) and t.strip() for t in targets):
            raise ValueError("target must be a non-empty host:port or a non-empty list of them")
        keys = [fleet.endpoint_key(t) for t in targets]
        if len(set(keys)) != len(keys):
            raise ValueError(f"a target is listed twice: {targets}")
        #: Every server of the fleet, as given.
        self.targets: List[str] = targets
        #: The device's order over them: its home box first, then the boxes it fails over to.
        self.order: List[str] = [targets[i] for i in fleet.rendezvous_order(device_id, targets)]
        #: The server being used or tried (the home box before the first attempt).
        self.target = self.order[0]
        self._current: Optional[str] = None
        self._used: List[str] = []
        self._failovers = 0
        self.tls = tls
        self.device_id = device_id
        self.model = model
        self.version = int(version)
        #: The torque profile sent in ``Open.profile`` ("" = none).
        self.profile = profile
        self.channels = list(channels)
        self.sample_rate_hz = float(sample_rate_hz)
        self.hop = max(1, int(hop))
        self.period = self.hop / self.sample_rate_hz
        self.deadline = self.period if deadline is None else float(deadline)
        if not self.deadline > 0:
            raise ValueError(f"deadline {deadline} is not positive")
        self.silence_timeout = float(silence_timeout)
        self.max_frame_samples = int(max_frame_samples)
        self.connect_timeout = float(connect_timeout)
        self.backoff = backoff or Backoff()
        self._stale = self.period + self.deadline
        self._c = len(self.channels)
        self._stats = Stats()
        self._published = _Published(False, 0.0, Reason.CONNECTING, 0, time.monotonic())
        self._ring: List[Optional[tuple]] = [None] * _RING
        self._pushed_end = 0
        self._dropped_end = 0
        self._dropped_at = 0.0
        self._queue: "queue.Queue[tuple]" = queue.Queue(maxsize=queue_capacity)
        self._events: "queue.Queue" = queue.Queue(maxsize=decision_buffer)
        self._closing = threading.Event()
        self._ready = threading.Event()
        self._stopped = False
        self._error: Optional[ClientError] = None
        self._streams = 0
        self._last_seq = 0
        self._rng = random.Random()
        self._thread = threading.Thread(
            target=self._run, name=f"exogate-client-{device_id}", daemon=True
        )

    # -- the control loop's side ---------------------------------------------------------------

    def start(self) -> "GateClient":
        """Starts the background thread (connecting happens there)."""
        if not self._thread.is_alive() and not self._stopped:
            self._thread.start()
        return self

    def __enter__(self) -> "GateClient":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    def push_samples(self, seq: int, samples) -> bool:
        """Queues consecutive samples whose first is ``seq`` (the device's sample counter):
        a flat sequence of ``n * channels`` floats or ``n`` rows of ``channels``. Never waits.
        Returns False when the queue was full: the samples were dropped (counted) and
        ``current()`` disengages (``QUEUE_FULL``) until the server has decided past them."""
        if self._stopped:
            raise ClientClosed(str(self._error or "the client is closed"))
        vals = _flatten(samples)
        n, rest = divmod(len(vals), self._c)
        if n == 0 or rest:
            raise ValueError(f"{len(vals)} values is not a positive multiple of {self._c} channels")
        now = time.monotonic()
        ring = self._ring
        for s in range(seq, seq + n):
            ring[s % _RING] = (s, now)
        if seq + n > self._pushed_end:
            self._pushed_end = seq + n
        try:
            self._queue.put_nowait((seq, vals))
        except queue.Full:
            self._dropped_at = now
            if seq + n > self._dropped_end:
                self._dropped_end = seq + n
            self._stats.dropped_samples += n
            return False
        self._stats.pushed_samples += n
        return True

    def current(self) -> GateState:
        """What to do now. Never blocks.

        ``torque_nm`` is the last decision's command torques only while the state assists, the
        decision carried a command and no sample past the command's ``valid_until_seq`` has been
        pushed; otherwise ``(0.0, 0.0)``, with ``torque_reason`` saying why."""
        p = self._published
        now = time.monotonic()
        if p.reason.is_local:
            return GateState(False, 0.0, p.reason, p.seq, now - p.at)
        cmd = p.command
        dropped_end = self._dropped_end
        if dropped_end > p.seq + 1:
            return GateState(False, 0.0, Reason.QUEUE_FULL, dropped_end - 1, now - self._dropped_at,
                             command=cmd)
        watch = self._watch(p)
        if watch is not None:
            nxt, due, stale = watch
            # The next window is complete and its decision overdue.
            if due is not None and now > due:
                return GateState(False, 0.0, Reason.WATCHDOG, nxt, now - due, command=cmd)
            # Or the decision has outlived a period and a deadline.
            if now > stale:
                return GateState(False, 0.0, Reason.WATCHDOG, nxt, now - stale, command=cmd)
        if not p.assist:
            return GateState(False, 0.0, p.reason, p.seq, now - p.at, command=cmd)
        if cmd is None:
            torque, why = (0.0, 0.0), TORQUE_NO_COMMAND
        elif self._pushed_end - 1 > cmd.valid_until_seq:
            torque, why = (0.0, 0.0), TORQUE_EXPIRED
        else:
            torque, why = p.torque_nm, TORQUE_ASSIST
        return GateState(True, p.torque_scale, p.reason, p.seq, now - p.at, torque, why, cmd)

    def _watch(self, p: _Published) -> Optional[tuple]:
        """The watchdog's instants for the published decision ``p``, when it expects a next
        window: ``(that window, when its decision falls due or None while it is not complete,
        when p goes stale)``, monotonic seconds."""
        if p.reason not in _EXPECTS_NEXT_WINDOW:
            return None
        nxt = p.seq + self.hop
        due = None
        if self._pushed_end > nxt:
            entry = self._ring[nxt % _RING]
            due = entry[1] + self.deadline if entry is not None and entry[0] == nxt else 0.0
        return (nxt, due, p.at + self._stale)

    def _next_watchdog(self) -> Optional[tuple]:
        """When :meth:`current` turns to WATCHDOG if nothing new comes (no decision, no push):
        ``(seq of the overdue window, monotonic time)``; None while the state is local,
        disengaged for dropped samples, or expects no next window."""
        p = self._published
        if p.reason.is_local or self._dropped_end > p.seq + 1:
            return None
        watch = self._watch(p)
        if watch is None:
            return None
        nxt, due, stale = watch
        return (nxt, stale if due is None else min(due, stale))

    # -- everyone else's side ------------------------------------------------------------------

    def next_decision(self, timeout: Optional[float] = None) -> Optional[Decision]:
        """The next decision (server or local), or None on timeout or once the client stopped.
        Decisions are kept up to ``decision_buffer``; past that the oldest are lost."""
        try:
            d = self._events.get(timeout=timeout)
        except queue.Empty:
            return None
        if d is _CLOSED:
            self._events.put(_CLOSED)  # keep telling later readers
            return None
        return d

    def decisions(self, timeout: Optional[float] = None) -> Iterator[Decision]:
        """Every decision until the client stops (or none came within ``timeout`` seconds)."""
        while True:
            d = self.next_decision(timeout)
            if d is None:
                return
            yield d

    def wait_ready(self, timeout: Optional[float] = None) -> None:
        """Waits until a stream is open. Raises :class:`StreamRefused` (permanent refusal),
        :class:`GaveUp`, :class:`ClientClosed`, or ``TimeoutError``."""
        if not self._ready.wait(timeout):
            raise TimeoutError(f"no stream open within {timeout} s")
        if self._error is not None:
            raise self._error

    @property
    def error(self) -> Optional[ClientError]:
        """Why the client stopped, once it has."""
        return self._error

    @property
    def server(self) -> Optional[str]:
        """The server of the open stream; None while connecting, failing over or stopped."""
        return self._current

    def route(self) -> Route:
        """The server of the open stream, the servers used in order, the fail-over count."""
        return Route(self._current, tuple(self._used), self._failovers)

    @property
    def connected(self) -> bool:
        return self._ready.is_set() and self._error is None and not self._stopped

    def stats(self) -> Stats:
        s = self._stats
        return Stats(**vars(s))

    def close(self, timeout: float = 5.0) -> None:
        """Stops the stream and the thread; ``current()`` then reports ``CLOSED``."""
        self._closing.set()
        if self._thread.is_alive():
            self._thread.join(timeout)
        if not self._stopped:
            self._finish(ClientClosed("the client is closed"))

    # -- the background thread -----------------------------------------------------------------

    def _publish(self, assist, torque_scale, reason, seq):
        self._published = _Published(assist, torque_scale, reason, seq, time.monotonic())

    def _emit(self, d: Decision) -> None:
        while True:
            try:
                self._events.put_nowait(d)
                return
            except queue.Full:
                try:
                    self._events.get_nowait()
                    self._stats.lagged_decisions += 1
                except queue.Empty:
                    pass

    def _local(self, reason: Reason, detail: str, seq: Optional[int] = None) -> None:
        seq = self._last_seq if seq is None else seq
        if reason is not Reason.WATCHDOG:
            self._publish(False, 0.0, reason, seq)
        self._emit(
            Decision(seq, False, 0.0, reason, detail, None, None, None, float("nan"), "", 0, 0.0,
                     time.monotonic(), self._streams, server=self.target)
        )

    def _finish(self, error: ClientError) -> None:
        self._error = error
        self._stopped = True
        self._local(Reason.REFUSED if isinstance(error, StreamRefused) else Reason.CLOSED, str(error))
        self._ready.set()
        self._emit(_CLOSED)

    def _run(self) -> None:
        # Consecutive failed attempts (any box) and failed rounds (every box failed in a row).
        failures = 0
        rounds = 0
        # The attempt order, the next position in it, this round's failures (a lost stream
        # counts as its box's failure).
        home_first = list(self.order)
        plan = list(home_first)
        pos = 0
        failed = 0
        n = len(plan)
        error: ClientError = ClientClosed("the client is closed")
        try:
            while not self._closing.is_set():
                self._discard()
                self.target = plan[pos % n]
                server = self.target
                self._stats.connect_attempts += 1
                try:
                    call, channel, conn = self._open(server)
                except _Permanent as e:
                    error = StreamRefused(e.code, e.details, self.model, self.version)
                    log.error("%s: %s (%s); not retrying", self.device_id, error, server)
                    break
                except _Transient as e:
                    failures += 1
                    failed += 1
                    pos += 1
                    why = str(e)
                else:
                    decided = self._stats.decisions
                    self._streams += 1
                    self._stats.streams_opened += 1
                    self._opened_on(server)
                    log.info("%s: gate stream %d open on %s", self.device_id, self._streams, server)
                    self._local(
                        Reason.CONNECTING,
                        f"stream {self._streams} open on {server}; waiting for its first decision",
                    )
                    self._ready.set()
                    try:
                        why = self._stream(call, conn)
                    finally:
                        self._current = None
                        conn.stop.set()
                        call.cancel()
                        channel.close()
                    if why is None:
                        break
                    # A stream that decided something resets the backoff; one lost before its
                    # first decision counts as a failed attempt.
                    if self._stats.decisions > decided:
                        failures = 0
                        rounds = 0
                    else:
                        failures += 1
                    # Next: the first other box of the order; the lost one last.
                    plan = [home_first[i] for i in
                            fleet.after_loss(range(n), home_first.index(server))]
                    pos = 0
                    failed = 1
                limit = self.backoff.max_retries
                if limit is not None and failures > limit:
                    error = GaveUp(f"gave up after {failures} failed connection attempts; last error: {why}")
                    break
                delay = 0.0
                if failed >= n:
                    failed = 0
                    rounds += 1
                    delay = self.backoff.delay(max(rounds - 1, 0), self._rng)
                nxt = plan[pos % n]
                log.warning("%s: gate stream on %s down (%s); next %s in %.3f s",
                            self.device_id, server, why, nxt, delay)
                if nxt == server:
                    self._local(Reason.DISCONNECTED, f"{server}: {why}; reconnecting in {delay:.3f} s")
                else:
                    self._local(Reason.DISCONNECTED,
                                f"{server}: {why}; failing over to {nxt} in {delay:.3f} s")
                end = time.monotonic() + delay
                while delay > 0 and not self._closing.wait(min(0.01, max(0.0, end - time.monotonic()))):
                    self._discard()
                    if time.monotonic() >= end:
                        break
        except Exception as e:  # a bug must still leave the gate disengaged
            log.exception("%s: client thread failed", self.device_id)
            error = ClientClosed(f"client thread failed: {e!r}")
        self._finish(error)

    def _opened_on(self, server: str) -> None:
        if self._used and self._used[-1] != server:
            self._failovers += 1
            self._stats.failovers += 1
        if not self._used or self._used[-1] != server:
            self._used.append(server)
        self._current = server

    def _discard(self) -> None:
        """Drops what was pushed while no stream was open."""
        while True:
            try:
                _, vals = self._queue.get_nowait()
            except queue.Empty:
                return
            self._stats.discarded_samples += len(vals) // self._c

    def _open(self, target: str):
        options = [
            ("grpc.keepalive_time_ms", 10_000),
            ("grpc.keepalive_timeout_ms", 5_000),
        ]
        if self.tls is None:
            channel = grpc.insecure_channel(target, options=options)
        else:
            if self.tls.server_name:
                options.append(("grpc.ssl_target_name_override", self.tls.server_name))
            channel = grpc.secure_channel(target, self.tls.credentials(), options=options)
        try:
            self._wait_connected(channel, target)
            conn = _Conn(quiet_since=time.monotonic())
            call = pb_grpc.GateStub(channel).Stream(self._requests(conn), metadata=self._metadata)
            # Headers (accepted) or the status (refused) arrive in one round trip.
            waiter = threading.Thread(target=call.initial_metadata, daemon=True)
            waiter.start()
            waiter.join(self.connect_timeout)
            if waiter.is_alive():
                call.cancel()
                raise _Transient(f"the server did not accept the stream within {self.connect_timeout} s")
            if call.done():
                code = call.code()
                if code in PERMANENT_CODES:
                    raise _Permanent(code, call.details() or "")
                raise _Transient(f"open failed ({code.name}): {call.details()}")
            return call, channel, conn
        except BaseException:
            channel.close()
            raise

    def _wait_connected(self, channel, target: str) -> None:
        """READY within the connect timeout; a failed connection fails the attempt at once (our
        backoff, not gRPC's, spaces the retries)."""
        states: "queue.Queue" = queue.Queue()
        channel.subscribe(states.put, try_to_connect=True)
        try:
            end = time.monotonic() + self.connect_timeout
            while True:
                left = end - time.monotonic()
                if left <= 0:
                    raise _Transient(f"cannot connect to {target} within {self.connect_timeout} s")
                try:
                    s = states.get(timeout=min(left, 0.05))
                except queue.Empty:
                    if self._closing.is_set():
                        raise _Transient("closing")
                    continue
                if s is grpc.ChannelConnectivity.READY:
                    return
                if s in (grpc.ChannelConnectivity.TRANSIENT_FAILURE, grpc.ChannelConnectivity.SHUTDOWN):
                    raise _Transient(f"cannot connect to {target} ({s.name.lower()})")
        finally:
            channel.unsubscribe(states.put)

    def _requests(self, conn: _Conn):
        yield pb.StreamRequest(
            open=pb.Open(
                device_id=self.device_id,
                model=self.model,
                version=self.version,
                channels=self.channels,
                sample_rate_hz=self.sample_rate_hz,
                hop=self.hop,
                profile=self.profile,
            )
        )
        c = self._c
        max_values = self.max_frame_samples * c
        q = self._queue
        while not conn.stop.is_set():
            try:
                seq, vals = q.get(timeout=0.02)
            except queue.Empty:
                continue
            # Coalesce what has queued up (consecutive samples) into few messages.
            while len(vals) < max_values:
                try:
                    nseq, nvals = q.get_nowait()
                except queue.Empty:
                    break
                if nseq == seq + len(vals) // c:
                    vals = vals + nvals
                else:
                    yield self._frames(conn, seq, vals)
                    seq, vals = nseq, nvals
            yield self._frames(conn, seq, vals)

    def _frames(self, conn: _Conn, seq: int, vals: list):
        self._stats.sent_samples += len(vals) // self._c
        if not conn.sent_since_decision:
            conn.sent_since_decision = True
            conn.quiet_since = max(conn.quiet_since, time.monotonic() - 0.02)
        return pb.StreamRequest(frames=pb.Frames(seq=seq, samples=vals))

    def _stream(self, call, conn: _Conn) -> Optional[str]:
        """Runs an open stream; returns why it was lost, or None when closing."""
        stream = self._streams
        server = self.target

        def read():
            try:
                for d in call:
                    self._on_decision(d, stream, conn, server)
                conn.end = "the server ended the stream"
            except grpc.RpcError as e:
                conn.end = f"stream failed ({e.code().name}): {e.details()}"
            except Exception as e:  # noqa: BLE001 - reported as a lost stream
                conn.end = f"stream failed: {e!r}"
            finally:
                conn.ended.set()

        reader = threading.Thread(target=read, name=f"exogate-reader-{self.device_id}", daemon=True)
        reader.start()
        # Wake when the watchdog's next window falls due (or after `longest`, for the silence
        # check and a close), not on a fixed tick: a healthy stream pushes the instant on with
        # every decision, so the thread wakes about once a decision, not four times a deadline.
        longest = 0.02
        tripped_for = None
        while True:
            wait = longest
            nw = self._next_watchdog()
            if nw is not None and nw[0] != tripped_for:
                # `current` compares strictly: just past the instant.
                wait = min(longest, max(nw[1] - time.monotonic(), 0.0) + 0.0002)
            if conn.ended.wait(wait):
                return conn.end
            if self._closing.is_set():
                return None
            st = self.current()
            if st.reason is Reason.WATCHDOG and tripped_for != st.seq:
                tripped_for = st.seq
                self._stats.watchdog_trips += 1
                log.warning("%s: watchdog: decision overdue, disengaged", self.device_id)
                self._local(
                    Reason.WATCHDOG,
                    f"no decision for the window ending at sample {st.seq} within {self.deadline} s",
                    seq=st.seq,
                )
            if conn.sent_since_decision and time.monotonic() - conn.quiet_since > self.silence_timeout:
                return f"no decision for {self.silence_timeout} s while sending samples"

    def _on_decision(self, d, stream: int, conn: _Conn, server: str) -> None:
        now = time.monotonic()
        reason = _FROM_PB.get(d.reason, Reason.UNSPECIFIED)
        torque = d.torque_scale if d.assist else 0.0
        command = TorqueCommand.from_pb(d.command) if d.HasField("command") else None
        self._last_seq = d.seq
        self._published = _Published(d.assist, torque, reason, d.seq, now, command,
                                     (0.0, 0.0) if command is None else command.torque_nm)
        self._stats.decisions += 1
        conn.quiet_since = now
        conn.sent_since_decision = False
        self._emit(
            Decision(
                seq=d.seq,
                assist=d.assist,
                torque_scale=torque,
                reason=reason,
                detail=d.detail,
                score=d.score if d.HasField("score") else None,
                filtered_score=d.filtered_score if d.HasField("filtered_score") else None,
                p_ood=d.p_ood if d.HasField("p_ood") else None,
                threshold=d.threshold,
                model=d.model,
                version=d.version,
                server_latency_s=d.server_latency_us / 1e6,
                received_at=now,
                stream=stream,
                server=server,
                group=d.group,
                command=command,
                shadows=tuple(
                    ShadowResult(
                        model=x.model,
                        version=x.version,
                        seq=x.seq,
                        score=x.score if x.HasField("score") else None,
                        filtered_score=x.filtered_score if x.HasField("filtered_score") else None,
                        p_ood=x.p_ood if x.HasField("p_ood") else None,
                        threshold=x.threshold,
                        would_assist=x.would_assist,
                        reason=_FROM_PB.get(x.reason, Reason.UNSPECIFIED),
                        latency_s=x.latency_us / 1e6,
                        agrees_with_primary=x.agrees_with_primary,
                    )
                    for x in d.shadows
                ),
            )
        )


def _flatten(samples) -> list:
    if hasattr(samples, "tolist"):  # numpy
        samples = samples.tolist()
    samples = list(samples)
    if samples and isinstance(samples[0], (list, tuple)):
        return [float(v) for row in samples for v in row]
    return [float(v) for v in samples]
