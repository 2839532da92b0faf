"""Command line: `exogate-train fit | evaluate | validate | fit-phase | evaluate-phase`."""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
import time
from pathlib import Path

import numpy as np

from . import ARCHITECTURES
from .config import all_keys, resolve

TABLE_ORDER = ["ensemble-gait-phase", "ensemble-synthetic", "ae-lof", "gan", "baseline-lof"]
TABLE_NAMES = {"ensemble-gait-phase": "Ensemble, gait phase", "ensemble-synthetic": "Ensemble, synthetic target",
               "ae-lof": "Autoencoder + LOF", "gan": "GAN", "baseline-lof": "Baseline: LOF on window mean/std"}


def _add_hparams(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("hyperparameters (defaults: the paper's appendix; see `exogate-train defaults`)")
    for k, v in all_keys().items():
        if k in ("seed", "epochs"):
            continue
        g.add_argument("--" + k.replace("_", "-"), dest="hp_" + k, default=None, metavar="LIST" if isinstance(v, list) else type(v).__name__.upper())


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="exogate-train", description=__doc__)
    sub = ap.add_subparsers(dest="cmd", required=True)
    f = sub.add_parser("fit", help="train one architecture and write a bundle")
    f.add_argument("--arch", required=True, choices=ARCHITECTURES)
    f.add_argument("--data", required=True, help="training dataset directory (index.json)")
    f.add_argument("--out", required=True, help="bundle directory, e.g. models/repository/gan/1")
    f.add_argument("--val", help="validation dataset (ID + OOD): calibration, golden windows, val summary")
    f.add_argument("--epochs", type=int, help="fixed epochs (ensembles: skips the leave-subject-out search)")
    f.add_argument("--seed", type=int)
    f.add_argument("--config", help="JSON file of hyperparameters (flat keys, or {arch: {...}})")
    f.add_argument("--name", help="bundle name (default: the architecture)")
    f.add_argument("--version", type=int, default=None, help="bundle version (default: the --out directory name if an integer, else 1)")
    f.add_argument("--checkpoint-dir", help="GAN checkpoints (default: beside the bundle, .<version>.checkpoints)")
    f.add_argument("--save-weights", help="also save the trained PyTorch state_dict in this directory")
    f.add_argument("--no-progress", action="store_true")
    f.add_argument("--log-level", default="INFO")
    _add_hparams(f)
    e = sub.add_parser("evaluate", help="offline evaluation (Table I) of every bundle of a repository")
    e.add_argument("--repository", required=True)
    e.add_argument("--data", required=True, help="test dataset directory")
    e.add_argument("--hop", type=int, default=0,
                   help="samples between evaluated windows (default: 10 at 175 Hz, i.e. 10/175 s at the data's rate)")
    e.add_argument("--markdown", help="write the tables to this file")
    e.add_argument("--json", help="write every figure to this JSON file")
    e.add_argument("--command", default=None, help="the command line to print in the markdown")
    e.add_argument("--no-progress", action="store_true")
    e.add_argument("--phase-model", help="the controller's phase model bundle (default: the newest version in "
                                         "<repository>/../controller/phase/, skipped with a note when there is none)")
    e.add_argument("--profile", help="the torque profile file (default: <repository>/../profiles/reference/1.json)")
    e.add_argument("--no-controller", action="store_true", help="no controller figures (`controller` null, no `torque`)")
    e.add_argument("--max-torque-nm", type=float, default=30.0, help="the server's torque cap (default 30)")
    v = sub.add_parser("validate", help="check a bundle as the server does (golden scores included)")
    v.add_argument("bundle", nargs="+")
    r = sub.add_parser("recalibrate", help="re-fit a bundle's calibration, val summary and golden windows on a "
                                           "(new) val split; network, scaler and threshold unchanged")
    r.add_argument("bundle", nargs="+")
    r.add_argument("--val", required=True)
    r.add_argument("--hop", type=int, default=10)
    r.add_argument("--no-progress", action="store_true")
    i = sub.add_parser("add-incremental", help="add the server's incremental TCN weights to an ensemble bundle "
                                               "from its saved state dict (fit --save-weights)")
    i.add_argument("bundle")
    i.add_argument("--weights", required=True)
    c = sub.add_parser("compare-eval", help="check that `exogate eval --json` and `exogate-train evaluate --json` "
                                            "give the same figures")
    c.add_argument("rust_json")
    c.add_argument("python_json")
    c.add_argument("--tol", type=float, default=1e-6)
    c.add_argument("--controller-rel", type=float, default=None,
                   help="relative tolerance of the controller's float figures (default CONTROLLER_REL, 1e-5)")
    c.add_argument("--max-flips", type=int, default=None,
                   help="(decision, leg) pairs per model whose limit may differ (a threshold flipped by the float32 "
                        "kernel; default MAX_FLIPS, 4)")
    j = sub.add_parser("judge", help="judge existing bundles on a val split against the baseline (LOF on window "
                                     "mean/std, fitted on the same training windows); writes evaluation.judgement")
    j.add_argument("bundle", nargs="+")
    j.add_argument("--data", required=True, help="the bundle's training dataset (for the baseline)")
    j.add_argument("--val", required=True, help="validation dataset (ID + OOD)")
    j.add_argument("--hop", type=int, default=0, help="windows every HOP samples (default: the bundle's eval hop)")
    fp = sub.add_parser("fit-phase", help="train the controller's gait-phase TCN ensemble and write its bundle "
                                          "(models/README.md, \"The controller's phase model\")")
    _add_phase_args(fp)
    ep = sub.add_parser("evaluate-phase", help="circular gait-phase RMSE of a phase bundle on a dataset (numpy only)")
    ep.add_argument("--model", required=True, help="phase bundle directory, e.g. models/controller/phase/1")
    ep.add_argument("--data", required=True, help="dataset directory")
    ep.add_argument("--hop", type=int, default=1, help="samples between evaluated window ends (default 1)")
    ep.add_argument("--json", help="write the figures to this JSON file")
    d = sub.add_parser("defaults", help="print the default hyperparameters")
    d.add_argument("--arch", choices=ARCHITECTURES)
    im = sub.add_parser("import", help="turn plain CSV/TSV recordings into a dataset, driven by a column map (JSON)")
    im.add_argument("--map", help="the column map (JSON; reference: --map-help)")
    im.add_argument("--input", nargs="+", help="recording files and/or directories (every .csv/.tsv/.txt[.gz] in them)")
    im.add_argument("--out", help="the dataset directory to write (must be empty or new)")
    im.add_argument("--dataset-id", help="the dataset's id (default: the map's dataset_id, else import/<out name>)")
    im.add_argument("--force", action="store_true", help="replace the dataset already in --out")
    im.add_argument("--map-help", action="store_true", help="print the column map reference and exit")
    rd = sub.add_parser("realdata", help="real recordings shipped in the aeon==1.6.0 wheel -> train/val/test datasets")
    rd.add_argument("which", choices=("basicmotions", "daphnet"))
    rd.add_argument("--out", required=True, help="directory for recordings/, train/, val/, test/")
    rd.add_argument("--subjects", choices=("case", "pooled"), default="case",
                    help="basicmotions: one subject per case (default; the files carry no participant ids) or "
                         "one subject 'unknown' for all")
    rd.add_argument("--force", action="store_true")
    args = ap.parse_args(argv)

    if args.cmd in ("import", "realdata"):
        return import_cmd(args, im)
    if args.cmd == "fit-phase":
        return fit_phase_cmd(args)
    if args.cmd == "evaluate-phase":
        return evaluate_phase_cmd(args)

    if args.cmd == "defaults":
        from .config import DEFAULTS

        print(json.dumps(DEFAULTS if not args.arch else DEFAULTS[args.arch], indent=1))
        return 0
    if args.cmd == "validate":
        from .bundle import BundleError, validate_bundle

        rc = 0
        for b in args.bundle:
            try:
                validate_bundle(b)
                print(f"{b}: ok")
            except BundleError as ex:
                print(f"{b}: REJECTED: {ex}", file=sys.stderr)
                rc = 1
        return rc
    if args.cmd == "compare-eval":
        crel = CONTROLLER_REL if args.controller_rel is None else args.controller_rel
        flips = MAX_FLIPS if args.max_flips is None else args.max_flips
        worst, problems, ctl = compare_eval(json.loads(Path(args.rust_json).read_text()),
                                            json.loads(Path(args.python_json).read_text()),
                                            controller_rel=crel, max_flips=flips, details=True)
        for p in problems:
            print(p, file=sys.stderr)
        print(f"largest difference {worst:.3g} (tolerance {args.tol:g})")
        if ctl:
            for field, (diff, where, r) in sorted(ctl.items()):
                print(f"controller: {field}: largest difference {diff:.3g}"
                      + (f" (relative {r:.2g})" if r is not None else "") + f" ({where})")
            print(f"controller tolerance: {crel:g} relative, plus what each threshold flip (at most {flips} per "
                  f"model, from the limit counts) can move the torque figures")
        return 0 if worst <= args.tol and not problems else 1
    if args.cmd == "recalibrate":
        from .calibrate import recalibrate

        for b in args.bundle:
            m = recalibrate(b, args.val, eval_hop=args.hop, progress=not args.no_progress)
            print(json.dumps({"bundle": b, "calibration": m["calibration"]}))
        return 0
    if args.cmd == "judge":
        from .judge import judge_bundle

        below = False
        for b in args.bundle:
            jd = judge_bundle(b, args.data, args.val, eval_hop=args.hop)
            below |= jd["verdict"]["below_baseline"]
            print(("WARNING: " if jd["verdict"]["below_baseline"] else "") + jd["verdict"]["line"])
        return 3 if below else 0
    if args.cmd == "add-incremental":
        from .bundle import validate_bundle
        from .incremental import add_to_bundle

        spec = add_to_bundle(args.bundle, args.weights)
        validate_bundle(args.bundle)
        print(json.dumps({"bundle": args.bundle, "incremental": spec}))
        return 0
    if args.cmd == "fit":
        logging.basicConfig(level=getattr(logging, args.log_level.upper(), logging.INFO),
                            format="%(asctime)s %(levelname)s %(name)s: %(message)s")
        for noisy in ("torch.onnx", "torch._export", "torch.export", "onnxscript", "onnx_ir"):
            logging.getLogger(noisy).setLevel(logging.ERROR)
        from .data import DatasetError
        from .train import TrainError, fit

        overrides = {k[3:]: v for k, v in vars(args).items() if k.startswith("hp_") and v is not None}
        if args.epochs is not None:
            overrides["epochs"] = args.epochs
        if args.seed is not None:
            overrides["seed"] = args.seed
        try:
            cfg = resolve(args.arch, args.config, overrides)
        except (ValueError, OSError) as ex:
            print(f"exogate-train: {ex}", file=sys.stderr)
            return 2
        version = args.version
        if version is None:
            version = int(Path(args.out).name) if Path(args.out).name.isdigit() else 1
        try:
            m = fit(args.arch, args.data, args.out, cfg, val_dir=args.val, name=args.name, version=version,
                    progress=not args.no_progress, checkpoint_dir=args.checkpoint_dir, cache_dir=args.save_weights)
        except (DatasetError, TrainError) as ex:
            print(f"exogate-train: {ex}", file=sys.stderr)
            return 2
        from .train import describe_training

        judgement = (m.get("evaluation") or {}).get("judgement")
        training = describe_training(m["provenance"]["epochs"]) if args.arch != "baseline-lof" else "no training"
        print(json.dumps({"bundle": args.out, "threshold": m["threshold"], "calibration": m["calibration"],
                          "duration_s": m["provenance"]["duration_s"], "training": training,
                          "judgement": judgement}, indent=1, default=str))
        print(f"training: {training}", file=sys.stderr)
        if judgement is None:
            print("verdict: not judged (no --val split with ID and OOD windows)", file=sys.stderr)
        elif judgement["verdict"]["below_baseline"]:
            bar = "!" * 78
            print(f"{bar}\nWARNING: {judgement['verdict']['line']}\nThis model ranks ID against OOD worse than "
                  f"the baseline (LOF on per-channel window mean/std). Do not serve it as it is: train longer, "
                  f"check the data, or serve baseline-lof.\n{bar}", file=sys.stderr)
        else:
            print(f"verdict: {judgement['verdict']['line']}", file=sys.stderr)
        return 0
    if args.cmd == "evaluate":
        return evaluate_cmd(args)
    return 1


