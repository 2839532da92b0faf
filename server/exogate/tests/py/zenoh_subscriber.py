"""A Zenoh subscriber in Python (eclipse-zenoh), driven by tests/observability.rs.

Connects to one endpoint (peer mode, no scouting, no listener), subscribes to --key, prints
"ready" once a sample arrives on --ready-key (the server then routes to this session), then one
JSON line {"key": ..., "value": <decoded JSON payload>} per sample on --key, until killed.
"""

import argparse
import json
import sys
import threading

import zenoh


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--connect", required=True)
    ap.add_argument("--key", required=True)
    ap.add_argument("--ready-key", required=True)
    ap.add_argument("--timeout", type=float, default=30.0)
    args = ap.parse_args()

    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("connect/endpoints", json.dumps([args.connect]))
    conf.insert_json5("listen/endpoints", "[]")
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "false")
    with zenoh.open(conf) as session:
        ready = threading.Event()
        sub = session.declare_subscriber(args.key)
        ready_sub = session.declare_subscriber(args.ready_key, lambda _s: ready.set())
        if not ready.wait(args.timeout):
            print("no sample on the ready key", file=sys.stderr)
            return 1
        ready_sub.undeclare()
        print("ready", flush=True)
        for sample in sub:
            value = json.loads(sample.payload.to_bytes())
            try:
                print(json.dumps({"key": str(sample.key_expr), "value": value}), flush=True)
            except BrokenPipeError:
                return 0
    return 0


if __name__ == "__main__":
    sys.exit(main())
