"""Per-device tokens against the real server started with ``--device-tokens`` (a file of
``<device_id> <sha256 hex>`` lines in a tempdir): the right token streams decisions, also after the
server restarts; no token is refused for good with UNAUTHENTICATED, another device's token with
PERMISSION_DENIED (neither retried); the token never shows in the client's repr or errors."""

import hashlib
import time

import grpc
import pytest

from conftest import MODEL, RATE, Pusher, Server, next_matching
from exogate_client import (
    CHANNELS,
    DEVICE_TOKEN_METADATA_KEY,
    Backoff,
    GateClient,
    Reason,
    StreamRefused,
)

LONG = 60.0
TOKEN_A = "5e0b7c21-python-device-a-token"
TOKEN_B = "a93f6d08-python-device-b-token"


@pytest.fixture
def token_file(tmp_path):
    path = tmp_path / "device-tokens.sha256"
    path.write_text(
        "# test fleet\n"
        f"exo-py-a {hashlib.sha256(TOKEN_A.encode()).hexdigest()}\n"
        f"exo-py-b {hashlib.sha256(TOKEN_B.encode()).hexdigest()}\n"
    )
    return path


@pytest.fixture
def token_server(exogate_bin, token_file):
    s = Server(exogate_bin, extra_args=("--device-tokens", str(token_file)))
    yield s
    s.stop()


def _client(addr, device, **kw):
    return GateClient(addr, device, MODEL, CHANNELS, RATE, hop=35, deadline=2.0,
                      silence_timeout=20.0, connect_timeout=5.0,
                      backoff=Backoff(initial=0.05, max=0.4, jitter=False), **kw)


def _refusal(client) -> StreamRefused:
    with pytest.raises(StreamRefused) as e:
        client.wait_ready(LONG)
    time.sleep(0.3)
    assert client.stats().connect_attempts == 1, "not retried"
    assert client.current().reason is Reason.REFUSED and not client.current().assist
    return e.value


def test_metadata_key_is_the_servers():
    assert DEVICE_TOKEN_METADATA_KEY == "x-exogate-device-token"


def test_device_token_streams_also_after_the_server_restarts(exogate_bin, token_file):
    server = Server(exogate_bin, extra_args=("--device-tokens", str(token_file)))
    port = server.port
    client = _client(server.addr, "exo-py-a", device_token=TOKEN_A)
    assert TOKEN_A not in repr(client)
    client.start()
    pusher = Pusher(client, limit=300)
    try:
        client.wait_ready(LONG)
        d = next_matching(client, LONG, "server decision on stream 1", lambda d: not d.reason.is_local)
        assert d.model == MODEL and d.stream == 1
        # The reopened stream carries the token again (without it: refused for good).
        server.stop()
        next_matching(client, LONG, "disconnected", lambda d: d.reason is Reason.DISCONNECTED)
        server = Server(exogate_bin, port=port, extra_args=("--device-tokens", str(token_file)))
        d = next_matching(client, LONG, "server decision on stream 2", lambda d: not d.reason.is_local)
        assert d.stream == 2
        assert client.error is None
    finally:
        pusher.stop()
        client.close()
        server.stop()


def test_no_device_token_is_unauthenticated(token_server):
    client = _client(token_server.addr, "exo-py-a").start()
    err = _refusal(client)
    assert err.code is grpc.StatusCode.UNAUTHENTICATED
    assert DEVICE_TOKEN_METADATA_KEY in err.details
    client.close()


def test_another_devices_token_is_permission_denied(token_server):
    client = _client(token_server.addr, "exo-py-a", device_token=TOKEN_B).start()
    err = _refusal(client)
    assert err.code is grpc.StatusCode.PERMISSION_DENIED
    assert "exo-py-a" in err.details
    assert TOKEN_B not in str(err) and TOKEN_B not in repr(err) and TOKEN_B not in repr(client)
    client.close()
    # A device the file does not list: PERMISSION_DENIED too.
    client = _client(token_server.addr, "exo-py-unlisted", device_token=TOKEN_A).start()
    assert _refusal(client).code is grpc.StatusCode.PERMISSION_DENIED
    client.close()
    # The right token on the same server streams.
    with _client(token_server.addr, "exo-py-b", device_token=TOKEN_B) as client:
        client.wait_ready(LONG)
        pusher = Pusher(client)
        d = next_matching(client, LONG, "server decision", lambda d: not d.reason.is_local)
        pusher.stop()
        assert d.model == MODEL


@pytest.mark.parametrize("bad", ["", "two\nlines", " padded", "caf\u00e9", b"bytes"])
def test_a_device_token_that_cannot_be_metadata_is_refused_at_construction(bad):
    with pytest.raises(ValueError) as e:
        _client("127.0.0.1:9", "exo-py-a", device_token=bad)
    assert not bad or str(bad) not in str(e.value)