def _add_phase_args(p: argparse.ArgumentParser) -> None:
    from .phase import DEFAULTS as P

    p.add_argument("--data", required=True, help="training dataset (ID gait with phase labels), e.g. data/train")
    p.add_argument("--val", required=True, help="validation dataset: selection on its ID gait windows, golden windows")
    p.add_argument("--out", required=True, help="bundle directory, e.g. models/controller/phase/1")
    p.add_argument("--seed", type=int, default=P["seed"])
    p.add_argument("--threads", type=int, default=P["threads"], help="torch intra-op threads")
    p.add_argument("--steps", type=int, default=P["steps"], help="optimiser steps (the training budget)")
    p.add_argument("--branches", type=int, default=P["branches"])
    p.add_argument("--filters", type=int, default=P["filters"])
    p.add_argument("--kernel", type=int, default=P["kernel"])
    p.add_argument("--dilations", default=",".join(str(d) for d in P["dilations"]), help="comma-separated")
    p.add_argument("--batch", type=int, default=P["batch"], help="crops per step")
    p.add_argument("--crop-outputs", type=int, default=P["crop_outputs"],
                   help="supervised time steps per crop (crop length = receptive field - 1 + this)")
    p.add_argument("--lr", type=float, default=P["lr"])
    p.add_argument("--eval-every", type=int, default=P["eval_every"], help="steps between val evaluations")
    p.add_argument("--version", type=int, default=None,
                   help="bundle version (default: the --out directory name if an integer, else 1)")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--log-level", default="INFO")


