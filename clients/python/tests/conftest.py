"""The real exogate server as a child process on 127.0.0.1, and a thread that pushes synthetic
samples at the device rate like a control loop."""

import math
import os
import pathlib
import queue
import signal
import subprocess
import threading
import time

import pytest

from exogate_client import CHANNELS

REPO = pathlib.Path(__file__).resolve().parents[3]
MODEL = "ensemble-gait-phase"
RATE = 175.0


def repository() -> pathlib.Path:
    """The bundled repository; ``EXOGATE_TEST_REPOSITORY`` points the tests at another one."""
    return pathlib.Path(os.environ.get("EXOGATE_TEST_REPOSITORY", REPO / "models" / "repository"))


def synthetic_sample(t: int) -> list:
    """A smooth, valid, never-constant 16-channel sample at step ``t`` (175 Hz)."""
    x = t / RATE
    out = []
    for ch in range(16):
        amp = (0.8, 0.8, 0.8, 120.0, 120.0, 120.0, 15.0, 90.0)[ch % 8]
        out.append(amp * math.sin(2 * math.pi * 1.8 * x + ch) + (1.0 if ch % 8 == 1 else 0.0))
    return out


@pytest.fixture(scope="session")
def exogate_bin() -> pathlib.Path:
    """The server binary, built once per session as ``cargo test --workspace`` builds it (so that
    after it nothing is compiled again; ``-p exogate`` unified other features: a second build)."""
    subprocess.run(["cargo", "build", "-q", "--workspace", "--tests", "--bin", "exogate"], cwd=REPO, check=True,
                   timeout=3600)
    target = pathlib.Path(os.environ.get("CARGO_TARGET_DIR", REPO / "target"))
    return target / "debug" / "exogate"


class Server:
    """``exogate serve`` on 127.0.0.1; ``addr`` once it listens."""

    def __init__(self, binary: pathlib.Path, port: int = 0, extra_args: tuple = ()):
        self.proc = subprocess.Popen(
            [
                str(binary),
                "serve",
                "--repository",
                str(repository()),
                "--grpc-addr",
                f"127.0.0.1:{port}",
                "--http-addr",
                "127.0.0.1:0",
                "--no-zenoh",
                *extra_args,
            ],
            cwd=REPO,
            stdout=subprocess.PIPE,
            stderr=subprocess.DEVNULL,
            text=True,
        )
        lines: "queue.Queue[str]" = queue.Queue()
        threading.Thread(target=self._pump, args=(lines,), daemon=True).start()
        end = time.monotonic() + 60
        self.addr = None
        seen = []
        while self.addr is None:
            left = end - time.monotonic()
            if left <= 0 or self.proc.poll() is not None:
                self.kill()
                raise RuntimeError(f"exogate did not start listening: {seen}")
            try:
                line = lines.get(timeout=min(left, 0.5))
            except queue.Empty:
                continue
            seen.append(line)
            if line.startswith("grpc listening on "):
                self.addr = line.split()[-1]
        self.port = int(self.addr.rsplit(":", 1)[1])

    def _pump(self, lines):
        for line in self.proc.stdout:
            lines.put(line.strip())

    def kill(self):
        """SIGKILL: the connection drops without a goodbye."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGKILL)
        self.proc.wait(timeout=30)

    def stop(self):
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                self.kill()


@pytest.fixture
def server(exogate_bin):
    s = Server(exogate_bin)
    yield s
    s.stop()


class Pusher:
    """Pushes synthetic samples at ``rate`` from a thread until stopped (at most ``limit`` s)."""

    def __init__(self, client, rate: float = RATE, limit: float = 120.0):
        self.client = client
        self.rate = rate
        self.limit = limit
        self.seq = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self):
        start = time.monotonic()
        while not self._stop.is_set() and time.monotonic() - start < self.limit:
            wait = start + self.seq / self.rate - time.monotonic()
            if wait > 0:
                time.sleep(wait)
            try:
                self.client.push_samples(self.seq, synthetic_sample(self.seq))
            except Exception:  # closed
                return
            self.seq += 1

    def stop(self) -> int:
        self._stop.set()
        self._thread.join(10)
        return self.seq


def next_matching(client, limit: float, what: str, pred):
    """The next decision satisfying ``pred`` within ``limit`` seconds."""
    end = time.monotonic() + limit
    while True:
        left = end - time.monotonic()
        assert left > 0, f"no decision ({what}) within {limit} s"
        d = client.next_decision(timeout=left)
        if d is not None and pred(d):
            return d


def eventually(limit: float, what: str, cond):
    end = time.monotonic() + limit
    while not cond():
        assert time.monotonic() < end, f"not within {limit} s: {what}"
        time.sleep(0.001)


__all__ = ["CHANNELS"]
