"""The controller ports (exogate_train/controller.py) against the server's own cases:
server/control/src/phase.rs + phase_tests.rs (the tracker), command.rs + command_tests.rs (the
command), gate.rs's tests and pipeline.rs's resolve (the engagement); and the evaluation's
controller figures through the CLI."""

import copy
import json
import math

import numpy as np
import pytest

from exogate_train import controller as C
from exogate_train.cli import compare_eval, main
from exogate_train.testdata import write_dataset

TAU = 2 * math.pi


def branches_at(phases_l, phases_r, amp=1.0):
    """Branch outputs [B, 4] whose branches point at the given phases (left, right)."""
    return np.array([[amp * math.sin(TAU * a), amp * math.sin(TAU * b), amp * math.cos(TAU * a), amp * math.cos(TAU * b)]
                     for a, b in zip(phases_l, phases_r)], np.float32)


# ---------------------------------------------------------------------------------------------
# the tracker (phase.rs)


def test_wrap_is_the_circular_difference():
    assert C.wrap(0.01 - 0.99) == pytest.approx(0.02, abs=1e-12)
    assert C.wrap(0.99 - 0.01) == pytest.approx(-0.02, abs=1e-12)
    assert C.wrap(0.25) == pytest.approx(0.25)
    assert C.wrap(0.5) == 0.5 and C.wrap(-0.5) == 0.5  # (-0.5, 0.5]


def test_phase_spread_amplitude_from_hand_built_branches():
    # three branches agreeing on 0.3 (left) and 0.8 (right): cos tells 0.8 from 0.5 - 0.8 mod 1 = 0.7
    ph, sp, am = C.legs_of(branches_at([0.3] * 3, [0.8] * 3))
    assert ph == pytest.approx([0.3, 0.8], abs=1e-6)
    assert sp[0] < 1e-3 and am == pytest.approx([1.0, 1.0], abs=1e-6)
    # branches at 0.2, 0.3, 0.4: R = (1 + 2 cos 0.2 pi) / 3, spread = sqrt(-2 ln R) / 2 pi (about 0.0816)
    ph, sp, am = C.legs_of(branches_at([0.2, 0.3, 0.4], [0.0] * 3))
    r = (1 + 2 * math.cos(0.2 * math.pi)) / 3
    assert ph[0] == pytest.approx(0.3, abs=1e-6)
    assert sp[0] == pytest.approx(math.sqrt(-2 * math.log(r)) / TAU, abs=1e-6)
    assert sp[0] == pytest.approx(0.0816, abs=0.005)
    # amplitude: the length of the mean (sin, cos), not of the unit vectors; spread only from the angles
    ph, sp, am = C.legs_of(branches_at([0.6] * 3, [0.1] * 3, amp=0.4))
    assert am == pytest.approx([0.4, 0.4], abs=1e-6) and sp[0] < 1e-3
    # opposite branches: R clamps at 1e-12 (spread finite), amplitude 0; a zero branch adds no unit vector
    ph, sp, am = C.legs_of(np.array([[0, 0, 1, 1], [0, 0, -1, -1]], np.float32))
    assert np.isfinite(sp).all() and sp[0] == pytest.approx(math.sqrt(-2 * math.log(1e-12)) / TAU)
    assert am[0] == 0.0
    ph, sp, am = C.legs_of(np.array([[0, 0, 1, 1], [0, 0, 0, 0]], np.float32))
    assert sp[0] == pytest.approx(math.sqrt(-2 * math.log(0.5)) / TAU) and ph[0] == 0.0
    # a tiny negative angle: rem_euclid rounds up to 1.0, written as 0.0
    ph, _, _ = C.legs_of(np.array([[-1e-20, 0, 1, 1]] * 2, np.float64))
    assert 0.0 <= ph[0] < 1.0


def ramp_outputs(n, hz, fs, start=0.1, branches=3):
    t = np.arange(n)
    ph = (start + hz * t / fs) % 1.0
    a = TAU * ph
    one = np.stack([np.sin(a), np.sin(a + 1.0), np.cos(a), np.cos(a + 1.0)], axis=1)
    return np.repeat(one[:, None, :], branches, axis=1).astype(np.float32), ph


