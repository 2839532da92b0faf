"""Model bundles (models/BUNDLE.md): writing, loading, scoring and validation."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from . import scoring
from .jsonio import json_clean  # noqa: F401  (re-exported: the bundle writers' strict JSON)
from .data import standardise

FORMAT = "exogate-bundle"
FORMAT_VERSION = 1
HEADS = {"ensemble-gait-phase": "ensemble_variance", "ensemble-synthetic": "ensemble_variance",
         "ae-lof": "lof", "gan": "one_minus_d", "baseline-lof": "lof"}
MIN_GOLDEN = 24


class BundleError(ValueError):
    """An incomplete or inconsistent bundle; the message names what is wrong."""


def _fail(where: Path, msg: str):
    raise BundleError(f"{where}: {msg}")


def write_manifest(bundle_dir: Path, manifest: dict) -> None:
    bundle_dir.mkdir(parents=True, exist_ok=True)
    text = json.dumps(json_clean(manifest), indent=2, allow_nan=False)
    (bundle_dir / "manifest.json").write_text(text + "\n")


def read_manifest(bundle_dir: str | Path) -> dict:
    bundle_dir = Path(bundle_dir)
    p = bundle_dir / "manifest.json"
    if not p.is_file():
        _fail(bundle_dir, "manifest.json is missing")
    try:
        m = json.loads(p.read_text())
    except json.JSONDecodeError as e:
        _fail(p, f"malformed JSON: {e}")
    if not isinstance(m, dict):
        _fail(p, "manifest is not a JSON object")
    return m


def _need(m: dict, key: str, types, where: Path, ctx: str = ""):
    if key not in m:
        _fail(where, f"manifest lacks {ctx}{key!r}")
    v = m[key]
    ok = isinstance(v, types) and not (isinstance(v, bool) and bool not in (types if isinstance(types, tuple) else (types,)))
    if not ok:
        _fail(where, f"manifest {ctx}{key!r} has the wrong type ({type(v).__name__})")
    return v


def check_manifest(m: dict, where: Path) -> None:
    """Everything that can be checked without the files."""
    num = (int, float)
    if _need(m, "format", str, where) != FORMAT:
        _fail(where, f"format is {m['format']!r}, expected {FORMAT!r}")
    if _need(m, "format_version", int, where) != FORMAT_VERSION:
        _fail(where, f"format_version {m['format_version']} is not supported ({FORMAT_VERSION})")
    _need(m, "name", str, where)
    if _need(m, "version", int, where) < 1:
        _fail(where, "version must be a positive integer")
    arch = _need(m, "architecture", str, where)
    if arch not in HEADS:
        _fail(where, f"unknown architecture {arch!r}")
    rate = _need(m, "sample_rate_hz", num, where)
    if not (math.isfinite(rate) and rate > 0):
        _fail(where, "sample_rate_hz must be positive")
    if _need(m, "window", int, where) < 2:
        _fail(where, "window must be >= 2")
    chans = _need(m, "channels", list, where)
    if not chans:
        _fail(where, "channels is empty")
    for i, c in enumerate(chans):
        if not isinstance(c, dict):
            _fail(where, f"channels[{i}] is not an object")
        _need(c, "name", str, where, f"channels[{i}].")
        _need(c, "unit", str, where, f"channels[{i}].")
        lo, hi = _need(c, "min", num, where, f"channels[{i}]."), _need(c, "max", num, where, f"channels[{i}].")
        if not lo < hi:
            _fail(where, f"channels[{i}] ({c['name']}) has an empty valid range [{lo}, {hi}]")
    sc = _need(m, "scaler", dict, where)
    mean, std = _need(sc, "mean", list, where, "scaler."), _need(sc, "std", list, where, "scaler.")
    if len(mean) != len(chans) or len(std) != len(chans):
        _fail(where, f"scaler has {len(mean)} means and {len(std)} stds for {len(chans)} channels")
    if not all(isinstance(s, num) and math.isfinite(s) and s > 0 for s in std):
        _fail(where, "scaler std must be finite and positive (a std of 0 is written as 1)")
    if not all(isinstance(v, num) and math.isfinite(v) for v in mean):
        _fail(where, "scaler mean must be finite")
    ox = _need(m, "onnx", dict, where)
    _need(ox, "file", str, where, "onnx.")
    _need(ox, "input", str, where, "onnx.")
    score = _need(m, "score", dict, where)
    head = _need(score, "head", str, where, "score.")
    if head != HEADS[arch]:
        _fail(where, f"architecture {arch} cannot use the score head {head!r} (expected {HEADS[arch]!r})")
    _need(score, "output", str, where, "score.")
    if head == "ensemble_variance":
        if _need(score, "branches", int, where, "score.") < 2 or _need(score, "heads", int, where, "score.") < 1:
            _fail(where, "ensemble_variance needs >= 2 branches and >= 1 head")
    elif head == "lof":
        if _need(score, "latent_dim", int, where, "score.") < 1 or _need(score, "k", int, where, "score.") < 1:
            _fail(where, "lof needs latent_dim >= 1 and k >= 1")
        _need(score, "reference", str, where, "score.")
    thr = _need(m, "threshold", num, where)
    if not math.isfinite(thr):
        _fail(where, "threshold is not finite")
    mf = _need(m, "median_filter", dict, where)
    if set(mf) == {"seconds"}:
        sec = mf["seconds"]
        if not (isinstance(sec, num) and math.isfinite(sec) and sec > 0):
            _fail(where, f"median_filter seconds must be positive and finite, got {sec!r}")
    elif set(mf) == {"length", "at_hop"}:  # bundles before the span was given in seconds
        if _need(mf, "length", int, where, "median_filter.") < 1 or _need(mf, "at_hop", int, where, "median_filter.") < 1:
            _fail(where, "median_filter length and at_hop must be positive")
    else:
        _fail(where, "median_filter needs either `seconds` (e.g. {\"seconds\": 0.5}) or, in older bundles, both "
                     f"`length` and `at_hop` (got keys {sorted(mf)})")
    if "window_s" in m:
        ws = m["window_s"]
        if not (isinstance(ws, num) and math.isfinite(ws) and abs(ws * m["sample_rate_hz"] - m["window"]) <= 0.5):
            _fail(where, f"window_s {ws!r} at {m['sample_rate_hz']} Hz is not the window of {m['window']} samples")
    if "decision" in m:
        d = _need(m, "decision", dict, where)
        for k in ("hold_s", "ramp_s"):
            v = _need(d, k, num, where, "decision.")
            if not (math.isfinite(v) and v >= 0):
                _fail(where, f"decision.{k} {v} must be finite and non-negative")
    cal = _need(m, "calibration", dict, where)
    kind = _need(cal, "kind", str, where, "calibration.")
    if kind == "logistic":
        s = _need(cal, "steepness", num, where, "calibration.")
        if not (math.isfinite(s) and s > 0):
            _fail(where, f"calibration steepness {s} must be positive")
    elif kind != "identity":
        _fail(where, f"unknown calibration kind {kind!r}")
    g = _need(m, "golden", dict, where)
    for k in ("inputs", "scores"):
        _need(g, k, str, where, "golden.")
    for k in ("rtol", "atol"):
        if _need(g, k, num, where, "golden.") < 0:
            _fail(where, f"golden.{k} must be >= 0")


def _onnx_shape(vi) -> list:
    dims = []
    for d in vi.type.tensor_type.shape.dim:
        dims.append(d.dim_value if d.HasField("dim_value") else (d.dim_param or None))
    return dims


class Scorer:
    """Raw windows -> scaler -> ONNX (onnxruntime) -> numpy score head (float64): the served path."""

    def __init__(self, bundle_dir: str | Path, manifest: dict | None = None, threads: int = 2):
        import onnxruntime as ort

        self.dir = Path(bundle_dir)
        self.m = manifest if manifest is not None else read_manifest(self.dir)
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = threads
        opts.inter_op_num_threads = 1
        self.sess = ort.InferenceSession(str(self.dir / self.m["onnx"]["file"]), opts,
                                         providers=["CPUExecutionProvider"])
        self.mean = np.asarray(self.m["scaler"]["mean"], dtype=np.float64)
        self.std = np.asarray(self.m["scaler"]["std"], dtype=np.float64)
        self.score = self.m["score"]
        self.reference = None
        if self.score["head"] == "lof":
            self.reference = np.load(self.dir / self.score["reference"])

    def outputs(self, x_std: np.ndarray, name: str, batch: int = 1024) -> np.ndarray:
        res = []
        for i in range(0, len(x_std), batch):
            res.append(self.sess.run([name], {self.m["onnx"]["input"]: x_std[i:i + batch]})[0])
        return np.concatenate(res) if res else np.zeros((0,), np.float32)

    def head(self, out: np.ndarray) -> np.ndarray:
        h = self.score["head"]
        if h == "ensemble_variance":
            return scoring.ensemble_variance(out)
        if h == "lof":
            return scoring.lof_scores(out, self.reference, k=self.score["k"])
        return scoring.one_minus_d(out)

    def scores(self, raw: np.ndarray, batch: int = 1024) -> np.ndarray:
        if len(raw) == 0:
            return np.zeros(0)
        x = standardise(raw, self.mean, self.std)
        return self.head(self.outputs(x, self.score["output"], batch))

    def p_ood(self, filtered: np.ndarray) -> np.ndarray:
        cal = self.m["calibration"]
        if cal["kind"] == "identity":
            return np.clip(filtered, 0.0, 1.0)
        return scoring.logistic(filtered, self.m["threshold"], cal["steepness"])


def validate_bundle(bundle_dir: str | Path, check_golden: bool = True) -> dict:
    """Raise BundleError naming the problem when the bundle is incomplete or inconsistent."""
    import onnx

    bundle_dir = Path(bundle_dir)
    if not bundle_dir.is_dir():
        _fail(bundle_dir, "bundle directory does not exist")
    m = read_manifest(bundle_dir)
    mp = bundle_dir / "manifest.json"
    check_manifest(m, mp)
    c, w = len(m["channels"]), m["window"]
    files = [m["onnx"]["file"], m["golden"]["inputs"], m["golden"]["scores"]]
    if m["score"]["head"] == "lof":
        files.append(m["score"]["reference"])
    inc = m.get("incremental")
    if inc is not None:
        if not isinstance(inc, dict) or not isinstance(inc.get("weights"), str):
            _fail(bundle_dir, "manifest 'incremental' must be an object naming its 'weights' file")
        files.append(inc["weights"])
    for f in files:
        if not (bundle_dir / f).is_file():
            _fail(bundle_dir, f"file {f!r} named in the manifest is missing")
    try:
        model = onnx.load(str(bundle_dir / m["onnx"]["file"]), load_external_data=False)
    except Exception as e:  # noqa: BLE001
        _fail(bundle_dir, f"{m['onnx']['file']} is not a readable ONNX model: {e}")
    for init in model.graph.initializer:
        if init.data_location == onnx.TensorProto.EXTERNAL:
            _fail(bundle_dir, f"{m['onnx']['file']} uses external data (tensor {init.name}); one file expected")
    inputs = {i.name: i for i in model.graph.input if i.name not in {x.name for x in model.graph.initializer}}
    name = m["onnx"]["input"]
    if list(inputs) != [name]:
        _fail(bundle_dir, f"ONNX inputs are {list(inputs)}, the manifest says one input {name!r}")
    ishape = _onnx_shape(inputs[name])
    if len(ishape) != 3 or ishape[1:] != [c, w]:
        _fail(bundle_dir, f"ONNX input {name!r} has shape {ishape}, the manifest says [batch, {c}, {w}]")
    if isinstance(ishape[0], int) and ishape[0] > 0:
        _fail(bundle_dir, f"ONNX input {name!r} has a fixed batch axis {ishape[0]} (must be dynamic)")
    outs = {o.name: _onnx_shape(o) for o in model.graph.output}
    sc = m["score"]
    if sc["head"] == "ensemble_variance":
        expected = {sc["output"]: [sc["branches"], sc["heads"]]}
    elif sc["head"] == "lof":
        expected = {sc["output"]: [sc["latent_dim"]]}
        if m["architecture"] == "ae-lof":
            expected["reconstruction"] = [c, w]
    else:
        expected = {sc["output"]: [1]}
    for o, shp in expected.items():
        if o not in outs:
            _fail(bundle_dir, f"ONNX model has no output {o!r} (outputs: {list(outs)})")
        if outs[o][1:] != shp:
            _fail(bundle_dir, f"ONNX output {o!r} has shape {outs[o]}, the manifest implies [batch, {', '.join(map(str, shp))}]")
    opset = max((o.version for o in model.opset_import if o.domain in ("", "ai.onnx")), default=0)
    if opset < 17:
        _fail(bundle_dir, f"ONNX opset {opset} < 17")
    if sc["head"] == "lof":
        ref = np.load(bundle_dir / sc["reference"])
        if ref.dtype != np.float64 or ref.ndim != 2 or ref.shape[1] != sc["latent_dim"] + 2:
            _fail(bundle_dir, f"LOF reference {sc['reference']} is {ref.dtype} {list(ref.shape)}, expected float64 "
                              f"[m, {sc['latent_dim'] + 2}]")
        if ref.shape[0] < sc["k"] + 1:
            _fail(bundle_dir, f"LOF reference has {ref.shape[0]} rows, fewer than k + 1 = {sc['k'] + 1}")
    if inc is not None:
        from .incremental import expected_len

        wts = np.load(bundle_dir / inc["weights"])
        try:
            n_exp = expected_len(inc)
        except (KeyError, TypeError) as e:
            _fail(bundle_dir, f"manifest 'incremental' is incomplete: {e}")
        if wts.dtype != np.float32 or wts.ndim != 1 or wts.size != n_exp:
            _fail(bundle_dir, f"incremental weights {inc['weights']} are {wts.dtype} {list(wts.shape)}, the spec "
                              f"implies float32 [{n_exp}]")
    gi = np.load(bundle_dir / m["golden"]["inputs"])
    gs = np.load(bundle_dir / m["golden"]["scores"])
    if gi.dtype != np.float32 or gi.ndim != 3 or list(gi.shape[1:]) != [c, w]:
        _fail(bundle_dir, f"golden inputs are {gi.dtype} {list(gi.shape)}, expected float32 [n, {c}, {w}]")
    if gs.dtype != np.float64 or gs.shape != (gi.shape[0],):
        _fail(bundle_dir, f"golden scores are {gs.dtype} {list(gs.shape)}, expected float64 [{gi.shape[0]}]")
    if gi.shape[0] < MIN_GOLDEN:
        _fail(bundle_dir, f"only {gi.shape[0]} golden windows (at least {MIN_GOLDEN})")
    if check_golden:
        got = Scorer(bundle_dir, m).scores(gi)
        tol = m["golden"]["atol"] + m["golden"]["rtol"] * np.abs(gs)
        bad = np.nonzero(~(np.abs(got - gs) <= tol))[0]
        if len(bad):
            i = int(bad[0])
            _fail(bundle_dir, f"golden window {i}: score {got[i]!r} differs from the expected {gs[i]!r} "
                              f"beyond atol + rtol * |expected| ({len(bad)} of {len(gs)} out of tolerance)")
    return m
