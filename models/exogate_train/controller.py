"""The server's base controller and the gate's engagement, in numpy (no torch), for the offline
evaluation (`exogate-train evaluate`) to report what `exogate eval` reports about the torque.

Ports of, and to be read beside:
- server/control/src/phase.rs `PhaseTracker` (`track_outputs`, `legs_of`, `wrap`): per sample, per
  leg, phase = atan2(mean sin, mean cos) / 2 pi mod 1, spread = sqrt(-2 ln R) / 2 pi with R the
  length of the mean of the branches' unit (sin, cos) vectors clamped to [1e-12, 1], amplitude =
  |(mean sin, mean cos)|; stride_hz from the unwrapped phase over the last round(0.5 fs) samples;
  outputs valid from a receptive field after a start or a sequence gap (a restart), a sample
  outside its channel's [min, max] or non-finite is fed as a standardised 0 and invalidates the
  next receptive field of outputs;
- server/control/src/command.rs `Controller::command_at` / `leg` (`Controller`), without fades
  (one profile version per evaluation);
- server/control/src/profile.rs `Spline::at`, `TorqueProfile` defaults and validation (`Profile`);
- server/gate/src/gate.rs `GateState::step` and server/gate/src/pipeline.rs `StreamGate::resolve`'s
  origin of stream time (`GateState`, `engage`): a problem or a warm-up decision disengages and
  restarts the clock; a verdict steps the hold and ramp.

The TCN runs densely over a whole run of samples from a zero state (phase.numpy_forward), which is
the incremental kernel's output sample by sample; runs split at sequence gaps, where the tracker
restarts the kernel.
"""

from __future__ import annotations

import json
import math
from collections import deque
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import phase as phase_mod

TAU = 2.0 * math.pi
FREQ_WINDOW_S = 0.5
# Limit::ALL, in order, named as Limit::as_str
LIMITS = ("none", "disengaged", "no_phase", "phase_spread", "stride_period", "backwards", "profile_peak",
          "device_cap", "server_cap", "rise_rate")
ZEROES = {"disengaged", "no_phase", "phase_spread", "stride_period", "backwards"}
# exogate_gate::gate::Reason::as_str of the reasons the offline path produces
IN_DISTRIBUTION, OUT_OF_DISTRIBUTION, WARM_UP, SENSOR_FAULT, MODEL_ERROR, HOLD = (
    "in_distribution", "out_of_distribution", "warm_up", "sensor_fault", "model_error", "hold")


class ControllerError(ValueError):
    pass


def _round_half_away(x: float) -> int:
    return int(math.floor(abs(x) + 0.5)) * (1 if x >= 0 else -1)


def rem1(x: float) -> float:
    """f64::rem_euclid(x, 1.0) (Python's float % has the same result for a positive divisor)."""
    return x % 1.0


def wrap(d: float) -> float:
    """Circular difference in (-0.5, 0.5] of a stride (phase.rs `wrap`)."""
    w = d % 1.0
    return w - 1.0 if w > 0.5 else w


# ---------------------------------------------------------------------------------------------
# the profile (profile.rs)


ZHANG_2017 = {"peak_time": 0.529, "rise_time": 0.262, "fall_time": 0.098}


def spline_at(spline: dict, phase) -> np.ndarray:
    """Spline::at, vectorised: 0 outside (onset, end), smoothstep rise to the peak, smoothstep fall."""
    p = np.asarray(phase, np.float64)
    pt, rt, ft = float(spline["peak_time"]), float(spline["rise_time"]), float(spline["fall_time"])
    onset, end = pt - rt, pt + ft
    with np.errstate(invalid="ignore"):
        inside = (p > onset) & (p < end)
        u_r = (p - onset) / rt
        u_f = (p - pt) / ft
        rise = u_r * u_r * (3.0 - 2.0 * u_r)
        fall = 1.0 - u_f * u_f * (3.0 - 2.0 * u_f)
        v = np.where(p <= pt, rise, fall)
    return np.where(inside, v, 0.0)


