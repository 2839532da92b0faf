//! The dataset splits of `exo-sim generate` (train, val, test, course).

use std::collections::BTreeMap;
use std::path::PathBuf;

use exo_data::{DataError, DatasetWriter, TrialMeta, exoboot_channels};
use rand::Rng;
use serde_json::{Value, json};

use crate::TrialData;
use crate::activity::{Activity, Condition, Setting};
use crate::faults::{FaultKind, apply_fault};
use crate::session::{RATE_HZ, Session, Station};
use crate::subject::{Subject, rng_for};

/// Which split to generate.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Split {
    Train,
    Val,
    Test,
    Course,
}

impl Split {
    pub fn name(self) -> &'static str {
        match self {
            Split::Train => "train",
            Split::Val => "val",
            Split::Test => "test",
            Split::Course => "course",
        }
    }
    pub fn parse(s: &str) -> Option<Split> {
        [Split::Train, Split::Val, Split::Test, Split::Course]
            .into_iter()
            .find(|x| x.name() == s)
    }
    /// Subject id prefix: ids never overlap between splits (`s01`, `v01`, `t01`, `c01`).
    pub fn prefix(self) -> &'static str {
        match self {
            Split::Train => "s",
            Split::Val => "v",
            Split::Test => "t",
            Split::Course => "c",
        }
    }
    /// Default number of subjects (as in the paper: 9 train, 3 val, 3 test, 3 online).
    pub fn default_subjects(self) -> usize {
        match self {
            Split::Train => 9,
            _ => 3,
        }
    }
}

/// Options of `exo-sim generate`.
#[derive(Debug, Clone, PartialEq)]
pub struct GenerateConfig {
    pub out: PathBuf,
    pub seed: u64,
    pub split: Split,
    /// Number of subjects (default per split).
    pub subjects: Option<usize>,
    /// Seconds per activity (default 20; for the course, station durations scale with it).
    pub duration_s: Option<f64>,
    pub faults: bool,
    pub gzip: bool,
}

impl GenerateConfig {
    pub fn new(out: impl Into<PathBuf>, seed: u64, split: Split) -> Self {
        GenerateConfig {
            out: out.into(),
            seed,
            split,
            subjects: None,
            duration_s: None,
            faults: false,
            gzip: false,
        }
    }
}

/// What `generate_split` wrote.
#[derive(Debug, Clone, PartialEq)]
pub struct GenerateReport {
    pub trials: usize,
    pub samples: usize,
    pub ood_samples: usize,
    pub subjects: Vec<String>,
}

/// One planned trial.
#[derive(Debug, Clone, PartialEq)]
pub struct PlannedTrial {
    pub subject: String,
    pub trial: String,
    pub stations: Vec<Station>,
    /// Blend length between stations, s.
    pub transition_s: f64,
    /// The trial's condition (for the index).
    pub condition: Condition,
}

/// Default seconds per activity.
pub const DEFAULT_DURATION_S: f64 = 20.0;

/// Rounds to a multiple of `step` (given as 1/step to keep decimals clean: 0.7, not
/// 0.7000000000000001), never returning -0.0.
fn round_to(x: f64, step: f64) -> f64 {
    let per = (1.0 / step).round();
    let v = (x * per).round() / per;
    if v == 0.0 { 0.0 } else { v }
}

