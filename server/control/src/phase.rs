//! The controller's gait-phase model and its per-stream tracker.
//!
//! The model is a small ensemble of causal dilated TCNs (the gate's incremental kernel,
//! [`TcnModel`]) whose branches predict sin and cos of each leg's gait phase at the current
//! sample. Per leg, the phase is the angle of the branch means (`atan2(mean sin, mean cos)`, in
//! [0, 1) of a stride from heel strike): unlike sin alone it tells φ from 0.5 − φ. Its spread is
//! the circular standard deviation of the branches' angles, `sqrt(-2 ln R) / 2π` of a stride
//! (`R` the length of the mean of their unit vectors). The stride frequency is the unwrapped
//! phase's advance over the last half second.
//!
//! The model lives in its own bundle (`models/controller/phase/<version>/`, written by
//! `exogate-train fit-phase`): it runs for every stream that opened a torque profile, whatever
//! model gates it, so a stream's command never depends on the arm of an A/B group it is in.

use std::collections::VecDeque;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use exogate_gate::manifest::{ChannelSpec, Scaler, TcnSpec};
use exogate_gate::tcn::{TcnError, TcnModel, TcnScratch, TcnState};
use serde::{Deserialize, Serialize};

/// The `format` string of a phase model's manifest.
pub const FORMAT: &str = "exogate-phase-model";
/// The heads, in order.
pub const OUTPUTS: [&str; 4] = ["sin_left", "sin_right", "cos_left", "cos_right"];
/// The stride frequency is measured over this long.
pub const FREQ_WINDOW_S: f64 = 0.5;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PhaseGolden {
    pub inputs: String,
    pub outputs: String,
    pub atol: f64,
}

/// `manifest.json` of a phase model.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PhaseManifest {
    pub format: String,
    pub format_version: u32,
    pub name: String,
    pub version: u32,
    pub sample_rate_hz: f64,
    pub channels: Vec<ChannelSpec>,
    pub scaler: Scaler,
    pub incremental: TcnSpec,
    pub outputs: Vec<String>,
    pub receptive_field: usize,
    pub golden: PhaseGolden,
    #[serde(default)]
    pub evaluation: serde_json::Value,
    #[serde(default)]
    pub provenance: serde_json::Value,
}

/// Why a phase model does not load.
#[derive(Debug, thiserror::Error)]
pub enum PhaseModelError {
    #[error("{}: {source}", path.display())]
    Read {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{}: not a phase model manifest: {source}", path.display())]
    Parse {
        path: PathBuf,
        source: serde_json::Error,
    },
    #[error("{}: {what}", dir.display())]
    Invalid { dir: PathBuf, what: String },
    #[error("{}: {source}", dir.display())]
    Tcn { dir: PathBuf, source: TcnError },
    #[error("{}: golden {file}: {source}", dir.display())]
    GoldenRead {
        dir: PathBuf,
        file: String,
        source: ndarray_npy::ReadNpyError,
    },
    #[error(
        "{}: golden window {index}, output {output}: got {got}, expected {expected} (atol {atol})",
        dir.display()
    )]
    Golden {
        dir: PathBuf,
        index: usize,
        output: usize,
        got: f32,
        expected: f32,
        atol: f64,
    },
}

/// A loaded, verified phase model.
#[derive(Debug)]
pub struct PhaseModel {
    pub manifest: PhaseManifest,
    pub dir: PathBuf,
    tcn: TcnModel,
    mean: Vec<f32>,
    inv_std: Vec<f32>,
    lo: Vec<f32>,
    hi: Vec<f32>,
    /// The largest deviation of the golden check.
    pub golden_deviation: f64,
}

impl PhaseModel {
    /// Reads `dir/manifest.json` and the weights, and checks the golden outputs sample by sample
    /// through the incremental kernel, as a stream would run them.
    pub fn load(dir: &Path) -> Result<Self, PhaseModelError> {
        let path = dir.join("manifest.json");
        let text = std::fs::read_to_string(&path).map_err(|source| PhaseModelError::Read {
            path: path.clone(),
            source,
        })?;
        let manifest: PhaseManifest =
            serde_json::from_str(&text).map_err(|source| PhaseModelError::Parse {
                path: path.clone(),
                source,
            })?;
        let invalid = |what: String| PhaseModelError::Invalid {
            dir: dir.to_path_buf(),
            what,
        };
        check_manifest(&manifest).map_err(invalid)?;
        let tcn =
            TcnModel::load(dir, &manifest.incremental).map_err(|source| PhaseModelError::Tcn {
                dir: dir.to_path_buf(),
                source,
            })?;
        let mut model = Self {
            mean: manifest.scaler.mean.iter().map(|&m| m as f32).collect(),
            inv_std: manifest
                .scaler
                .std
                .iter()
                .map(|&s| (1.0 / s) as f32)
                .collect(),
            lo: manifest.channels.iter().map(|c| c.min as f32).collect(),
            hi: manifest.channels.iter().map(|c| c.max as f32).collect(),
            dir: dir.to_path_buf(),
            manifest,
            tcn,
            golden_deviation: 0.0,
        };
        model.golden_deviation = model.verify_golden()?;
        Ok(model)
    }