@dataclass
class Profile:
    """One torque profile version (profile.rs `TorqueProfile`), defaults applied."""

    name: str
    version: int
    body_mass_kg: float
    peak_torque_nm_per_kg: float
    spline: dict
    leg_scale: tuple[float, float]
    rise_rate_nm_per_s: float
    device_cap_nm: float
    max_phase_spread: float
    stride_min_s: float
    stride_max_s: float

    @property
    def peak_nm(self) -> float:
        return self.body_mass_kg * self.peak_torque_nm_per_kg

    @property
    def key(self) -> str:
        return f"{self.name}@{self.version}"

    def torque_at(self, leg: int, phase) -> np.ndarray:
        """TorqueProfile::torque_at: peak_nm * leg_scale * spline(phase) (leg 0 left, 1 right)."""
        return self.peak_nm * self.leg_scale[leg] * spline_at(self.spline, phase)

    @classmethod
    def from_json(cls, j: dict, where: str = "profile") -> "Profile":
        known = {"format", "format_version", "name", "version", "devices", "body_mass_kg", "peak_torque_nm_per_kg",
                 "spline", "leg_scale", "rise_rate_nm_per_s", "device_cap_nm", "max_phase_spread",
                 "stride_period_s", "notes"}
        extra = sorted(set(j) - known)
        if extra:
            raise ControllerError(f"{where}: unknown field {extra[0]!r}")
        for k in ("format", "format_version", "name", "version", "devices", "body_mass_kg", "peak_torque_nm_per_kg",
                  "rise_rate_nm_per_s", "device_cap_nm"):
            if k not in j:
                raise ControllerError(f"{where}: missing field {k!r}")
        sp = {**ZHANG_2017, **(j.get("spline") or {})}
        ls = {"left": 1.0, "right": 1.0, **(j.get("leg_scale") or {})}
        st = {"min": 0.5, "max": 2.0, **(j.get("stride_period_s") or {})}
        p = cls(name=str(j["name"]), version=int(j["version"]), body_mass_kg=float(j["body_mass_kg"]),
                peak_torque_nm_per_kg=float(j["peak_torque_nm_per_kg"]), spline={k: float(v) for k, v in sp.items()},
                leg_scale=(float(ls["left"]), float(ls["right"])), rise_rate_nm_per_s=float(j["rise_rate_nm_per_s"]),
                device_cap_nm=float(j["device_cap_nm"]), max_phase_spread=float(j.get("max_phase_spread", 0.05)),
                stride_min_s=float(st["min"]), stride_max_s=float(st["max"]))
        why = p._invalid(j)
        if why:
            raise ControllerError(f"{where}: {why}")
        return p

    def _invalid(self, j: dict) -> str | None:
        """TorqueProfile::validate (the first rule broken)."""
        if j["format"] != "exogate-torque-profile" or j["format_version"] != 1:
            return f"format {j['format']!r} v{j['format_version']}, expected 'exogate-torque-profile' v1"
        if self.version < 1:
            return "version must be >= 1"
        if not j["devices"]:
            return "devices is empty"

        def rng(what, v, lo, hi):
            return None if (math.isfinite(v) and lo <= v <= hi) else f"{what} = {v} is outside [{lo}, {hi}]"

        s = self.spline
        checks = [rng("body_mass_kg", self.body_mass_kg, 10.0, 250.0),
                  rng("peak_torque_nm_per_kg", self.peak_torque_nm_per_kg, 0.0, 1.5),
                  rng("spline.peak_time", s["peak_time"], 0.0, 1.0), rng("spline.rise_time", s["rise_time"], 0.0, 1.0),
                  rng("spline.fall_time", s["fall_time"], 0.0, 1.0),
                  "spline: rise_time and fall_time must be > 0" if s["rise_time"] <= 0 or s["fall_time"] <= 0 else None,
                  "spline: the onset is before heel strike" if s["rise_time"] > s["peak_time"] else None,
                  "spline: the end is past the stride" if s["peak_time"] + s["fall_time"] >= 1.0 else None,
                  rng("leg_scale.left", self.leg_scale[0], 0.0, 1.0), rng("leg_scale.right", self.leg_scale[1], 0.0, 1.0),
                  rng("rise_rate_nm_per_s", self.rise_rate_nm_per_s, 0.0, 10_000.0),
                  "rise_rate_nm_per_s must be > 0" if self.rise_rate_nm_per_s <= 0 else None,
                  rng("device_cap_nm", self.device_cap_nm, 0.0, 300.0),
                  rng("max_phase_spread", self.max_phase_spread, 0.0, 0.5),
                  "max_phase_spread must be > 0" if self.max_phase_spread <= 0 else None,
                  rng("stride_period_s.min", self.stride_min_s, 0.2, 5.0),
                  rng("stride_period_s.max", self.stride_max_s, 0.2, 5.0),
                  "stride_period_s: min is not below max" if self.stride_min_s >= self.stride_max_s else None]
        return next((c for c in checks if c), None)