def test_stride_hz_from_the_unwrapped_phase_after_a_receptive_field_and_half_a_second():
    fs, rf = 100.0, 7
    tr = C.PhaseTracker(rf, fs)
    assert tr.freq_len == 50  # round(0.5 * 100)
    out, ph = ramp_outputs(300, 1.3, fs)
    e = C.track_outputs(out, rf, fs)
    assert not e.valid[:rf - 1].any() and e.valid[rf - 1:].all()
    first_hz = rf - 1 + tr.freq_len  # freq_len + 1 valid entries in the ring
    assert np.isnan(e.stride_hz[:first_hz]).all()
    assert e.stride_hz[first_hz:] == pytest.approx(np.full((300 - first_hz, 2), 1.3), abs=1e-5)
    assert C.phase_mod.circular_error(e.phase[rf - 1:, 0], ph[rf - 1:]) == pytest.approx(0.0, abs=1e-6)
    # backwards: a negative frequency, unwrapped through the wrap-around
    out, _ = ramp_outputs(200, -0.8, fs)
    e = C.track_outputs(out, rf, fs)
    assert e.stride_hz[100:] == pytest.approx(np.full((100, 2), -0.8), abs=1e-5)
    # the same one sample at a time through PhaseTracker.push_outputs
    tr = C.PhaseTracker(rf, fs)
    got = [tr.push_outputs(i, out[i]) for i in range(200)]
    assert got[rf - 2] is None and got[rf - 1][0]["stride_hz"] is None
    assert got[150][1]["stride_hz"] == pytest.approx(e.stride_hz[150, 1])
    assert got[150][0]["phase"] == pytest.approx(e.phase[150, 0])


def test_a_gap_restarts_and_a_bad_sample_invalidates_a_receptive_field():
    # phase_tests.rs: estimates_start_after_a_receptive_field_and_again_after_a_gap_or_a_bad_sample
    fs, rf = 100.0, 7
    out, _ = ramp_outputs(400, 1.0, fs)
    seq = np.concatenate([np.arange(100, 150), np.arange(160, 180), np.arange(180, 210)])
    clean = np.ones(len(seq), bool)
    clean[70] = False  # sample 180 (a NaN, or a value outside its range)
    e = C.track_outputs(out[:len(seq)], rf, fs, seq, clean)
    at = {int(s): i for i, s in enumerate(seq)}
    assert not e.valid[at[100 + rf - 2]] and e.valid[at[100 + rf - 1]]
    assert not e.valid[at[160]] and not e.valid[at[160 + rf - 2]] and e.valid[at[160 + rf - 1]]  # the gap restarts
    assert not e.valid[at[180]] and not e.valid[at[180 + rf - 1]] and e.valid[at[180 + rf]]  # the bad sample
    # the unwrapped history clears with every invalid output: stride_hz needs freq_len + 1 valid again
    assert np.isnan(e.stride_hz[at[180 + rf]:]).all()
    # a sample already seen is skipped
    tr = C.PhaseTracker(rf, fs)
    ph = C.legs_of(out[:1])
    legs = tuple(a[0].tolist() for a in ph)
    assert tr.push(5, legs) is None and tr.push(5, legs) is C.PhaseTracker.SKIPPED and tr.seen == 1