    /// `name@version`.
    pub fn key(&self) -> String {
        format!("{}@{}", self.manifest.name, self.manifest.version)
    }

    pub fn channels(&self) -> usize {
        self.manifest.channels.len()
    }

    /// The step kernel the model runs on (chosen from the CPU at load).
    pub fn kernel_name(&self) -> &'static str {
        self.tcn.kernel().name()
    }

    pub fn sample_rate_hz(&self) -> f64 {
        self.manifest.sample_rate_hz
    }

    /// Bytes of one stream's tracker state (the kernel's rings and the estimates' history).
    pub fn state_bytes(&self) -> usize {
        self.tcn.state_bytes()
    }

    fn verify_golden(&self) -> Result<f64, PhaseModelError> {
        use ndarray::{Array3, Ix3};
        let g = &self.manifest.golden;
        let read = |file: &str| -> Result<Array3<f32>, PhaseModelError> {
            ndarray_npy::read_npy::<_, ndarray::Array<f32, Ix3>>(self.dir.join(file)).map_err(
                |source| PhaseModelError::GoldenRead {
                    dir: self.dir.clone(),
                    file: file.to_string(),
                    source,
                },
            )
        };
        let inputs = read(&g.inputs)?;
        let outputs = read(&g.outputs)?;
        let spec = &self.manifest.incremental;
        let (n, t, c) = inputs.dim();
        let invalid = |what: String| PhaseModelError::Invalid {
            dir: self.dir.clone(),
            what,
        };
        if n == 0 || c != self.channels() || t < self.manifest.receptive_field {
            return Err(invalid(format!(
                "golden inputs are {n} x {t} x {c}: need at least one window of at least {} samples of {} channels",
                self.manifest.receptive_field,
                self.channels()
            )));
        }
        if outputs.dim() != (n, spec.branches, spec.heads) {
            return Err(invalid(format!(
                "golden outputs are {:?}, expected ({n}, {}, {})",
                outputs.dim(),
                spec.branches,
                spec.heads
            )));
        }
        let mut worst = 0.0f64;
        let mut scratch = TcnScratch::default();
        let mut row = vec![0.0f32; c];
        let mut out = Vec::new();
        for i in 0..n {
            let mut state = self.tcn.new_state();
            for s in 0..t {
                for (k, v) in row.iter_mut().enumerate() {
                    *v = (inputs[[i, s, k]] - self.mean[k]) * self.inv_std[k];
                }
                self.tcn
                    .step(&mut [&mut state], &row, &mut out, &mut scratch);
            }
            let want = outputs.slice(ndarray::s![i, .., ..]);
            for (j, (&got, &expected)) in out.iter().zip(want.iter()).enumerate() {
                let dev = f64::from((got - expected).abs());
                if dev.is_nan() || dev > g.atol {
                    return Err(PhaseModelError::Golden {
                        dir: self.dir.clone(),
                        index: i,
                        output: j,
                        got,
                        expected,
                        atol: g.atol,
                    });
                }
                worst = worst.max(dev);
            }
        }
        Ok(worst)
    }
}

fn check_manifest(m: &PhaseManifest) -> Result<(), String> {
    if m.format != FORMAT || m.format_version != 1 {
        return Err(format!(
            "format {:?} v{}, expected {FORMAT:?} v1",
            m.format, m.format_version
        ));
    }
    if m.version == 0 {
        return Err("version must be >= 1".into());
    }
    if !(m.sample_rate_hz.is_finite() && m.sample_rate_hz > 0.0) {
        return Err(format!("sample_rate_hz {} is not a rate", m.sample_rate_hz));
    }
    let c = m.channels.len();
    if c == 0 || m.scaler.mean.len() != c || m.scaler.std.len() != c || m.incremental.channels != c
    {
        return Err(format!(
            "{c} channels, a scaler of {} / {} and weights of {} channels",
            m.scaler.mean.len(),
            m.scaler.std.len(),
            m.incremental.channels
        ));
    }
    if m.scaler.std.iter().any(|s| !(s.is_finite() && *s > 0.0))
        || m.scaler.mean.iter().any(|v| !v.is_finite())
    {
        return Err("the scaler has a non-finite mean or a std that is not > 0".into());
    }
    if m.outputs != OUTPUTS || m.incremental.heads != OUTPUTS.len() || !m.incremental.tanh {
        return Err(format!(
            "outputs {:?} (heads {}, tanh {}): expected {OUTPUTS:?} through tanh",
            m.outputs, m.incremental.heads, m.incremental.tanh
        ));
    }
    if m.incremental.branches < 2 {
        return Err("a phase ensemble needs at least two branches for its spread".into());
    }
    if m.receptive_field != m.incremental.receptive_field() {
        return Err(format!(
            "receptive_field {} but the weights' is {}",
            m.receptive_field,
            m.incremental.receptive_field()
        ));
    }
    Ok(())
}