def load_profile(path: str | Path) -> Profile:
    p = Path(path)
    try:
        j = json.loads(p.read_text())
    except (OSError, json.JSONDecodeError) as ex:
        raise ControllerError(f"{p}: {ex}") from ex
    return Profile.from_json(j, str(p))


# ---------------------------------------------------------------------------------------------
# the phase tracker (phase.rs)


def legs_of(out) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Branch outputs [..., B, 4] ([sin_l, sin_r, cos_l, cos_r]) -> (phase, spread, amplitude), each
    [..., 2] (left, right), float64, summed over the branches in order as phase.rs `legs_of`."""
    o = np.asarray(out, np.float64)
    nb = o.shape[-2]
    shape = o.shape[:-2] + (2,)
    s, c, us, uc = (np.zeros(shape) for _ in range(4))
    for b in range(nb):
        sb, cb = o[..., b, 0:2], o[..., b, 2:4]
        s = s + sb
        c = c + cb
        norm = np.hypot(sb, cb)
        pos = norm > 0.0
        safe = np.where(pos, norm, 1.0)
        us = us + np.where(pos, sb / safe, 0.0)
        uc = uc + np.where(pos, cb / safe, 0.0)
    s, c = s / nb, c / nb
    r = np.clip(np.hypot(us / nb, uc / nb), 1e-12, 1.0)
    ph = np.mod(np.arctan2(s, c) / TAU, 1.0)
    ph = np.where(ph >= 1.0, 0.0, ph)
    spread = np.sqrt(-2.0 * np.log(r)) / TAU
    return ph, spread, np.hypot(s, c)


@dataclass
class Estimates:
    """The tracker's estimate at every sample of a trial: `valid` [T] (legs Some), and per leg [T, 2]
    phase, spread, amplitude, stride_hz (NaN where None)."""

    valid: np.ndarray
    phase: np.ndarray
    spread: np.ndarray
    amplitude: np.ndarray
    stride_hz: np.ndarray


class PhaseTracker:
    """phase.rs `PhaseTracker` over given model outputs. `push` takes each sample's sequence number,
    the legs_of of the branch outputs the kernel gives for it (the caller's kernel restarts where
    `restarts(seq)` says, before stepping that sample) and whether the sample was clean; it returns
    SKIPPED for a sample already seen, None while outputs are not valid, else the two legs (dicts of
    phase, spread, amplitude, stride_hz or None)."""

    SKIPPED = "skipped"

    def __init__(self, receptive_field: int, sample_rate_hz: float):
        self.rf = int(receptive_field)
        self.fs = float(sample_rate_hz)
        self.freq_len = max(1, _round_half_away(FREQ_WINDOW_S * self.fs))
        self.next_seq: int | None = None
        self.valid_from = self.rf
        self.seen = 0  # TcnState::samples_seen
        self.unwrapped: deque = deque()

    def restarts(self, seq: int) -> bool:
        """Whether the sample at `seq` starts the model over (a gap before it)."""
        return self.next_seq is not None and seq > self.next_seq

    def push(self, seq: int, legs: tuple, clean: bool = True):
        """`legs` = (phase [2], spread [2], amplitude [2]) of this sample's outputs."""
        if self.next_seq is not None and seq < self.next_seq:
            return self.SKIPPED
        if self.restarts(seq):
            self.restart()
        self.next_seq = seq + 1
        if not clean:
            self.valid_from = max(self.valid_from, self.seen + 1 + self.rf)
        self.seen += 1  # the kernel steps on this sample (a standardised 0 if not clean)
        if self.seen < self.valid_from:
            self.unwrapped.clear()
            return None
        ph, sp, am = legs
        hz = self._track(ph)
        return [{"phase": float(ph[k]), "spread": float(sp[k]), "amplitude": float(am[k]), "stride_hz": hz[k]}
                for k in range(2)]

    def push_outputs(self, seq: int, out, clean: bool = True):
        """`push` from the raw branch outputs [B, 4] of this sample."""
        ph, sp, am = legs_of(np.asarray(out)[None])
        return self.push(seq, (ph[0].tolist(), sp[0].tolist(), am[0].tolist()), clean)

    def _track(self, ph) -> list:
        """PhaseTracker::track: the unwrapped phase ring and the stride frequency (None until full)."""
        if not self.unwrapped:
            nxt = [float(ph[0]), float(ph[1])]
        else:
            prev = self.unwrapped[-1]
            nxt = [prev[k] + wrap(ph[k] - rem1(prev[k])) for k in range(2)]
        if len(self.unwrapped) == self.freq_len + 1:
            self.unwrapped.popleft()
        self.unwrapped.append(nxt)
        if len(self.unwrapped) == self.freq_len + 1:
            first = self.unwrapped[0]
            dt = self.freq_len / self.fs
            return [(nxt[k] - first[k]) / dt for k in range(2)]
        return [None, None]

    def restart(self) -> None:
        """PhaseTracker::restart (a gap): the kernel state, the history and valid_from start over."""
        self.seen = 0
        self.unwrapped.clear()
        self.valid_from = self.rf


