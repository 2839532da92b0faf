"""The Python client over TLS and mTLS against the real server, with a CA and certificates made at
test time by the openssl command line (nothing committed)."""

import pathlib
import subprocess

import grpc
import pytest

from conftest import MODEL, RATE, Pusher, Server, next_matching
from exogate_client import CHANNELS, Backoff, GateClient, StreamRefused, Tls

LONG = 60.0


def _openssl(*args, cwd):
    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True, timeout=60)


def _issue(d: pathlib.Path, name: str, san: str, usage: str):
    ext = d / f"{name}.ext"
    ext.write_text(
        f"subjectAltName={san}\nextendedKeyUsage={usage}\nkeyUsage=digitalSignature\n"
        "basicConstraints=CA:FALSE\n"
    )
    _openssl("req", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes",
             "-keyout", f"{name}.key", "-out", f"{name}.csr", "-subj", f"/CN={san.split(':')[1].split(',')[0]}",
             cwd=d)
    _openssl("x509", "-req", "-in", f"{name}.csr", "-CA", "ca.pem", "-CAkey", "ca.key",
             "-CAcreateserial", "-out", f"{name}.pem", "-days", "1", "-extfile", ext.name, cwd=d)


@pytest.fixture(scope="module")
def pki(tmp_path_factory) -> pathlib.Path:
    d = tmp_path_factory.mktemp("pki")
    _openssl("req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes",
             "-keyout", "ca.key", "-out", "ca.pem", "-days", "1", "-subj", "/CN=exogate test CA",
             "-addext", "basicConstraints=critical,CA:TRUE",
             "-addext", "keyUsage=critical,keyCertSign,cRLSign", cwd=d)
    _issue(d, "server", "DNS:localhost,IP:127.0.0.1", "serverAuth")
    _issue(d, "exo-py-tls", "DNS:exo-py-tls", "clientAuth")
    return d


@pytest.fixture
def mtls_server(exogate_bin, pki):
    s = Server(exogate_bin, extra_args=(
        "--tls-cert", str(pki / "server.pem"),
        "--tls-key", str(pki / "server.key"),
        "--tls-client-ca", str(pki / "ca.pem"),
    ))
    yield s
    s.stop()


def _client(server, pki, device):
    tls = Tls.from_files(pki / "ca.pem", pki / "exo-py-tls.pem", pki / "exo-py-tls.key",
                         server_name="localhost")
    return GateClient(server.addr, device, MODEL, CHANNELS, RATE, hop=35, deadline=2.0,
                      silence_timeout=20.0, connect_timeout=5.0,
                      backoff=Backoff(initial=0.05, max=0.4, jitter=False), tls=tls)


def test_mtls_device_streams_with_its_certificate(mtls_server, pki):
    with _client(mtls_server, pki, "exo-py-tls") as client:
        client.wait_ready(LONG)
        pusher = Pusher(client)
        d = next_matching(client, LONG, "server decision", lambda d: not d.reason.is_local)
        pusher.stop()
        assert d.model == MODEL and d.shadows == () and d.group == ""


def test_a_device_id_its_certificate_does_not_name_is_refused(mtls_server, pki):
    client = _client(mtls_server, pki, "exo-someone-else").start()
    with pytest.raises(StreamRefused) as e:
        client.wait_ready(LONG)
    assert e.value.code is grpc.StatusCode.PERMISSION_DENIED
    assert "exo-py-tls" in e.value.details
    client.close()


def test_a_plaintext_client_gets_no_stream(mtls_server):
    client = GateClient(mtls_server.addr, "exo-py-tls", MODEL, CHANNELS, RATE, hop=35,
                        connect_timeout=2.0, backoff=Backoff(initial=0.05, max=0.2, jitter=False))
    client.start()
    with pytest.raises(TimeoutError):
        client.wait_ready(6.0)
    assert client.stats().streams_opened == 0
    client.close()
