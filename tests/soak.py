#!/usr/bin/env python3
"""Bounded soak test of `exogate serve` (outside CI): churning streams and model swaps.

Starts its own server on 127.0.0.1 (ports 0, no Zenoh, no repository watch) on a temporary copy
of two bundled models plus a second version of the gait-phase ensemble, then for --duration-s:

- N paced devices stream 175 Hz frames of `hop` samples in real time through Gate/Stream and read
  the decisions; each closes its stream and opens a new one every 5-30 s (seeded);
- every --swap-interval-s an admin call on exogate.v1.Models swaps the ensemble's default
  (SetDefault 1 <-> 2; every third swap Unload v2, then Load v2 again).

It samples the server (RSS, threads, open fds, /metrics) after the warm-up and at the end, closes
every stream, waits for exogate_active_streams to reach 0, stops the server with SIGTERM and
prints a report (and writes JSON with --json). See tests/SOAK.md.

Exit status: 0 when every check passed, 1 when one failed, 2 on a setup error.
"""

from __future__ import annotations

import argparse
import collections
import csv
import http.client
import json
import math
import os
import pathlib
import queue
import random
import re
import secrets
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time

REPO = pathlib.Path(__file__).resolve().parents[1]

try:
    import grpc
    from exogate_client._pb.exogate.v1 import gate_pb2 as pb
    from exogate_client._pb.exogate.v1 import gate_pb2_grpc as pb_grpc
except ImportError:  # not installed in this interpreter: use the checkout's sources
    sys.path.insert(0, str(REPO / "clients" / "python" / "src"))
    import grpc
    from exogate_client._pb.exogate.v1 import gate_pb2 as pb
    from exogate_client._pb.exogate.v1 import gate_pb2_grpc as pb_grpc

SWAP_MODEL = "ensemble-gait-phase"
OTHER_MODEL = "ae-lof"
MODELS = (SWAP_MODEL, OTHER_MODEL)
HOLD_S = 0.5  # the server's --hold-s default (not overridden here)
REASONS = {v.number: v.name.removeprefix("REASON_").lower() for v in pb.Reason.DESCRIPTOR.values}
WARM_UP = pb.Reason.Value("REASON_WARM_UP")
ANSI = re.compile(r"\x1b\[[0-9;]*m")
METRIC_LINE = re.compile(r"^([a-zA-Z_:][a-zA-Z0-9_:]*)(\{[^}]*\})?\s+(\S+)")
LABEL = re.compile(r'(\w+)="((?:[^"\\]|\\.)*)"')


def log(msg: str) -> None:
    print(f"[soak {time.strftime('%H:%M:%S')}] {msg}", flush=True)


# ---------------------------------------------------------------------------------------------
# Setup: repository copy, token, signal


def make_repository(src: pathlib.Path, dst: pathlib.Path) -> None:
    """`ensemble-gait-phase/1`, `ae-lof/1`, and `ensemble-gait-phase/2` (v1 with version 2)."""
    for name in MODELS:
        shutil.copytree(src / name / "1", dst / name / "1")
    v2 = dst / SWAP_MODEL / "2"
    shutil.copytree(dst / SWAP_MODEL / "1", v2)
    manifest = json.loads((v2 / "manifest.json").read_text())
    manifest["version"] = 2
    (v2 / "manifest.json").write_text(json.dumps(manifest, indent=2))


def hop_len(length: int, at_hop: int, hop: int) -> int:
    """The server's median-filter length at `hop` (server/gate/src/median.rs: round half up)."""
    num, den = length * at_hop, max(hop, 1)
    q, r = divmod(num, den)
    return max(1, q + (1 if 2 * r >= den else 0))


def refill_windows(manifest: dict, hop: int) -> int:
    """Windows after a filter reset that must all disengage: the filter fills on its F-th window,
    the gate engages once the verdict has been in distribution for the hold (ceil(hold*rate/hop)
    more windows, torque scale still 0 there), so the first assist can come at index F + H."""
    mf = manifest["median_filter"]
    f = hop_len(int(mf["length"]), int(mf.get("at_hop", 1)), hop)
    h = math.ceil(HOLD_S * float(manifest["sample_rate_hz"]) / hop - 1e-9)
    return f + h