def track_outputs(outputs: np.ndarray, rf: int, fs: float, seq=None, clean=None) -> Estimates:
    """The tracker over a trial's kernel outputs [T, B, 4] (computed with the kernel restarted at
    every gap), with the trial's sequence numbers (default 0..T-1) and clean flags (default all)."""
    outputs = np.asarray(outputs)
    n = len(outputs)
    seq = np.arange(n) if seq is None else np.asarray(seq)
    clean = np.ones(n, bool) if clean is None else np.asarray(clean, bool)
    ph, sp, am = legs_of(outputs) if n else (np.zeros((0, 2)),) * 3
    phl, spl, aml = ph.tolist(), sp.tolist(), am.tolist()
    tr = PhaseTracker(rf, fs)
    e = Estimates(np.zeros(n, bool), *(np.full((n, 2), np.nan) for _ in range(4)))
    for i in range(n):
        legs = tr.push(int(seq[i]), (phl[i], spl[i], aml[i]), bool(clean[i]))
        if legs is None or legs is PhaseTracker.SKIPPED:
            continue
        e.valid[i] = True
        e.phase[i], e.spread[i], e.amplitude[i] = phl[i], spl[i], aml[i]
        if legs[0]["stride_hz"] is not None:
            e.stride_hz[i] = [legs[0]["stride_hz"], legs[1]["stride_hz"]]
    return e


