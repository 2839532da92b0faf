"""Several servers: the rendezvous hash agrees with the Rust client's (the committed fixture both
suites check), and a device whose home box is SIGKILLed mid-stream fails over to the next box of
its order, disengaged through the gap, onto a fresh stream that the new box warms up."""

import json
import pathlib
import threading
import time

import pytest

from conftest import MODEL, RATE, Pusher, Server, next_matching
from exogate_client import CHANNELS, Backoff, GateClient, Reason, Route, fleet

LONG = 60.0
FIXTURE = pathlib.Path(__file__).resolve().parents[2] / "exogate-client" / "tests" / "data" / "rendezvous.json"
# From losing a box to the next box's first decision: the failover is immediate; the rest is the
# new box filling a whole window (1 s of samples) on a loaded machine.
FAILOVER_BOUND = 10.0


def test_the_orders_are_the_fixtures_the_rust_client_checks():
    f = json.loads(FIXTURE.read_text())
    assert str(fleet.rendezvous_weight("exo-7", "127.0.0.1:50051")) == f["weights"]["exo-7 @ 127.0.0.1:50051"]
    checked = 0
    for case in f["cases"]:
        eps = case["endpoints"]
        bare = [fleet.endpoint_key(e) for e in eps]  # this client's host:port form
        rev = list(reversed(eps))
        for device, want in case["orders"].items():
            assert fleet.rendezvous_order(device, eps) == want, device
            assert fleet.rendezvous_order(device, bare) == want, device
            assert [len(eps) - 1 - i for i in fleet.rendezvous_order(device, rev)] == want, device
            assert fleet.home_index(device, eps) == want[0]
            if device.strip():
                c = GateClient(bare, device, MODEL, CHANNELS, RATE)
                assert c.order == [bare[i] for i in want]
                assert c.target == bare[want[0]]
            checked += 1
    assert checked >= 60


def test_fnv1a_vectors_keys_and_spread():
    assert fleet._fnv1a64(b"") == 0xCBF29CE484222325
    assert fleet._fnv1a64(b"a") == 0xAF63DC4C8601EC8C
    assert fleet._fnv1a64(b"foobar") == 0x85944171F73967E8
    for e in ("http://Box-0:50051/", "https://box-0:50051", " box-0:50051 "):
        assert fleet.endpoint_key(e) == "box-0:50051"
    boxes = [f"exogate-{i}.exogate-headless:50051" for i in range(4)]
    homes = [0] * 4
    for d in range(4000):
        homes[fleet.home_index(f"exo-{d:04}", boxes)] += 1
    assert all(850 <= h <= 1150 for h in homes), homes
    # Removing a box moves only its devices.
    three = boxes[:2] + boxes[3:]
    for d in range(1000):
        before = boxes[fleet.home_index(f"exo-{d}", boxes)]
        after = three[fleet.home_index(f"exo-{d}", three)]
        assert before == boxes[2] or after == before
    with pytest.raises(ValueError):
        GateClient(["a:1", "A:1/"], "exo", MODEL, CHANNELS, RATE)
    with pytest.raises(ValueError):
        GateClient([], "exo", MODEL, CHANNELS, RATE)


def _homed_at(targets, want):
    i = 0
    while fleet.home_index(f"exo-py-failover-{i}", targets) != want:
        i += 1
    return f"exo-py-failover-{i}"


def test_a_killed_home_box_fails_the_device_over_disengaged_onto_a_fresh_warm_up(exogate_bin):
    servers = [Server(exogate_bin), Server(exogate_bin)]
    targets = [s.addr for s in servers]
    device = _homed_at(targets, 1)
    home, other = targets[1], targets[0]
    client = GateClient(targets, device, MODEL, CHANNELS, RATE, hop=35, deadline=0.8,
                        silence_timeout=20.0, connect_timeout=5.0,
                        backoff=Backoff(initial=0.05, max=0.4, jitter=False)).start()
    assert client.order == [home, other]
    seen = []
    stop = threading.Event()

    def monitor():  # the control loop's view, every millisecond
        while not stop.is_set():
            st = client.current()
            if st.assist:
                seen.append((time.monotonic(), st))
            time.sleep(0.001)

    threading.Thread(target=monitor, daemon=True).start()
    pusher = Pusher(client, limit=300)
    try:
        first = next_matching(client, LONG, "a decision from the home box", lambda d: not d.reason.is_local)
        assert first.server == home and client.server == home
        t_kill = time.monotonic()
        servers[1].kill()
        lost = next_matching(client, LONG, "disconnected", lambda d: d.reason is Reason.DISCONNECTED)
        assert lost.server == home and not lost.assist
        assert f"failing over to {other}" in lost.detail, lost.detail
        after = []
        while len(after) < 4:
            d = next_matching(client, LONG, "decisions from the next box", lambda d: not d.reason.is_local)
            if d.server == other:
                after.append(d)
        gap = after[0].received_at - t_kill
        assert gap < FAILOVER_BOUND, gap
        # A fresh stream: the new box warms it up; nothing assisted since the loss was seen,
        # except what that box itself said.
        assert after[0].reason is Reason.WARM_UP and after[0].stream == 2, after[0]
        first_assist = next((d for d in after if d.assist), None)
        limit = first_assist.received_at if first_assist else time.monotonic()
        early = [s for s in seen if lost.received_at < s[0] < limit]
        assert not early, early
        assert client.route() == Route(other, (home, other), 1)
        st = client.stats()
        assert (st.failovers, st.streams_opened, st.connect_attempts) == (1, 2, 2), st
        print(f"failover: first decision of the next box {gap:.3f} s after the SIGKILL")
    finally:
        stop.set()
        pusher.stop()
        client.close()
        for s in servers:
            s.stop()
