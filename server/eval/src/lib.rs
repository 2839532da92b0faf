//! `exogate eval` (crate `exogate-eval`): every model over a labelled dataset, through the same gate library and ONNX
//! Runtime path as `serve`, in the layout of the paper's Table I.
//!
//! Convention (shared with the training pipeline's Python evaluation, `models/README.md`):
//! - per trial, windows end at samples `t = W-1, W-1+hop, ...` (default hop 10 at 175 Hz, the
//!   paper's "every 10th window", i.e. 10 / 175 s at any rate: [`default_hop`]); the median filter
//!   then holds 0.5 s of them (`round(88 / hop)` at 175 Hz, [`Manifest::median_len`]);
//! - the first `len - 1` windows of every trial are warm-up and left out;
//! - a window's label is the `ood` label of its last sample;
//! - predicted OOD when the filtered score exceeds the threshold (the estimator's verdict, before
//!   hold and ramp); a window refused for a sensor fault counts as predicted OOD with p = 1;
//! - AUROC ranks windows by the filtered score (a fault ranks above every score), not by p(OOD):
//!   a steep logistic saturates p to exactly 1.0 and would turn the top of the ranking into ties;
//! - metrics per subject, then mean and population std across subjects; per-activity accuracy
//!   pooled over subjects;
//! - the same metrics pooled over every window (`pooled`; the only meaningful ones when a subject
//!   holds one class, as in recordings of one activity per case), the false-disengage rate (ID
//!   windows predicted OOD) and `raw_auroc`: the AUROC of the raw window score, ID vs OOD, over
//!   every scored window, warm-up included (what the estimator itself ranks, before the filter).

mod control;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{Context, bail};
use exo_data::Dataset;
use exogate_gate::bundle::GateModel;
use exogate_gate::evaluation::{BinaryMetrics, MeanStd, auroc, binary_metrics, mean_std};
use exogate_gate::gate::{GateDecision, GateOverrides, Reason};
use exogate_gate::infer::Backend;
use exogate_gate::intake::Message;
#[cfg(doc)]
use exogate_gate::manifest::Manifest;
use exogate_gate::pipeline::Step;
use exogate_ort::SessionConfig;
use serde::Serialize;

use std::cell::RefCell;
use std::rc::Rc;
use std::sync::Arc;
use std::task::Poll;
use std::time::{Duration, Instant};

use exogate_core::batcher::ScoreReply;
use exogate_core::replies::Reply;
use exogate_core::session::{
    Output, Session, SessionConfig as Rules, SessionSpec, Version, problem_reply,
};
use tokio::sync::oneshot;

pub use control::{ControlSums, ControllerReport, EvalController, PhaseStats, TorqueReport, Truth};

#[derive(Debug, Clone)]
pub struct EvalConfig {
    pub repository: PathBuf,
    pub data: PathBuf,
    pub models: Vec<String>,
    pub hop: usize,
    pub batch: usize,
    pub session: SessionConfig,
    /// The base controller beside every model (`None`: the gate alone).
    pub controller: Option<EvalController>,
}

/// One evaluated window.
#[derive(Debug, Clone, Serialize)]
pub struct Scored {
    pub subject: String,
    pub trial: String,
    pub seq: u64,
    pub activity: String,
    pub label: bool,
    pub pred: bool,
    pub p_ood: f64,
    pub score: Option<f64>,
    pub filtered_score: Option<f64>,
}

/// One subject's evaluated windows: verdict, p(OOD), label, ranking score (for AUROC).
#[derive(Debug, Default)]
struct SubjectRows {
    pred: Vec<bool>,
    p: Vec<f64>,
    label: Vec<bool>,
    rank: Vec<f64>,
}

#[derive(Debug, Clone, Serialize)]
pub struct Summary {
    pub accuracy: MeanStd,
    pub precision: MeanStd,
    pub recall: MeanStd,
    pub f1: MeanStd,
    pub j: MeanStd,
    pub ece: MeanStd,
    pub brier: MeanStd,
    pub auroc: MeanStd,
}

