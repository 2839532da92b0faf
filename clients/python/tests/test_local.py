"""Client behaviour that needs no model: the watchdog against a scripted in-process server that
stops answering, the push path with a full queue, backoff, the torque command's safety rule."""

import math
import random
import threading
import time
from concurrent import futures

import grpc

from conftest import MODEL, RATE, Pusher, eventually, next_matching, synthetic_sample
from exogate_client import CHANNELS, PERMANENT_CODES, Backoff, ClientClosed, GateClient, Reason
from exogate_client.client import _Conn
from exogate_client._pb.exogate.v1 import gate_pb2 as pb
from exogate_client._pb.exogate.v1 import gate_pb2_grpc as pb_grpc

LONG = 60.0


class Scripted(pb_grpc.GateServicer):
    """Answers every hop-th sample with an assisting decision; the first stream goes silent
    (open, reading, answering nothing) from sample ``silent_from`` on."""

    def __init__(self, silent_from):
        self.silent_from = silent_from
        self.streams = 0
        self.lock = threading.Lock()

    def Stream(self, request_iterator, context):
        first = next(request_iterator)
        open_ = first.open
        context.send_initial_metadata(())  # accepted (as the real server does on a valid open)
        with self.lock:
            self.streams += 1
            stream = self.streams
        limit = self.silent_from if stream == 1 else float("inf")
        hop, c = max(open_.hop, 1), len(open_.channels)
        for req in request_iterator:
            if req.WhichOneof("msg") != "frames":
                continue
            f = req.frames
            for s in range(f.seq, f.seq + len(f.samples) // c):
                if (s + 1) % hop == 0 and s < limit:
                    yield pb.Decision(seq=s, device_id=open_.device_id, model=open_.model, version=1,
                                      assist=True, torque_scale=1.0, reason=pb.REASON_IN_DISTRIBUTION)


def test_watchdog_disengages_a_silent_stream_within_its_deadline_and_reconnects():
    gate = Scripted(silent_from=100)
    srv = grpc.server(futures.ThreadPoolExecutor(max_workers=8))
    pb_grpc.add_GateServicer_to_server(gate, srv)
    port = srv.add_insecure_port("127.0.0.1:0")
    srv.start()
    client = GateClient(f"127.0.0.1:{port}", "exo-py", MODEL, CHANNELS, RATE, hop=5, deadline=0.1,
                        silence_timeout=3.0, backoff=Backoff(0.05, 0.4, jitter=False)).start()
    client.wait_ready(LONG)  # open before the first sample: the server sees samples 0..100
    pusher = Pusher(client)
    try:
        last = next_matching(client, LONG, "the last decision before the silence",
                             lambda d: not d.reason.is_local and d.seq == 99)
        assert last.assist
        first_off = None
        end = time.monotonic() + 5
        while time.monotonic() < end:
            st = client.current()
            if not st.assist:
                first_off = (st, time.monotonic() - last.received_at)
                break
            time.sleep(0.0005)
        assert first_off is not None, "the watchdog disengages"
        st, after = first_off
        assert st.reason is Reason.WATCHDOG and st.seq == 104 and st.torque_scale == 0.0, st
        # Due ~29 ms (next window) + 100 ms (deadline) after the last decision.
        assert after < 1.5, after  # slack for a loaded machine; silence timeout is 3 s
        print(f"watchdog: disengaged {after * 1000:.1f} ms after the last decision (due ~129 ms)")
        trip = next_matching(client, LONG, "watchdog event", lambda d: d.reason is Reason.WATCHDOG)
        assert not trip.assist and "104" in trip.detail
        back = next_matching(client, LONG, "assisting decision on stream 2",
                             lambda d: not d.reason.is_local and d.stream == 2)
        assert back.assist
        assert gate.streams == 2
        st = client.stats()
        assert st.watchdog_trips >= 1 and st.streams_opened == 2, st
    finally:
        pusher.stop()
        client.close()
        srv.stop(0)


def test_push_never_blocks_when_the_queue_is_full():
    # Never started: nothing drains the queue.
    client = GateClient("127.0.0.1:9", "exo-q", MODEL, CHANNELS, RATE, queue_capacity=8)
    sample = synthetic_sample(0)
    slowest = 0.0
    results = []
    t0 = time.perf_counter()
    for seq in range(10_000):
        t = time.perf_counter()
        results.append(client.push_samples(seq, sample))
        st = client.current()
        slowest = max(slowest, time.perf_counter() - t)
        assert not st.assist
    total = time.perf_counter() - t0
    assert all(results[:8]) and not any(results[8:])
    s = client.stats()
    assert s.pushed_samples == 8 and s.dropped_samples == 10_000 - 8
    assert slowest < 0.5, slowest  # a push that waited would hang, not take 0.5 s
    print(f"10k push+current: total {total * 1000:.1f} ms, slowest {slowest * 1e6:.0f} us")
    try:
        client.push_samples(0, sample[:5])
        raise AssertionError("a ragged sample is refused")
    except ValueError:
        pass
    client.close()
    assert client.current().reason is Reason.CLOSED


def test_backoff_is_bounded_and_deterministic_without_jitter():
    b = Backoff(initial=0.01, max=0.1, jitter=False)
    assert [round(b.delay(a), 6) for a in range(7)] == [0.01, 0.02, 0.04, 0.08, 0.1, 0.1, 0.1]
    j = Backoff(initial=0.01, max=0.1)
    rng = random.Random(1)
    for a in range(20):
        full = b.delay(a)
        assert full / 2 <= j.delay(a, rng) <= full


def test_open_errors_are_permanent_transport_errors_are_not():
    for c in (grpc.StatusCode.NOT_FOUND, grpc.StatusCode.FAILED_PRECONDITION, grpc.StatusCode.INVALID_ARGUMENT):
        assert c in PERMANENT_CODES
    for c in (grpc.StatusCode.UNAVAILABLE, grpc.StatusCode.DEADLINE_EXCEEDED, grpc.StatusCode.RESOURCE_EXHAUSTED,
              grpc.StatusCode.UNKNOWN, grpc.StatusCode.INTERNAL):
        assert c not in PERMANENT_CODES


def test_a_connection_refused_is_retried_with_backoff():
    client = GateClient("127.0.0.1:9", "exo-r", MODEL, CHANNELS, RATE, connect_timeout=1.0,
                        backoff=Backoff(0.01, 0.05, jitter=False, max_retries=3)).start()
    eventually(LONG, "gave up", lambda: client.error is not None)
    assert client.stats().connect_attempts == 4
    assert "gave up after 4" in str(client.error)
    assert client.current().reason is Reason.CLOSED


# -- the torque command: driven through the client's decision path, no network -----------------


def _command(valid_until, left=12.5, right=7.25, limit=pb.TORQUE_LIMIT_NONE, **kw):
    return pb.TorqueCommand(
        valid_until_seq=valid_until,
        left=pb.LegCommand(phase=0.25, phase_spread=0.01, stride_hz=0.9, profile_torque_nm=20.0,
                           torque_nm=left, limit=limit),
        right=pb.LegCommand(profile_torque_nm=3.0, torque_nm=right, limit=pb.TORQUE_LIMIT_NO_PHASE),
        profile="ankle-walk", profile_version=2, blend=1.0, **kw,
    )


def _decision(seq, assist=True, command=None, reason=pb.REASON_IN_DISTRIBUTION):
    d = pb.Decision(seq=seq, device_id="exo-t", model=MODEL, version=1, assist=assist,
                    torque_scale=1.0 if assist else 0.0, reason=reason)
    if command is not None:
        d.command.CopyFrom(command)
    return d


def _client(**kw):
    """Never started; a long deadline keeps the watchdog out of the way unless asked for."""
    kw.setdefault("deadline", LONG)
    return GateClient("127.0.0.1:9", "exo-t", MODEL, CHANNELS, RATE, hop=5, profile="ankle-walk", **kw)


def _push(client, upto):
    """Pushes samples 0..upto (inclusive) as one message."""
    sample = synthetic_sample(0)
    assert client.push_samples(0, [sample] * (upto + 1))


def _decide(client, d):
    client._on_decision(d, 1, _Conn(), client.target)


def test_profile_reaches_the_open_message():
    client = _client()
    first = next(client._requests(_Conn()))
    assert first.WhichOneof("msg") == "open"
    assert first.open.profile == "ankle-walk" and first.open.model == MODEL and first.open.hop == 5
    plain = GateClient("127.0.0.1:9", "exo-t", MODEL, CHANNELS, RATE)
    assert plain.profile == "" and next(plain._requests(_Conn())).open.profile == ""
    try:
        GateClient("127.0.0.1:9", "exo-t", MODEL, CHANNELS, RATE, profile=None)
        raise AssertionError("a profile that is not a str is refused")
    except ValueError:
        pass


def test_decision_carries_the_command_and_local_decisions_none():
    client = _client()
    client._local(Reason.CONNECTING, "test")
    assert client.next_decision(0).command is None
    _push(client, 4)
    _decide(client, _decision(4, command=_command(9, fading_from_version=1)))
    d = client.next_decision(0)
    c = d.command
    assert c is not None and c.valid_until_seq == 9 and c.profile == "ankle-walk"
    assert c.profile_version == 2 and c.fading_from_version == 1 and c.blend == 1.0
    assert (c.left.phase, c.left.phase_spread, c.left.stride_hz) == (0.25, 0.01, 0.9)
    assert c.left.torque_nm == 12.5 and c.left.profile_torque_nm == 20.0 and c.left.limit == "none"
    assert (c.right.phase, c.right.phase_spread, c.right.stride_hz) == (None, None, None)
    assert c.right.limit == "no_phase"
    _decide(client, _decision(9, command=_command(14, limit=pb.TORQUE_LIMIT_RISE_RATE)))
    c = client.next_decision(0).command
    assert c.fading_from_version is None and c.left.limit == "rise_rate"
    _decide(client, _decision(14))
    assert client.next_decision(0).command is None


def test_torque_is_the_commands_while_valid_and_zero_once_a_sample_passes_it():
    client = _client()
    assert client.current().torque_nm == (0.0, 0.0)
    _push(client, 4)
    _decide(client, _decision(4, command=_command(9)))
    st = client.current()
    assert st.assist and st.torque_nm == (12.5, 7.25) and st.torque_reason == "assist", st
    assert st.command.valid_until_seq == 9
    client.push_samples(5, [synthetic_sample(5)] * 5)  # up to 9: valid_until_seq itself holds
    st = client.current()
    assert st.torque_nm == (12.5, 7.25) and st.torque_reason == "assist", st
    client.push_samples(10, synthetic_sample(10))  # past it, no newer decision
    st = client.current()
    assert st.torque_nm == (0.0, 0.0) and st.torque_reason == "expired", st
    _decide(client, _decision(9, command=_command(14, left=3.0, right=4.0)))
    st = client.current()
    assert st.torque_nm == (3.0, 4.0) and st.torque_reason == "assist", st


def test_torque_is_zero_when_the_decision_disengages_or_has_no_command():
    client = _client()
    _push(client, 4)
    # A server that breaks the rule (torque with assist = false) still gives 0.
    _decide(client, _decision(4, assist=False, command=_command(9),
                              reason=pb.REASON_OUT_OF_DISTRIBUTION))
    st = client.current()
    assert not st.assist and st.torque_nm == (0.0, 0.0) and st.torque_reason == "disengaged", st
    _decide(client, _decision(4))
    st = client.current()
    assert st.assist and st.torque_nm == (0.0, 0.0) and st.torque_reason == "no_command", st


def test_torque_is_zero_after_the_stream_ends_and_on_local_decisions():
    client = _client()
    _push(client, 4)
    _decide(client, _decision(4, command=_command(100)))
    assert client.current().torque_nm == (12.5, 7.25)
    # What the client thread does when the stream is lost or ends.
    client._local(Reason.DISCONNECTED, "the server ended the stream")
    st = client.current()
    assert st.reason is Reason.DISCONNECTED and st.torque_nm == (0.0, 0.0)
    assert st.torque_reason == "disengaged" and st.command is None, st
    _decide(client, _decision(4, command=_command(100)))
    assert client.current().torque_nm == (12.5, 7.25)
    # The server's last word before it ends a stream.
    _decide(client, _decision(4, assist=False, command=_command(100), reason=pb.REASON_DRAINING))
    assert client.current().torque_nm == (0.0, 0.0)
    _decide(client, _decision(4, command=_command(100)))
    client._finish(ClientClosed("closed"))
    st = client.current()
    assert st.reason is Reason.CLOSED and st.torque_nm == (0.0, 0.0), st


def test_torque_is_zero_when_the_watchdog_trips_or_samples_are_dropped():
    client = _client(deadline=0.05)
    _push(client, 9)  # the next window (ending at 9) is complete: its decision is due in 50 ms
    _decide(client, _decision(4, command=_command(100)))
    eventually(LONG, "watchdog", lambda: client.current().reason is Reason.WATCHDOG)
    st = client.current()
    assert not st.assist and st.torque_nm == (0.0, 0.0) and st.torque_reason == "disengaged", st

    full = _client(queue_capacity=1)
    _push(full, 4)
    _decide(full, _decision(4, command=_command(100)))
    assert full.current().torque_nm == (12.5, 7.25)
    assert not full.push_samples(5, synthetic_sample(5))  # dropped
    st = full.current()
    assert st.reason is Reason.QUEUE_FULL and st.torque_nm == (0.0, 0.0), st


def test_non_finite_or_negative_torque_from_the_wire_is_zero():
    client = _client()
    _push(client, 4)
    for left, right in ((math.nan, 5.0), (-3.0, math.inf), (-math.inf, -0.0)):
        _decide(client, _decision(4, command=_command(100, left=left, right=right)))
        st = client.current()
        assert st.torque_reason == "assist", st
        for got, wire in zip(st.torque_nm, (left, right)):
            want = wire if math.isfinite(wire) and wire > 0 else 0.0
            assert got == want and not math.isnan(got) and got >= 0.0 and math.copysign(1, got) == 1, st


class Controlled(pb_grpc.GateServicer):
    """Records the open; answers every 5th sample with an assisting decision and a command."""

    def __init__(self):
        self.opens = []

    def Stream(self, request_iterator, context):
        first = next(request_iterator)
        self.opens.append(first.open)
        context.send_initial_metadata(())
        c = len(first.open.channels)
        for req in request_iterator:
            f = req.frames
            for s in range(f.seq, f.seq + len(f.samples) // c):
                if (s + 1) % 5 == 0:
                    yield _decision(s, command=_command(s + 5))


def test_profile_and_command_over_an_in_process_stream():
    gate = Controlled()
    srv = grpc.server(futures.ThreadPoolExecutor(max_workers=4))
    pb_grpc.add_GateServicer_to_server(gate, srv)
    port = srv.add_insecure_port("127.0.0.1:0")
    srv.start()
    client = GateClient(f"127.0.0.1:{port}", "exo-t", MODEL, CHANNELS, RATE, hop=5,
                        profile="ankle-walk@2", deadline=LONG).start()
    try:
        client.wait_ready(LONG)
        client.push_samples(0, [synthetic_sample(0)] * 5)
        d = next_matching(client, LONG, "a command", lambda d: not d.reason.is_local)
        assert d.command is not None and d.command.valid_until_seq == 9
        assert gate.opens[0].profile == "ankle-walk@2"
        eventually(LONG, "the state has it", lambda: client.current().torque_reason == "assist")
        assert client.current().torque_nm == (12.5, 7.25)
    finally:
        client.close()
        srv.stop(0)
    assert client.current().torque_nm == (0.0, 0.0)