def walk_signals(exo_sim: pathlib.Path, out: pathlib.Path, seed: int, channels: list) -> list:
    """Walking and jogging trials from `exo-sim generate --split train` (in distribution), as
    flat row-major float lists, one per trial."""
    subprocess.run(
        [str(exo_sim), "generate", "--out", str(out), "--split", "train", "--subjects", "1",
         "--duration", "30", "--seed", str(seed)],
        check=True, timeout=300, stdout=subprocess.DEVNULL,
    )
    names = [c["name"] for c in channels]
    trials = []
    for path in sorted(out.glob("*.csv")):
        with path.open(newline="") as f:
            rows = csv.DictReader(f)
            flat = []
            for row in rows:
                flat.extend(float(row[n]) for n in names)
        trials.append(flat)
    if not trials:
        raise RuntimeError(f"exo-sim wrote no trials under {out}")
    return trials


def sine_signals(manifest: dict, n: int) -> list:
    """A smooth multi-channel sinusoid around the scaler mean, well inside each channel's range
    (valid input; the models score it out of distribution, so the gate never assists)."""
    chans, mean, std = manifest["channels"], manifest["scaler"]["mean"], manifest["scaler"]["std"]
    rate = float(manifest["sample_rate_hz"])
    out = []
    for k in range(n):
        flat = []
        f0 = 1.0 + 0.1 * k
        for t in range(int(30 * rate)):
            x = t / rate
            for c, ch in enumerate(chans):
                lo, hi = float(ch["min"]), float(ch["max"])
                centre = min(max(mean[c], lo + 0.3 * (hi - lo)), hi - 0.3 * (hi - lo))
                amp = min(std[c], 0.2 * (hi - lo))
                flat.append(centre + amp * math.sin(2 * math.pi * f0 * x + 0.7 * c))
        out.append(flat)
    return out


# ---------------------------------------------------------------------------------------------
# The server


class Server:
    def __init__(self, exe: pathlib.Path, repo: pathlib.Path, token_file: pathlib.Path,
                 log_path: pathlib.Path, start_timeout: float):
        self.log_path = log_path
        self._log = log_path.open("w")
        self.proc = subprocess.Popen(
            [str(exe), "serve", "--repository", str(repo), "--grpc-addr", "127.0.0.1:0",
             "--http-addr", "127.0.0.1:0", "--no-zenoh", "--admin-token-file", str(token_file),
             "--watch-interval-s", "0"],
            cwd=REPO, stdout=subprocess.PIPE, stderr=self._log, stdin=subprocess.DEVNULL,
            text=True,
        )
        self.pid = self.proc.pid
        self.grpc_addr = self.http_addr = None
        lines: "queue.Queue[str]" = queue.Queue()
        threading.Thread(target=self._pump, args=(lines,), daemon=True).start()
        end = time.monotonic() + start_timeout
        while self.grpc_addr is None or self.http_addr is None:
            left = end - time.monotonic()
            if left <= 0 or self.proc.poll() is not None:
                self.kill()
                raise RuntimeError(f"exogate did not start listening (see {log_path})")
            try:
                line = lines.get(timeout=min(left, 0.5))
            except queue.Empty:
                continue
            if line.startswith("grpc listening on "):
                self.grpc_addr = line.split()[-1]
            elif line.startswith("http listening on "):
                self.http_addr = line.split()[-1]

    def _pump(self, lines):
        for line in self.proc.stdout:
            lines.put(line.strip())

    def alive(self) -> bool:
        return self.proc.poll() is None

    def http_get(self, path: str, timeout: float = 5.0):
        host, port = self.http_addr.rsplit(":", 1)
        conn = http.client.HTTPConnection(host, int(port), timeout=timeout)
        try:
            conn.request("GET", path)
            r = conn.getresponse()
            return r.status, r.read().decode("utf-8", "replace")
        finally:
            conn.close()

    def wait_ready(self, limit: float) -> None:
        end = time.monotonic() + limit
        while time.monotonic() < end and self.alive():
            try:
                if self.http_get("/ready", timeout=2)[0] == 200:
                    return
            except OSError:
                pass
            time.sleep(0.2)
        raise RuntimeError(f"exogate not ready within {limit} s (see {self.log_path})")

    def metrics(self) -> dict:
        """{name: [(labels, value)]} from /metrics."""
        status, body = self.http_get("/metrics")
        if status != 200:
            raise RuntimeError(f"/metrics answered {status}")
        out = collections.defaultdict(list)
        for line in body.splitlines():
            if not line or line.startswith("#"):
                continue
            m = METRIC_LINE.match(line)
            if m:
                labels = dict(LABEL.findall(m.group(2) or ""))
                try:
                    out[m.group(1)].append((labels, float(m.group(3))))
                except ValueError:
                    pass
        return out

    def proc_status(self) -> dict:
        st = {}
        with open(f"/proc/{self.pid}/status") as f:
            for line in f:
                k, _, v = line.partition(":")
                st[k] = v.strip()
        fds = len(os.listdir(f"/proc/{self.pid}/fd"))
        return {
            "rss_kb": int(st["VmRSS"].split()[0]),
            "hwm_kb": int(st["VmHWM"].split()[0]),
            "threads": int(st["Threads"]),
            "fds": fds,
        }

    def stop(self, limit: float = 30.0):
        """SIGTERM; SIGKILL after `limit` s. Returns (exit code, seconds, killed)."""
        t0 = time.monotonic()
        killed = False
        if self.alive():
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=limit)
            except subprocess.TimeoutExpired:
                self.kill()
                killed = True
        self._log.close()
        return self.proc.returncode, time.monotonic() - t0, killed

    def kill(self):
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait(timeout=30)


