"""The Python client against the real server (a child process on 127.0.0.1)."""

import time

import grpc
import pytest

from conftest import MODEL, RATE, Pusher, Server, eventually, next_matching, synthetic_sample
from exogate_client import CHANNELS, Backoff, ClientClosed, GateClient, Reason, StreamRefused

LONG = 60.0


def make_client(addr, hop=35, **kw):
    kw.setdefault("deadline", 2.0)  # a loaded test machine; the watchdog test sets its own
    kw.setdefault("silence_timeout", 20.0)
    kw.setdefault("connect_timeout", 5.0)
    kw.setdefault("backoff", Backoff(initial=0.05, max=0.4, jitter=False))
    return GateClient(addr, "exo-py", MODEL, CHANNELS, RATE, hop=hop, **kw)


def test_decisions_arrive(server):
    with make_client(server.addr) as client:
        client.wait_ready(LONG)
        pusher = Pusher(client)
        seqs = []
        while len(seqs) < 4:
            d = next_matching(client, LONG, "server decision", lambda d: not d.reason.is_local)
            assert d.model == MODEL and d.version >= 1 and d.stream == 1
            assert 0.0 <= d.torque_scale <= 1.0
            assert d.assist or d.torque_scale == 0.0
            seqs.append(d.seq)
            now = client.current()
            assert not now.reason.is_local or now.seq > d.seq, now
        pusher.stop()
        assert seqs[0] >= 34, seqs
        assert all(b - a == 35 for a, b in zip(seqs, seqs[1:])), seqs
        st = client.stats()
        assert st.streams_opened == 1 and st.connect_attempts == 1 and st.dropped_samples == 0, st
    assert client.current().reason is Reason.CLOSED


def test_watchdog_disengages_when_the_server_dies_and_recovers_on_restart(exogate_bin):
    server = Server(exogate_bin)
    port = server.port
    client = make_client(server.addr, deadline=0.5).start()
    pusher = Pusher(client, limit=300)
    try:
        before = next_matching(client, LONG, "server decision on stream 1", lambda d: not d.reason.is_local)
        assert before.stream == 1
        # Kill mid-stream: no draining decision, the connection just drops.
        t0 = time.monotonic()
        server.kill()
        eventually(LONG, "disengaged", lambda: not client.current().assist
                   and client.current().reason in (Reason.DISCONNECTED, Reason.WATCHDOG))
        lost = next_matching(client, LONG, "disconnected", lambda d: d.reason is Reason.DISCONNECTED)
        assert not lost.assist and lost.torque_scale == 0.0
        print(f"disconnection noticed {lost.received_at - t0:.3f} s after the kill")
        eventually(LONG, "a failed reconnection attempt", lambda: client.stats().connect_attempts >= 2)
        assert client.current().reason is Reason.DISCONNECTED
        assert not client.current().assist

        server = Server(exogate_bin, port)
        after = next_matching(client, LONG, "server decision on stream 2", lambda d: not d.reason.is_local)
        assert after.stream == 2
        assert after.seq > before.seq, "sequence numbers continue"
        st = client.stats()
        assert st.streams_opened == 2 and st.discarded_samples > 0, st
    finally:
        pusher.stop()
        client.close()
        server.stop()


def test_unknown_model_fails_clearly_and_is_not_retried(server):
    client = GateClient(server.addr, "exo-py", "no-such-model", CHANNELS, RATE, hop=35).start()
    with pytest.raises(StreamRefused) as e:
        client.wait_ready(LONG)
    assert e.value.code is grpc.StatusCode.NOT_FOUND
    assert "no-such-model" in str(e.value) and "NOT_FOUND" in str(e.value)
    time.sleep(0.5)
    assert client.stats().connect_attempts == 1, "not retried"
    st = client.current()
    assert not st.assist and st.reason is Reason.REFUSED
    assert isinstance(client.error, StreamRefused)
    with pytest.raises(ClientClosed):
        client.push_samples(0, synthetic_sample(0))

    # A channel layout the model does not take: FAILED_PRECONDITION, also permanent.
    swapped = [CHANNELS[1], CHANNELS[0]] + CHANNELS[2:]
    client = GateClient(server.addr, "exo-py", MODEL, swapped, RATE, hop=35).start()
    with pytest.raises(StreamRefused) as e:
        client.wait_ready(LONG)
    assert e.value.code is grpc.StatusCode.FAILED_PRECONDITION and "l_accel_y" in e.value.details
    assert client.stats().connect_attempts == 1