/// One leg's phase estimate at one sample.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LegPhase {
    /// In [0, 1) of a stride from heel strike.
    pub phase: f64,
    /// The circular standard deviation of the branches, in strides.
    pub spread: f64,
    /// Length of the mean (sin, cos) of the branches (1: all agree on a clean unit vector).
    pub amplitude: f64,
    /// Strides per second over the last [`FREQ_WINDOW_S`] (`None` until that much has been seen
    /// since the tracker last started over).
    pub stride_hz: Option<f64>,
}

/// The estimate at one sample: `None` legs while the model has not seen a whole receptive field
/// of clean samples.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Estimate {
    pub seq: u64,
    pub legs: Option<[LegPhase; 2]>,
}

/// One stream's phase model state: samples in, an estimate per sample out, kept until the
/// decision at that sample asks for it.
#[derive(Debug)]
pub struct PhaseTracker {
    model: Arc<PhaseModel>,
    state: TcnState,
    scratch: TcnScratch,
    row: Vec<f32>,
    out: Vec<f32>,
    /// The sequence number the next sample must carry (`None`: nothing seen yet).
    next_seq: Option<u64>,
    /// Outputs are valid from this many samples seen (a receptive field after a start, a gap or
    /// a sample that was not clean).
    valid_from: u64,
    /// The unwrapped phase of each leg over the last [`FREQ_WINDOW_S`] (front: oldest).
    unwrapped: VecDeque<[f64; 2]>,
    freq_len: usize,
    estimates: VecDeque<Estimate>,
    max_pending: usize,
}

impl PhaseTracker {
    /// A tracker that keeps at most `max_pending` estimates waiting for their decision (older
    /// ones are dropped: their decisions get no torque).
    pub fn new(model: Arc<PhaseModel>, max_pending: usize) -> Self {
        let c = model.channels();
        let freq_len = (FREQ_WINDOW_S * model.sample_rate_hz()).round().max(1.0) as usize;
        Self {
            state: model.tcn.new_state(),
            scratch: TcnScratch::default(),
            row: vec![0.0; c],
            out: Vec::new(),
            next_seq: None,
            valid_from: model.manifest.receptive_field as u64,
            unwrapped: VecDeque::with_capacity(freq_len + 1),
            freq_len,
            estimates: VecDeque::new(),
            max_pending: max_pending.max(1),
            model,
        }
    }

    pub fn model(&self) -> &Arc<PhaseModel> {
        &self.model
    }

    /// Consecutive samples (row-major `n x C`), the first at `seq`. Samples already seen are
    /// skipped; a gap starts the model over.
    pub fn push_frames(&mut self, seq: u64, samples: &[f32]) {
        let c = self.model.channels();
        for (i, row) in samples.chunks_exact(c).enumerate() {
            self.push_one(seq.saturating_add(i as u64), row);
        }
    }

    /// A whole window (row-major `W x C`) whose last sample is `seq`: only the samples after
    /// the last one seen are new.
    pub fn push_window(&mut self, seq: u64, data: &[f32]) {
        let c = self.model.channels();
        let w = data.len() / c;
        if w == 0 {
            return;
        }
        let first = seq.saturating_sub(w as u64 - 1);
        let from = match self.next_seq {
            Some(next) if next > first => next,
            _ => first,
        };
        for s in from..=seq {
            let i = (s - first) as usize;
            self.push_one(s, &data[i * c..(i + 1) * c]);
        }
    }