class PhaseModel:
    """A phase bundle read and golden-checked by phase.read_bundle, run densely with numpy."""

    def __init__(self, bundle_dir: str | Path, dtype=np.float64):
        self.b = phase_mod.read_bundle(bundle_dir)
        m = self.b["manifest"]
        self.manifest = m
        self.key = f"{m['name']}@{m['version']}"
        self.fs = float(m["sample_rate_hz"])
        self.rf = int(m["receptive_field"])
        self.channels = [c["name"] for c in m["channels"]]
        self.lo = np.array([c["min"] for c in m["channels"]], np.float32)
        self.hi = np.array([c["max"] for c in m["channels"]], np.float32)
        # PhaseModel::load: f32 mean and 1 / std, standardised as (x - mean) * inv_std in f32
        self.mean32 = np.asarray(m["scaler"]["mean"], np.float64).astype(np.float32)
        self.inv_std32 = (1.0 / np.asarray(m["scaler"]["std"], np.float64)).astype(np.float32)
        self.dtype = dtype
        if dtype != np.float64:
            self.branches = [{"layers": [tuple(a.astype(dtype) for a in layer) for layer in br["layers"]],
                              "head": tuple(a.astype(dtype) for a in br["head"])} for br in self.b["branches"]]
        else:
            self.branches = self.b["branches"]

    def forward(self, xs: np.ndarray) -> np.ndarray:
        """Standardised [C, T] -> branch outputs [T, B, 4], zero history before sample 0."""
        if self.dtype == np.float64:
            return phase_mod.numpy_forward(self.branches, self.b["spec"], xs[None])[0]
        return phase_mod.numpy_forward(self.branches, self.b["spec"], xs[None], self.dtype)[0]

    def estimates(self, x: np.ndarray, seq=None) -> Estimates:
        """A trial's raw samples [C, T] (this model's channel order) -> the tracker's estimates."""
        x = np.asarray(x, np.float32)
        c, n = x.shape
        clean = (np.isfinite(x) & (x >= self.lo[:, None]) & (x <= self.hi[:, None])).all(axis=0)
        with np.errstate(invalid="ignore", over="ignore"):
            xs = (x - self.mean32[:, None]) * self.inv_std32[:, None]
        xs = np.where(np.isfinite(x) & (x >= self.lo[:, None]) & (x <= self.hi[:, None]), xs, np.float32(0.0))
        seq_a = np.arange(n) if seq is None else np.asarray(seq, np.int64)
        # runs between gaps: the kernel restarts at each (seq strictly increasing in a dataset)
        starts = [0] + [i for i in range(1, n) if seq_a[i] > seq_a[i - 1] + 1]
        outs = np.zeros((n, len(self.branches), 4), np.float32)
        for a, b in zip(starts, starts[1:] + [n]):
            outs[a:b] = self.forward(xs[:, a:b].astype(np.float32)).astype(np.float32)  # the kernel's f32 outputs
        return track_outputs(outs, self.rf, self.fs, seq_a, clean)


# ---------------------------------------------------------------------------------------------
# the command (command.rs)


@dataclass
class LegCommand:
    torque_nm: float
    limit: str
    profile_torque_nm: float = 0.0