def _tiny_phase_bundle(path, rate=100.0):
    """A phase bundle of random weights (4 channels, rf 7) whose golden outputs are numpy's own."""
    from exogate_train import phase

    rng = np.random.default_rng(4)
    spec = {"kind": "tcn", "weights": "tcn_weights.npy", "branches": 3, "heads": 4, "channels": 4, "filters": 4,
            "kernel": 3, "dilations": [1, 2], "order": "conv_relu_bn", "tanh": True}
    n = 3 * ((4 * 4 * 3 + 12) + (4 * 4 * 3 + 12) + 16 + 4)
    w = (rng.standard_normal(n) * 0.5).astype(np.float32)
    path.mkdir(parents=True, exist_ok=True)
    np.save(path / "tcn_weights.npy", w)
    chans = [{"name": f"c{i}", "unit": "u", "min": -10.0, "max": 10.0} for i in range(4)]
    m = {"format": "exogate-phase-model", "format_version": 1, "name": "gait-phase", "version": 1,
         "sample_rate_hz": rate, "channels": chans, "scaler": {"mean": [0.5] * 4, "std": [2.0] * 4},
         "incremental": spec, "outputs": phase.OUTPUTS, "receptive_field": 7}
    (path / "manifest.json").write_text(json.dumps(m))
    b = phase.read_bundle(path)
    gi = rng.uniform(-1, 1, (3, 12, 4)).astype(np.float32)
    np.save(path / "golden_inputs.npy", gi)
    np.save(path / "golden_outputs.npy", phase.predict_windows(b, gi).astype(np.float32))
    m["golden"] = {"inputs": "golden_inputs.npy", "outputs": "golden_outputs.npy", "atol": 1e-5}
    (path / "manifest.json").write_text(json.dumps(m))
    return path


def test_phase_model_dense_run_restarts_at_gaps_and_zeroes_bad_samples(tmp_path):
    pm = C.PhaseModel(_tiny_phase_bundle(tmp_path / "pm"))
    rng = np.random.default_rng(1)
    x = rng.uniform(-1, 1, (4, 60)).astype(np.float32)
    seq = np.concatenate([np.arange(30), np.arange(40, 70)])
    e = pm.estimates(x, seq)
    # after the gap: what a fresh model gives on the second run alone
    e2 = pm.estimates(x[:, 30:])
    np.testing.assert_array_equal(e.valid[30:], e2.valid)
    np.testing.assert_allclose(e.phase[30:][e2.valid], e2.phase[e2.valid], atol=1e-12)
    assert not e.valid[30:36].any() and e.valid[36]
    # a NaN and a value outside [min, max] are fed as a standardised 0: outputs after the next
    # receptive field are those of a sample equal to the mean (0.5), and nothing is NaN
    bad = x.copy()
    bad[1, 10] = np.nan
    bad[2, 20] = 11.0
    eb = pm.estimates(bad)
    ref = x.copy()
    ref[:, 10] = 0.5  # the whole sample is fed as 0 (every channel), as PhaseTracker::push_one
    ref[:, 20] = 0.5
    er = pm.estimates(ref)
    assert not eb.valid[10:17].any() and not eb.valid[20:27].any() and eb.valid[27]
    np.testing.assert_allclose(eb.phase[27:], er.phase[27:], atol=1e-6)
    assert np.isfinite(eb.phase[eb.valid]).all()


# ---------------------------------------------------------------------------------------------
# the command (command.rs, command_tests.rs: profile p1, 100 Hz, hop 1)

RATE = 100.0
PEAK_PHASE = 0.529


def p1(**kw):
    j = {"format": "exogate-torque-profile", "format_version": 1, "name": "p1", "version": 1,
         "devices": ["exo-1", "lab-*"], "body_mass_kg": 70.0, "peak_torque_nm_per_kg": 0.4,
         "rise_rate_nm_per_s": 200.0, "device_cap_nm": 25.0}
    j.update(kw)
    return C.Profile.from_json(j)


def walking(phase=PEAK_PHASE, **kw):
    leg = {"phase": phase, "spread": 0.01, "amplitude": 0.95, "stride_hz": 1.0, **kw}
    return [dict(leg), dict(leg)]


