//! What each virtual device streams: a generated subject on an endless chain of course laps or of
//! mixed ID/OOD sessions, or a replayed dataset trial; optionally with the generator's sensor
//! faults. Every sample's ground truth (ood label, activity, group) is logged by sequence number
//! before fault injection, so a gap's missing samples still count for the transition regions.

use std::path::Path;
use std::sync::{Arc, Mutex};

use anyhow::{Context, bail};
use exo_data::{Dataset, exoboot_channels};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use serde_json::Value;

use super::groups::{Group, group_of};
use crate::activity::{Activity, Condition, Setting};
use crate::faults::{FaultKind, FaultyStream, StreamFault};
use crate::session::{CHANNELS, Sample, Session, Station};
use crate::subject::{Subject, derive_seed, rng_for};

/// Ground truth of one sample.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Truth {
    pub ood: bool,
    pub group: Group,
    /// Index into [`TruthLog::names`].
    pub activity: u16,
    /// Gait phase of each leg (left, right), where the movement is cyclic.
    pub phase: [Option<f32>; 2],
}

/// The ground truth of a device's stream, by sequence number.
#[derive(Debug, Default)]
pub(crate) struct TruthLog {
    pub by_seq: Vec<Truth>,
    pub names: Vec<String>,
    /// Sequence numbers where the ood label changes (a labelled ID/OOD change).
    pub changes: Vec<u64>,
    /// Sent samples with a value at a channel's rail (saturation), filled by the pusher.
    pub rails: Vec<u64>,
}

impl TruthLog {
    fn intern(&mut self, name: &str) -> u16 {
        if let Some(i) = self.names.iter().position(|n| n == name) {
            return i as u16;
        }
        self.names.push(name.to_string());
        (self.names.len() - 1) as u16
    }

    /// Logs the truth of sample `seq` (the samples arrive in increasing `seq`; a jump repeats
    /// the previous truth over the missing numbers).
    fn log(&mut self, seq: u64, ood: bool, activity: &str, group: Group, phase: [Option<f32>; 2]) {
        let activity = self.intern(activity);
        let t = Truth {
            ood,
            group,
            activity,
            phase,
        };
        let seq = seq as usize;
        if seq < self.by_seq.len() {
            return;
        }
        if let Some(prev) = self.by_seq.last().copied() {
            if prev.ood != ood {
                self.changes.push(seq as u64);
            }
            while self.by_seq.len() < seq {
                self.by_seq.push(prev);
            }
        } else {
            while self.by_seq.len() < seq {
                self.by_seq.push(t);
            }
        }
        self.by_seq.push(t);
    }

    pub fn get(&self, seq: u64) -> Option<Truth> {
        self.by_seq.get(seq as usize).copied()
    }

    pub fn name(&self, t: Truth) -> &str {
        self.names
            .get(t.activity as usize)
            .map_or("?", String::as_str)
    }

    /// Whether `seq` lies within `half` samples of a labelled ID/OOD change.
    pub fn near_change(&self, seq: u64, half: f64) -> bool {
        let i = self.changes.partition_point(|&c| c <= seq);
        let after = self.changes.get(i).map(|&c| (c - seq) as f64);
        let before = i
            .checked_sub(1)
            .and_then(|j| self.changes.get(j))
            .map(|&c| (seq - c) as f64);
        after.is_some_and(|d| d <= half) || before.is_some_and(|d| d <= half)
    }
}

/// A station in sequence numbers, for grouping samples.
#[derive(Debug, Clone)]
struct Span {
    start: u64,
    end: u64,
    activity: String,
    incline_deg: f64,
}