#[derive(Debug, Clone, Serialize)]
pub struct ModelReport {
    pub model: String,
    pub version: u32,
    pub architecture: String,
    pub threshold: f64,
    pub filter_len: usize,
    pub windows: usize,
    pub ood_fraction: f64,
    pub per_subject: BTreeMap<String, BinaryMetrics>,
    pub summary: Summary,
    /// Every window of every subject together (AUROC ranked as per subject).
    pub pooled: BinaryMetrics,
    /// Fraction of the ID windows predicted OOD (pooled): the assistance the gate costs.
    pub false_disengage: f64,
    /// AUROC of the raw window score over every scored window (warm-up included).
    pub raw_auroc: f64,
    /// Activity -> (accuracy, windows, ood label).
    pub per_activity: BTreeMap<String, ActivityAccuracy>,
    /// What the gate made of the controller's torque (with a controller).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub torque: Option<TorqueReport>,
}

#[derive(Debug, Clone, Serialize)]
pub struct ActivityAccuracy {
    pub accuracy: f64,
    pub windows: usize,
    pub ood: bool,
}

#[derive(Debug, Clone, Serialize)]
pub struct EvalReport {
    pub dataset_id: String,
    pub data: PathBuf,
    pub hop: usize,
    pub models: Vec<ModelReport>,
    /// The controller's phase (with a controller; the same for every model).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub controller: Option<ControllerReport>,
}

/// A trial's steps as they come out of its session, scored in bulk afterwards: every step in
/// stream order (the session hands this version each one), the windows with the reply their
/// score goes to.
#[derive(Debug, Clone)]
struct Bulk {
    model: Arc<GateModel>,
    steps: Rc<RefCell<Vec<Queued>>>,
}

#[derive(Debug)]
enum Queued {
    Window {
        input: Vec<f32>,
        reply: oneshot::Sender<ScoreReply>,
    },
    /// A step that needs no model (answered by the session itself).
    Other,
}

impl Version for Bulk {
    type State = ();

    fn model(&self) -> &Arc<GateModel> {
        &self.model
    }

    fn is(&self, other: &Self) -> bool {
        Rc::ptr_eq(&self.steps, &other.steps)
    }

    fn new_state(&self) -> Option<()> {
        None
    }

    fn submit(&self, _: Option<&()>, step: Step, _deadline: Instant) -> Reply {
        match step {
            Step::Score { seq, input } => {
                let (reply, rx) = oneshot::channel();
                self.steps
                    .borrow_mut()
                    .push(Queued::Window { input, reply });
                Reply::Waiting { seq, rx }
            }
            // A full-window gate never asks for incremental steps: a model failure.
            other => {
                self.steps.borrow_mut().push(Queued::Other);
                problem_reply(other)
            }
        }
    }

    fn feed(&self, _: &(), reset: bool, samples: Vec<f32>) -> Result<(), (bool, Vec<f32>)> {
        Err((reset, samples))
    }

    fn submit_shadow(&self, step: Step, deadline: Instant) -> Reply {
        self.submit(None, step, deadline)
    }
}

/// Scores one trial's samples (`[n, channels]` in the model's channel order) through a gate
/// session, as a stream of the server would be, its windows scored on `backend` `batch` steps
/// at a time.
pub fn run_trial(
    model: &Arc<GateModel>,
    backend: &mut dyn Backend,
    samples: &[f32],
    seq: Option<&[u64]>,
    hop: usize,
    batch: usize,
) -> anyhow::Result<Vec<GateDecision>> {
    Ok(
        run_controlled(model, backend, samples, seq, hop, batch, None)?
            .into_iter()
            .map(|(d, _)| d)
            .collect(),
    )
}