def test_spline_and_profile_defaults():
    s = C.ZHANG_2017
    onset, end = 0.529 - 0.262, 0.529 + 0.098
    assert C.spline_at(s, [0.0, onset, 0.529, end, 0.99]).tolist() == [0.0, 0.0, 1.0, 0.0, 0.0]
    assert C.spline_at(s, onset + 0.131) == pytest.approx(0.5)  # smoothstep at the middle of the rise
    assert C.spline_at(s, 0.529 + 0.049) == pytest.approx(0.5)
    p = p1()
    assert p.peak_nm == pytest.approx(28.0) and p.max_phase_spread == 0.05
    assert (p.stride_min_s, p.stride_max_s) == (0.5, 2.0) and p.leg_scale == (1.0, 1.0)
    assert p.torque_at(0, PEAK_PHASE) == pytest.approx(28.0)
    with pytest.raises(C.ControllerError, match="body_mass_kg"):
        p1(body_mass_kg=5.0)
    with pytest.raises(C.ControllerError, match="unknown field"):
        p1(colour="red")
    ref = C.load_profile(__import__("pathlib").Path(__file__).resolve().parents[1] / "profiles" / "reference" / "1.json")
    assert ref.key == "reference@1" and ref.peak_nm == pytest.approx(21.0)


def test_disengaged_is_exactly_zero_at_once_from_any_torque():
    c = C.Controller(p1(), RATE, 1)
    for seq in range(200):
        torque = c.command_at(seq, True, 1.0, walking())[0].torque_nm
    assert torque > 20.0
    cmd = c.command_at(200, False, 0.0, walking())
    assert [(l.torque_nm, l.limit) for l in cmd] == [(0.0, "disengaged")] * 2
    cmd = c.command_at(201, True, 1.0, walking())  # engaged again: the rise starts from 0
    assert cmd[0].limit == "rise_rate" and cmd[0].torque_nm == pytest.approx(200.0 / RATE, abs=1e-9)


def test_the_rise_is_held_to_the_rate_and_the_torque_to_the_smallest_cap():
    c = C.Controller(p1(), RATE, 1, max_torque_nm=30.0)
    prev, limits = 0.0, []
    for seq in range(400):
        cmd = c.command_at(seq, True, 1.0, walking())
        t = cmd[0].torque_nm
        assert t - prev <= 200.0 / RATE + 1e-9 and t <= 25.0
        limits.append(cmd[0].limit)
        prev = t
    assert limits[0] == "rise_rate" and limits[-1] == "device_cap" and prev == pytest.approx(25.0)
    c = C.Controller(p1(), RATE, 1, max_torque_nm=10.0)
    for seq in range(400):
        last = c.command_at(seq, True, 1.0, walking())
    assert last[0].limit == "server_cap" and last[0].torque_nm == 10.0
    # the profile's peak binds when it is the smallest; at the peak the curve is the peak: limit none
    c = C.Controller(p1(device_cap_nm=100.0, spline={"peak_time": 0.5, "rise_time": 0.2, "fall_time": 0.1}), RATE, 1)
    for seq in range(400):
        last = c.command_at(seq, True, 1.0, walking(0.5))
    assert last[0].torque_nm == pytest.approx(28.0, abs=1e-9) and last[0].limit == "none"
    c = C.Controller(p1(peak_torque_nm_per_kg=1.0, device_cap_nm=100.0), RATE, 1, max_torque_nm=100.0)
    for seq in range(400):
        last = c.command_at(seq, True, 1.0, walking(PEAK_PHASE + 0.01))
    assert last[0].limit == "none"  # 70 * spline < 70: not capped