class Controller:
    """command.rs `Controller` without fades: `command_at` per decision, in stream order."""

    def __init__(self, profile: Profile, sample_rate_hz: float, hop: int, max_torque_nm: float = 30.0,
                 min_amplitude: float = 0.5):
        self.p = profile
        self.fs = float(sample_rate_hz)
        self.hop = max(1, int(hop))
        self.max_torque_nm = float(max_torque_nm)
        self.min_amplitude = float(min_amplitude)
        self.last: tuple[int, list[float]] | None = None

    def command_at(self, seq: int, assist: bool, torque_scale: float, legs) -> list[LegCommand]:
        """`legs`: None (no estimate) or two dicts (phase, spread, amplitude, stride_hz or None)."""
        if self.last is None:
            dt = self.hop / self.fs
        elif seq > self.last[0]:
            dt = (seq - self.last[0]) / self.fs
        else:
            dt = 0.0
        prev = [0.0, 0.0] if self.last is None else self.last[1]
        cmds = [self.leg(assist, torque_scale, k, None if legs is None else legs[k], prev[k], dt) for k in range(2)]
        self.last = (seq, [cmds[0].torque_nm, cmds[1].torque_nm])
        return cmds

    def leg(self, assist: bool, torque_scale: float, k: int, p, prev: float, dt: float) -> LegCommand:
        if not assist:
            return LegCommand(0.0, "disengaged")
        if p is None:
            return LegCommand(0.0, "no_phase")
        pr = self.p
        spread = p["spread"]
        if spread > pr.max_phase_spread or p["amplitude"] < self.min_amplitude or not math.isfinite(spread):
            return LegCommand(0.0, "phase_spread")
        hz = p["stride_hz"]
        if hz is None:
            return LegCommand(0.0, "stride_period")
        shortest, longest = pr.stride_min_s, pr.stride_max_s
        if hz <= -1.0 / longest:
            return LegCommand(0.0, "backwards")
        if not (hz > 0.0 and shortest <= 1.0 / hz <= longest):
            return LegCommand(0.0, "stride_period")
        profile_torque = float(pr.torque_at(k, p["phase"]))
        scale = min(max(torque_scale, 0.0), 1.0) if math.isfinite(torque_scale) else 0.0
        torque = profile_torque * scale
        limit = "none"
        for cap, why in ((pr.peak_nm, "profile_peak"), (pr.device_cap_nm, "device_cap"),
                         (self.max_torque_nm, "server_cap")):
            if torque > cap:
                torque, limit = cap, why
        ceiling = prev + pr.rise_rate_nm_per_s * dt
        if torque > ceiling:
            torque, limit = ceiling, "rise_rate"
        torque = torque if torque > 0.0 else 0.0  # f64::max(0.0): also NaN -> 0
        return LegCommand(torque, limit, profile_torque)


def estimate_at(e: Estimates, i: int):
    """The legs of the estimate at row i (None when not valid), as Controller.command_at takes them."""
    if not e.valid[i]:
        return None
    return [{"phase": float(e.phase[i, k]), "spread": float(e.spread[i, k]), "amplitude": float(e.amplitude[i, k]),
             "stride_hz": None if np.isnan(e.stride_hz[i, k]) else float(e.stride_hz[i, k])} for k in range(2)]


# ---------------------------------------------------------------------------------------------
# the gate's engagement (gate.rs, pipeline.rs)


class GateState:
    """gate.rs `GateState`."""

    def __init__(self):
        self.id_since: float | None = None
        self.engaged_at: float | None = None

    def disengage(self) -> None:
        self.id_since = None
        self.engaged_at = None

    def step(self, hold_s: float, ramp_s: float, t: float, in_distribution: bool,
             reason: str = OUT_OF_DISTRIBUTION) -> tuple[bool, float, str]:
        if not in_distribution:
            self.disengage()
            return False, 0.0, reason
        if self.id_since is None:
            self.id_since = t
        if self.engaged_at is None and t - self.id_since >= hold_s:
            self.engaged_at = t
        if self.engaged_at is None:
            scale = 0.0
        elif ramp_s <= 0.0:
            scale = 1.0
        else:
            scale = min(max((t - self.engaged_at) / ramp_s, 0.0), 1.0)
        if scale > 0.0:
            return True, scale, IN_DISTRIBUTION
        return False, 0.0, HOLD