/// The group of a sample labelled `label` at `seq`: by the label, and for the blend between two
/// stations (label `transition`, OOD) by whichever neighbouring station is OOD, so that each
/// group stays wholly ID or wholly OOD as in the paper.
fn group_at(spans: &[Span], seq: u64, label: &str, margin: u64) -> Group {
    let at = |s: u64| {
        spans
            .iter()
            .find(|sp| s >= sp.start && s < sp.end)
            .or_else(|| {
                if spans.last().is_some_and(|l| s >= l.end) {
                    spans.last()
                } else {
                    spans.first()
                }
            })
    };
    if label == Activity::Transition.name() {
        // The nearest OOD station within the blend's reach.
        let (lo, hi) = (seq.saturating_sub(margin), seq.saturating_add(margin));
        let dist = |sp: &Span| {
            if seq < sp.start {
                sp.start - seq
            } else if seq >= sp.end {
                seq - sp.end + 1
            } else {
                0
            }
        };
        let pick = spans
            .iter()
            .filter(|sp| sp.start <= hi && sp.end > lo)
            .filter(|sp| group_is_ood(group_of(&sp.activity, sp.incline_deg)))
            .min_by_key(|sp| dist(sp))
            .or_else(|| at(seq));
        return pick.map_or(Group::Other, |sp| group_of(&sp.activity, sp.incline_deg));
    }
    let incline = at(seq).map_or(0.0, |sp| sp.incline_deg);
    group_of(label, incline)
}

fn group_is_ood(g: Group) -> bool {
    !matches!(
        g,
        Group::LevelWalking | Group::InclineDecline | Group::Jogging
    )
}

/// Which kind of generated session.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Kind {
    Course,
    Mixed,
}

/// The stations of one lap of a mixed ID/OOD session (about `lap_s` seconds): walking (level,
/// incline, decline) and jogging alternating with every OOD task of the generator.
pub(crate) fn mixed_stations(rng: &mut ChaCha8Rng, lap_s: f64) -> Vec<Station> {
    let og = Setting::Overground;
    let ood: Vec<Activity> = Activity::ALL
        .iter()
        .copied()
        .filter(|a| a.is_ood())
        .collect();
    let mut out = vec![Station {
        activity: Activity::Walk,
        condition: Condition::new(og, true, rng.random_range(1.0..1.4), 0.0),
        duration_s: rng.random_range(8.0..12.0),
    }];
    let mut total: f64 = out[0].duration_s;
    while total < lap_s {
        let st = if out.last().is_some_and(|s| !s.activity.is_ood()) || rng.random_bool(0.3) {
            let a = ood[rng.random_range(0..ood.len())];
            let v = match a {
                Activity::BackwardWalk => rng.random_range(0.6..1.0),
                Activity::Skipping => rng.random_range(1.8..2.6),
                Activity::SideShuffle => rng.random_range(0.8..1.4),
                Activity::StairAscent
                | Activity::StairDescent
                | Activity::LowStairAscent
                | Activity::LowStairDescent => 0.6,
                _ => 0.0,
            };
            let set = match a {
                Activity::BackwardWalk | Activity::SideShuffle => og,
                _ => Setting::Lab,
            };
            Station {
                activity: a,
                condition: Condition::new(set, true, v, 0.0),
                duration_s: rng.random_range(5.0..10.0),
            }
        } else {
            let (a, v, inc) = match rng.random_range(0..4) {
                0 => (Activity::Jog, rng.random_range(2.0..2.8), 0.0),
                1 => (
                    Activity::Walk,
                    rng.random_range(0.9..1.3),
                    rng.random_range(4.0..9.0),
                ),
                2 => (
                    Activity::Walk,
                    rng.random_range(0.9..1.3),
                    -rng.random_range(4.0..9.0),
                ),
                _ => (Activity::Walk, rng.random_range(0.8..1.7), 0.0),
            };
            Station {
                activity: a,
                condition: Condition::new(og, true, v, inc),
                duration_s: rng.random_range(8.0..15.0),
            }
        };
        total += st.duration_s;
        out.push(st);
    }
    out
}

/// An endless chain of generated laps (a new session per lap, sequence numbers continuing).
struct Laps {
    subject: Subject,
    kind: Kind,
    seed: u64,
    lap: u32,
    offset: u64,
    cur: Option<(Session, Vec<Span>)>,
    log: Arc<Mutex<TruthLog>>,
    rate: f64,
}