def sample(server: Server, label: str, t0: float) -> dict:
    s = {"label": label, "t_s": round(time.monotonic() - t0, 1)}
    try:
        s.update(server.proc_status())
    except OSError as e:
        s["proc_error"] = str(e)
    try:
        m = server.metrics()
    except (OSError, RuntimeError, http.client.HTTPException) as e:
        s["metrics_error"] = str(e)
        return s

    def gauge(name):
        v = m.get(name)
        return int(v[0][1]) if v else None

    s["active_streams"] = gauge("exogate_active_streams")
    s["alive_tasks"] = gauge("exogate_runtime_alive_tasks")  # None: not exported by this build
    by_reason = collections.Counter()
    for labels, v in m.get("exogate_decisions_total", []):
        by_reason[labels.get("reason", "?")] += int(v)
    s["decisions_total"] = sum(by_reason.values())
    s["decisions_by_reason"] = dict(sorted(by_reason.items()))
    s["stream_errors"] = {lb.get("code", "?"): int(v) for lb, v in m.get("exogate_stream_errors_total", []) if v}
    s["models_loaded"] = sorted(f"{lb.get('model')}/{lb.get('version')}" for lb, v in m.get("exogate_models_loaded", []) if v)
    return s


# ---------------------------------------------------------------------------------------------
# Devices