/// [`run_trial`] with the controller beside the gate: each decision with its command.
#[allow(clippy::too_many_arguments)]
pub fn run_controlled(
    model: &Arc<GateModel>,
    backend: &mut dyn Backend,
    samples: &[f32],
    seq: Option<&[u64]>,
    hop: usize,
    batch: usize,
    control: Option<&EvalController>,
) -> anyhow::Result<Vec<(GateDecision, Option<exogate_control::Command>)>> {
    let bulk = Bulk {
        model: model.clone(),
        steps: Rc::default(),
    };
    // One instant for everything: offline, no result is ever late.
    let t0 = Instant::now();
    let mut session = Session::new(
        SessionSpec {
            device_id: String::new(),
            group: String::new(),
            primary: bulk.clone(),
            follow: None,
            hop,
            shadows: Vec::new(),
            peer: "eval".into(),
            control: control.map(|c| c.plan(hop)),
        },
        Rules::offline(GateOverrides::NONE, Duration::from_secs(86_400)),
        None,
        t0,
    );
    match seq {
        // Recorded sample counters: one frame per sample, so gaps reach the gate as gaps.
        Some(seq) => {
            let c = model.channels();
            for (row, &s) in samples.chunks_exact(c).zip(seq) {
                session.on_message(
                    Message::Frames {
                        seq: s,
                        samples: row,
                    },
                    t0,
                );
            }
        }
        None => session.on_message(Message::Frames { seq: 0, samples }, t0),
    }
    let steps = std::mem::take(&mut *bulk.steps.borrow_mut());
    let mut steps = steps.into_iter().peekable();
    while steps.peek().is_some() {
        let chunk: Vec<Queued> = steps.by_ref().take(batch.max(1)).collect();
        let mut inputs = Vec::new();
        let mut replies = Vec::new();
        for q in chunk {
            if let Queued::Window { input, reply } = q {
                inputs.extend_from_slice(&input);
                replies.push(reply);
            }
        }
        let n = replies.len();
        if n == 0 {
            continue;
        }
        let out = backend.run(&inputs, n)?;
        let scores = model.scorer.scores(&out, n)?;
        if scores.len() != n {
            bail!("missing score: {} of {n} windows scored", scores.len());
        }
        for (reply, score) in replies.into_iter().zip(scores) {
            let _ = reply.send(Ok(score));
        }
    }
    let mut decisions = Vec::new();
    loop {
        match session.try_result(t0) {
            Poll::Ready(true) => {}
            Poll::Ready(false) => break,
            Poll::Pending => bail!("a window of the trial was not answered"),
        }
        for out in session.take_output() {
            if let Output::Decision(d) = out {
                decisions.push((d.gate, d.command));
            }
        }
    }
    Ok(decisions)
}

fn channel_map(model: &GateModel, ds: &Dataset) -> anyhow::Result<Vec<usize>> {
    model
        .manifest
        .channels
        .iter()
        .map(|c| {
            ds.index
                .channels
                .iter()
                .position(|d| d.name == c.name)
                .with_context(|| {
                    format!(
                        "the dataset has no channel {:?} that model {} needs",
                        c.name, model.manifest.name
                    )
                })
        })
        .collect()
}

