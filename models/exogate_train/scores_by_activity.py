"""Where each activity's raw window scores fall against each bundle's threshold.

A model can rank ID below OOD (a high AUROC) and still let OOD through when the threshold (the
99.5th percentile of its training scores) sits above most OOD scores: this table shows which of
the two limits a model. Per bundle of a repository and per activity of a labelled dataset: the
10th, 50th and 90th percentile of the raw window score (every window, hop 1 by default), each as a
multiple of the threshold (so > 1 disengages), and the share of windows above the threshold; plus
the training scores' median and 99.5th percentile (from the training log) on the same scale.

    python -m exogate_train.scores_by_activity --repository DIR --data TEST_DIR [--hop 1] [--json F] [--markdown F]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from .bundle import Scorer, read_manifest
from .data import load_dataset
from .evaluation import score_dataset


def table(repository: str | Path, data: str | Path, hop: int = 1) -> dict:
    ds = load_dataset(data)
    out: dict = {"data": ds.dataset_id, "hop": hop, "models": {}}
    for mdir in sorted(p for p in Path(repository).iterdir() if p.is_dir()):
        versions = sorted((v for v in mdir.iterdir() if v.name.isdigit()), key=lambda v: int(v.name))
        if not versions:
            continue
        b = versions[-1]
        m = read_manifest(b)
        thr = m["threshold"]
        trials = score_dataset(Scorer(b, m, threads=1), ds, m["window"], hop)
        scores = np.concatenate([t.scores for t in trials])
        acts = np.concatenate([t.activity for t in trials])
        ood = np.concatenate([t.ood for t in trials])
        ok = np.isfinite(scores)
        rows = {}
        for a in sorted(set(acts.tolist())):
            s = scores[ok & (acts == a)]
            if len(s) == 0:
                continue
            q = np.percentile(s, [10, 50, 90]) / thr
            rows[a] = {"ood": bool(ood[acts == a].max()), "windows": int(len(s)),
                       "p10": float(q[0]), "p50": float(q[1]), "p90": float(q[2]),
                       "above_threshold": float((s > thr).mean())}
        log = json.loads((b / "training_log.json").read_text()) if (b / "training_log.json").is_file() else {}
        ts = log.get("train_scores", {})
        out["models"][m["name"]] = {
            "architecture": m["architecture"], "threshold": thr, "activities": rows,
            "train_p50": ts["p50"] / thr if "p50" in ts else None,
            "train_p99_5": ts["p99.5"] / thr if "p99.5" in ts else None,
        }
    return out


def markdown(t: dict) -> str:
    lines = [f"Raw window scores on `{t['data']}` (hop {t['hop']}) as multiples of each model's threshold: "
             "p10 / p50 / p90, and the share of windows above it (disengaging before the filter).", "",
             "| model | activity | label | p10 | p50 | p90 | above threshold |", "|---|---|---|---|---|---|---|"]
    for name, m in t["models"].items():
        if m["train_p50"] is not None:
            lines.append(f"| {name} | *training windows* | ID | | {m['train_p50']:.2f} | | 0.5 % (by definition) |")
        for a, r in m["activities"].items():
            lines.append(f"| {name} | {a} | {'OOD' if r['ood'] else 'ID'} | {r['p10']:.2f} | {r['p50']:.2f} | "
                         f"{r['p90']:.2f} | {100 * r['above_threshold']:.1f} % |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m exogate_train.scores_by_activity", description=__doc__.split("\n\n")[0])
    ap.add_argument("--repository", required=True)
    ap.add_argument("--data", required=True)
    ap.add_argument("--hop", type=int, default=1)
    ap.add_argument("--json")
    ap.add_argument("--markdown")
    a = ap.parse_args(argv)
    t = table(a.repository, a.data, a.hop)
    md = markdown(t)
    if a.json:
        Path(a.json).write_text(json.dumps(t, indent=1) + "\n")
    if a.markdown:
        Path(a.markdown).write_text(md)
    print(md, end="")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