def test_a_leg_whose_phase_is_unsure_gets_zero_with_the_reason():
    c = C.Controller(p1(), RATE, 1)
    ok = walking(amplitude=0.9)[0]
    cases = [({**ok, "spread": 0.2}, "phase_spread"), ({**ok, "amplitude": 0.1}, "phase_spread"),
             ({**ok, "spread": float("nan")}, "phase_spread"), ({**ok, "stride_hz": None}, "stride_period"),
             ({**ok, "stride_hz": 0.1}, "stride_period"), ({**ok, "stride_hz": 5.0}, "stride_period"),
             ({**ok, "stride_hz": 0.0}, "stride_period"), ({**ok, "stride_hz": -1.0}, "backwards"),
             ({**ok, "stride_hz": -0.5}, "backwards"),  # hz <= -1 / longest (2 s)
             ({**ok, "stride_hz": -0.4}, "stride_period")]
    for seq, (bad, why) in enumerate(cases):
        cmd = c.command_at(seq, True, 1.0, [bad, ok])
        assert (cmd[0].torque_nm, cmd[0].limit) == (0.0, why), why
        assert cmd[1].limit != why
    assert c.command_at(20, True, 1.0, None)[0].limit == "no_phase"
    # the order: disengaged before no phase, no phase before everything else
    assert c.command_at(21, False, 0.0, None)[0].limit == "disengaged"
    # the stride period bounds are inclusive: 1 / hz == 2.0 s and 0.5 s are accepted
    for hz in (0.5, 2.0):
        assert c.command_at(30 + int(hz), True, 1.0, [{**ok, "stride_hz": hz}, ok])[0].limit != "stride_period"
    # spread exactly at the bound and amplitude exactly at the minimum are accepted
    assert c.command_at(40, True, 1.0, [{**ok, "spread": 0.05, "amplitude": 0.5}, ok])[0].limit not in C.ZEROES


def test_torque_scale_first_decision_and_rate_over_the_decisions_samples():
    c = C.Controller(p1(device_cap_nm=100.0), RATE, 10, max_torque_nm=100.0)
    cmd = c.command_at(500, True, 1.0, walking())  # the first decision: from 0, one hop (0.1 s) earlier
    assert cmd[0].limit == "rise_rate" and cmd[0].torque_nm == pytest.approx(20.0)
    cmd = c.command_at(503, True, 0.5, walking())  # 3 samples later: ceiling 20 + 6 = 26 > 14
    assert cmd[0].limit == "none" and cmd[0].torque_nm == pytest.approx(14.0)
    assert cmd[0].profile_torque_nm == pytest.approx(28.0)
    cmd = c.command_at(504, True, float("nan"), walking())  # a NaN scale is 0
    assert (cmd[0].torque_nm, cmd[0].limit) == (0.0, "none")
    cmd = c.command_at(504, True, 7.0, walking())  # the same sample again: dt 0, scale clamped to 1
    assert (cmd[0].torque_nm, cmd[0].limit) == (0.0, "rise_rate")
    c = C.Controller(p1(leg_scale={"left": 0.5, "right": 1.0}), RATE, 1)
    for seq in range(300):
        cmd = c.command_at(seq, True, 1.0, walking())
    assert cmd[0].torque_nm == pytest.approx(14.0) and cmd[1].torque_nm == pytest.approx(25.0)


# ---------------------------------------------------------------------------------------------
# the engagement (gate.rs tests, pipeline.rs resolve)

GATE_RATE = 175.0


def run_gate(hold, ramp, verdicts):
    g = C.GateState()
    return [g.step(hold, ramp, i / GATE_RATE, v) for i, v in enumerate(verdicts)]


def test_ood_disengages_at_once():
    e = run_gate(0.0, 0.0, [True, True, False, True])
    assert e[1][:2] == (True, 1.0)
    assert e[2] == (False, 0.0, C.OUT_OF_DISTRIBUTION)
    assert e[3][0], "hold 0 re-engages at the next ID verdict"


def test_hold_then_linear_ramp_timing():
    e = run_gate(0.5, 0.5, [True] * 200)
    hold = math.ceil(0.5 * GATE_RATE)  # 88: the first t >= 0.5 s
    for i in range(hold + 1):
        assert (e[i][0], e[i][2]) == (False, C.HOLD), i
    t_e = hold / GATE_RATE
    for i in range(hold + 1, 200):
        assert e[i][0] and abs(e[i][1] - min(max((i / GATE_RATE - t_e) / 0.5, 0), 1)) < 1e-12
    assert e[199][1] == 1.0 and 0.49 < e[hold + 44][1] < 0.51


def test_a_single_ood_verdict_restarts_the_hold():
    v = [True] * 30
    v[20] = False
    e = run_gate(0.1, 0.0, v)
    assert next(i for i, x in enumerate(e) if x[0]) == 18  # 18 / 175 >= 0.1
    assert not e[20][0] and not e[21][0] and e[21][2] == C.HOLD
    assert e[29][2] == C.HOLD, "0.1 s = 17.5 samples not yet elapsed since 21"