/// Laps after which a generated device stops (~8 h of course).
const MAX_LAPS: u32 = 120;
/// Seconds of one mixed lap.
const MIXED_LAP_S: f64 = 180.0;
/// Transition blend of generated sessions (as the course's).
const TRANSITION_S: f64 = 1.5;

impl Laps {
    fn session(&self) -> Session {
        let lap = self.lap.to_string();
        let seed = derive_seed(self.seed, &["fleet", &self.subject.id, &lap]);
        match self.kind {
            Kind::Course => crate::course_session(&self.subject, seed, 1.0),
            Kind::Mixed => {
                let mut rng = rng_for(seed, &["mixed"]);
                let st = mixed_stations(&mut rng, MIXED_LAP_S);
                Session::new(&self.subject, &st, TRANSITION_S, seed)
            }
        }
    }
}

impl Iterator for Laps {
    type Item = Sample;
    fn next(&mut self) -> Option<Sample> {
        loop {
            if self.cur.is_none() {
                if self.lap >= MAX_LAPS {
                    return None;
                }
                let s = self.session();
                let off = self.offset;
                let rate = self.rate;
                let spans = s
                    .schedule()
                    .into_iter()
                    .map(|(a, b, st)| Span {
                        start: off + (a * rate).round() as u64,
                        end: off + (b * rate).round() as u64,
                        activity: st.activity.name().to_string(),
                        incline_deg: st.condition.incline_deg,
                    })
                    .collect();
                self.cur = Some((s, spans));
            }
            let (session, spans) = self.cur.as_mut()?;
            match session.next() {
                Some(mut s) => {
                    s.seq += self.offset;
                    let label = s.activity.name();
                    let margin = (TRANSITION_S * self.rate) as u64;
                    let g = group_at(spans, s.seq, label, margin);
                    if let Ok(mut log) = self.log.lock() {
                        log.log(s.seq, s.ood, label, g, [s.l_phase, s.r_phase]);
                    }
                    return Some(s);
                }
                None => {
                    self.offset += session.len();
                    self.lap += 1;
                    self.cur = None;
                    if self.offset == 0 {
                        return None;
                    }
                }
            }
        }
    }
}

/// One replayed trial: rows in the standard channel order, with the trial's labels.
struct Replay {
    rows: Vec<[f32; CHANNELS]>,
    seq: Vec<u64>,
    ood: Vec<bool>,
    activity: Vec<String>,
    phase: Vec<[Option<f32>; 2]>,
    spans: Vec<Span>,
    next: usize,
    log: Arc<Mutex<TruthLog>>,
    rate: f64,
}

impl Iterator for Replay {
    type Item = Sample;
    fn next(&mut self) -> Option<Sample> {
        let i = self.next;
        if i >= self.rows.len() {
            return None;
        }
        self.next += 1;
        let seq = self.seq[i];
        let label = &self.activity[i];
        let g = group_at(&self.spans, seq, label, (TRANSITION_S * self.rate) as u64);
        if let Ok(mut log) = self.log.lock() {
            log.log(seq, self.ood[i], label, g, self.phase[i]);
        }
        Some(Sample {
            seq,
            t: seq as f64 / self.rate,
            values: self.rows[i],
            activity: Activity::from_name(label).unwrap_or(Activity::Transition),
            ood: self.ood[i],
            l_phase: self.phase[i][0],
            r_phase: self.phase[i][1],
        })
    }
}

/// A device's stream: samples (faults applied) and the log of their ground truth.
pub(crate) struct Source {
    pub samples: Box<dyn Iterator<Item = Sample> + Send>,
    pub truth: Arc<Mutex<TruthLog>>,
    pub faults: Vec<StreamFault>,
    pub subject: String,
    pub description: String,
}

impl std::fmt::Debug for Source {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Source")
            .field("subject", &self.subject)
            .field("description", &self.description)
            .field("faults", &self.faults.len())
            .finish()
    }
}

