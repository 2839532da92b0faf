//! The [`Oracle`]: follows one stream on its own and checks every step and decision (the
//! invariants in the crate docs).

use super::*;

/// Follows one stream on its own and checks the gate's steps and decisions (see the module
/// docs for the invariants).
#[derive(Debug)]
pub(crate) struct Oracle {
    pub(crate) model: Arc<GateModel>,
    pub(crate) c: usize,
    pub(crate) w: usize,
    pub(crate) hop: usize,
    pub(crate) lo: Vec<f32>,
    pub(crate) hi: Vec<f32>,
    pub(crate) gate: GateConfig,
    pub(crate) incremental: bool,
    pub(crate) max_frame: usize,
    pub(crate) budget: bool,
    // Frames: the contiguous accepted samples since the last restart (row-major, the first at
    // `hist_start`), the window schedule, and what the incremental state has seen since its
    // last reset (first and last sample).
    pub(crate) next: Option<u64>,
    pub(crate) hist_start: u128,
    pub(crate) hist: VecDeque<f32>,
    pub(crate) filled: usize,
    pub(crate) since_emit: usize,
    pub(crate) inc: Option<(u128, u128)>,
    // Whole windows.
    pub(crate) last_window: Option<u64>,
    /// Which kind of message the gate was last given (`true`: a whole window), if any.
    pub(crate) track: Option<bool>,
    // Decisions: the clean scores since the last reset (at most `filter_len`), the
    // in-distribution verdicts in a row, and the incremental resynchronisation.
    pub(crate) filter_len: usize,
    pub(crate) filter: VecDeque<f64>,
    pub(crate) verdicts: u64,
    pub(crate) untrusted_until: u64,
    /// The run of in-distribution verdicts: whether it came from whole windows, and its last
    /// verdict's `seq` (each is `hop` samples after the one before).
    pub(crate) run_window: bool,
    pub(crate) run_last: u64,
    // The hold and ramp, as specified: stream time is `(seq - origin) / rate`, `origin` the
    // first verdict's `seq` since the gate last disengaged for a problem, a failure or a warm-up
    // (not for an out-of-distribution verdict) or was rebound; `id_since` the time of the first
    // in-distribution verdict of the run, `engaged_at` the time the hold had passed.
    pub(crate) origin: Option<u64>,
    pub(crate) id_since: Option<f64>,
    pub(crate) engaged_at: Option<f64>,
}

pub(crate) fn problem_of(step: &Step) -> Option<(u64, Reason)> {
    match step {
        Step::Problem {
            seq,
            reason,
            detail,
        } => {
            assert!(!detail.is_empty(), "a problem without a detail: {step:?}");
            Some((*seq, *reason))
        }
        _ => None,
    }
}

#[track_caller]
pub(crate) fn expect_problem(step: Option<&Step>, seq: u128, reason: Reason, why: &str) {
    match step.and_then(problem_of) {
        Some((s, r)) if u128::from(s) == seq && r == reason => {}
        _ => panic!("{why}: expected a {reason} problem at {seq}, got {step:?}"),
    }
}

/// Like [`expect_problem`], and the detail says `words` (compared with runs of whitespace taken
/// as one space).
#[track_caller]
pub(crate) fn expect_problem_saying(
    step: Option<&Step>,
    seq: u128,
    reason: Reason,
    why: &str,
    words: &str,
) {
    expect_problem(step, seq, reason, why);
    if let Some(Step::Problem { detail, .. }) = step {
        let said = detail.split_whitespace().collect::<Vec<_>>().join(" ");
        assert!(
            said.contains(words),
            "{why}: the problem's detail does not say \"{words}\": {detail:?}"
        );
    }
}

impl Oracle {
    pub(crate) fn new(
        model: Arc<GateModel>,
        cfg: &StreamConfig,
        incremental: bool,
        filter_len: usize,
    ) -> Self {
        let m = &model.manifest;
        Self {
            c: m.channels.len(),
            w: m.window,
            hop: cfg.hop.max(1),
            lo: m.channels.iter().map(|c| c.min as f32).collect(),
            hi: m.channels.iter().map(|c| c.max as f32).collect(),
            gate: cfg.gate,
            incremental,
            max_frame: cfg.limits.max_frame_samples,
            budget: cfg.limits.burst_s.is_some(),
            next: None,
            hist_start: 0,
            hist: VecDeque::new(),
            filled: 0,
            since_emit: 0,
            inc: None,
            last_window: None,
            track: None,
            filter_len,
            filter: VecDeque::new(),
            verdicts: 0,
            untrusted_until: 0,
            run_window: false,
            run_last: 0,
            origin: None,
            id_since: None,
            engaged_at: None,
            model,
        }
    }