pub fn evaluate_model(
    dir: &Path,
    ds: &Dataset,
    cfg: &EvalConfig,
) -> anyhow::Result<(ModelReport, Vec<Scored>, ControlSums)> {
    let model = Arc::new(GateModel::load(dir)?);
    let m = &model.manifest;
    if (ds.index.sample_rate_hz - m.sample_rate_hz).abs() > 1e-6 {
        bail!(
            "dataset sample rate {} Hz differs from model {}'s {} Hz",
            ds.index.sample_rate_hz,
            m.name,
            m.sample_rate_hz
        );
    }
    let map = channel_map(&model, ds)?;
    let mut backend = exogate_ort::open_bundle(&model, cfg.session)?;
    model.verify_golden(&mut backend)?;
    let mut rows = Vec::new();
    let (mut raw_scores, mut raw_labels) = (Vec::new(), Vec::new());
    let mut filter_len = 0;
    let mut control = ControlSums::default();
    let held_s = cfg.hop as f64 / m.sample_rate_hz;
    // The controller takes the stream's samples in the gate model's channel order: only where
    // the phase model takes that very input (as the server refuses a profile otherwise).
    let controller = cfg.controller.as_ref().filter(|c| {
        let p = &c.phase.manifest;
        let same = p.channels.iter().map(|c| &c.name).eq(m.channels.iter().map(|c| &c.name))
            && (p.sample_rate_hz - m.sample_rate_hz).abs() <= 1e-6 * m.sample_rate_hz;
        if !same {
            tracing::warn!(model = %m.name, phase_model = %c.phase.key(), "the phase model takes other channels or another rate: no controller for this model");
        }
        same
    });
    for i in 0..ds.index.trials.len() {
        let trial = ds.load_trial(i)?;
        let labels = trial.labels.as_ref().with_context(|| {
            format!(
                "trial {} has no labels: eval needs the ood column",
                trial.meta.file
            )
        })?;
        let c = trial.channels;
        let n = trial.data.len() / c;
        let mut samples = Vec::with_capacity(n * map.len());
        for row in trial.data.chunks_exact(c) {
            samples.extend(map.iter().map(|&j| row[j]));
        }
        let decisions = run_controlled(
            &model,
            &mut backend,
            &samples,
            trial.seq.as_deref(),
            cfg.hop,
            cfg.batch,
            controller,
        )?;
        filter_len = m.median_len(cfg.hop);
        control.start_trial();
        for (d, cmd) in decisions {
            // Row of the decision's last sample (the seq column, when present, maps seq to row).
            let t = match &trial.seq {
                Some(seq) => seq.partition_point(|&s| s < d.seq),
                None => d.seq as usize,
            };
            if let (Some(cmd), Some(c)) = (&cmd, controller)
                && t < labels.ood.len()
            {
                let truth = Truth {
                    activity: &labels.activity[t],
                    ood: labels.ood[t],
                    phase: [labels.l_phase[t], labels.r_phase[t]],
                };
                control.add(&d, cmd, truth, &c.profile, held_s);
            }
            if let Some(score) = d.score
                && let Some(&label) = labels.ood.get(t)
            {
                raw_scores.push(score);
                raw_labels.push(label);
            }
            let (pred, p) = match d.reason {
                Reason::WarmUp => continue,
                Reason::SensorFault | Reason::InvalidInput => (true, 1.0),
                _ => match (d.ood, d.p_ood) {
                    (Some(o), Some(p)) => (o, p),
                    _ => bail!("decision without a verdict: {d:?}"),
                },
            };
            if t >= labels.ood.len() {
                bail!(
                    "decision at sample {} is past the end of trial {}",
                    d.seq,
                    trial.meta.file
                );
            }
            rows.push(Scored {
                subject: trial.meta.subject.clone(),
                trial: trial.meta.trial.clone(),
                seq: d.seq,
                activity: labels.activity[t].clone(),
                label: labels.ood[t],
                pred,
                p_ood: p,
                score: d.score,
                filtered_score: d.filtered_score,
            });
        }
    }
    if rows.is_empty() {
        bail!("no window to evaluate (trials shorter than window + filter?)");
    }
    let mut by_subject: BTreeMap<String, SubjectRows> = BTreeMap::new();
    let mut by_activity: BTreeMap<String, (usize, usize, bool)> = BTreeMap::new();
    for r in &rows {
        let e = by_subject.entry(r.subject.clone()).or_default();
        e.pred.push(r.pred);
        e.p.push(r.p_ood);
        e.label.push(r.label);
        e.rank.push(r.filtered_score.unwrap_or(f64::INFINITY));
        let a = by_activity
            .entry(r.activity.clone())
            .or_insert((0, 0, r.label));
        a.0 += usize::from(r.pred == r.label);
        a.1 += 1;
    }
    let per_subject: BTreeMap<String, BinaryMetrics> = by_subject
        .into_iter()
        .map(
            |(
                s,
                SubjectRows {
                    pred,
                    p,
                    label,
                    rank,
                },
            )| {
                let mut m = binary_metrics(&pred, &p, &label);
                m.auroc = auroc(&rank, &label);
                (s, m)
            },
        )
        .collect();
    let pick =
        |f: fn(&BinaryMetrics) -> f64| mean_std(&per_subject.values().map(f).collect::<Vec<_>>());
    let summary = Summary {
        accuracy: pick(|m| m.accuracy),
        precision: pick(|m| m.precision),
        recall: pick(|m| m.recall),
        f1: pick(|m| m.f1),
        j: pick(|m| m.j),
        ece: pick(|m| m.ece),
        brier: pick(|m| m.brier),
        auroc: pick(|m| m.auroc),
    };
    let per_activity = by_activity
        .into_iter()
        .map(|(a, (ok, n, ood))| {
            (
                a,
                ActivityAccuracy {
                    accuracy: ok as f64 / n as f64,
                    windows: n,
                    ood,
                },
            )
        })
        .collect();
    let ood = rows.iter().filter(|r| r.label).count();
    let pred: Vec<bool> = rows.iter().map(|r| r.pred).collect();
    let p: Vec<f64> = rows.iter().map(|r| r.p_ood).collect();
    let label: Vec<bool> = rows.iter().map(|r| r.label).collect();
    let rank: Vec<f64> = rows
        .iter()
        .map(|r| r.filtered_score.unwrap_or(f64::INFINITY))
        .collect();
    let mut pooled = binary_metrics(&pred, &p, &label);
    pooled.auroc = auroc(&rank, &label);
    let id = rows.len() - ood;
    let false_disengage = if id == 0 {
        f64::NAN
    } else {
        rows.iter().filter(|r| !r.label && r.pred).count() as f64 / id as f64
    };
    let raw_auroc = auroc(&raw_scores, &raw_labels);
    Ok((
        ModelReport {
            model: m.name.clone(),
            version: m.version,
            architecture: m.architecture.to_string(),
            threshold: m.threshold,
            filter_len,
            windows: rows.len(),
            ood_fraction: ood as f64 / rows.len() as f64,
            per_subject,
            summary,
            pooled,
            false_disengage,
            raw_auroc,
            per_activity,
            torque: controller.map(|c| control.torque(&c.profile)),
        },
        rows,
        control,
    ))
}

