//! Sensor faults (`exo-sim generate --faults`), injected after synthesis.
//!
//! Every fault is recorded in the trial's `faults` list of the index (kind, channel, rows); the
//! per-sample `ood` label stays the movement's ground truth. A gap removes rows: the `seq`
//! column then jumps (see the exo-data README, "Gaps").

use exo_data::{ChannelSpec, FaultSpec};
use rand::Rng;

use crate::{CHANNELS, TrialData};

/// The kinds of injected fault.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum FaultKind {
    /// A channel reads exactly 0 (a dropped channel filled with zeros).
    DropoutZero,
    /// A channel reads NaN (a dropped channel).
    DropoutNan,
    /// A channel repeats its last value (frozen sensor).
    Frozen,
    /// Isolated large spikes on a channel.
    Spikes,
    /// A channel driven into its rails (clipped at min/max).
    Saturation,
    /// Samples missing from the stream (rows removed, `seq` jumps).
    Gap,
}

impl FaultKind {
    pub const ALL: [FaultKind; 6] = [
        FaultKind::DropoutZero,
        FaultKind::DropoutNan,
        FaultKind::Frozen,
        FaultKind::Spikes,
        FaultKind::Saturation,
        FaultKind::Gap,
    ];
    pub fn name(self) -> &'static str {
        match self {
            FaultKind::DropoutZero => "dropout_zero",
            FaultKind::DropoutNan => "dropout_nan",
            FaultKind::Frozen => "frozen",
            FaultKind::Spikes => "spikes",
            FaultKind::Saturation => "saturation",
            FaultKind::Gap => "gap",
        }
    }
}

/// Injects one fault of `kind` into `td` (channels = the 16 ExoBoot channels, for the rails).
/// The affected rows lie in the middle of the trial, 0.5-3 s long.
pub fn apply_fault(
    td: &mut TrialData,
    kind: FaultKind,
    channels: &[ChannelSpec],
    rng: &mut impl Rng,
) {
    let n = td.samples();
    if n < 20 {
        return;
    }
    // 0.5-3 s (88-525 samples) in long trials, a tenth to a quarter of short ones.
    let lo = (n / 10).clamp(1, 88);
    let hi = (n / 4).clamp(lo + 1, 525);
    let len = rng.random_range(lo..hi);
    let start = rng.random_range(n / 5..(n - len - n / 10).max(n / 5 + 1));
    let end = start + len;
    let ch = rng.random_range(0..CHANNELS);
    let spec = &channels[ch];
    let idx = |r: usize| r * CHANNELS + ch;
    match kind {
        FaultKind::DropoutZero | FaultKind::DropoutNan => {
            let v = if kind == FaultKind::DropoutZero {
                0.0
            } else {
                f32::NAN
            };
            for r in start..end {
                td.data[idx(r)] = v;
            }
        }
        FaultKind::Frozen => {
            let v = td.data[idx(start)];
            for r in start..end {
                td.data[idx(r)] = v;
            }
        }
        FaultKind::Spikes => {
            // 4-10 single-sample spikes to 60-95 % of the rail (EMI / bus errors).
            let k = rng.random_range(4..=10);
            for _ in 0..k {
                let r = rng.random_range(start..end);
                let sign = if rng.random_bool(0.5) { 1.0 } else { -1.0 };
                let rail = if sign > 0.0 { spec.max } else { spec.min };
                td.data[idx(r)] = (rail * rng.random_range(0.6..0.95)) as f32;
            }
        }
        FaultKind::Saturation => {
            // Gain/offset fault: the signal x20 plus 3/4 of the range, clipped at the rails.
            let off = if rng.random_bool(0.5) { 0.75 } else { -0.75 } * (spec.max - spec.min);
            for r in start..end {
                let v = td.data[idx(r)] as f64 * 20.0 + off;
                td.data[idx(r)] = v.clamp(spec.min, spec.max) as f32;
            }
        }
        FaultKind::Gap => {
            td.data.drain(start * CHANNELS..end * CHANNELS);
            td.labels.activity.drain(start..end);
            td.labels.ood.drain(start..end);
            td.labels.l_phase.drain(start..end);
            td.labels.r_phase.drain(start..end);
            td.seq.drain(start..end);
            td.faults.push(FaultSpec {
                kind: kind.name().to_string(),
                channel: None,
                start,
                end: start,
                missing: Some(len),
            });
            return;
        }
    }
    td.faults.push(FaultSpec {
        kind: kind.name().to_string(),
        channel: Some(spec.name.clone()),
        start,
        end,
        missing: None,
    });
}

/// A fault scheduled on a stream, in sample indices (`seq`) of the source session.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StreamFault {
    pub kind: FaultKind,
    /// Channel index (ignored for `Gap`).
    pub channel: usize,
    /// First affected sample (seq), inclusive.
    pub start: u64,
    /// End (exclusive).
    pub end: u64,
}

/// Streaming fault injection for the fleet simulator and the gate's tests: wraps any iterator of
/// [`crate::Sample`]s (e.g. a [`crate::Session`]) and applies scheduled faults sample by sample.
/// A `Gap` drops the samples, so the consumer sees a jump in `seq`. `Spikes` puts a spike on
/// every 25th sample of its range; `Saturation` clips the channel x20 + 3/4 of the range at the
/// rails, like [`apply_fault`]. Rails come from `channels` (the index's channel list).
#[derive(Debug, Clone)]
pub struct FaultyStream<I> {
    inner: I,
    faults: Vec<StreamFault>,
    rails: Vec<(f64, f64)>,
    frozen: Vec<Option<f32>>,
}

impl<I: Iterator<Item = crate::Sample>> FaultyStream<I> {
    pub fn new(inner: I, faults: Vec<StreamFault>, channels: &[ChannelSpec]) -> Self {
        let n = faults.len();
        FaultyStream {
            inner,
            faults,
            rails: channels.iter().map(|c| (c.min, c.max)).collect(),
            frozen: vec![None; n],
        }
    }
}

impl<I: Iterator<Item = crate::Sample>> Iterator for FaultyStream<I> {
    type Item = crate::Sample;
    fn next(&mut self) -> Option<crate::Sample> {
        'outer: loop {
            let mut s = self.inner.next()?;
            for (k, f) in self.faults.iter().enumerate() {
                if s.seq < f.start || s.seq >= f.end {
                    continue;
                }
                let c = f.channel.min(CHANNELS - 1);
                let (lo, hi) = self.rails.get(c).copied().unwrap_or((f64::MIN, f64::MAX));
                match f.kind {
                    FaultKind::Gap => continue 'outer,
                    FaultKind::DropoutZero => s.values[c] = 0.0,
                    FaultKind::DropoutNan => s.values[c] = f32::NAN,
                    FaultKind::Frozen => {
                        let v = *self.frozen[k].get_or_insert(s.values[c]);
                        s.values[c] = v;
                    }
                    FaultKind::Spikes => {
                        if (s.seq - f.start) % 25 == 12 {
                            let rail = if (s.seq / 25) % 2 == 0 { hi } else { lo };
                            s.values[c] = (0.8 * rail) as f32;
                        }
                    }
                    FaultKind::Saturation => {
                        let off = 0.75 * (hi - lo);
                        s.values[c] = (s.values[c] as f64 * 20.0 + off).clamp(lo, hi) as f32;
                    }
                }
            }
            return Some(s);
        }
    }
}