def engage(kinds, seqs, ood, sample_rate_hz: float, hold_s: float = 0.5, ramp_s: float = 0.5):
    """One stream's decisions, in order, as StreamGate::resolve makes them: `kinds[i]` is "verdict"
    (a filtered score: `ood[i]` is filtered > threshold), "warm_up" (the filter is not full) or a
    problem's reason (refused window, model error): those disengage and restart the stream clock
    (`origin`); a verdict steps GateState at t = (seq - origin) / rate. Returns (assist [n] bool,
    torque_scale [n], reason [n] object)."""
    n = len(kinds)
    assist = np.zeros(n, bool)
    scale = np.zeros(n)
    reason = np.empty(n, dtype=object)
    st = GateState()
    origin = None
    for i in range(n):
        k = kinds[i]
        if k != "verdict":
            st.disengage()
            origin = None
            reason[i] = k
            continue
        s = int(seqs[i])
        if origin is None:
            origin = s
        t = max(s - origin, 0) / sample_rate_hz
        a, sc, r = st.step(hold_s, ramp_s, t, not bool(ood[i]))
        assist[i], scale[i], reason[i] = a, sc, r
    return assist, scale, reason


def decision_kinds(scores: np.ndarray, fault: np.ndarray, f: np.ndarray, keep: np.ndarray) -> list[str]:
    """Per evaluated window (evaluation.filter_trial's f and keep): what the served gate resolves it
    to: a refused window is a problem, a window before the filter is full warm-up, a kept one with a
    non-finite filtered score a model error (the server's would never reach the filter), else a verdict."""
    out = []
    for i in range(len(fault)):
        if fault[i]:
            out.append(SENSOR_FAULT)
        elif not keep[i]:
            out.append(WARM_UP)
        elif not np.isfinite(f[i]):
            out.append(MODEL_ERROR)
        else:
            out.append("verdict")
    return out


# ---------------------------------------------------------------------------------------------
# the evaluation's figures


def _rmse_pct(e: np.ndarray):
    return float(np.sqrt(np.mean(e ** 2)) * 100.0) if e.size else None


@dataclass
class TrialPhase:
    """The gate-independent part of one trial: estimates at its decision rows and the labels there."""

    rows: np.ndarray  # decision rows (window ends)
    seqs: np.ndarray  # their sequence numbers
    est: Estimates  # at every row of the trial
    ood: np.ndarray  # [n] label at the decision rows
    activity: np.ndarray  # [n]
    true: np.ndarray  # [n, 2] true phase (NaN where missing)


def trial_phase(model: PhaseModel, ds, trial, window: int, hop: int) -> TrialPhase:
    from .data import window_ends

    idx = [ds.channel_names.index(c) for c in model.channels]
    rows = window_ends(trial.samples, window, hop)
    est = model.estimates(trial.x[idx], trial.seq)
    nan = np.full(trial.samples, np.nan)
    lp = trial.l_phase if trial.l_phase is not None else nan
    rp = trial.r_phase if trial.r_phase is not None else nan
    seqs = rows if trial.seq is None else trial.seq[rows]
    return TrialPhase(rows, np.asarray(seqs, np.int64), est, trial.ood[rows].astype(bool), trial.activity[rows],
                      np.stack([lp[rows], rp[rows]], axis=1))


def phase_report(trials: list[TrialPhase]) -> tuple[dict, float | None]:
    """`controller.phase` and `id_phase_rmse_pct`: over every decision sample of every trial, each leg
    whose true phase is present and whose label is ID; circular error e = ((est - true + 0.5) mod 1)
    - 0.5; n the pairs with an estimate, missing those without."""
    per: dict = {}
    pooled = []
    for tp in trials:
        for j, i in enumerate(tp.rows):
            if tp.ood[j]:
                continue
            a = str(tp.activity[j])
            d = per.setdefault(a, {"errs": ([], []), "missing": 0})
            for k in range(2):
                t = tp.true[j, k]
                if not np.isfinite(t):
                    continue
                if not tp.est.valid[i]:
                    d["missing"] += 1
                    continue
                e = float(phase_mod.circular_error(tp.est.phase[i, k], t))
                d["errs"][k].append(e)
    out = {}
    for a in sorted(per):
        d = per[a]
        el, er = np.array(d["errs"][0]), np.array(d["errs"][1])
        both = np.concatenate([el, er])
        if not both.size and not d["missing"]:
            continue  # an ID activity without phase labels
        pooled.append(both)
        out[a] = {"left_rmse_pct": _rmse_pct(el), "right_rmse_pct": _rmse_pct(er), "rmse_pct": _rmse_pct(both),
                  "n": int(both.size), "missing": int(d["missing"])}
    allp = np.concatenate(pooled) if pooled else np.zeros(0)
    return out, _rmse_pct(allp)