/// The plan of a split: subjects and their trials (deterministic in the seed).
pub fn plan_split(cfg: &GenerateConfig) -> Vec<PlannedTrial> {
    let n = cfg.subjects.unwrap_or(cfg.split.default_subjects());
    let d = cfg.duration_s.unwrap_or(DEFAULT_DURATION_S);
    let mut out = Vec::new();
    for si in 0..n {
        let sid = format!("{}{:02}", cfg.split.prefix(), si + 1);
        let mut rng = rng_for(cfg.seed, &["plan", cfg.split.name(), &sid]);
        let r = &mut rng;
        let mut trials: Vec<(Activity, Condition)> = Vec::new();
        let speed = |r: &mut rand_chacha::ChaCha8Rng, lo: f64, hi: f64| {
            round_to(r.random_range(lo..=hi), 0.05)
        };
        let incl = |r: &mut rand_chacha::ChaCha8Rng, lo: f64, hi: f64| {
            round_to(r.random_range(lo..=hi), 0.5)
        };
        match cfg.split {
            Split::Train => {
                // Treadmill, ID only: walking 0.6-1.8 m/s, jogging 1.8-3.0 m/s, inclines
                // -10..+10 deg, actuated and unactuated (stratified so every subject covers
                // the ranges).
                use Activity::{Jog, Walk};
                let tm = Setting::Treadmill;
                let w = [
                    (Walk, speed(r, 0.6, 0.9), 0.0),
                    (Walk, speed(r, 0.9, 1.3), 0.0),
                    (Walk, speed(r, 1.3, 1.8), 0.0),
                    (Walk, speed(r, 0.8, 1.5), incl(r, 3.0, 10.0)),
                    (Walk, speed(r, 0.8, 1.5), incl(r, -10.0, -3.0)),
                    (Walk, speed(r, 0.6, 1.8), incl(r, -10.0, 10.0)),
                    (Jog, speed(r, 1.8, 2.4), 0.0),
                    (Jog, speed(r, 2.4, 3.0), incl(r, -5.0, 5.0)),
                    (Jog, speed(r, 1.8, 3.0), incl(r, -10.0, 10.0)),
                ];
                for (k, (a, v, i)) in w.into_iter().enumerate() {
                    let actuated = (k + si) % 2 == 0;
                    trials.push((a, Condition::new(tm, actuated, v, i)));
                }
            }
            Split::Val | Split::Test => {
                let og = Setting::Overground;
                let tm = Setting::Treadmill;
                let lab = Setting::Lab;
                let act = r.random_bool(0.5);
                trials.push((
                    Activity::Walk,
                    Condition::new(og, act, speed(r, 1.0, 1.5), 0.0),
                ));
                trials.push((
                    Activity::Walk,
                    Condition::new(tm, !act, speed(r, 0.7, 1.7), 0.0),
                ));
                trials.push((
                    Activity::Jog,
                    Condition::new(tm, act, speed(r, 1.9, 2.9), 0.0),
                ));
                let mut ood: Vec<Activity> = vec![
                    Activity::Standing,
                    Activity::WeightShift,
                    Activity::ToeRaise,
                    Activity::Chair,
                    Activity::SeatedFootTapping,
                    Activity::Squat,
                    Activity::Lunge,
                    Activity::Kick,
                    Activity::JumpInPlace,
                    Activity::JumpingJack,
                    Activity::Skipping,
                    Activity::BackwardWalk,
                    Activity::SideShuffle,
                    Activity::StairAscent,
                    Activity::StairDescent,
                ];
                if cfg.split == Split::Test {
                    // New tasks: incline/decline walking (ID), lying down, new sitting tasks,
                    // standing poses, and the rest of the paper's list.
                    trials.push((
                        Activity::Walk,
                        Condition::new(og, act, speed(r, 0.9, 1.4), incl(r, 4.0, 10.0)),
                    ));
                    trials.push((
                        Activity::Walk,
                        Condition::new(og, !act, speed(r, 0.9, 1.4), incl(r, -10.0, -4.0)),
                    ));
                    trials.push((
                        Activity::Jog,
                        Condition::new(og, !act, speed(r, 1.9, 2.6), 0.0),
                    ));
                    ood.extend([
                        Activity::Sitting,
                        Activity::SeatedLegSwing,
                        Activity::SingleLegStance,
                        Activity::LyingDown,
                        Activity::Hanging,
                        Activity::ObjectPickup,
                        Activity::PedalBin,
                        Activity::CurbStep,
                        Activity::LowStairAscent,
                        Activity::LowStairDescent,
                    ]);
                }
                for a in ood {
                    let act = r.random_bool(0.5);
                    let v = match a {
                        Activity::BackwardWalk => speed(r, 0.6, 1.0),
                        Activity::Skipping => speed(r, 1.8, 2.6),
                        Activity::StairAscent
                        | Activity::StairDescent
                        | Activity::LowStairAscent
                        | Activity::LowStairDescent => 0.6,
                        _ => 0.0,
                    };
                    let set = match a {
                        Activity::BackwardWalk | Activity::SideShuffle => og,
                        _ => lab,
                    };
                    trials.push((a, Condition::new(set, act, v, 0.0)));
                }
            }
            Split::Course => {
                out.push(PlannedTrial {
                    subject: sid.clone(),
                    trial: "t001".into(),
                    stations: course_stations(r, d / DEFAULT_DURATION_S),
                    transition_s: 1.5,
                    condition: Condition::new(Setting::Course, true, 0.0, 0.0),
                });
                continue;
            }
        }
        for (k, (a, c)) in trials.into_iter().enumerate() {
            out.push(PlannedTrial {
                subject: sid.clone(),
                trial: format!("t{:03}", k + 1),
                stations: vec![Station {
                    activity: a,
                    condition: c,
                    duration_s: d,
                }],
                transition_s: 0.0,
                condition: c,
            });
        }
    }
    out
}

