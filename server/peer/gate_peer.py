"""A straightforward Python gate server: the benchmark's peer (`exogate-lab bench`).

It implements the same `exogate.v1.Gate/Stream` contract over the same model bundles, the way a
lab would write it: grpcio with a thread pool, one process, and for every evaluated window one
ONNX Runtime call at batch 1 (no batching across streams, no incremental evaluation), then the
score head in numpy, a causal median filter and the threshold. It exists to be measured against,
not to be deployed: it has none of exogate's input checks beyond the layout.

    .venv/bin/python server/peer/gate_peer.py --repository models/repository --port 0

Prints `grpc listening on 127.0.0.1:PORT` once serving. Stubs come from the project's Python
client package (`clients/python`, generated from proto/ at install).
"""

from __future__ import annotations

import argparse
import collections
import json
import pathlib
import sys
import time
from concurrent import futures

import grpc
import numpy as np
import onnxruntime as ort

from exogate_client._pb.exogate.v1 import gate_pb2 as pb
from exogate_client._pb.exogate.v1 import gate_pb2_grpc as pb_grpc


class Model:
    def __init__(self, bundle: pathlib.Path):
        self.m = json.loads((bundle / "manifest.json").read_text())
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = 1
        self.sess = ort.InferenceSession(str(bundle / self.m["onnx"]["file"]), opts,
                                         providers=["CPUExecutionProvider"])
        self.mean = np.asarray(self.m["scaler"]["mean"], np.float32)
        self.std = np.asarray(self.m["scaler"]["std"], np.float32)
        self.channels = [c["name"] for c in self.m["channels"]]
        self.window = int(self.m["window"])
        self.head = self.m["score"]
        if self.head["head"] == "lof":
            ref = np.load(bundle / self.head["reference"])
            d = self.head["latent_dim"]
            self.ref, self.kdist, self.lrd = ref[:, :d], ref[:, d], ref[:, d + 1]

    def score(self, window: np.ndarray) -> float:
        """window: [samples, channels] raw."""
        x = ((window - self.mean) / self.std).T[None].astype(np.float32)
        out = self.sess.run([self.head["output"]], {"window": x})[0].astype(np.float64)
        h = self.head["head"]
        if h == "ensemble_variance":
            return float(out[0].var(axis=0).mean())
        if h == "one_minus_d":
            return float(1.0 - out[0, 0])
        k = self.head["k"]
        dist = np.sqrt(((self.ref - out[0]) ** 2).sum(axis=1))
        nn = np.argsort(dist)[:k]
        reach = np.maximum(self.kdist[nn], dist[nn])
        lrd = 1.0 / (reach.mean() + 1e-10)
        return float(self.lrd[nn].mean() / lrd)

    def p_ood(self, f: float) -> float:
        c = self.m["calibration"]
        if c["kind"] == "identity":
            return min(max(f, 0.0), 1.0)
        return float(1.0 / (1.0 + np.exp(-c["steepness"] * (f - self.m["threshold"]))))


class Gate(pb_grpc.GateServicer):
    def __init__(self, models: dict[str, Model]):
        self.models = models

    def Stream(self, request_iterator, context):
        first = next(request_iterator, None)
        if first is None or first.WhichOneof("msg") != "open":
            context.abort(grpc.StatusCode.INVALID_ARGUMENT, "the first message of a stream must be open")
        o = first.open
        model = self.models.get(o.model)
        if model is None:
            context.abort(grpc.StatusCode.NOT_FOUND, f"unknown model {o.model!r}")
        if list(o.channels) != model.channels:
            context.abort(grpc.StatusCode.FAILED_PRECONDITION, "channel layout does not match the model")
        # Answer the open at once (headers), as a gRPC server should; decisions follow per window.
        context.send_initial_metadata(())
        hop = max(1, o.hop)
        m = model.m
        n_filter = max(1, int(round(m["median_filter"]["length"] * m["median_filter"]["at_hop"] / hop)))
        c = len(model.channels)
        buf = collections.deque(maxlen=model.window)
        scores = collections.deque(maxlen=n_filter)
        since = 0
        for req in request_iterator:
            if req.WhichOneof("msg") != "frames":
                continue
            received = time.perf_counter()
            rows = np.asarray(req.frames.samples, np.float32).reshape(-1, c)
            for i, row in enumerate(rows):
                buf.append(row)
                since += 1
                if len(buf) < model.window or since < hop:
                    continue
                since = 0
                seq = req.frames.seq + i
                s = model.score(np.stack(buf))
                scores.append(s)
                d = pb.Decision(seq=seq, device_id=o.device_id, model=o.model, version=m["version"], score=s,
                                threshold=m["threshold"])
                if len(scores) < n_filter:
                    d.reason = pb.REASON_WARM_UP
                else:
                    f = float(np.median(scores))
                    ood = f > m["threshold"]
                    d.filtered_score, d.p_ood = f, model.p_ood(f)
                    d.assist = not ood
                    d.torque_scale = 0.0 if ood else 1.0
                    d.reason = pb.REASON_OUT_OF_DISTRIBUTION if ood else pb.REASON_IN_DISTRIBUTION
                d.server_latency_us = int((time.perf_counter() - received) * 1e6)
                yield d


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repository", type=pathlib.Path, required=True)
    ap.add_argument("--port", type=int, default=50061)
    ap.add_argument("--workers", type=int, default=1024)
    args = ap.parse_args()
    models = {}
    for d in sorted(args.repository.iterdir()):
        versions = sorted((int(v.name), v) for v in d.iterdir() if v.is_dir() and v.name.isdigit()) if d.is_dir() else []
        if versions:
            models[d.name] = Model(versions[-1][1])
    server = grpc.server(futures.ThreadPoolExecutor(max_workers=args.workers))
    pb_grpc.add_GateServicer_to_server(Gate(models), server)
    port = server.add_insecure_port(f"127.0.0.1:{args.port}")
    server.start()
    print(f"grpc listening on 127.0.0.1:{port}", flush=True)
    server.wait_for_termination()
    return 0


if __name__ == "__main__":
    sys.exit(main())