class Device(threading.Thread):
    def __init__(self, idx: int, addr: str, model: str, manifest: dict, hop: int, signal_flat: list,
                 rng: random.Random, churn: tuple, stop: threading.Event, hard_end: float):
        super().__init__(name=f"device-{idx}", daemon=True)
        self.idx, self.addr, self.model, self.hop = idx, addr, model, hop
        self.device_id = f"soak-{idx:02d}"
        self.channels = [c["name"] for c in manifest["channels"]]
        self.nch = len(self.channels)
        self.rate = float(manifest["sample_rate_hz"])
        self.refill = refill_windows(manifest, hop)
        self.signal = signal_flat
        self.nrows = len(signal_flat) // self.nch
        self.offset = rng.randrange(self.nrows)
        self.rng, self.churn, self.stop, self.hard_end = rng, churn, stop, hard_end
        self.seq = 0  # the device's sample counter, continued across streams
        self.lock = threading.Lock()
        self.call = None
        # counters
        self.streams_opened = 0
        self.streams_ok = 0
        self.decisions = 0
        self.assists = 0
        self.by_reason = collections.Counter()
        self.errors = collections.Counter()
        self.error_details = []
        self.refills = collections.Counter()  # cause -> count
        self.reset_after = collections.Counter()  # reason before a warm-up without a swap
        self.refill_first_assist = collections.defaultdict(list)  # cause -> window index
        self.violations = []
        self.violation_count = 0
        self.latencies = []  # s, frame sent -> decision received
        self.interval_lat = []
        self.versions_seen = collections.Counter()

    def _frame(self, seq: int) -> list:
        n, start = self.hop, (self.offset + seq) % self.nrows
        a, b = start * self.nch, (start + n) * self.nch
        if start + n <= self.nrows:
            return self.signal[a:b]
        return self.signal[a:] + self.signal[: (start + n - self.nrows) * self.nch]

    def _requests(self, life: float, sent: list, seq0: int):
        yield pb.StreamRequest(open=pb.Open(
            device_id=self.device_id, model=self.model, version=0, channels=self.channels,
            sample_rate_hz=self.rate, hop=self.hop))
        t0 = time.monotonic()
        period = self.hop / self.rate
        k = 0
        while True:
            due = t0 + (k + 1) * period  # the frame's last sample is "captured" then
            now = time.monotonic()
            if due - t0 > life or now >= self.hard_end:
                return
            if due > now and self.stop.wait(due - now):
                return
            if self.stop.is_set():
                return
            seq = seq0 + k * self.hop
            frame = self._frame(seq)
            sent.append(time.monotonic())
            self.seq = seq + self.hop
            yield pb.StreamRequest(frames=pb.Frames(seq=seq, samples=frame))
            k += 1

    def run(self):
        channel = grpc.insecure_channel(self.addr)
        stub = pb_grpc.GateStub(channel)
        try:
            while not self.stop.is_set() and time.monotonic() < self.hard_end:
                life = self.rng.uniform(*self.churn)
                self._one_stream(stub, life)
        finally:
            channel.close()

    def _one_stream(self, stub, life: float):
        sent: list = []
        seq0 = self.seq
        call = stub.Stream(self._requests(life, sent, seq0), timeout=life + 30.0)
        with self.lock:
            self.call = call
        self.streams_opened += 1
        n_since, cause = 0, "open"
        self.refills["open"] += 1
        first_assist_done = False
        last_version = last_reason = None
        try:
            for d in call:
                now = time.monotonic()
                self.decisions += 1
                self.by_reason[REASONS.get(d.reason, str(d.reason))] += 1
                self.versions_seen[f"{d.model}/{d.version}"] += 1
                k = (d.seq - seq0) // self.hop
                if 0 <= k < len(sent):
                    lat = now - sent[k]
                    self.latencies.append(lat)
                    with self.lock:
                        self.interval_lat.append(lat)
                trigger = None
                if last_version is not None and d.version != last_version:
                    trigger = "swap"
                elif d.reason == WARM_UP and last_reason is not None and last_reason != WARM_UP:
                    trigger = "reset"
                    self.reset_after[REASONS.get(last_reason, str(last_reason))] += 1
                if trigger:
                    n_since, cause, first_assist_done = 0, trigger, False
                    self.refills[trigger] += 1
                if d.assist:
                    self.assists += 1
                    if n_since < self.refill:
                        self.violation_count += 1
                        if len(self.violations) < 20:
                            self.violations.append({
                                "device": self.device_id, "stream": self.streams_opened,
                                "cause": cause, "window": n_since, "refill": self.refill,
                                "seq": d.seq, "model": d.model, "version": d.version,
                                "reason": REASONS.get(d.reason), "torque_scale": d.torque_scale})
                    if not first_assist_done:
                        first_assist_done = True
                        self.refill_first_assist[cause].append(n_since)
                last_version, last_reason = d.version, d.reason
                n_since += 1
            self.streams_ok += 1
        except grpc.RpcError as e:
            code = e.code().name if e.code() else "UNKNOWN"
            self.errors[code] += 1
            if len(self.error_details) < 20:
                self.error_details.append({"device": self.device_id, "stream": self.streams_opened,
                                           "code": code, "details": e.details()})
            self.stop.wait(1.0)  # no tight reopen loop against a failing server
        finally:
            with self.lock:
                self.call = None

    def cancel(self):
        with self.lock:
            if self.call is not None:
                self.call.cancel()

    def take_interval_latencies(self) -> list:
        with self.lock:
            out, self.interval_lat = self.interval_lat, []
        return out


# ---------------------------------------------------------------------------------------------
# Swaps


class Swapper(threading.Thread):
    """Every `interval` s: SetDefault to the other version; every third time Unload v2, wait
    `gap` s (streams on v2 move to v1), then Load v2."""

    def __init__(self, addr: str, token: str, interval: float, gap: float, stop: threading.Event,
                 hard_end: float, t0: float):
        super().__init__(name="swapper", daemon=True)
        self.t0 = t0
        self.addr, self.interval, self.gap, self.stop, self.hard_end = addr, interval, gap, stop, hard_end
        self.md = [("authorization", f"Bearer {token}")]
        self.ops = []
        self.errors = collections.Counter()
        self.default = None

    def _call(self, op: str, fn, req):
        t0 = time.monotonic()
        rec = {"op": op, "t_s": round(t0 - self.t0, 2)}
        try:
            resp = fn(req, metadata=self.md, timeout=60)
            rec["ok"] = True
            if op == "unload":
                rec["unloaded"] = list(resp.versions)
                status = resp.model if resp.HasField("model") else None
            else:
                status = resp
            if status is not None:
                self.default = status.default_version
                rec["default_after"] = status.default_version
        except grpc.RpcError as e:
            rec["ok"] = False
            rec["code"] = e.code().name
            rec["details"] = e.details()
            self.errors[e.code().name] += 1
        rec["ms"] = round((time.monotonic() - t0) * 1000, 1)
        self.ops.append(rec)
        return rec

    def run(self):
        channel = grpc.insecure_channel(self.addr)
        stub = pb_grpc.ModelsStub(channel)
        try:
            st = stub.Get(pb.GetModelRequest(name=SWAP_MODEL), metadata=self.md, timeout=30)
            self.default = st.default_version
        except grpc.RpcError as e:
            self.errors[e.code().name] += 1
        k = 0
        try:
            while not self.stop.wait(self.interval) and time.monotonic() + self.gap + 5 < self.hard_end:
                k += 1
                if k % 3 == 0:
                    self._call("unload", stub.Unload, pb.UnloadModelRequest(name=SWAP_MODEL, version=2))
                    self.stop.wait(self.gap)  # even when stopping: never leave v2 unloaded
                    self._call("load", stub.Load, pb.LoadModelRequest(name=SWAP_MODEL, version=2))
                else:
                    target = 1 if self.default == 2 else 2
                    self._call("set_default", stub.SetDefault,
                               pb.SetDefaultRequest(name=SWAP_MODEL, version=target))
        finally:
            channel.close()


