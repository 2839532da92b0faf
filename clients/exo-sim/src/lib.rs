//! exo-sim: seeded synthetic bilateral ankle-exoskeleton (Dephy ExoBoot) sensor data.
//!
//! - [`Subject::from_seed`]: a subject (anthropometry, gait style, mounting, sensor errors).
//! - [`synthesize_trial`]: one activity in one condition for a duration -> samples + labels.
//! - [`Session`]: a streaming iterator over a continuous session of stations with transitions
//!   (the outdoor course; the fleet simulator can consume it sample by sample).
//! - [`generate_split`]: writes a whole dataset directory in the `exo-data` format.
//!
//! Output is byte-identical for the same seed and options (all randomness comes from ChaCha8
//! streams derived from the seed and string tags; no hash-map iteration reaches the output;
//! floats are written with fixed decimals per unit, see `exo_data::decimals_for_unit`).

pub mod activity;
pub mod curve;
pub mod faults;
pub mod fleet;
pub mod session;
pub mod split;
pub mod subject;

pub use activity::{Activity, Condition, Motion, Setting, build_motion};
pub use faults::{FaultKind, FaultyStream, StreamFault, apply_fault};
pub use session::{CHANNELS, RATE_HZ, Sample, Session, Station};
pub use split::{GenerateConfig, GenerateReport, Split, generate_split, plan_split};
pub use subject::{Subject, derive_seed};

use exo_data::{FaultSpec, Labels};

/// Generated samples of one trial, ready for `exo_data::DatasetWriter`.
#[derive(Debug, Clone, PartialEq)]
pub struct TrialData {
    /// Row-major `[samples x 16]`.
    pub data: Vec<f32>,
    pub labels: Labels,
    /// Sample index in the recording of each row (0, 1, 2, ... unless a gap fault removed rows).
    pub seq: Vec<u64>,
    pub faults: Vec<FaultSpec>,
}

impl TrialData {
    pub fn samples(&self) -> usize {
        self.data.len() / CHANNELS
    }

    /// Collects a session into a trial.
    pub fn from_session(session: Session) -> TrialData {
        let n = session.len() as usize;
        let mut data = Vec::with_capacity(n * CHANNELS);
        let mut labels = Labels::with_capacity(n);
        let mut seq = Vec::with_capacity(n);
        for s in session {
            data.extend_from_slice(&s.values);
            labels.activity.push(s.activity.name().to_string());
            labels.ood.push(s.ood);
            labels.l_phase.push(s.l_phase);
            labels.r_phase.push(s.r_phase);
            seq.push(s.seq);
        }
        TrialData {
            data,
            labels,
            seq,
            faults: Vec::new(),
        }
    }
}

/// Synthesises one trial: `activity` by `subject` in `condition` for `duration_s` seconds.
pub fn synthesize_trial(
    subject: &Subject,
    activity: Activity,
    condition: Condition,
    duration_s: f64,
    seed: u64,
) -> TrialData {
    let st = Station {
        activity,
        condition,
        duration_s,
    };
    TrialData::from_session(Session::new(subject, &[st], 0.0, seed))
}

/// The outdoor course (`split::course_stations`) for `subject` as a streaming session, with the
/// generator's 1.5 s transitions. `scale` multiplies every station's duration (1 = ~4 min).
pub fn course_session(subject: &Subject, seed: u64, scale: f64) -> Session {
    let mut rng = subject::rng_for(seed, &["plan", "course", &subject.id]);
    let stations = split::course_stations(&mut rng, scale);
    Session::new(subject, &stations, 1.5, seed)
}