def test_engage_restarts_the_clock_at_every_problem_and_warm_up():
    # decisions every 10 samples at 175 Hz: warm-up, then ID verdicts; hold 0.5 s, ramp 0.5 s
    n = 40
    seqs = 174 + 10 * np.arange(n)
    kinds = [C.WARM_UP] * 8 + ["verdict"] * 20 + [C.SENSOR_FAULT] + ["verdict"] * 11
    ood = np.zeros(n, bool)
    assist, scale, reason = C.engage(kinds, seqs, ood, GATE_RATE, 0.5, 0.5)
    assert list(reason[:8]) == [C.WARM_UP] * 8 and not assist[:8].any()
    # the first verdict (index 8) is t = 0; t - since >= 0.5 s first at 90 samples (index 17): engaged
    # with scale 0 (hold), then the ramp: index 18 is 10 / 87.5
    assert not assist[8:18].any() and all(r == C.HOLD for r in reason[8:18])
    assert assist[18] and scale[18] == pytest.approx(10 / 87.5)
    assert scale[27] == 1.0
    assert reason[28] == C.SENSOR_FAULT and not assist[28]
    # after the problem the clock starts over at the next verdict: hold again
    assert not assist[29:39].any() and assist[39]
    # an OOD verdict disengages but keeps the clock: the hold restarts from the next ID verdict
    ood2 = np.zeros(n, bool)
    ood2[12] = True
    a2, s2, r2 = C.engage(kinds, seqs, ood2, GATE_RATE, 0.5, 0.5)
    assert r2[12] == C.OUT_OF_DISTRIBUTION and not a2[12:23].any() and r2[22] == C.HOLD and a2[23]
    assert s2[23] == pytest.approx(10 / 87.5)
    # the bundle's decision block; ramp 0 assists at full scale once the hold has passed
    a3, s3, _ = C.engage(kinds, seqs, ood, GATE_RATE, 0.0, 0.0)
    assert a3[8] and s3[8] == 1.0


def test_decision_kinds_follow_the_filter():
    scores = np.array([1.0, 2.0, np.nan, 1.0, 1.0, 1.0])
    fault = np.array([False, False, True, False, False, False])
    from exogate_train.evaluation import filter_trial

    f, keep = filter_trial(scores, fault, 2)
    assert C.decision_kinds(scores, fault, f, keep) == [C.WARM_UP, "verdict", C.SENSOR_FAULT, C.WARM_UP,
                                                        "verdict", "verdict"]


# ---------------------------------------------------------------------------------------------
# the evaluation's figures and their comparison