    pub(crate) fn shrink(&mut self) {
        self.hist.shrink_to_fit();
        self.filter.shrink_to_fit();
    }

    /// The intake's answer to one message.
    pub(crate) fn admission(&self, msg: &Message<'_>, a: &Admitted<'_>) {
        let refused = |a: &Admitted<'_>| match a {
            Admitted::Refused { problem, lost } => {
                let (_, r) = problem_of(problem)
                    .unwrap_or_else(|| panic!("a refusal that is not a problem: {problem:?}"));
                Some((r, *lost))
            }
            _ => None,
        };
        match *msg {
            Message::Open | Message::Empty => {
                assert_eq!(
                    refused(a),
                    Some((Reason::InvalidInput, None)),
                    "{msg:?} -> {a:?}"
                );
            }
            Message::Frames { seq, samples } => {
                let n = (samples.len() / self.c) as u64;
                if samples.len() > self.max_frame.saturating_mul(self.c) {
                    assert_eq!(
                        refused(a),
                        Some((Reason::InvalidInput, Some((seq, n)))),
                        "an oversized frame of {} values",
                        samples.len()
                    );
                    return;
                }
                match refused(a) {
                    None => {
                        assert!(
                            matches!(a, Admitted::Frames { seq: s, samples: x } if *s == seq && x.len() == samples.len())
                        );
                    }
                    Some(r) => {
                        assert!(self.budget && n > 0, "refused without a budget: {a:?}");
                        assert_eq!(r, (Reason::Overload, Some((seq, n))), "{a:?}");
                    }
                }
            }
            Message::Window { seq, data } => match refused(a) {
                None => {
                    assert!(
                        matches!(a, Admitted::Window { seq: s, data: x } if *s == seq && x.len() == data.len())
                    );
                }
                Some(r) => {
                    assert!(self.budget, "refused without a budget: {a:?}");
                    assert_eq!(r, (Reason::Overload, None), "{a:?}");
                }
            },
        }
    }

    pub(crate) fn restart(&mut self) {
        self.hist.clear();
        self.filled = 0;
        self.since_emit = 0;
        self.inc = None;
    }

    /// A frame the intake refused: its samples are lost.
    pub(crate) fn lost(&mut self, seq: u64, n: u64) {
        self.restart();
        let end = seq.saturating_add(n);
        self.next = Some(self.next.map_or(end, |e| e.max(end)));
    }

    pub(crate) fn invalid(&self, row: &[f32]) -> bool {
        row.iter()
            .enumerate()
            .any(|(ch, &v)| v.is_nan() || v < self.lo[ch] || v > self.hi[ch])
    }

    pub(crate) fn at_rail(&self, row: &[f32]) -> bool {
        row.iter()
            .enumerate()
            .any(|(ch, &v)| v <= self.lo[ch] || v >= self.hi[ch])
    }

    /// Whether a sample-major window is a sensor fault (a sample at a rail, a frozen channel).
    pub(crate) fn faulty(&self, rows: &[f32]) -> bool {
        let c = self.c;
        rows.chunks_exact(c).any(|r| self.at_rail(r))
            || (0..c).any(|ch| {
                rows.chunks_exact(c)
                    .all(|r| r[ch].to_bits() == rows[ch].to_bits())
            })
    }

    pub(crate) fn standardise(&self, v: f32, ch: usize) -> f32 {
        (v - self.model.mean[ch]) * self.model.inv_std[ch]
    }

    /// The accepted rows `from..=to` (row-major), which must all be in the history.
    pub(crate) fn rows(&self, from: u128, to: u128, what: &str) -> Vec<f32> {
        let end = self.hist_start + (self.hist.len() / self.c) as u128;
        assert!(
            from >= self.hist_start && to < end && from <= to,
            "{what}: samples {from}..={to} were not all accepted contiguously since the last \
             restart (accepted: {}..{end})",
            self.hist_start
        );
        let a = ((from - self.hist_start) as usize) * self.c;
        let b = ((to - self.hist_start + 1) as usize) * self.c;
        self.hist.range(a..b).copied().collect()
    }

    /// The gate was given a frame (`window` false) or a whole window at `seq`: after the other
    /// kind, the first step is a problem (the two kinds' sequence numbers are unrelated, so the
    /// filter and the hold start over). The steps after it.
    pub(crate) fn switch_track<'s>(
        &mut self,
        window: bool,
        seq: u64,
        steps: &'s [Step],
    ) -> &'s [Step] {
        if self.track.replace(window).is_none_or(|w| w == window) {
            return steps;
        }
        let words = if window {
            "the stream switched from frames to whole windows"
        } else {
            "the stream switched from whole windows to frames"
        };
        expect_problem_saying(
            steps.first(),
            seq.into(),
            Reason::InvalidInput,
            "a switch between frames and whole windows",
            words,
        );
        &steps[1..]
    }

    /// An admitted frame and the steps the gate made of it.
    pub(crate) fn frames(&mut self, seq: u64, samples: &[f32], steps: &[Step]) {
        let c = self.c;
        let w = self.w as u128;
        let steps = self.switch_track(false, seq, steps);
        if samples.is_empty() || !samples.len().is_multiple_of(c) {
            assert_eq!(steps.len(), 1, "{steps:?}");
            expect_problem(
                steps.first(),
                seq.into(),
                Reason::InvalidInput,
                "ragged frame",
            );
            return;
        }
        let n = samples.len() / c;
        // The end of the sequence space: a frame's samples must leave a next sequence number
        // (the last may be u64::MAX - 1). Refused whatever came before; the stream starts over
        // and any next frame is a fresh start.
        if seq.checked_add(n as u64).is_none() {
            assert_eq!(steps.len(), 1, "a frame past u64::MAX: {steps:?}");
            expect_problem_saying(
                steps.first(),
                seq.into(),
                Reason::InvalidInput,
                "a frame past u64::MAX",
                "runs past the last sequence number (2^64 - 1)",
            );
            self.restart();
            self.next = None;
            return;
        }
        let mut steps = steps.iter().peekable();
        if let Some(next) = self.next {
            if seq < next {
                expect_problem(
                    steps.next(),
                    seq.into(),
                    Reason::InvalidInput,
                    "reordered frame",
                );
                assert!(steps.next().is_none(), "a dropped frame made windows");
                return;
            }
            if seq > next {
                expect_problem(steps.next(), seq.into(), Reason::SensorFault, "gap");
                self.restart();
            }
        }
        self.next = Some(seq + n as u64);
        if let Some(i) = samples.chunks_exact(c).position(|r| self.invalid(r)) {
            self.restart();
            expect_problem(
                steps.next(),
                u128::from(seq) + i as u128,
                Reason::InvalidInput,
                "invalid value",
            );
            assert!(steps.next().is_none(), "an invalid frame made windows");
            return;
        }
        // Accepted: keep at most a window of older rows, then the frame.
        let keep = self.w * c;
        while self.hist.len() > keep {
            for _ in 0..c {
                self.hist.pop_front();
            }
            self.hist_start += 1;
        }
        if self.hist.is_empty() {
            self.hist_start = seq.into();
        }
        let expected = self.hist_start + (self.hist.len() / c) as u128;
        assert_eq!(
            expected,
            u128::from(seq),
            "a frame at {seq} is taken as the continuation of samples that end at {} (a \
             duplicate or a jump accepted as contiguous)",
            expected - 1
        );
        self.hist.extend(samples.iter().copied());
        let mut ends = Vec::new();
        for i in 0..n {
            self.filled = (self.filled + 1).min(self.w);
            self.since_emit += 1;
            if self.filled == self.w && self.since_emit >= self.hop {
                self.since_emit = 0;
                ends.push(u128::from(seq) + i as u128);
            }
        }
        let rest: Vec<&Step> = steps.collect();
        assert_eq!(
            rest.iter().map(|s| u128::from(s.seq())).collect::<Vec<_>>(),
            ends,
            "windows of a frame of {n} at {seq} (window {}, hop {}): {rest:?}",
            self.w,
            self.hop
        );
        for (step, &end) in rest.into_iter().zip(&ends) {
            let from = end + 1 - w;
            let rows = self.rows(from, end, "a window from frames");
            let faulty = self.faulty(&rows);
            match step {
                Step::Problem { reason, .. } => {
                    assert!(
                        faulty && *reason == Reason::SensorFault,
                        "a window at {end} reported as {reason} (faulty: {faulty})"
                    );
                }
                _ if faulty => {
                    panic!("a faulty window (rail or frozen) at {end} is scored: {step:?}")
                }
                Step::Score { input, .. } => {
                    assert!(!self.incremental, "a full-window step in incremental mode");
                    let want = self.channel_major(&rows);
                    assert!(
                        bits_eq(input, &want),
                        "the window at {end} does not carry its samples, standardised"
                    );
                }
                Step::Advance { reset, samples, .. } => {
                    assert!(self.incremental, "an advance in full-window mode");
                    assert!(
                        !samples.is_empty()
                            && samples.len() % c == 0
                            && samples.len() / c <= self.w,
                        "an advance of {} values (window {}, {c} channels)",
                        samples.len(),
                        self.w
                    );
                    let k = (samples.len() / c) as u128;
                    let first = end + 1 - k;
                    let fed = self.rows(first, end, "an advance");
                    let want: Vec<f32> = fed
                        .chunks_exact(c)
                        .flat_map(|r| r.iter().enumerate().map(|(ch, &v)| self.standardise(v, ch)))
                        .collect();
                    assert!(
                        bits_eq(samples, &want),
                        "the advance at {end} does not carry its samples"
                    );
                    let start = if *reset {
                        first
                    } else {
                        let (start, last) = self.inc.unwrap_or_else(|| {
                            panic!("an advance at {end} without reset after a restart")
                        });
                        assert_eq!(
                            last + 1,
                            first,
                            "the advance at {end} does not continue the model state (fed up to {last})"
                        );
                        start
                    };
                    assert!(
                        start <= from,
                        "the model state scored at {end} has seen samples {start}..={end} only, \
                         not the whole window from {from}"
                    );
                    self.inc = Some((start, end));
                }
            }
        }
    }

    pub(crate) fn channel_major(&self, rows: &[f32]) -> Vec<f32> {
        let (c, w) = (self.c, self.w);
        let mut out = vec![0.0; c * w];
        for (t, r) in rows.chunks_exact(c).enumerate() {
            for (ch, &v) in r.iter().enumerate() {
                out[ch * w + t] = self.standardise(v, ch);
            }
        }
        out
    }

    /// An admitted whole window and the step the gate made of it.
    pub(crate) fn window(&mut self, seq: u64, data: &[f32], steps: &[Step]) {
        let steps = self.switch_track(true, seq, steps);
        assert_eq!(steps.len(), 1, "a window makes one step: {steps:?}");
        let step = &steps[0];
        let hop = self.hop as u64;
        if let Some(last) = self.last_window {
            if seq <= last {
                return expect_problem(
                    Some(step),
                    seq.into(),
                    Reason::InvalidInput,
                    "window reordered",
                );
            }
            if seq - last != hop {
                self.last_window = Some(seq);
                let r = if seq - last > hop {
                    Reason::SensorFault
                } else {
                    Reason::InvalidInput
                };
                return expect_problem(Some(step), seq.into(), r, "window spacing");
            }
        }
        self.last_window = Some(seq);
        if data.len() != self.w * self.c {
            return expect_problem(
                Some(step),
                seq.into(),
                Reason::InvalidInput,
                "window length",
            );
        }
        if data.chunks_exact(self.c).any(|r| self.invalid(r)) {
            return expect_problem(Some(step), seq.into(), Reason::InvalidInput, "window value");
        }
        if self.faulty(data) {
            return expect_problem(Some(step), seq.into(), Reason::SensorFault, "window fault");
        }
        match step {
            Step::Score { seq: s, input } => {
                assert_eq!(*s, seq);
                assert!(
                    bits_eq(input, &self.channel_major(data)),
                    "the window at {seq} is not its data, standardised"
                );
            }
            other => panic!("a clean window at {seq} is not scored: {other:?}"),
        }
    }

    /// The stream moved to `model` (compatible).
    pub(crate) fn rebound(&mut self, model: Arc<GateModel>, incremental: bool, filter_len: usize) {
        self.model = model;
        self.incremental = incremental;
        self.filter_len = filter_len;
        self.filter.clear();
        self.disengage();
        self.untrusted_until = 0;
        // The incremental state starts over on the kept samples.
        self.inc = None;
    }

    pub(crate) fn median(&self) -> f64 {
        let mut v: Vec<f64> = self.filter.iter().copied().collect();
        v.sort_by(f64::total_cmp);
        let n = v.len();
        if n % 2 == 1 {
            v[n / 2]
        } else {
            (v[n / 2 - 1] + v[n / 2]) / 2.0
        }
    }

    /// One decision, for `step` resolved with `score`.
    pub(crate) fn decision(
        &mut self,
        step: &Step,
        from_window: bool,
        score: &Option<Result<f64, ScoreFailure>>,
        d: &GateDecision,
    ) {
        let seq = step.seq();
        let m = &self.model.manifest;
        assert_eq!(d.seq, seq, "{d:?}");
        assert!(
            d.torque_scale.is_finite() && (0.0..=1.0).contains(&d.torque_scale),
            "torque scale {}",
            d.torque_scale
        );
        assert_eq!(
            d.assist,
            d.torque_scale > 0.0,
            "assist and torque scale disagree: {d:?}"
        );
        assert_eq!(d.threshold.to_bits(), m.threshold.to_bits());
        if let Some(p) = d.p_ood {
            assert!((0.0..=1.0).contains(&p), "p_ood {p}");
        }
        if d.assist {
            assert_eq!(d.reason, Reason::InDistribution, "{d:?}");
            assert_eq!(d.ood, Some(false), "{d:?}");
            let f = d.filtered_score.unwrap_or(f64::NAN);
            assert!(
                f <= d.threshold,
                "an assist with filtered score {f} over {}",
                d.threshold
            );
            assert!(d.p_ood.is_some(), "{d:?}");
        }
        let expect = |want: Reason| {
            assert!(
                !d.assist && d.reason == want && d.torque_scale == 0.0,
                "expected a disengaging {want} decision for {step:?} / {score:?}, got {d:?}"
            );
        };
        let Step::Problem { reason, .. } = step else {
            return self.scored(seq, from_window, score, d);
        };
        expect(*reason);
        assert!(d.filtered_score.is_none() && d.ood.is_none(), "{d:?}");
        self.filter.clear();
        self.disengage();
    }

    pub(crate) fn scored(
        &mut self,
        seq: u64,
        from_window: bool,
        score: &Option<Result<f64, ScoreFailure>>,
        d: &GateDecision,
    ) {
        let expect = |want: Reason| {
            assert!(
                !d.assist && d.reason == want && d.torque_scale == 0.0,
                "expected a disengaging {want} decision at {seq} for {score:?}, got {d:?}"
            );
        };
        let sc = score
            .clone()
            .unwrap_or_else(|| Err(ScoreFailure::Model("window was not scored".into())));
        if sc.is_err() {
            self.filter.clear();
        }
        if self.incremental && matches!(sc, Err(ref e) if !matches!(e, ScoreFailure::Late(_))) {
            self.untrusted_until = seq.saturating_add(self.w as u64);
        }
        match sc {
            Ok(_) if self.incremental && seq < self.untrusted_until => {
                expect(Reason::WarmUp);
                self.disengage();
            }
            Ok(s) if s.is_finite() => {
                self.filter.push_back(s);
                while self.filter.len() > self.filter_len {
                    self.filter.pop_front();
                }
                if self.filter.len() < self.filter_len {
                    expect(Reason::WarmUp);
                    assert_eq!(d.score, Some(s));
                    self.disengage();
                    return;
                }
                let med = self.median();
                assert!(
                    d.filtered_score == Some(med),
                    "filtered score {:?}, the median of the last {} clean scores {:?} is {med}",
                    d.filtered_score,
                    self.filter_len,
                    self.filter
                );
                let ood = med > self.model.manifest.threshold;
                assert_eq!(d.ood, Some(ood), "{d:?}");
                // A verdict: the stream time counts from here if it does not already.
                let t = self.time(seq);
                if ood {
                    expect(Reason::OutOfDistribution);
                    self.verdicts = 0;
                    self.id_since = None;
                    self.engaged_at = None;
                    return;
                }
                let k = self.verdicts + 1;
                if k > 1 {
                    assert_eq!(
                        from_window, self.run_window,
                        "in-distribution verdicts in a row at {} and {seq}, one from frames and \
                         one from a whole window",
                        self.run_last
                    );
                    assert_eq!(
                        u128::from(seq),
                        u128::from(self.run_last) + self.hop as u128,
                        "in-distribution verdicts in a row at {} and {seq}, not one hop ({}) apart",
                        self.run_last,
                        self.hop
                    );
                }
                self.run_window = from_window;
                self.run_last = seq;
                self.verdicts = k;
                self.hold(seq, t, k, d);
            }
            Ok(_) => {
                expect(Reason::ModelError);
                self.filter.clear();
                self.disengage();
            }
            Err(ScoreFailure::Deadline(_) | ScoreFailure::Late(_)) => {
                expect(Reason::Deadline);
                self.disengage();
            }
            Err(ScoreFailure::Overload(_)) => {
                expect(Reason::Overload);
                self.disengage();
            }
            Err(ScoreFailure::Model(_)) => {
                expect(Reason::ModelError);
                self.disengage();
            }
        }
    }

    /// A problem, a failure, a warm-up or a rebind: the run of verdicts ends and the stream
    /// time's origin is forgotten (the next verdict is the new origin).
    pub(crate) fn disengage(&mut self) {
        self.verdicts = 0;
        self.origin = None;
        self.id_since = None;
        self.engaged_at = None;
    }

    /// Stream time of a verdict at `seq`: `(seq - origin) / rate`, the origin the first verdict
    /// since the last [`disengage`](Self::disengage).
    pub(crate) fn time(&mut self, seq: u64) -> f64 {
        let origin = *self.origin.get_or_insert(seq);
        assert!(
            seq >= origin,
            "a verdict at {seq} before the first one ({origin}) since the gate disengaged"
        );
        (seq - origin) as f64 / self.model.manifest.sample_rate_hz
    }

    /// The `k`-th in-distribution verdict in a row, at `seq` (stream time `t`), decided `d`.
    ///
    /// Counted in verdicts, whatever the sequence numbers: `k` verdicts `hop` samples apart
    /// span `(k - 1) * hop` samples, and an assist needs that to reach the hold time. Timed as
    /// specified: the hold passes at the first verdict `hold_s` after the run's first, and the
    /// torque scale then ramps from 0 (at that verdict) to 1 over `ramp_s` (at once without a
    /// ramp); the gate assists exactly when the scale is positive.
    pub(crate) fn hold(&mut self, seq: u64, t: f64, k: u64, d: &GateDecision) {
        let rate = self.model.manifest.sample_rate_hz;
        let (hold, ramp) = (self.gate.hold_s, self.gate.ramp_s);
        let span = (k - 1) as f64 * self.hop as f64 / rate;
        assert!(
            !d.assist || span >= hold - 1e-9 * hold.max(1.0),
            "assist at {seq} after {k} in-distribution verdicts ({span} s at hop {} and {rate} Hz), \
             before the hold time of {hold} s",
            self.hop
        );
        let since = *self.id_since.get_or_insert(t);
        if self.engaged_at.is_none() && t - since >= hold {
            self.engaged_at = Some(t);
        }
        let scale = match self.engaged_at {
            None => 0.0,
            Some(_) if ramp <= 0.0 => 1.0,
            Some(e) => ((t - e) / ramp).clamp(0.0, 1.0),
        };
        let reason = if scale > 0.0 {
            Reason::InDistribution
        } else {
            Reason::Hold
        };
        assert!(
            d.torque_scale.to_bits() == scale.to_bits() && d.reason == reason,
            "in-distribution verdict {k} in a row at {seq} (origin {:?}, t {t} s, in distribution \
             since {since} s, hold {hold} s, engaged at {:?}, ramp {ramp} s): expected torque \
             scale {scale} ({reason}), got {d:?}",
            self.origin,
            self.engaged_at
        );
    }
}

pub(crate) fn bits_eq(a: &[f32], b: &[f32]) -> bool {
    a.len() == b.len() && a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits())
}