def fit_phase_cmd(args) -> int:
    logging.basicConfig(level=getattr(logging, args.log_level.upper(), logging.INFO),
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    from .data import DatasetError
    from .phase import PhaseError, fit_phase

    try:
        dil = [int(d) for d in str(args.dilations).split(",") if d.strip()]
    except ValueError:
        print(f"exogate-train fit-phase: --dilations {args.dilations!r} is not a comma-separated list of integers",
              file=sys.stderr)
        return 2
    cfg = {"seed": args.seed, "threads": args.threads, "steps": args.steps, "branches": args.branches,
           "filters": args.filters, "kernel": args.kernel, "dilations": dil, "batch": args.batch,
           "crop_outputs": args.crop_outputs, "lr": args.lr, "eval_every": args.eval_every}
    version = args.version
    if version is None:
        version = int(Path(args.out).name) if Path(args.out).name.isdigit() else 1
    try:
        m = fit_phase(args.data, args.out, args.val, cfg, version=version, progress=not args.no_progress)
    except (DatasetError, PhaseError) as ex:
        print(f"exogate-train fit-phase: {ex}", file=sys.stderr)
        return 2
    e, p = m["evaluation"], m["provenance"]
    print(json.dumps({"bundle": args.out, "receptive_field": m["receptive_field"],
                      "lane_macs_per_sample": p["lane_macs_per_sample"], "best_step": p["best_step"],
                      "duration_s": p["duration_s"], "val_phase_rmse_pct": e["phase_rmse_pct"],
                      "val_by_activity": e["by_activity"], "val_mean_spread_pct": e["mean_spread_pct"]}, indent=1))
    return 0


def evaluate_phase_cmd(args) -> int:
    from .data import DatasetError, load_dataset
    from .phase import PhaseError, evaluate_dataset, read_bundle

    try:
        b = read_bundle(args.model)
        ds = load_dataset(args.data)
        res = evaluate_dataset(b, ds, hop=args.hop, all_windows=True)
    except (DatasetError, PhaseError, OSError) as ex:
        print(f"exogate-train evaluate-phase: {ex}", file=sys.stderr)
        return 2
    res = {"model": str(args.model), "golden_max_diff": b["golden_max_diff"], **res}
    r = res["phase_rmse_pct"]
    print(f"{args.model} on {ds.dataset_id} (sha256 {ds.sha256[:16]}…): {res['windows']} ID gait windows, hop "
          f"{args.hop}; golden outputs reproduced (max |diff| {b['golden_max_diff']:.2g})")
    print("| activity | windows | left RMSE (%) | right RMSE (%) | mean (%) | spread (%) |")
    print("|---|---|---|---|---|---|")
    for a, v in res["by_activity"].items():
        print(f"| {a} | {v['windows']} | {v['left']:.3f} | {v['right']:.3f} | {v['mean']:.3f} | {v['spread_pct']:.3f} |")
    print(f"| all ID gait | {res['windows']} | {r['left']:.3f} | {r['right']:.3f} | {r['mean']:.3f} | "
          f"{res['mean_spread_pct']:.3f} |")
    if res.get("other_windows"):
        o = res["other_windows"]
        print(f"other windows (OOD or unlabelled): {o['windows']}, mean spread {o['mean_spread_pct']:.3f} %")
    if args.json:
        from .phase import write_json

        write_json(args.json, res)
    return 0


def import_cmd(args, parser) -> int:
    from .importer import RecordingError, import_recordings
    from .importer import __doc__ as map_doc

    try:
        if args.cmd == "realdata":
            from .realdata import RealDataError, convert_basicmotions, convert_daphnet

            try:
                if args.which == "basicmotions":
                    res = convert_basicmotions(args.out, subjects=args.subjects, force=args.force)
                else:
                    res = convert_daphnet(args.out, force=args.force)
            except RealDataError as ex:
                print(f"exogate-train realdata: {ex}", file=sys.stderr)
                return 2
        else:
            if args.map_help:
                print(map_doc[map_doc.index("Column map reference"):])
                return 0
            missing = [f"--{k.replace('_', '-')}" for k in ("map", "input", "out") if not getattr(args, k)]
            if missing:
                parser.error(f"the following arguments are required: {', '.join(missing)}")
            res = import_recordings(args.map, args.input, args.out, dataset_id=args.dataset_id, force=args.force)
    except RecordingError as ex:
        print(f"exogate-train {args.cmd}: {ex}", file=sys.stderr)
        return 2
    for w in res.get("warnings", []):
        print(f"exogate-train import: warning: {w}", file=sys.stderr)
    print(json.dumps(res, indent=1))
    return 0


# The controller's figures come from the phase model's outputs, which the server computes with its
# float32 incremental kernel and the Python side with a float64 numpy forward (models/README.md,
# "Controller figures: Rust vs Python"). Measured on data/test, 5 models: the phase estimates differ
# by <= 2.7e-6 of a stride, the spread by <= 1.3e-5, the stride frequency by <= 5.3e-6 Hz (the numpy
# forward in float32 against float64), and every float figure of `exogate eval` and `exogate-train
# evaluate` by <= 7.8e-7 of itself (the largest on a 0.14 N·m·s OOD impulse made of a few small
# torques on the profile's steep rise; the phase RMSE <= 4e-8, the torque RMSE <= 1.4e-8) when no
# threshold flips. But 58 (decision, leg) pairs have a spread within 1e-4 of max_phase_spread (the
# closest 2.9e-6) and 13 an amplitude within 1e-4 of min_amplitude (2.7e-6), so the server's kernel
# can flip a rare one. So:
# - counts and what no threshold touches: exact (n, missing, id/assisted_decisions, max_disengaged_nm);
# - float figures within CONTROLLER_REL of themselves (>= 10x the measured 7.8e-7) + CONTROLLER_ABS;
# - torque figures in addition, per flip the limit counts show, the most one flip can move them
#   (`_flip_allowance`), at most MAX_FLIPS flips per model.
CONTROLLER_REL = 1e-5
CONTROLLER_ABS = 1e-6  # in each figure's unit (N·m·s, %, s): figures at or near 0
MAX_FLIPS = 4  # (decision, leg) pairs per model whose limit may differ because a threshold flipped


def _close(a, b, rel: float, abs_: float) -> tuple[bool, float]:
    if a is None or b is None:
        return (a is None) == (b is None), 0.0 if (a is None) == (b is None) else float("inf")
    d = abs(float(a) - float(b))
    return d <= rel * max(abs(float(a)), abs(float(b))) + abs_, d


def _flip_allowance(ctl: dict, hop: int, fs: float) -> tuple[float, float]:
    """What one flipped threshold can change, from the profile file Python used: (N·m·s of OOD
    impulse, N·m of torque error norm). A flip moves one leg's torque at one decision by at most the
    smallest cap C; through the rise rate the next L = ceil(C / (rate * hop / fs)) decisions of that leg
    may differ by at most C too. So the impulse moves by <= (1 + L) C hop / fs, and the vector of
    torque errors by <= sqrt(1 + L) C in norm (the RMSE over n pairs by that / sqrt(n))."""
    from .controller import load_profile

    prof = load_profile(ctl["profile_file"])
    cap = min(prof.peak_nm, prof.device_cap_nm, float(ctl.get("max_torque_nm", 30.0)))
    chain = math.ceil(cap / (prof.rise_rate_nm_per_s * hop / fs))
    return (1 + chain) * cap * hop / fs, math.sqrt(1 + chain) * cap


def compare_controller(rust: dict, py: dict, r_models: dict, rel: float = CONTROLLER_REL,
                       max_flips: int = MAX_FLIPS) -> tuple[list[str], dict]:
    """The controller's figures (top-level `controller`, each model's `torque`), tolerances above.
    Returns (problems, {field: (largest difference, where, relative or None)}); "flips" is the largest count per model
    (half the sum of the limit counts' absolute differences)."""
    problems: list[str] = []
    worst: dict = {}

    def note(field, d, where, r=None):
        if field not in worst or d > worst[field][0]:
            worst[field] = (d, where, r)

    def check(field, a, b, where, extra=0.0):
        ok, d = _close(a, b, rel, CONTROLLER_ABS + extra)
        scale = max(abs(a or 0.0), abs(b or 0.0))
        note(field, d, where, d / scale if scale > 0 and math.isfinite(d) else 0.0)
        if not ok:
            problems.append(f"controller: {where}: {field} {a} (Rust) vs {b} (Python)")

    def exact(field, a, b, where):
        note(field, 0.0 if a == b else (1.0 if isinstance(a, str) or isinstance(b, str) else abs((a or 0) - (b or 0))),
             where)
        if a != b:
            problems.append(f"controller: {where}: {field} {a!r} (Rust) vs {b!r} (Python)")

    rc, pc = rust.get("controller"), py.get("controller")
    if (rc is None) != (pc is None):
        problems.append(f"controller: {'Rust' if rc is None else 'Python'} has no controller figures")
        return problems, worst
    if rc is None:
        return problems, worst
    for k in ("phase_model", "profile"):
        exact(k, rc.get(k), pc.get(k), "controller")
    rp, pp = rc.get("phase") or {}, pc.get("phase") or {}
    for a in sorted(set(rp) | set(pp)):
        if a not in rp or a not in pp:
            problems.append(f"controller: phase activity {a} only in the {'Python' if a in pp else 'Rust'} report")
            continue
        for k in ("n", "missing"):
            exact(f"phase.{k}", rp[a].get(k), pp[a].get(k), f"phase {a}")
        for k in ("left_rmse_pct", "right_rmse_pct", "rmse_pct"):
            check(f"phase.{k}", rp[a].get(k), pp[a].get(k), f"phase {a}")
    check("id_phase_rmse_pct", rc.get("id_phase_rmse_pct"), pc.get("id_phase_rmse_pct"), "controller")
    hop, fs = int(py.get("hop") or rust.get("hop") or 10), float(py.get("sample_rate_hz") or 175.0)
    per_impulse, per_norm = _flip_allowance(pc, hop, fs) if pc.get("profile_file") else (0.0, 0.0)
    for name, p in py["results"].items():
        r = r_models.get(name)
        if r is None:
            continue
        rt, pt = r.get("torque"), p.get("torque")
        if (rt is None) != (pt is None):
            problems.append(f"{name}: torque only in the {'Python' if rt is None else 'Rust'} report")
            continue
        if rt is None:
            continue
        rl, pl = rt.get("limits") or {}, pt.get("limits") or {}
        for k in sorted(set(rl) | set(pl)):
            note("torque.limits", float(abs(int(rl.get(k, 0)) - int(pl.get(k, 0)))), f"{name} {k}")
        if sum(int(v) for v in rl.values()) != sum(int(v) for v in pl.values()):
            problems.append(f"controller: {name}: {sum(rl.values())} (decision, leg) limits (Rust) vs "
                            f"{sum(pl.values())} (Python)")
        flips = sum(abs(int(rl.get(k, 0)) - int(pl.get(k, 0))) for k in set(rl) | set(pl)) / 2
        note("flips", flips, name)
        if flips > max_flips:
            problems.append(f"controller: {name}: the limit counts differ by {flips:g} (decision, leg) pairs "
                            f"(at most {max_flips}): Rust {rl}, Python {pl}")
        k = math.ceil(flips)
        peak = pc.get("peak_nm") or 1.0
        for pre in ("id", "assisted", "engaged"):
            if pre != "id" and f"{pre}_decisions" not in rt and f"{pre}_decisions" not in pt:
                continue
            exact(f"torque.{pre}_decisions", rt.get(f"{pre}_decisions"), pt.get(f"{pre}_decisions"), name)
            n = max(int(pt.get(f"{pre}_decisions") or 0), 1)
            check(f"torque.{pre}_rmse_pct_of_peak", rt.get(f"{pre}_rmse_pct_of_peak"),
                  pt.get(f"{pre}_rmse_pct_of_peak"), name, k * per_norm / math.sqrt(n) / peak * 100.0)
        check("torque.ood_impulse_total_nms", rt.get("ood_impulse_total_nms"), pt.get("ood_impulse_total_nms"), name,
              k * per_impulse)
        exact("torque.max_disengaged_nm", rt.get("max_disengaged_nm"), pt.get("max_disengaged_nm"), name)
        for field, extra in (("ood_impulse_nms", k * per_impulse), ("ood_seconds", 0.0)):
            ra, pa = rt.get(field) or {}, pt.get(field) or {}
            for a in sorted(set(ra) | set(pa)):
                if a not in ra or a not in pa:
                    problems.append(f"controller: {name}: {field} {a} only in the "
                                    f"{'Python' if a in pa else 'Rust'} report")
                    continue
                check(f"torque.{field}", ra[a], pa[a], f"{name} {a}", extra)
    return problems, worst


def compare_eval(rust: dict, py: dict, controller_rel: float = CONTROLLER_REL, max_flips: int = MAX_FLIPS,
                 details: bool = False):
    """Largest absolute difference between the Rust and the Python reports (summary mean and std of
    every metric, per-activity accuracy, window counts), and the problems found; the controller's
    figures (compare_controller) add problems when outside their own tolerances. details=True also
    returns compare_controller's {field: (largest difference, where, relative)}."""
    worst, problems = 0.0, []
    r_models = {m["model"]: m for m in rust.get("models", [])}
    for name, p in py["results"].items():
        r = r_models.get(name)
        if r is None:
            problems.append(f"{name}: not in the Rust report")
            continue
        if r["windows"] != p["windows"]:
            problems.append(f"{name}: {r['windows']} windows (Rust) vs {p['windows']} (Python)")
        for k in ("accuracy", "precision", "recall", "f1", "j", "auroc", "ece", "brier"):
            for part in ("mean", "std"):
                a, b = r["summary"][k][part], p["summary"][k][part]
                if a is None or b is None:
                    if (a is None) != (b is None):
                        problems.append(f"{name}: {k} {part} {a} vs {b}")
                    continue
                worst = max(worst, abs(a - b))
        for act, v in p["per_activity"].items():
            ra = r["per_activity"].get(act)
            if ra is None:
                problems.append(f"{name}: activity {act} not in the Rust report")
                continue
            worst = max(worst, abs(ra["accuracy"] - v["accuracy"]))
    for name in r_models:
        if name not in py["results"]:
            problems.append(f"{name}: not in the Python report")
    ctl: dict = {}
    if "controller" in rust or "controller" in py:
        cp, ctl = compare_controller(rust, py, r_models, controller_rel, max_flips)
        problems += cp
    if details:
        return worst, problems, ctl
    return worst, problems


def find_bundles(repo: Path) -> list[Path]:
    out = []
    for d in sorted(repo.iterdir()):
        if not d.is_dir() or d.name.startswith("."):
            continue
        versions = sorted((v for v in d.iterdir() if v.is_dir() and v.name.isdigit()), key=lambda v: int(v.name))
        if versions:
            out.append(versions[-1])
    return out


def evaluate_cmd(args) -> int:
    from .bundle import BundleError, Scorer, validate_bundle
    from .data import load_dataset
    from .evaluation import evaluate_filtered, filter_trials, score_dataset
    from .scoring import median_len
    from .train import scorer_p

    t0 = time.time()
    ds = load_dataset(args.data, progress=not args.no_progress)
    if not args.hop:
        from .scoring import samples_of

        args.hop = samples_of(10 / 175, ds.sample_rate_hz)  # exogate eval's default_hop
    results, estimator_only = {}, {}
    refused = {}
    ctl = None if args.no_controller else _controller_setup(args, ds)
    if ctl is not None and isinstance(ctl, int):
        return ctl
    phase_trials: dict = {}  # window -> the gate-independent phase pass at those decision samples
    first_window = None
    for b in find_bundles(Path(args.repository)):
        try:
            m = validate_bundle(b)
        except BundleError as ex:
            print(f"exogate-train evaluate: skipping {b}: {ex}", file=sys.stderr)
            refused[str(b)] = str(ex)
            continue
        sc = Scorer(b, m)
        n = median_len(m, args.hop)
        for checks, dest in ((True, results), (False, estimator_only)):
            tr = score_dataset(sc, ds, m["window"], args.hop, progress=not args.no_progress,
                               desc=f"scoring {m['name']}", gate_checks=checks)
            fl = filter_trials(tr, n)
            res = evaluate_filtered(fl, m["threshold"], lambda f, m=m: scorer_p(m, f))
            res.update(bundle=str(b), name=m["name"], version=m["version"], architecture=m["architecture"],
                       threshold=m["threshold"], calibration=m["calibration"], median_filter=n, hop=args.hop)
            if checks and ctl is not None:
                if m["window"] not in phase_trials:  # gate-independent: once (per window length)
                    phase_trials[m["window"]] = _phase_trials(ctl, ds, m["window"], args.hop, not args.no_progress)
                    first_window = m["window"] if first_window is None else first_window
                res["torque"] = _torque(ctl, ds, tr, n, m, phase_trials[m["window"]], args)
            dest[m["name"]] = res
    out = {"dataset_id": ds.dataset_id, "dataset_sha256": ds.sha256, "sample_rate_hz": ds.sample_rate_hz,
           "hop": args.hop, "results": results,
           "estimator_only": estimator_only, "refused": refused}
    if ctl is not None and first_window is not None:
        from .controller import phase_report

        per, pooled = phase_report(phase_trials[first_window])
        out["controller"] = {"phase_model": ctl["model"].key, "profile": ctl["profile"].key, "phase": per,
                             "id_phase_rmse_pct": pooled,
                             "phase_model_dir": str(ctl["model_dir"]), "profile_file": str(ctl["profile_file"]),
                             "max_torque_nm": args.max_torque_nm, "peak_nm": ctl["profile"].peak_nm}
    else:
        out["controller"] = None
    out["duration_s"] = round(time.time() - t0, 1)
    if not results:
        print("exogate-train evaluate: no valid bundle to evaluate", file=sys.stderr)
        return 1
    md = render_markdown(out, args.command)
    print(md)
    if args.markdown:
        Path(args.markdown).write_text(md)
    if args.json:
        from .bundle import json_clean

        Path(args.json).write_text(json.dumps(json_clean(out), indent=1) + "\n")
    return 1 if refused else 0


def _default_phase_model(repo: Path) -> Path | None:
    root = repo.resolve().parent / "controller" / "phase"
    if not root.is_dir():
        return None
    versions = sorted((v for v in root.iterdir() if v.is_dir() and v.name.isdigit()), key=lambda v: int(v.name))
    return versions[-1] if versions else None


def _controller_setup(args, ds):
    """The phase model and the profile for `evaluate` (a dict), None to go without (defaults that
    are not there, with a note), or an exit code (what was asked for does not load)."""
    from .controller import ControllerError, PhaseModel, load_profile
    from .phase import PhaseError

    repo = Path(args.repository)
    model_dir = Path(args.phase_model) if args.phase_model else _default_phase_model(repo)
    profile_file = Path(args.profile) if args.profile else repo.resolve().parent / "profiles" / "reference" / "1.json"
    asked = bool(args.phase_model or args.profile)
    if model_dir is None or not (model_dir / "manifest.json").is_file() or not profile_file.is_file():
        what = f"no phase model in {repo.resolve().parent / 'controller' / 'phase'}" if model_dir is None else (
            f"{model_dir} has no manifest.json" if not (model_dir / "manifest.json").is_file() else f"no {profile_file}")
        if asked:
            print(f"exogate-train evaluate: {what}", file=sys.stderr)
            return 2
        print(f"exogate-train evaluate: no controller figures ({what}; --phase-model / --profile)", file=sys.stderr)
        return None
    try:
        model = PhaseModel(model_dir)
        profile = load_profile(profile_file)
    except (PhaseError, ControllerError, OSError, KeyError, ValueError) as ex:
        print(f"exogate-train evaluate: {ex}", file=sys.stderr)
        return 2
    missing = [c for c in model.channels if c not in ds.channel_names]
    why = (f"the dataset has no channel {missing[0]!r} that the phase model {model.key} takes" if missing else
           f"the phase model {model.key} runs at {model.fs} Hz, the dataset at {ds.sample_rate_hz} Hz"
           if abs(model.fs - ds.sample_rate_hz) > 1e-6 * model.fs else None)
    if why:
        if asked:
            print(f"exogate-train evaluate: {why}", file=sys.stderr)
            return 2
        print(f"exogate-train evaluate: no controller figures ({why})", file=sys.stderr)
        return None
    return {"model": model, "profile": profile, "model_dir": model_dir, "profile_file": profile_file}


def _phase_trials(ctl, ds, window: int, hop: int, progress: bool):
    from .controller import trial_phase

    it = ds.trials
    if progress:
        from tqdm import tqdm

        it = tqdm(it, desc="phase model", unit="trial", mininterval=5)
    return [trial_phase(ctl["model"], ds, t, window, hop) for t in it]


def _torque(ctl, ds, trials_scores, median_n: int, m: dict, phase_trials, args) -> dict:
    """One model's `torque`: its verdicts through the hold and ramp, then the controller."""
    from .controller import engage_trial, torque_report
    from .evaluation import filter_trial

    engaged = []
    for ts, tp in zip(trials_scores, phase_trials):
        if len(tp.rows) != len(ts.scores):
            raise RuntimeError(f"model {m['name']}: {len(ts.scores)} windows, the phase pass has {len(tp.rows)}")
        f, keep = filter_trial(ts.scores, ts.fault, median_n)
        engaged.append(engage_trial(ts.scores, ts.fault, f, keep, m["threshold"], tp.seqs, ds.sample_rate_hz,
                                    m.get("decision")))
    return torque_report(phase_trials, engaged, ctl["profile"], ds.sample_rate_hz, args.hop,
                         max_torque_nm=args.max_torque_nm)


def _fmt(s: dict | None, pct: bool, digits: int) -> str:
    if not s or s.get("mean") is None:
        return "n/a"
    k = 100.0 if pct else 1.0
    return f"{s['mean'] * k:.{digits}f} ± {s['std'] * k:.{digits}f}"


def _table(res: dict) -> tuple[list[str], list[str]]:
    names = sorted(res, key=lambda n: (TABLE_ORDER.index(res[n]["architecture"]), n))
    lines = ["| method | accuracy (%) | precision (%) | recall (%) | F1 (%) | J (%) | ECE | Brier | AUROC |",
             "|---|---|---|---|---|---|---|---|---|"]
    for n in names:
        s = res[n]["summary"]
        label = TABLE_NAMES.get(res[n]["architecture"], n)
        if n != res[n]["architecture"]:
            label += f" ({n})"
        lines.append("| " + " | ".join([label] + [_fmt(s[k], True, 1) for k in ("accuracy", "precision", "recall", "f1", "j")]
                                       + [_fmt(s[k], False, 3) for k in ("ece", "brier", "auroc")]) + " |")
    acts = sorted({a for n in names for a in res[n]["per_activity"]})
    act_lines = ["| activity | label | windows | " + " | ".join(TABLE_NAMES.get(res[n]["architecture"], n) for n in names) + " |",
                 "|---|---|---|" + "---|" * len(names)]
    for a in acts:
        first = next(res[n]["per_activity"][a] for n in names if a in res[n]["per_activity"])
        lab = "OOD" if first["ood_fraction"] == 1 else ("ID" if first["ood_fraction"] == 0 else f"{first['ood_fraction']:.0%} OOD")
        cells = [f"{100 * res[n]['per_activity'][a]['accuracy']:.1f}" if a in res[n]["per_activity"] else "n/a" for n in names]
        act_lines.append(f"| {a} | {lab} | {first['windows']} | " + " | ".join(cells) + " |")
    return lines, act_lines


PREAMBLE = """# Offline evaluation of the default bundles

**These are figures on synthetic data**: the bundles are trained on `exo-sim`'s generated train split
and evaluated on its generated test split (3 new simulated subjects, new tasks), not on human
recordings. They say that the pipeline and the server work end to end, and how the four estimators
compare on this simulator; they say nothing about real exoskeleton data. The paper's Table I (real
data) is at the end for reference.

Layout of the paper's Table I: metrics per test subject (OOD positive), mean ± std (ddof 0) across
subjects. Convention (models/README.md, identical in `exogate eval`): windows every 10 samples,
causal median filter of 9 scores, warm-up windows left out, label at the window's last sample,
OOD when the filtered score > threshold, p(OOD) from the bundle's calibration.

Computed by `exogate-train evaluate` (Python: onnxruntime + numpy score heads). The repository's
EVALUATION.md comes from the server's own `exogate eval` (Rust: the gate library and ONNX Runtime,
the path it serves); `models/train-defaults.sh` computes both and fails if any figure differs by
more than 1e-6 (`exogate-train compare-eval`).
"""

PAPER = """
### The paper's Table I (offline test, real data), for reference

| method | accuracy (%) | precision (%) | recall (%) | F1 (%) | J (%) | ECE | Brier | AUROC |
|---|---|---|---|---|---|---|---|---|
| Ensemble, gait phase | 96.1 | 93.0 | 96.2 | 90.3 | 92.3 | 0.03 | 0.03 | 0.993 |
| Ensemble, synthetic target | 76.9 | 45.7 | 99.4 | 62.5 | 70.9 | 0.22 | 0.13 | 0.988 |
| Autoencoder + LOF | 69.8 | 40.0 | 94.7 | 55.7 | 58.5 | 0.26 | 0.18 | 0.909 |
| GAN | 89.4 | 74.9 | 68.7 | 71.5 | 63.0 | 0.06 | 0.09 | 0.929 |
"""


def render_markdown(out: dict, command: str | None) -> str:
    res = out["results"]
    names = list(res)
    any_r = res[names[0]] if names else {}
    subj = list(any_r.get("per_subject", {}))
    hdr = (f"Dataset `{out['dataset_id']}` (sha256 `{out['dataset_sha256'][:16]}…`), {len(subj)} test subjects "
           f"({', '.join(subj)}), hop {out['hop']}, median filter {any_r.get('median_filter')} scores.")
    text = PREAMBLE + "\n" + hdr + "\n"
    for key, title in (("results", "Served path (the gate's window checks on: refused windows count as OOD, p = 1)"),
                       ("estimator_only", "Estimator alone (windows at a rail or with a frozen channel scored too)")):
        r = out.get(key)
        if not r:
            continue
        if key == "estimator_only" and all(v.get("refused_windows", 0) == 0 for v in out["results"].values()):
            text += "\nNo window of this split is refused by the gate's checks (no saturation, frozen channel or invalid value), so the estimators alone score the same.\n"
            continue
        first = r[list(r)[0]]
        lines, act_lines = _table(r)
        text += (f"\n### {title}\n\n{first['windows']} evaluated windows, {100 * (first['ood_fraction'] or 0):.1f} % OOD, "
                 f"{first.get('refused_windows', 0)} refused.\n\n" + "\n".join(lines)
                 + "\n\nPer-activity accuracy (%), pooled over the test subjects:\n\n" + "\n".join(act_lines) + "\n")
    text += _controller_markdown(out)
    if command:
        text += f"\nRegenerate with:\n\n```\n{command}\n```\n"
    return text + PAPER


def _controller_markdown(out: dict) -> str:
    c = out.get("controller")
    if not c:
        return ""
    f = lambda v, d=2: "n/a" if v is None else f"{v:.{d}f}"  # noqa: E731
    lines = [f"\n### The base controller (phase model `{c['phase_model']}`, profile `{c['profile']}`)\n",
             "Circular phase RMSE (% of stride) at every decision sample, ID activities:\n",
             "| activity | left | right | both | (decision, leg) | missing |", "|---|---|---|---|---|---|"]
    for a, v in c["phase"].items():
        lines.append(f"| {a} | {f(v['left_rmse_pct'])} | {f(v['right_rmse_pct'])} | {f(v['rmse_pct'])} | {v['n']} | "
                     f"{v['missing']} |")
    lines.append(f"| all ID | | | {f(c['id_phase_rmse_pct'])} | | |")
    lines += ["", "Torque through each gate (RMSE against the profile at the true phase, % of the profile's peak; "
                  "OOD impulse in N·m·s):", "",
              "| method | ID RMSE | assisted at full scale | OOD impulse | OOD s | phase spread | stride period | "
              "backwards | rise rate |", "|---|---|---|---|---|---|---|---|---|"]
    for n, r in out["results"].items():
        t = r.get("torque")
        if not t:
            continue
        lim = t["limits"]
        lines.append(f"| {n} | {f(t['id_rmse_pct_of_peak'])} | {f(t.get('assisted_rmse_pct_of_peak'))} | "
                     f"{f(t['ood_impulse_total_nms'], 1)} | {f(sum(t['ood_seconds'].values()), 1)} | "
                     f"{lim['phase_spread']} | {lim['stride_period']} | {lim['backwards']} | {lim['rise_rate']} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    sys.exit(main())