# ---------------------------------------------------------------------------------------------
# Report


def pct(xs: list, q: float):
    if not xs:
        return None
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(round(q * (len(xs) - 1))))]


def fmt(v, unit=""):
    if v is None:
        return "n/a"
    if isinstance(v, float):
        return f"{v:.1f}{unit}"
    return f"{v}{unit}"


def slope_mb_per_h(timeline: list):
    """Least-squares slope of RSS over the timeline samples, in MB per hour."""
    pts = [(s["t_s"], s["rss_kb"] / 1024) for s in timeline if "rss_kb" in s]
    if len(pts) < 3:
        return None
    xs, ys = zip(*pts)
    mx, my = statistics.fmean(xs), statistics.fmean(ys)
    den = sum((x - mx) ** 2 for x in xs)
    return None if den == 0 else sum((x - mx) * (y - my) for x, y in zip(xs, ys)) / den * 3600


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--exe", type=pathlib.Path, default=REPO / "target" / "debug" / "exogate",
                    help="the exogate binary (default: target/debug/exogate)")
    ap.add_argument("--duration-s", type=float, default=1800.0)
    ap.add_argument("--quick", action="store_true",
                    help="a 60 s check (swaps every 10 s, samples every 10 s) unless given otherwise")
    ap.add_argument("--devices", type=int, default=8)
    ap.add_argument("--hop", type=int, default=10, help="samples per frame and between windows")
    ap.add_argument("--churn-min-s", type=float, default=5.0)
    ap.add_argument("--churn-max-s", type=float, default=30.0)
    ap.add_argument("--swap-interval-s", type=float, default=None, help="default 20 (quick: 10)")
    ap.add_argument("--unload-gap-s", type=float, default=1.0,
                    help="seconds between Unload v2 and Load v2")
    ap.add_argument("--warmup-s", type=float, default=10.0, help="before the start sample")
    ap.add_argument("--sample-every-s", type=float, default=None, help="timeline; default 60 (quick: 10)")
    ap.add_argument("--signal", choices=("walk", "sine"), default="walk",
                    help="walk: exo-sim walking/jogging trials (in distribution, the gate assists); "
                         "sine: a smooth sinusoid (valid but out of distribution)")
    ap.add_argument("--exo-sim", type=pathlib.Path, default=None,
                    help="exo-sim binary for --signal walk (default: next to --exe)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--max-rss-growth-mb", type=float, default=50.0)
    ap.add_argument("--json", type=pathlib.Path, default=None)
    ap.add_argument("--keep", action="store_true", help="keep the temporary directory (server log)")
    args = ap.parse_args(argv)
    if args.quick and args.duration_s == 1800.0:
        args.duration_s = 60.0
    if args.swap_interval_s is None:
        args.swap_interval_s = 10.0 if args.quick else 20.0
    if args.sample_every_s is None:
        args.sample_every_s = 10.0 if args.quick else 60.0
    if args.duration_s <= args.warmup_s + 5:
        ap.error("--duration-s must exceed --warmup-s by more than 5 s")
    if not (0 < args.churn_min_s <= args.churn_max_s) or args.devices < 1 or args.hop < 1:
        ap.error("bad --churn-*/--devices/--hop")
    exe = args.exe.resolve()
    if not exe.is_file():
        print(f"soak: no exogate binary at {exe} (build it, or pass --exe)", file=sys.stderr)
        return 2

    tmp = pathlib.Path(tempfile.mkdtemp(prefix="exogate-soak-"))
    server = None
    stop = threading.Event()
    try:
        repo = tmp / "repository"
        make_repository(REPO / "models" / "repository", repo)
        token = secrets.token_urlsafe(24)
        token_file = tmp / "admin.token"
        token_file.write_text(token + "\n")
        token_file.chmod(0o600)
        manifests = {m: json.loads((repo / m / "1" / "manifest.json").read_text()) for m in MODELS}

        signal_kind = args.signal
        if signal_kind == "walk":
            exo_sim = (args.exo_sim or exe.parent / "exo-sim").resolve()
            if exo_sim.is_file():
                log(f"generating walking/jogging trials with {exo_sim}")
                signals = walk_signals(exo_sim, tmp / "walk", args.seed, manifests[SWAP_MODEL]["channels"])
            else:
                log(f"no exo-sim at {exo_sim}: falling back to --signal sine (the gate will not assist)")
                signal_kind = "sine"
        if signal_kind == "sine":
            signals = sine_signals(manifests[SWAP_MODEL], 4)
        for m in MODELS:
            for flat in signals:
                chans = manifests[m]["channels"]
                for c, ch in enumerate(chans):
                    col = flat[c :: len(chans)]
                    if not ch["min"] < min(col) <= max(col) < ch["max"]:
                        raise RuntimeError(f"signal outside the range of {m} channel {ch['name']}")

        log(f"starting {exe} serve")
        t_start_server = time.monotonic()
        server = Server(exe, repo, token_file, tmp / "server.log", start_timeout=120)
        server.wait_ready(120)
        log(f"serving grpc {server.grpc_addr} http {server.http_addr} (pid {server.pid}, "
            f"ready in {time.monotonic() - t_start_server:.1f} s)")

        time.sleep(3.0)  # the server starts some of its tasks just after it is ready
        t0 = time.monotonic()
        idle_sample = sample(server, "idle", t0)  # loaded and settled, no stream yet
        hard_end = t0 + args.duration_s + 5  # nothing streams past this, whatever happens
        master = random.Random(args.seed)
        devices = []
        for i in range(args.devices):
            model = OTHER_MODEL if i % 4 == 3 else SWAP_MODEL
            devices.append(Device(i, server.grpc_addr, model, manifests[model], args.hop,
                                  signals[i % len(signals)], random.Random(master.random()),
                                  (args.churn_min_s, args.churn_max_s), stop, hard_end))
        # Devices boot out of phase across the first second.
        for d in devices:
            d.start()
            time.sleep(1.0 / len(devices))
        swapper = Swapper(server.grpc_addr, token, args.swap_interval_s, args.unload_gap_s, stop, hard_end, t0)
        swapper.start()
        log(f"{args.devices} devices, hop {args.hop}, churn {args.churn_min_s:g}-{args.churn_max_s:g} s, "
            f"swap every {args.swap_interval_s:g} s, {args.duration_s:g} s, signal {signal_kind}")

        timeline = []
        start_sample = None
        died_at = None
        next_sample = t0 + args.warmup_s
        end = t0 + args.duration_s
        while time.monotonic() < end:
            time.sleep(min(1.0, max(0.0, end - time.monotonic())))
            if not server.alive():
                died_at = round(time.monotonic() - t0, 1)
                log(f"server died at {died_at} s (exit {server.proc.returncode})")
                break
            if time.monotonic() >= next_sample:
                s = sample(server, "timeline", t0)
                lats = [x for d in devices for x in d.take_interval_latencies()]
                s["client_latency_p99_ms"] = round(pct(lats, 0.99) * 1000, 2) if lats else None
                s["streams_opened"] = sum(d.streams_opened for d in devices)
                timeline.append(s)
                if start_sample is None:
                    start_sample = dict(s, label="start")
                log(f"t={s['t_s']:.0f}s rss={s.get('rss_kb', 0) / 1024:.1f}MB threads={s.get('threads')} "
                    f"fds={s.get('fds')} active={s.get('active_streams')} tasks={fmt(s.get('alive_tasks'))} "
                    f"decisions={s.get('decisions_total')} p99={fmt(s['client_latency_p99_ms'])}ms")
                next_sample += args.sample_every_s

        # The end: sample under load, then no more swaps, close every stream.
        end_sample = sample(server, "end", t0) if server.alive() else None
        stop.set()
        swapper.join(70)
        for d in devices:
            d.join(max(0.1, t0 + args.duration_s + 15 - time.monotonic()))
        stuck = [d.device_id for d in devices if d.is_alive()]
        for d in devices:
            if d.is_alive():
                d.cancel()
                d.join(10)
        closed_sample = None
        waited = None
        if server.alive():
            w0 = time.monotonic()
            while True:
                closed_sample = sample(server, "closed", t0)
                if closed_sample.get("active_streams") == 0 or time.monotonic() - w0 > 10:
                    break
                time.sleep(0.1)
            waited = round(time.monotonic() - w0, 2)
            if closed_sample.get("active_streams") == 0:
                # The runtime gauges refresh every 250 ms: let them catch up with the close.
                time.sleep(1.0)
                closed_sample = sample(server, "closed", t0)
        died = died_at is not None or not server.alive()
        exit_code, stop_s, killed = server.stop()
        server = None

        # ------------------------------------------------------------------ aggregate
        errors = collections.Counter()
        for d in devices:
            errors.update(d.errors)
        by_reason = collections.Counter()
        for d in devices:
            by_reason.update(d.by_reason)
        refills = collections.Counter()
        reset_after = collections.Counter()
        for d in devices:
            reset_after.update(d.reset_after)
        first_assist = collections.defaultdict(list)
        for d in devices:
            refills.update(d.refills)
            for c, xs in d.refill_first_assist.items():
                first_assist[c].extend(xs)
        lats = [x for d in devices for x in d.latencies]
        violations = sum(d.violation_count for d in devices)
        decisions = sum(d.decisions for d in devices)
        log_text = ANSI.sub("", (tmp / "server.log").read_text(errors="replace"))
        log_levels = collections.Counter(
            m.group(1) for m in re.finditer(r"^\S+\s+(ERROR|WARN)\b", log_text, re.M))
        log_samples = [ln for ln in log_text.splitlines() if re.match(r"^\S+\s+(ERROR|WARN)\b", ln)][:10]

        def rss_mb(s):
            return s["rss_kb"] / 1024 if s and "rss_kb" in s else None

        growth = None
        if rss_mb(start_sample) is not None and rss_mb(end_sample) is not None:
            growth = rss_mb(end_sample) - rss_mb(start_sample)
        active_after = closed_sample.get("active_streams") if closed_sample else None
        checks = {
            "server alive until SIGTERM": (not died, f"died at {died_at} s" if died_at else "alive"),
            "start and end samples taken": (start_sample is not None and end_sample is not None
                                            and closed_sample is not None,
                                            ", ".join(n for n, x in (("start", start_sample), ("end", end_sample),
                                                                     ("closed", closed_sample)) if x) or "none"),
            "active_streams back to 0": (active_after == 0,
                                         f"{active_after} after {waited} s" if closed_sample else "no sample"),
            "no stream errors": (not errors, dict(errors) or "none"),
            "no admin errors": (not swapper.errors, dict(swapper.errors) or "none"),
            "no assist inside a refill": (violations == 0, f"{violations} violations"),
            f"RSS growth <= {args.max_rss_growth_mb:g} MB": (
                growth is not None and growth <= args.max_rss_growth_mb, fmt(growth, " MB")),
            "streams closed by the server after half-close": (not stuck, stuck or "all"),
            "decisions received": (decisions > 0, decisions),
            "clean exit on SIGTERM": (exit_code == 0 and not killed, f"exit {exit_code} in {stop_s:.1f} s"
                                      + (" (killed)" if killed else "")),
        }
        passed = all(ok for ok, _ in checks.values())

        swaps = collections.Counter(op["op"] for op in swapper.ops)
        report = {
            "passed": passed,
            "config": {"exe": str(exe), "duration_s": args.duration_s, "devices": args.devices,
                       "models": {d.device_id: d.model for d in devices}, "hop": args.hop,
                       "churn_s": [args.churn_min_s, args.churn_max_s],
                       "swap_interval_s": args.swap_interval_s, "unload_gap_s": args.unload_gap_s,
                       "warmup_s": args.warmup_s, "signal": signal_kind, "seed": args.seed,
                       "refill_windows": {m: refill_windows(manifests[m], args.hop) for m in MODELS},
                       "max_rss_growth_mb": args.max_rss_growth_mb},
            "samples": {"idle": idle_sample, "start": start_sample, "end": end_sample,
                        "closed": closed_sample},
            "rss_growth_mb": growth,
            "rss_slope_mb_per_h": slope_mb_per_h(timeline),
            "rss_slope_second_half_mb_per_h": slope_mb_per_h(timeline[len(timeline) // 2:]),
            "timeline": timeline,
            "client": {
                "streams_opened": sum(d.streams_opened for d in devices),
                "streams_completed": sum(d.streams_ok for d in devices),
                "decisions": decisions,
                "assists": sum(d.assists for d in devices),
                "decisions_by_reason": dict(sorted(by_reason.items())),
                "versions_seen": dict(sum((d.versions_seen for d in devices), collections.Counter())),
                "refills": dict(refills),
                "resets_after_reason": dict(reset_after),
                "refill_first_assist_window": {c: {"n": len(xs), "min": min(xs), "median": statistics.median(xs)}
                                               for c, xs in first_assist.items() if xs},
                "assist_inside_refill": violations,
                "violations": [v for d in devices for v in d.violations][:20],
                "stream_errors": dict(errors),
                "stream_error_details": [e for d in devices for e in d.error_details][:20],
                "latency_ms": {"p50": fmt(pct(lats, 0.5) and pct(lats, 0.5) * 1000),
                               "p99": fmt(pct(lats, 0.99) and pct(lats, 0.99) * 1000),
                               "max": fmt(max(lats) * 1000 if lats else None), "n": len(lats)},
            },
            "swaps": {"counts": dict(swaps), "errors": dict(swapper.errors), "ops": swapper.ops},
            "server": {"died_at_s": died_at, "exit_code": exit_code, "stop_s": round(stop_s, 2),
                       "killed": killed, "log_levels": dict(log_levels), "log_samples": log_samples},
            "checks": {k: {"ok": ok, "detail": det} for k, (ok, det) in checks.items()},
        }

        # ------------------------------------------------------------------ print
        print()
        print(f"exogate soak: {args.duration_s:g} s, {args.devices} devices, hop {args.hop}, signal {signal_kind}, "
              f"seed {args.seed}")
        cols = (idle_sample, start_sample, end_sample, closed_sample)

        def row(key, scale=None):
            return [None if not x or x.get(key) is None else (x[key] / scale if scale else x[key]) for x in cols]

        rows = [("RSS (MB)", row("rss_kb", 1024)), ("threads", row("threads")), ("open fds", row("fds")),
                ("alive tasks", row("alive_tasks")), ("active streams", row("active_streams")),
                ("decisions_total", row("decisions_total"))]
        print(f"{'':18}{'idle':>10}{'start':>10}{'end':>10}{'closed':>10}{'end-start':>11}")
        for name, (i, a, b, c) in rows:
            delta = b - a if isinstance(a, (int, float)) and isinstance(b, (int, float)) else None
            print(f"{name:18}{fmt(i):>10}{fmt(a):>10}{fmt(b):>10}{fmt(c):>10}{fmt(delta):>11}")
        if closed_sample:
            print(f"server decisions by reason (closed): {closed_sample.get('decisions_by_reason')}")
            print(f"server stream errors (closed): {closed_sample.get('stream_errors') or 'none'}")
        c = report["client"]
        print(f"RSS slope over the timeline: {fmt(report['rss_slope_mb_per_h'], ' MB/h')} "
              f"(second half: {fmt(report['rss_slope_second_half_mb_per_h'], ' MB/h')}); "
              f"RSS by sample (MB): {[round(x['rss_kb'] / 1024, 1) for x in timeline if 'rss_kb' in x]}")
        print(f"streams opened {c['streams_opened']} (completed {c['streams_completed']}), "
              f"decisions {c['decisions']}, assists {c['assists']}")
        print(f"client decisions by reason: {c['decisions_by_reason']}")
        print(f"refills {c['refills']} (resets after {c['resets_after_reason'] or 'none'}), "
              f"first assist after a refill (window index): {c['refill_first_assist_window']}")
        print(f"client latency ms p50 {c['latency_ms']['p50']} p99 {c['latency_ms']['p99']} max {c['latency_ms']['max']}")
        print(f"swaps {dict(swaps)} errors {dict(swapper.errors) or 'none'}; stream errors {dict(errors) or 'none'}")
        print(f"server log: {dict(log_levels) or 'no WARN/ERROR lines'}")
        for ln in log_samples[:5]:
            print(f"  {ln[:200]}")
        print()
        for k, (ok, det) in checks.items():
            print(f"  [{'PASS' if ok else 'FAIL'}] {k}: {det}")
        print(f"\nsoak {'PASSED' if passed else 'FAILED'}")
        if args.json:
            args.json.parent.mkdir(parents=True, exist_ok=True)
            args.json.write_text(json.dumps(report, indent=2, default=str))
            print(f"JSON: {args.json}")
        if args.keep or not passed:
            keep = pathlib.Path(tempfile.mkdtemp(prefix="exogate-soak-log-"))
            shutil.copy(tmp / "server.log", keep / "server.log")
            print(f"server log kept: {keep / 'server.log'}")
        return 0 if passed else 1
    except (RuntimeError, OSError, subprocess.SubprocessError) as e:
        print(f"soak: setup failed: {e}", file=sys.stderr)
        log_path = tmp / "server.log"
        if log_path.exists():
            tail = ANSI.sub("", log_path.read_text(errors="replace")).splitlines()[-20:]
            print("server log (tail):\n  " + "\n  ".join(tail), file=sys.stderr)
        return 2
    finally:
        stop.set()
        if server is not None:
            server.stop()
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
