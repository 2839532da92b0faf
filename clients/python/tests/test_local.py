"""Client behaviour that needs no model: the watchdog against a scripted in-process server that
stops answering, the push path with a full queue, backoff."""

import random
import threading
import time
from concurrent import futures

import grpc

from conftest import MODEL, RATE, Pusher, eventually, next_matching, synthetic_sample
from exogate_client import CHANNELS, PERMANENT_CODES, Backoff, GateClient, Reason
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