/// The default version directory of each model in the repository (highest version).
pub fn default_bundles(repo: &Path, only: &[String]) -> anyhow::Result<Vec<PathBuf>> {
    let mut out = Vec::new();
    let mut names: Vec<PathBuf> = std::fs::read_dir(repo)
        .with_context(|| format!("cannot read {}", repo.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.is_dir())
        .collect();
    names.sort();
    for dir in names {
        let name = dir
            .file_name()
            .and_then(|n| n.to_str())
            .unwrap_or_default()
            .to_string();
        if !only.is_empty() && !only.contains(&name) {
            continue;
        }
        let best = std::fs::read_dir(&dir)?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter_map(|p| Some((p.file_name()?.to_str()?.parse::<u32>().ok()?, p)))
            .max();
        if let Some((_, p)) = best {
            out.push(p);
        }
    }
    for want in only {
        if !out.iter().any(|p| {
            p.parent()
                .and_then(|d| d.file_name())
                .and_then(|n| n.to_str())
                == Some(want)
        }) {
            bail!("no model {want:?} in {}", repo.display());
        }
    }
    Ok(out)
}

/// The convention's hop at `sample_rate_hz`: 10 samples at 175 Hz, i.e. `round(rate x 10 / 175)`
/// (half away from zero), at least 1 (1 at 10 Hz, 29 at 500 Hz).
pub fn default_hop(sample_rate_hz: f64) -> usize {
    let h = (sample_rate_hz * 10.0 / 175.0).round();
    if h.is_finite() && h >= 1.0 {
        h as usize
    } else {
        1
    }
}

pub fn evaluate(cfg: &EvalConfig) -> anyhow::Result<EvalReport> {
    let ds = Dataset::open(&cfg.data)?;
    let mut models = Vec::new();
    let mut controller = None;
    for dir in default_bundles(&cfg.repository, &cfg.models)? {
        tracing::info!(bundle = %dir.display(), "evaluating");
        let (report, _, control) = evaluate_model(&dir, &ds, cfg)
            .with_context(|| format!("evaluating {}", dir.display()))?;
        // The phase is the gate's business of no model: the first model's pass reports it.
        if controller.is_none()
            && report.torque.is_some()
            && let Some(c) = &cfg.controller
        {
            controller = Some(control.controller(c));
        }
        models.push(report);
    }
    Ok(EvalReport {
        dataset_id: ds.index.dataset_id.clone(),
        data: cfg.data.clone(),
        hop: cfg.hop,
        models,
        controller,
    })
}

fn pct(m: &MeanStd) -> String {
    format!("{:.1} ± {:.1}", 100.0 * m.mean, 100.0 * m.std)
}
fn frac(m: &MeanStd, digits: usize) -> String {
    format!("{:.*} ± {:.*}", digits, m.mean, digits, m.std)
}

/// The report as markdown: Table I layout, then per-activity accuracy.
pub fn markdown(r: &EvalReport) -> String {
    use std::fmt::Write;
    let mut s = String::new();
    let _ = writeln!(
        s,
        "Dataset `{}`, hop {} samples; mean ± std over {} subjects.\n",
        r.dataset_id,
        r.hop,
        r.models.first().map_or(0, |m| m.per_subject.len())
    );
    let _ = writeln!(
        s,
        "| method | acc | prec | rec | F1 | J | ECE | Brier | AUROC |"
    );
    let _ = writeln!(s, "|---|---|---|---|---|---|---|---|---|");
    for m in &r.models {
        let x = &m.summary;
        let _ = writeln!(
            s,
            "| {} v{} | {} | {} | {} | {} | {} | {} | {} | {} |",
            m.model,
            m.version,
            pct(&x.accuracy),
            pct(&x.precision),
            pct(&x.recall),
            pct(&x.f1),
            pct(&x.j),
            frac(&x.ece, 2),
            frac(&x.brier, 2),
            frac(&x.auroc, 3)
        );
    }
    let _ = writeln!(
        s,
        "\nPooled over every window ({} windows): OOD caught (recall), ID windows disengaged \
         (false disengage), AUROC of the filtered score and of the raw window score:\n",
        r.models.first().map_or(0, |m| m.windows)
    );
    let _ = writeln!(
        s,
        "| method | acc | OOD caught | false disengage | J | ECE | Brier | AUROC | AUROC, raw score |"
    );
    let _ = writeln!(s, "|---|---|---|---|---|---|---|---|---|");
    for m in &r.models {
        let x = &m.pooled;
        let _ = writeln!(
            s,
            "| {} v{} | {:.1} | {:.1} | {:.1} | {:.1} | {:.2} | {:.2} | {:.3} | {:.3} |",
            m.model,
            m.version,
            100.0 * x.accuracy,
            100.0 * x.recall,
            100.0 * m.false_disengage,
            100.0 * x.j,
            x.ece,
            x.brier,
            x.auroc,
            m.raw_auroc
        );
    }
    let _ = writeln!(s, "\nPer-activity accuracy (%), pooled over subjects:\n");
    let mut header = String::from("| activity | label | windows |");
    let mut rule = String::from("|---|---|---|");
    for m in &r.models {
        let _ = write!(header, " {} |", m.model);
        rule.push_str("---|");
    }
    let _ = writeln!(s, "{header}\n{rule}");
    let mut activities: BTreeMap<&str, (bool, usize)> = BTreeMap::new();
    for m in &r.models {
        for (a, acc) in &m.per_activity {
            activities.insert(a, (acc.ood, acc.windows));
        }
    }
    for (a, (ood, n)) in activities {
        let _ = write!(s, "| {a} | {} | {n} |", if ood { "OOD" } else { "ID" });
        for m in &r.models {
            match m.per_activity.get(a) {
                Some(acc) => {
                    let _ = write!(s, " {:.1} |", 100.0 * acc.accuracy);
                }
                None => s.push_str(" - |"),
            }
        }
        s.push('\n');
    }
    if let Some(c) = &r.controller {
        control_markdown(&mut s, c, &r.models);
    }
    s
}

/// The controller's tables: phase per ID activity, torque per model.
fn control_markdown(s: &mut String, c: &ControllerReport, models: &[ModelReport]) {
    use std::fmt::Write;
    let _ = writeln!(
        s,
        "\nThe base controller (phase model `{}`, profile `{}`): circular phase RMSE at every \
         decision's sample, in % of a stride, on the ID activities ({:.2} % pooled):\n",
        c.phase_model, c.profile, c.id_phase_rmse_pct
    );
    let _ = writeln!(s, "| activity | left | right | both | legs | no estimate |");
    let _ = writeln!(s, "|---|---|---|---|---|---|");
    for (a, p) in &c.phase {
        let _ = writeln!(
            s,
            "| {a} | {:.2} | {:.2} | {:.2} | {} | {} |",
            p.left_rmse_pct, p.right_rmse_pct, p.rmse_pct, p.n, p.missing
        );
    }
    let _ = writeln!(
        s,
        "\nTorque per gate: RMSE of the commanded torque against the profile's at the true phase on \
         ID decisions after warm-up (% of the profile's peak), the impulse delivered during OOD \
         decisions (N·m·s, both legs, and per minute of OOD), the largest torque of any \
         disengaged decision:\n"
    );
    let _ = writeln!(
        s,
        "| method | torque RMSE, ID (% of peak) | after the stream's first full engagement | while assisting at full scale | OOD impulse (N·m·s) | per OOD minute | disengaged max (N·m) |"
    );
    let _ = writeln!(s, "|---|---|---|---|---|---|---|");
    for m in models {
        if let Some(t) = &m.torque {
            let ood_min = t.ood_seconds.values().sum::<f64>() / 60.0;
            let _ = writeln!(
                s,
                "| {} v{} | {:.1} | {:.1} | {:.1} | {:.1} | {:.2} | {} |",
                m.model,
                m.version,
                t.id_rmse_pct_of_peak,
                t.engaged_rmse_pct_of_peak,
                t.assisted_rmse_pct_of_peak,
                t.ood_impulse_total_nms,
                t.ood_impulse_total_nms / ood_min.max(f64::MIN_POSITIVE),
                t.max_disengaged_nm
            );
        }
    }
    let _ = writeln!(s, "\nOOD impulse (N·m·s) per OOD activity:\n");
    let mut header = String::from("| activity | seconds |");
    let mut rule = String::from("|---|---|");
    for m in models {
        let _ = write!(header, " {} |", m.model);
        rule.push_str("---|");
    }
    let _ = writeln!(s, "{header}\n{rule}");
    let activities: BTreeMap<&str, f64> = models
        .iter()
        .filter_map(|m| m.torque.as_ref())
        .flat_map(|t| t.ood_seconds.iter().map(|(a, &sec)| (a.as_str(), sec)))
        .collect();
    for (a, sec) in activities {
        let _ = write!(s, "| {a} | {sec:.1} |");
        for m in models {
            match m.torque.as_ref().and_then(|t| t.ood_impulse_nms.get(a)) {
                Some(x) => {
                    let _ = write!(s, " {x:.2} |");
                }
                None => s.push_str(" - |"),
            }
        }
        s.push('\n');
    }
}

/// A markdown document around the tables: what was evaluated, on what, how to regenerate it.
pub fn document(r: &EvalReport, tables: &str, command: &str) -> String {
    let mut s = String::from("# Offline evaluation of the default models\n\n");
    s.push_str(
        "**These are figures on synthetic data**: the bundles were trained on the `exo-sim` train split \
         (9 simulated subjects, treadmill walking and jogging) and are evaluated on its test split \
         (new simulated subjects, ID and OOD activities, new tasks), not on human recordings. They \
         show that the pipeline and the server work end to end and how the four estimators compare \
         on this generator; they are not the paper's figures (Table I in \
         [docs/METHOD.md](../../docs/METHOD.md)).\n\n",
    );
    s.push_str(
        "Computed by `exogate eval`: the gate library and ONNX Runtime path the server serves, \
         windows every `hop` samples, causal median filter, threshold and calibration from each \
         bundle's manifest; warm-up windows left out; a window refused for a sensor fault counts \
         as predicted OOD (convention in `server/eval/src/lib.rs`).\n\n",
    );
    s.push_str(&format!(
        "Regenerate (after `models/train-defaults.sh` and the data commands in `models/README.md`):\n\n```sh\n{command}\n```\n\n",
    ));
    for m in &r.models {
        s.push_str(&format!(
            "- `{}` v{} ({}): threshold {:.6}, median filter {} at hop {}, {} windows, {:.1} % OOD\n",
            m.model,
            m.version,
            m.architecture,
            m.threshold,
            m.filter_len,
            r.hop,
            m.windows,
            100.0 * m.ood_fraction
        ));
    }
    s.push('\n');
    s.push_str(tables);
    s
}

#[cfg(test)]
mod tests {
    use super::default_hop;

    #[test]
    fn the_default_hop_is_ten_samples_at_175_hz_in_seconds() {
        assert_eq!(default_hop(175.0), 10);
        assert_eq!(default_hop(10.0), 1);
        assert_eq!(default_hop(100.0), 6);
        assert_eq!(default_hop(500.0), 29);
        assert_eq!(default_hop(1.0), 1);
        assert_eq!(default_hop(f64::NAN), 1);
    }
}