/// A generated device: subject `id` drawn from `seed`.
pub(crate) fn generated(id: &str, seed: u64, kind: Kind, rate: f64) -> Source {
    let subject = Subject::from_seed(id, seed);
    let log = Arc::new(Mutex::new(TruthLog::default()));
    let laps = Laps {
        subject,
        kind,
        seed,
        lap: 0,
        offset: 0,
        cur: None,
        log: log.clone(),
        rate,
    };
    Source {
        samples: Box::new(laps),
        truth: log,
        faults: Vec::new(),
        subject: id.to_string(),
        description: match kind {
            Kind::Course => "course".into(),
            Kind::Mixed => "mixed".into(),
        },
    }
}

/// Trial `i % trials` of the dataset `dir`, in the 16 standard channels.
pub(crate) fn replay(ds: &Dataset, i: usize, rate: f64) -> anyhow::Result<Source> {
    if ds.is_empty() {
        bail!("dataset {} has no trials", ds.dir.display());
    }
    if (ds.index.sample_rate_hz - rate).abs() > 1e-6 {
        bail!(
            "dataset {} is sampled at {} Hz, the devices at {rate} Hz (--rate)",
            ds.dir.display(),
            ds.index.sample_rate_hz
        );
    }
    let k = i % ds.len();
    let trial = ds.load_trial(k)?;
    let labels = trial.labels.as_ref().with_context(|| {
        format!(
            "trial {} has no labels: the fleet needs the ood and activity columns",
            trial.meta.file
        )
    })?;
    let map: Vec<usize> = exoboot_channels()
        .iter()
        .map(|c| {
            ds.index
                .channel_index(&c.name)
                .with_context(|| format!("dataset {} has no channel {}", ds.dir.display(), c.name))
        })
        .collect::<anyhow::Result<_>>()?;
    let n = trial.samples();
    let rows: Vec<[f32; CHANNELS]> = (0..n)
        .map(|r| {
            let row = trial.row(r);
            std::array::from_fn(|c| row[map[c]])
        })
        .collect();
    let seq = trial.seq.clone().unwrap_or_else(|| (0..n as u64).collect());
    let incline = trial
        .meta
        .condition
        .get("incline_deg")
        .and_then(Value::as_f64)
        .unwrap_or(0.0);
    let spans = match trial.meta.extra.get("stations").and_then(Value::as_array) {
        Some(st) => st
            .iter()
            .filter_map(|s| {
                Some(Span {
                    start: s.get("start")?.as_u64()?,
                    end: s.get("end")?.as_u64()?,
                    activity: s.get("activity")?.as_str()?.to_string(),
                    incline_deg: s.get("incline_deg").and_then(Value::as_f64).unwrap_or(0.0),
                })
            })
            .collect(),
        None => vec![Span {
            start: 0,
            end: u64::MAX,
            activity: labels.activity.first().cloned().unwrap_or_default(),
            incline_deg: incline,
        }],
    };
    // The faults recorded in the dataset, in sequence numbers (a gap: the missing numbers).
    let std_names = exoboot_channels();
    let seq_at = |row: usize| {
        seq.get(row)
            .copied()
            .unwrap_or_else(|| seq.last().map_or(0, |&s| s + 1))
    };
    let recorded: Vec<StreamFault> = trial
        .meta
        .faults
        .iter()
        .filter_map(|f| {
            let kind = FaultKind::ALL.into_iter().find(|k| k.name() == f.kind)?;
            let channel = f
                .channel
                .as_ref()
                .and_then(|c| std_names.iter().position(|s| &s.name == c))
                .unwrap_or(0);
            let (start, end) = match (kind, f.missing) {
                (FaultKind::Gap, Some(m)) => {
                    let e = seq_at(f.start);
                    (e.saturating_sub(m as u64), e)
                }
                _ => (seq_at(f.start), seq_at(f.end)),
            };
            Some(StreamFault {
                kind,
                channel,
                start,
                end,
            })
        })
        .collect();
    let log = Arc::new(Mutex::new(TruthLog::default()));
    let description = format!("replay {}", trial.meta.file);
    let subject = trial.meta.subject.clone();
    let r = Replay {
        rows,
        seq,
        ood: labels.ood.clone(),
        activity: labels.activity.clone(),
        phase: labels
            .l_phase
            .iter()
            .zip(&labels.r_phase)
            .map(|(&l, &r)| [l, r])
            .collect(),
        spans,
        next: 0,
        log: log.clone(),
        rate,
    };
    Ok(Source {
        samples: Box::new(r),
        truth: log,
        faults: recorded,
        subject,
        description,
    })
}

