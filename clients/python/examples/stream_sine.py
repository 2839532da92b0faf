#!/usr/bin/env python3
"""Streams synthetic sine-wave frames for one virtual exoskeleton at its sample rate and prints
the gate's decisions, plus what the control loop sees (`current()`) once a second.

    python clients/python/examples/stream_sine.py --server 127.0.0.1:50051 --seconds 10
"""

import argparse
import math
import threading
import time

from exogate_client import CHANNELS, GateClient, StreamRefused

# Amplitudes well inside the valid ranges: accel (g), gyro (deg/s), ankle angle (deg), velocity.
AMPLITUDE = (0.8, 0.8, 0.8, 120.0, 120.0, 120.0, 15.0, 90.0)


def sample(t: int, rate: float, hz: float) -> list:
    x = t / rate
    return [
        AMPLITUDE[ch % 8] * math.sin(2 * math.pi * hz * x + ch) + (1.0 if ch % 8 == 1 else 0.0)
        for ch in range(len(CHANNELS))
    ]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--server", default="127.0.0.1:50051", help="gate server host:port")
    ap.add_argument("--model", default="ensemble-gait-phase")
    ap.add_argument("--device", default="exo-sine")
    ap.add_argument("--rate", type=float, default=175.0, help="sample rate (Hz)")
    ap.add_argument("--hop", type=int, default=35, help="samples between decisions")
    ap.add_argument("--deadline", type=float, default=None, help="watchdog deadline (s); default one period")
    ap.add_argument("--gait-hz", type=float, default=1.8, help="frequency of the synthetic movement")
    ap.add_argument("--seconds", type=float, default=10.0)
    args = ap.parse_args()

    client = GateClient(args.server, args.device, args.model, CHANNELS, args.rate, hop=args.hop,
                        deadline=args.deadline).start()
    try:
        client.wait_ready(timeout=10)
    except StreamRefused as e:
        print(f"refused: {e}")
        return 2
    except TimeoutError:
        print(f"no stream to {args.server} within 10 s (still retrying in the background)")

    def printer():
        for d in client.decisions():
            score = "-" if d.score is None else f"{d.score:.3f}"
            print(f"decision seq={d.seq:6d} assist={d.assist!s:5} torque={d.torque_scale:.2f} "
                  f"reason={d.reason.value:20} score={score:>7} latency={d.server_latency_s * 1e3:.1f} ms"
                  f"{'  ' + d.detail if d.detail else ''}")

    threading.Thread(target=printer, daemon=True).start()
    start = time.monotonic()
    seq = 0
    next_report = start + 1.0
    while time.monotonic() - start < args.seconds:  # the control loop
        wait = start + seq / args.rate - time.monotonic()
        if wait > 0:
            time.sleep(wait)
        client.push_samples(seq, sample(seq, args.rate, args.gait_hz))
        seq += 1
        state = client.current()
        if time.monotonic() >= next_report:
            next_report += 1.0
            print(f"control loop: t={time.monotonic() - start:5.1f} s seq={seq} assist={state.assist} "
                  f"torque={state.torque_scale:.2f} reason={state.reason.value} age={state.age * 1e3:.0f} ms")
    client.close()
    print(f"stats: {client.stats()}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
