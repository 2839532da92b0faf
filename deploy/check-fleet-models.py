#!/usr/bin/env python3
"""Do all boxes of a fleet serve the same models? Asks each box's HTTP port for `GET /v1/models`
and compares what a device's stream depends on: the model versions loaded, each version's
bundle (architecture, channels, rate, window, filter, threshold, hold and ramp, mode), each
model's default version and version policy, and the routing groups.

    deploy/check-fleet-models.py https://exogate-0.exogate-headless.exogate.svc:8080 \\
        https://exogate-1.exogate-headless.exogate.svc:8080 \\
        --token-file admin-token --ca-file server-ca.crt

Exit status: 0 every box agrees; 1 the boxes disagree (each difference is printed, per box);
2 a box could not be asked (unreachable, refused, not exogate). With --protect-read (the
shipped compose and Kubernetes settings) the reads need the admin token (--token-file). Only the
Python standard library is used.
"""

from __future__ import annotations

import argparse
import json
import ssl
import sys
import urllib.error
import urllib.request
from typing import Any

# What a box reports per model version that differs by box or load, not by bundle: left out.
LOCAL_FIELDS = {"path", "golden_max_deviation", "stream_state_bytes"}


def fetch(url: str, token: str | None, context: ssl.SSLContext | None, timeout: float) -> dict:
    req = urllib.request.Request(url.rstrip("/") + "/v1/models")
    if token:
        req.add_header("Authorization", f"Bearer {token}")
    with urllib.request.urlopen(req, timeout=timeout, context=context) as r:
        doc = json.load(r)
    if not isinstance(doc, dict) or "models" not in doc or "statuses" not in doc:
        raise ValueError("the answer is not exogate's /v1/models")
    return doc


def fingerprint(doc: dict) -> dict[str, Any]:
    """What must be equal on every box, as comparable keys -> values."""
    out: dict[str, Any] = {}
    for m in doc["models"]:
        key = f"model {m['name']} v{m['version']}"
        out[key] = {k: v for k, v in sorted(m.items()) if k not in LOCAL_FIELDS | {"default"}}
    for s in doc["statuses"]:
        out[f"model {s['name']}: default version"] = s.get("default_version")
        out[f"model {s['name']}: version policy"] = s.get("policy")
    out["routing"] = doc.get("routing") or {}
    return out


def compare(prints: dict[str, dict[str, Any]]) -> list[str]:
    """The differences, one line each; empty when every box agrees."""
    boxes = list(prints)
    keys = sorted({k for p in prints.values() for k in p})
    lines = []
    for k in keys:
        values = {b: json.dumps(prints[b].get(k, "<absent>"), sort_keys=True) for b in boxes}
        if len(set(values.values())) > 1:
            groups: dict[str, list[str]] = {}
            for b, v in values.items():
                groups.setdefault(v, []).append(b)
            lines.append(f"{k}:")
            for v, bs in groups.items():
                shown = "not loaded" if v == '"<absent>"' else (v if len(v) <= 160 else v[:157] + "...")
                lines.append(f"    {', '.join(bs)}: {shown}")
    return lines


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("boxes", nargs="+", metavar="URL",
                    help="each box's HTTP base URL, e.g. https://exogate-0.exogate-headless.exogate.svc:8080")
    ap.add_argument("--token-file", help="the admin token (needed with --protect-read)")
    ap.add_argument("--ca-file", help="the CA that signed the servers' certificates (https)")
    ap.add_argument("--timeout", type=float, default=10.0, help="seconds per box (default 10)")
    args = ap.parse_args(argv)
    if len(set(args.boxes)) != len(args.boxes):
        ap.error("a box is listed twice")
    token = None
    if args.token_file:
        with open(args.token_file, encoding="utf-8") as f:
            token = f.read().strip()
    context = ssl.create_default_context(cafile=args.ca_file) if args.ca_file else None
    prints: dict[str, dict[str, Any]] = {}
    failed = False
    for url in args.boxes:
        try:
            prints[url] = fingerprint(fetch(url, token, context, args.timeout))
        except (OSError, ValueError, KeyError, urllib.error.URLError) as e:
            print(f"{url}: cannot read its models: {e}", file=sys.stderr)
            failed = True
    if failed:
        return 2
    diff = compare(prints)
    if diff:
        print(f"the {len(prints)} boxes disagree:")
        print("\n".join(diff))
        return 1
    models = sorted(k.removeprefix("model ") for k in next(iter(prints.values())) if k.startswith("model ")
                    and ":" not in k)
    print(f"all {len(prints)} boxes serve the same models: {', '.join(models)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