    fn push_one(&mut self, seq: u64, raw: &[f32]) {
        match self.next_seq {
            Some(next) if seq < next => return,
            Some(next) if seq > next => self.restart(),
            _ => {}
        }
        self.next_seq = Some(seq.saturating_add(1));
        let m = &self.model;
        let mut clean = true;
        for (k, (v, &x)) in self.row.iter_mut().zip(raw).enumerate() {
            // A sample the gate refuses still moves the model on, as its mean (a standardised
            // zero), and the outputs that see it are not used.
            if x.is_finite() && x >= m.lo[k] && x <= m.hi[k] {
                *v = (x - m.mean[k]) * m.inv_std[k];
            } else {
                *v = 0.0;
                clean = false;
            }
        }
        let rf = m.manifest.receptive_field as u64;
        let seen = self.state.samples_seen();
        if !clean {
            self.valid_from = self.valid_from.max(seen + 1 + rf);
        }
        m.tcn.step(
            &mut [&mut self.state],
            &self.row,
            &mut self.out,
            &mut self.scratch,
        );
        let legs = if self.state.samples_seen() >= self.valid_from {
            let legs = legs_of(&self.out, m.manifest.incremental.branches);
            self.track(legs)
        } else {
            self.unwrapped.clear();
            None
        };
        if self.estimates.len() == self.max_pending {
            self.estimates.pop_front();
        }
        self.estimates.push_back(Estimate { seq, legs });
    }

    /// Adds the stride frequency (from the unwrapped phase) to a valid estimate.
    fn track(&mut self, mut legs: [LegPhase; 2]) -> Option<[LegPhase; 2]> {
        let next = match self.unwrapped.back() {
            None => [legs[0].phase, legs[1].phase],
            Some(prev) => {
                let mut u = *prev;
                for (k, leg) in legs.iter().enumerate() {
                    u[k] += wrap(leg.phase - prev[k].rem_euclid(1.0));
                }
                u
            }
        };
        if self.unwrapped.len() == self.freq_len + 1 {
            self.unwrapped.pop_front();
        }
        self.unwrapped.push_back(next);
        if self.unwrapped.len() == self.freq_len + 1
            && let Some(first) = self.unwrapped.front()
        {
            let dt = self.freq_len as f64 / self.model.sample_rate_hz();
            for (k, leg) in legs.iter_mut().enumerate() {
                leg.stride_hz = Some((next[k] - first[k]) / dt);
            }
        }
        Some(legs)
    }

    /// Forgets the history (a gap): the model needs a receptive field of samples again.
    fn restart(&mut self) {
        self.state.reset();
        self.unwrapped.clear();
        self.valid_from = self.model.manifest.receptive_field as u64;
    }

    /// The estimate at `seq`, dropping every older one (decisions come in stream order). `None`
    /// when that sample was never seen or its estimate was dropped.
    pub fn take_at(&mut self, seq: u64) -> Option<Estimate> {
        while self.estimates.front().is_some_and(|e| e.seq < seq) {
            self.estimates.pop_front();
        }
        self.estimates.front().filter(|e| e.seq == seq).copied()
    }

    /// Estimates waiting for their decision.
    pub fn pending(&self) -> usize {
        self.estimates.len()
    }
}

/// Circular difference in (-0.5, 0.5] of a stride.
pub fn wrap(d: f64) -> f64 {
    let w = d.rem_euclid(1.0);
    if w > 0.5 { w - 1.0 } else { w }
}

/// Phase, spread and amplitude per leg from the branch outputs `[B, 4]`.
fn legs_of(out: &[f32], branches: usize) -> [LegPhase; 2] {
    let tau = std::f64::consts::TAU;
    let leg = |k: usize| {
        let (mut s, mut c, mut us, mut uc) = (0.0f64, 0.0f64, 0.0f64, 0.0f64);
        for b in out.chunks_exact(4).take(branches) {
            let (sb, cb) = (f64::from(b[k]), f64::from(b[2 + k]));
            s += sb;
            c += cb;
            // Branch outputs are tanh'd into [-1, 1]: no overflow for the plain sqrt.
            let norm = (sb * sb + cb * cb).sqrt();
            if norm > 0.0 {
                us += sb / norm;
                uc += cb / norm;
            }
        }
        let n = branches as f64;
        let (s, c) = (s / n, c / n);
        let (us, uc) = (us / n, uc / n);
        let r = (us * us + uc * uc).sqrt().clamp(1e-12, 1.0);
        let phase = (s.atan2(c) / tau).rem_euclid(1.0);
        LegPhase {
            // rem_euclid of a tiny negative angle rounds up to 1.0
            phase: if phase >= 1.0 { 0.0 } else { phase },
            spread: (-2.0 * r.ln()).sqrt() / tau,
            amplitude: (s * s + c * c).sqrt(),
            stride_hz: None,
        }
    };
    [leg(0), leg(1)]
}

#[cfg(test)]
#[path = "phase_tests.rs"]
mod tests;