/// Seconds from the stream start to the first fault, and between fault starts.
pub const FAULT_FIRST_S: f64 = 2.5;
pub const FAULT_EVERY_S: f64 = 5.0;

/// The fault schedule of the `nth` faulty device: one fault every [`FAULT_EVERY_S`] s, 2-3 s
/// long (longer than a window, so a frozen channel is frozen over whole windows), on a random
/// channel, the kinds cycling through every [`FaultKind`] from a per-device offset, up to
/// `horizon_s` seconds of stream.
/// Generates the first `n` samples of every source now, on every core (the generator is the
/// simulator's largest cost per sample), so that the run sends them from memory; each source
/// goes on with its generator after them. The samples, their order and the truth log are the
/// same as without.
pub(crate) async fn pregenerate(
    sources: Vec<(String, Source)>,
    n: usize,
) -> anyhow::Result<Vec<(String, Source)>> {
    if n == 0 || sources.is_empty() {
        return Ok(sources);
    }
    tokio::task::spawn_blocking(move || {
        let mut sources = sources;
        // The generators run on every core, a share of the devices each.
        let threads = std::thread::available_parallelism()
            .map_or(1, std::num::NonZero::get)
            .min(sources.len());
        let per = sources.len().div_ceil(threads);
        std::thread::scope(|scope| {
            for chunk in sources.chunks_mut(per) {
                scope.spawn(move || {
                    for (_, src) in chunk {
                        let mut rest =
                            std::mem::replace(&mut src.samples, Box::new(std::iter::empty()));
                        let head: Vec<Sample> = rest.by_ref().take(n).collect();
                        src.samples = Box::new(head.into_iter().chain(rest));
                    }
                });
            }
        });
        sources
    })
    .await
    .map_err(|e| anyhow::anyhow!("sample generation failed: {e}"))
}

pub(crate) fn fault_schedule(
    seed: u64,
    id: &str,
    nth: usize,
    rate: f64,
    horizon_s: f64,
) -> Vec<StreamFault> {
    let mut rng = rng_for(seed, &["fleet", "faults", id]);
    let mut out = Vec::new();
    let mut k = 0usize;
    loop {
        let start_s = FAULT_FIRST_S + FAULT_EVERY_S * k as f64;
        if start_s > horizon_s || out.len() >= 4096 {
            break;
        }
        let len_s = rng.random_range(2.0..3.0);
        let start = (start_s * rate).round() as u64;
        out.push(StreamFault {
            kind: FaultKind::ALL[(nth + k) % FaultKind::ALL.len()],
            channel: rng.random_range(0..CHANNELS),
            start,
            end: start + (len_s * rate).round() as u64,
        });
        k += 1;
    }
    out
}

/// Wraps the source's samples with a fault schedule (added to the faults already recorded in a
/// replayed dataset).
pub(crate) fn with_faults(mut src: Source, faults: Vec<StreamFault>) -> Source {
    let channels = exoboot_channels();
    let inner = std::mem::replace(&mut src.samples, Box::new(std::iter::empty()));
    src.samples = Box::new(FaultyStream::new(inner, faults.clone(), &channels));
    src.faults.extend(faults);
    src.faults.sort_by_key(|f| f.start);
    src
}