/// The outdoor course of the paper's online test: stairs (standard and low), ramps and hanging,
/// trash can with foot pedal and picking up objects, sit-stand and seated foot tapping, curb,
/// jumping, skipping, squats, lunges, toe raises, jumping jacks, brisk walking, slow jogging,
/// with level walking between stations. Durations in s at `scale` 1 (~4 min in all).
pub fn course_stations(rng: &mut impl Rng, scale: f64) -> Vec<Station> {
    use Activity::*;
    let c = Setting::Course;
    let walk = |v: f64, inc: f64| (Walk, Condition::new(c, true, v, inc));
    let task = |a: Activity| (a, Condition::new(c, true, 0.6, 0.0));
    let v = rng.random_range(1.15..1.35);
    let ramp = rng.random_range(5.0..9.0);
    let plan: Vec<((Activity, Condition), f64)> = vec![
        (walk(v, 0.0), 15.0),
        (task(StairAscent), 8.0),
        (task(Standing), 3.0),
        (task(StairDescent), 8.0),
        (walk(v, 0.0), 8.0),
        (task(LowStairAscent), 6.0),
        (task(LowStairDescent), 6.0),
        (walk(v, 0.0), 8.0),
        (walk(v * 0.95, ramp), 10.0),
        (task(Hanging), 6.0),
        (walk(v, -ramp), 10.0),
        (walk(v, 0.0), 6.0),
        (task(PedalBin), 5.0),
        (task(ObjectPickup), 9.0),
        (walk(v, 0.0), 6.0),
        (task(Chair), 11.0),
        (task(SeatedFootTapping), 6.0),
        (task(Chair), 8.0),
        (walk(v, 0.0), 8.0),
        (task(CurbStep), 7.0),
        (task(JumpInPlace), 5.0),
        (task(Skipping), 6.0),
        (walk(v, 0.0), 6.0),
        (task(Squat), 8.0),
        (task(Lunge), 10.0),
        (task(ToeRaise), 6.0),
        (task(JumpingJack), 6.0),
        (walk(1.7, 0.0), 15.0),
        ((Jog, Condition::new(c, true, 2.2, 0.0)), 12.0),
        (walk(1.0, 0.0), 6.0),
        (task(Standing), 4.0),
    ];
    plan.into_iter()
        .map(|((activity, condition), dur)| Station {
            activity,
            condition,
            duration_s: dur * scale,
        })
        .collect()
}

fn condition_map(c: &Condition) -> BTreeMap<String, Value> {
    let mut m = BTreeMap::new();
    m.insert("setting".into(), json!(c.setting.name()));
    m.insert("actuated".into(), json!(c.actuated));
    m.insert("speed_mps".into(), json!(round_to(c.speed_mps, 0.01)));
    m.insert("incline_deg".into(), json!(round_to(c.incline_deg, 0.1)));
    m
}

/// Generates one split into `cfg.out` (created if needed) and writes its `index.json`.
pub fn generate_split(cfg: &GenerateConfig) -> Result<GenerateReport, DataError> {
    let channels = exoboot_channels();
    let dataset_id = format!("exo-sim/{}/seed-{}", cfg.split.name(), cfg.seed);
    let mut w = DatasetWriter::create(&cfg.out, dataset_id, RATE_HZ, channels.clone())?;
    w.set_generator(json!({
        "name": "exo-sim",
        "version": env!("CARGO_PKG_VERSION"),
        "seed": cfg.seed,
        "split": cfg.split.name(),
        "subjects": cfg.subjects.unwrap_or(cfg.split.default_subjects()),
        "duration_s": cfg.duration_s.unwrap_or(DEFAULT_DURATION_S),
        "faults": cfg.faults,
    }));
    let plan = plan_split(cfg);
    let mut report = GenerateReport {
        trials: 0,
        samples: 0,
        ood_samples: 0,
        subjects: Vec::new(),
    };
    let mut subjects: BTreeMap<String, Subject> = BTreeMap::new();
    for (k, p) in plan.iter().enumerate() {
        let subj = subjects
            .entry(p.subject.clone())
            .or_insert_with(|| Subject::from_seed(&p.subject, cfg.seed))
            .clone();
        let tseed =
            crate::subject::derive_seed(cfg.seed, &[cfg.split.name(), &p.subject, &p.trial]);
        let session = Session::new(&subj, &p.stations, p.transition_s, tseed);
        let schedule = session.schedule();
        let mut td = TrialData::from_session(session);
        if cfg.faults {
            let kind = FaultKind::ALL[k % FaultKind::ALL.len()];
            let mut frng = rng_for(tseed, &["fault"]);
            apply_fault(&mut td, kind, &channels, &mut frng);
        }
        let mut meta = TrialMeta::new(p.subject.clone(), p.trial.clone());
        meta.condition = condition_map(&p.condition);
        meta.faults = td.faults.clone();
        if p.stations.len() > 1 {
            let st: Vec<Value> = schedule
                .iter()
                .map(|(s, e, st)| {
                    json!({
                        "start": (s * RATE_HZ).round() as u64,
                        "end": (e * RATE_HZ).round() as u64,
                        "activity": st.activity.name(),
                        "speed_mps": round_to(st.condition.speed_mps, 0.01),
                        "incline_deg": round_to(st.condition.incline_deg, 0.1),
                    })
                })
                .collect();
            meta.extra.insert("stations".into(), Value::Array(st));
        }
        let has_gap = td.faults.iter().any(|f| f.kind == "gap");
        report.samples += td.samples();
        report.ood_samples += td.labels.ood.iter().filter(|&&o| o).count();
        report.trials += 1;
        w.write_trial_seq(
            meta,
            &td.data,
            Some(&td.labels),
            has_gap.then_some(td.seq.as_slice()),
            cfg.gzip,
        )?;
    }
    report.subjects = subjects.into_keys().collect();
    w.finish()?;
    Ok(report)
}