def test_evaluate_writes_the_controller_figures_and_compare_eval_checks_them(tmp_path, capsys):
    root = tmp_path
    train = write_dataset(root / "train", subjects=2, trials_per_subject=1, samples=500, channels=16, rate=175.0,
                          seed=11)
    test = write_dataset(root / "test", subjects=2, trials_per_subject=1, samples=600, channels=16, rate=175.0,
                         ood_kinds=("stand",), seed=12)
    repo = root / "models" / "repository"
    assert main(["fit", "--arch", "baseline-lof", "--data", str(train), "--val", str(test), "--out",
                 str(repo / "baseline-lof" / "1"), "--stride", "5", "--lof-reference-size", "60", "--golden-n", "24",
                 "--no-progress"]) == 0
    assert main(["fit-phase", "--data", str(train), "--val", str(test), "--out", str(root / "models" / "controller" /
                 "phase" / "1"), "--branches", "2", "--filters", "4", "--kernel", "3", "--dilations", "1,2",
                 "--steps", "12", "--batch", "4", "--crop-outputs", "32", "--eval-every", "6", "--no-progress"]) == 0
    prof = root / "models" / "profiles" / "reference" / "1.json"
    prof.parent.mkdir(parents=True)
    prof.write_text(json.dumps({"format": "exogate-torque-profile", "format_version": 1, "name": "reference",
                                "version": 1, "devices": ["exo-*"], "body_mass_kg": 70.0,
                                "peak_torque_nm_per_kg": 0.3, "rise_rate_nm_per_s": 150.0, "device_cap_nm": 25.0,
                                "max_phase_spread": 0.5, "stride_period_s": {"min": 0.2, "max": 5.0}}))
    # a gate that calls everything ID (the toy model is no judge): the torque figures are not vacuous
    mf = repo / "baseline-lof" / "1" / "manifest.json"
    m = json.loads(mf.read_text())
    m["threshold"] = 1e9
    mf.write_text(json.dumps(m))
    js = root / "py.json"
    # the defaults: beside the repository
    assert main(["evaluate", "--repository", str(repo), "--data", str(test), "--json", str(js), "--no-progress"]) == 0
    out = json.loads(js.read_text())
    c = out["controller"]
    assert c["phase_model"] == "gait-phase@1" and c["profile"] == "reference@1"
    assert set(c["phase"]) == {"walk"} and c["phase"]["walk"]["n"] > 0 and c["phase"]["walk"]["missing"] == 0
    t = out["results"]["baseline-lof"]["torque"]
    assert set(t["limits"]) == set(C.LIMITS)
    decisions = 4 * len(range(174, 600, 10))  # 4 trials (2 subjects, walk and stand)
    assert sum(t["limits"].values()) == 2 * decisions
    assert t["limits"]["disengaged"] >= 2 * 4 * (9 + 9)  # warm-up (9 windows), then the 0.5 s hold (9 windows)
    assert t["limits"]["none"] + t["limits"]["rise_rate"] > 0
    assert t["max_disengaged_nm"] == 0.0 and t["id_decisions"] > 0 and t["id_rmse_pct_of_peak"] > 0
    assert set(t["ood_seconds"]) == {"stand"} and t["ood_seconds"]["stand"] == pytest.approx(2 * 43 * 10 / 175)
    assert t["ood_impulse_total_nms"] == pytest.approx(sum(t["ood_impulse_nms"].values()))
    # compare-eval: the same figures in the Rust layout agree; a moved figure does not
    rust = {"models": [{"model": n, **r} for n, r in out["results"].items()], "controller": copy.deepcopy(c)}
    worst, problems = compare_eval(rust, out)
    assert (worst, problems) == (0.0, [])
    bad = copy.deepcopy(rust)
    bad["controller"]["id_phase_rmse_pct"] *= 1 + 1e-4
    bad["models"][0]["torque"]["limits"]["none"] += 1
    _, problems = compare_eval(bad, out)
    assert any("id_phase_rmse_pct" in p for p in problems)
    assert any("limits (Rust)" in p for p in problems)  # the totals differ: not a flip
    # one flip (a leg moves from one limit to another) widens the torque tolerances, no more
    flip = copy.deepcopy(rust)
    lim = flip["models"][0]["torque"]["limits"]
    lim["none"] -= 1
    lim["phase_spread"] += 1
    flip["models"][0]["torque"]["ood_impulse_total_nms"] += 0.5
    assert compare_eval(flip, out)[1] == []
    flip["models"][0]["torque"]["ood_impulse_total_nms"] += 100.0
    assert any("ood_impulse_total_nms" in p for p in compare_eval(flip, out)[1])
    # --no-controller: null, no torque; a model without the controller on one side is a problem
    assert main(["evaluate", "--repository", str(repo), "--data", str(test), "--json", str(js), "--no-progress",
                 "--no-controller"]) == 0
    off = json.loads(js.read_text())
    assert off["controller"] is None and "torque" not in off["results"]["baseline-lof"]
    assert any("no controller figures" in p for p in compare_eval(rust, off)[1])
    # an explicit phase model that is not there is an error
    assert main(["evaluate", "--repository", str(repo), "--data", str(test), "--no-progress", "--phase-model",
                 str(root / "nowhere")]) == 2
    capsys.readouterr()