def torque_report(trials: list[TrialPhase], engaged: list[tuple], profile: Profile, fs: float, hop: int,
                  max_torque_nm: float = 30.0, min_amplitude: float = 0.5) -> dict:
    """One model's `torque`: `engaged[i]` = (assist, torque_scale, reason) of trial i's decisions."""
    limits = dict.fromkeys(LIMITS, 0)
    sq, n_id = 0.0, 0
    sq_full, n_full = 0.0, 0  # the same over the ID decisions assisted at full torque scale
    sq_eng, n_eng = 0.0, 0  # ... after each trial's first decision at full torque scale
    impulse: dict = {}
    seconds: dict = {}
    max_dis = 0.0
    step_s = hop / fs
    for tp, (assist, scale, reason) in zip(trials, engaged):
        c = Controller(profile, fs, hop, max_torque_nm, min_amplitude)
        engaged_once = False
        for j, i in enumerate(tp.rows):
            engaged_once = engaged_once or (bool(assist[j]) and float(scale[j]) >= 1.0)
            cmds = c.command_at(int(tp.seqs[j]), bool(assist[j]), float(scale[j]), estimate_at(tp.est, i))
            tq = [cmds[0].torque_nm, cmds[1].torque_nm]
            for cm in cmds:
                limits[cm.limit] += 1
            if not assist[j]:
                max_dis = max(max_dis, tq[0], tq[1])
            if tp.ood[j]:
                a = str(tp.activity[j])
                impulse[a] = impulse.get(a, 0.0) + (tq[0] + tq[1]) * step_s
                seconds[a] = seconds.get(a, 0.0) + step_s  # summed per decision, as the server does
            elif reason[j] != WARM_UP:
                for k in range(2):
                    t = tp.true[j, k]
                    if np.isfinite(t):
                        e2 = (tq[k] - float(profile.torque_at(k, t))) ** 2
                        sq += e2
                        n_id += 1
                        if assist[j] and scale[j] >= 1.0:
                            sq_full += e2
                            n_full += 1
                        if engaged_once:
                            sq_eng += e2
                            n_eng += 1
    return {"id_rmse_pct_of_peak": math.sqrt(sq / n_id) / profile.peak_nm * 100.0 if n_id else None,
            "id_decisions": n_id,
            "assisted_rmse_pct_of_peak": math.sqrt(sq_full / n_full) / profile.peak_nm * 100.0 if n_full else None,
            "assisted_decisions": n_full,
            "engaged_rmse_pct_of_peak": math.sqrt(sq_eng / n_eng) / profile.peak_nm * 100.0 if n_eng else None,
            "engaged_decisions": n_eng,
            "ood_impulse_nms": {a: impulse[a] for a in sorted(impulse)},
            "ood_impulse_total_nms": float(sum(impulse[a] for a in sorted(impulse))),
            "ood_seconds": {a: seconds[a] for a in sorted(seconds)},
            "max_disengaged_nm": max_dis,
            "limits": limits}


def engage_trial(scores, fault, f, keep, threshold: float, seqs, fs: float, decision: dict | None):
    """A trial's windows (evaluation.TrialScores + filter_trial) -> (assist, torque_scale, reason)."""
    d = decision or {}
    kinds = decision_kinds(scores, fault, f, keep)
    with np.errstate(invalid="ignore"):
        ood = np.asarray(f) > threshold
    return engage(kinds, seqs, ood, fs, float(d.get("hold_s", 0.5)), float(d.get("ramp_s", 0.5)))