/// Opens the dataset of `--replay`.
pub(crate) fn open_dataset(dir: &Path) -> anyhow::Result<Dataset> {
    Dataset::open(dir).with_context(|| format!("cannot open the dataset {}", dir.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn truth_log_fills_gaps_and_finds_changes() {
        let mut l = TruthLog::default();
        l.log(0, false, "walk", Group::LevelWalking, [None, None]);
        l.log(1, false, "walk", Group::LevelWalking, [None, None]);
        l.log(5, true, "squat", Group::SlowOod, [None, None]);
        assert_eq!(l.by_seq.len(), 6);
        assert_eq!(l.get(4).map(|t| t.ood), Some(false));
        assert_eq!(l.changes, vec![5]);
        assert!(l.near_change(3, 2.0));
        assert!(!l.near_change(0, 2.0));
        assert!(l.near_change(7, 2.0));
        assert!(!l.near_change(8, 2.0));
        assert_eq!(l.name(l.get(5).unwrap_or(l.by_seq[0])), "squat");
    }

    #[test]
    fn a_generated_source_is_labelled_and_continuous() {
        let src = generated("c01", 7, Kind::Course, 175.0);
        let log = src.truth.clone();
        let seqs: Vec<u64> = src.samples.take(400).map(|s| s.seq).collect();
        assert_eq!(seqs, (0..400).collect::<Vec<_>>());
        let l = exogate_gate::sync::lock(&log);
        assert_eq!(l.by_seq.len(), 400);
        assert_eq!(l.get(0).map(|t| t.group), Some(Group::LevelWalking));
    }

    #[tokio::test]
    async fn pregenerated_sources_send_the_same_samples_and_truth() {
        let make = || {
            let faults = fault_schedule(5, "exo-002", 0, 175.0, 60.0);
            vec![
                (
                    "exo-001".to_string(),
                    generated("m01", 5, Kind::Mixed, 175.0),
                ),
                (
                    "exo-002".to_string(),
                    with_faults(generated("m02", 5, Kind::Mixed, 175.0), faults),
                ),
                (
                    "exo-003".to_string(),
                    generated("c03", 5, Kind::Course, 175.0),
                ),
            ]
        };
        let live = make();
        let ahead = pregenerate(make(), 300).await.expect("pregeneration runs");
        for ((id_a, a), (id_b, b)) in live.into_iter().zip(ahead) {
            assert_eq!(id_a, id_b);
            // Past the pregenerated head the generator goes on where it stopped.
            let xs: Vec<Sample> = a.samples.take(1000).collect();
            let ys: Vec<Sample> = b.samples.take(1000).collect();
            assert_eq!(xs.len(), 1000);
            assert!(xs == ys, "{id_a}: the samples differ");
            let (la, lb) = (
                exogate_gate::sync::lock(&a.truth),
                exogate_gate::sync::lock(&b.truth),
            );
            assert_eq!(la.by_seq.len(), lb.by_seq.len());
            assert_eq!(la.changes, lb.changes);
            for s in 0..1000 {
                assert_eq!(
                    la.get(s).map(|t| (t.ood, t.group)),
                    lb.get(s).map(|t| (t.ood, t.group))
                );
            }
        }
    }

    #[test]
    fn mixed_laps_alternate_id_and_ood() {
        let mut rng = rng_for(3, &["t"]);
        let st = mixed_stations(&mut rng, 120.0);
        assert!(st.iter().map(|s| s.duration_s).sum::<f64>() >= 120.0);
        assert!(st.iter().any(|s| s.activity.is_ood()));
        assert!(st.iter().any(|s| !s.activity.is_ood()));
    }

    #[test]
    fn fault_schedules_cover_every_kind() {
        let f = fault_schedule(1, "x", 0, 175.0, 40.0);
        assert!(f.len() >= 6);
        for k in FaultKind::ALL {
            assert!(f.iter().any(|x| x.kind == k));
        }
        for w in f.windows(2) {
            assert!(w[0].end < w[1].start);
            assert!(w[0].end - w[0].start > 175);
        }
    }
}
