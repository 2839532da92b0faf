//! The dataset index (`index.json`): the format constants, the channel list, the per-trial
//! metadata and labelled segments, and every check the index alone allows ([`Index::validate`],
//! [`validate_segments`]).

use std::collections::BTreeMap;
use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::DataError;

/// The `format` value of every index.
pub const FORMAT: &str = "exogate-dataset";
/// The only supported `format_version`.
pub const FORMAT_VERSION: u32 = 1;
/// The per-sample label columns, in the order the writer puts them.
pub const LABEL_COLUMNS: [&str; 4] = ["activity", "ood", "l_phase", "r_phase"];
/// The optional sequence-number column (see README, "Gaps: the `seq` column").
pub const SEQ_COLUMN: &str = "seq";

/// One channel of the index: name, unit, physical valid range (the sensor's rails).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ChannelSpec {
    pub name: String,
    pub unit: String,
    pub min: f64,
    pub max: f64,
}

impl ChannelSpec {
    pub fn new(name: impl Into<String>, unit: impl Into<String>, min: f64, max: f64) -> Self {
        ChannelSpec {
            name: name.into(),
            unit: unit.into(),
            min,
            max,
        }
    }
}

/// A labelled segment of a trial: `start` inclusive, `end` exclusive (sample indices = data rows).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Segment {
    pub start: usize,
    pub end: usize,
    pub activity: String,
    pub ood: bool,
}

/// A sensor fault injected into a trial (`exo-sim generate --faults`). Optional per-trial key
/// `faults` of the index; see README "Faults".
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FaultSpec {
    /// `dropout_zero`, `dropout_nan`, `frozen`, `spikes`, `saturation` or `gap`.
    pub kind: String,
    /// The affected channel (absent for `gap`, which affects all channels).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub channel: Option<String>,
    /// First affected data row (for `gap`: the first row after the missing samples).
    pub start: usize,
    /// End (exclusive) of the affected rows (for `gap`: `start`, nothing is in the file).
    pub end: usize,
    /// For `gap`: how many samples are missing before row `start`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub missing: Option<usize>,
}

/// One trial of the index.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrialMeta {
    pub file: String,
    pub subject: String,
    pub trial: String,
    pub samples: usize,
    #[serde(default)]
    pub condition: BTreeMap<String, serde_json::Value>,
    pub segments: Vec<Segment>,
    /// Injected faults (optional key, written only when non-empty).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub faults: Vec<FaultSpec>,
    /// Unknown per-trial keys, kept and written back.
    #[serde(flatten)]
    pub extra: BTreeMap<String, serde_json::Value>,
}

impl TrialMeta {
    /// A trial with no file name yet (the writer fills `file` and `samples`).
    pub fn new(subject: impl Into<String>, trial: impl Into<String>) -> Self {
        TrialMeta {
            file: String::new(),
            subject: subject.into(),
            trial: trial.into(),
            samples: 0,
            condition: BTreeMap::new(),
            segments: Vec::new(),
            faults: Vec::new(),
            extra: BTreeMap::new(),
        }
    }

    /// The segment that holds sample `i`, if any.
    pub fn segment_at(&self, i: usize) -> Option<&Segment> {
        self.segments.iter().find(|s| s.start <= i && i < s.end)
    }
}

/// The dataset index (`index.json`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Index {
    pub format: String,
    pub format_version: u32,
    pub dataset_id: String,
    pub sample_rate_hz: f64,
    pub channels: Vec<ChannelSpec>,
    pub trials: Vec<TrialMeta>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub generator: Option<serde_json::Value>,
    /// Unknown top-level keys: kept and ignored.
    #[serde(flatten)]
    pub extra: BTreeMap<String, serde_json::Value>,
}

impl Index {
    /// The position of a channel by name.
    pub fn channel_index(&self, name: &str) -> Option<usize> {
        self.channels.iter().position(|c| c.name == name)
    }

    /// Checks everything the index alone can tell (`file` names the index file in errors).
    pub fn validate(&self, file: &Path) -> Result<(), DataError> {
        let bad = |msg: String| DataError::Index {
            file: file.to_path_buf(),
            msg,
        };
        self.check_header().map_err(bad)?;
        self.check_channels().map_err(bad)?;
        for (ti, t) in self.trials.iter().enumerate() {
            self.check_trial(ti, t).map_err(bad)?;
            validate_segments(&t.segments, t.samples).map_err(|msg| DataError::BadSegments {
                file: file.to_path_buf(),
                trial: ti,
                name: t.file.clone(),
                msg,
            })?;
        }
        Ok(())
    }

    /// The format, its version, the rate, a channel list at all.
    fn check_header(&self) -> Result<(), String> {
        if self.format != FORMAT {
            return Err(format!(
                "`format` is `{}`, expected `{FORMAT}`",
                self.format
            ));
        }
        if self.format_version != FORMAT_VERSION {
            return Err(format!(
                "`format_version` is {}, only {FORMAT_VERSION} is supported",
                self.format_version
            ));
        }
        if !(self.sample_rate_hz.is_finite() && self.sample_rate_hz > 0.0) {
            return Err(format!(
                "`sample_rate_hz` must be positive, got {}",
                self.sample_rate_hz
            ));
        }
        if self.channels.is_empty() {
            return Err("`channels` is empty".into());
        }
        Ok(())
    }

    /// Channel names (CSV-safe, not a label column, unique) and ranges (finite, min < max).
    fn check_channels(&self) -> Result<(), String> {
        let reserved: Vec<&str> = LABEL_COLUMNS
            .iter()
            .copied()
            .chain(std::iter::once(SEQ_COLUMN))
            .collect();
        for (i, c) in self.channels.iter().enumerate() {
            if c.name.is_empty() || c.name.contains([',', '"', '\n', '\r']) {
                return Err(format!("channel {i}: invalid name `{}`", c.name));
            }
            if reserved.contains(&c.name.as_str()) {
                return Err(format!(
                    "channel {i}: `{}` is a reserved label column name",
                    c.name
                ));
            }
            if self.channels[..i].iter().any(|d| d.name == c.name) {
                return Err(format!("duplicate channel `{}`", c.name));
            }
            if !(c.min.is_finite() && c.max.is_finite() && c.min < c.max) {
                return Err(format!(
                    "channel `{}`: range [{}, {}] is not a finite min < max",
                    c.name, c.min, c.max
                ));
            }
        }
        Ok(())
    }

    /// Trial `ti`'s file name (relative, inside the directory, unique) and condition values.
    fn check_trial(&self, ti: usize, t: &TrialMeta) -> Result<(), String> {
        if t.file.is_empty() {
            return Err(format!("trial {ti}: empty `file`"));
        }
        if Path::new(&t.file).is_absolute() || t.file.split(['/', '\\']).any(|p| p == "..") {
            return Err(format!(
                "trial {ti}: `file` must be relative to the dataset directory: `{}`",
                t.file
            ));
        }
        if self.trials[..ti].iter().any(|u| u.file == t.file) {
            return Err(format!("trial {ti}: duplicate file `{}`", t.file));
        }
        for (k, v) in &t.condition {
            if !(v.is_string() || v.is_number() || v.is_boolean()) {
                return Err(format!(
                    "trial {ti}: condition `{k}` must be a string, number or bool"
                ));
            }
        }
        Ok(())
    }
}

/// Parses and validates an index from JSON text (`file` is used in error messages).
pub fn parse_index(text: &str, file: &Path) -> Result<Index, DataError> {
    let index: Index = serde_json::from_str(text).map_err(|e| DataError::Json {
        file: file.to_path_buf(),
        line: e.line(),
        column: e.column(),
        msg: e.to_string(),
    })?;
    index.validate(file)?;
    Ok(index)
}

/// Segments must cover `[0, samples)` in order, without overlap or gap, each non-empty.
pub fn validate_segments(segments: &[Segment], samples: usize) -> Result<(), String> {
    if samples == 0 {
        if segments.is_empty() {
            return Ok(());
        }
        return Err("segments given for a trial with 0 samples".into());
    }
    if segments.is_empty() {
        return Err(format!("no segments, they must cover 0..{samples}"));
    }
    let mut at = 0usize;
    for (i, s) in segments.iter().enumerate() {
        if s.start >= s.end {
            return Err(format!(
                "segment {i} ({}): start {} is not before end {}",
                s.activity, s.start, s.end
            ));
        }
        if s.start < at {
            return Err(format!(
                "segment {i} ({}): starts at {} and overlaps the previous one, which ends at {at}",
                s.activity, s.start
            ));
        }
        if s.start > at {
            return Err(format!(
                "segment {i} ({}): starts at {}, leaving samples {at}..{} unlabelled",
                s.activity, s.start, s.start
            ));
        }
        if s.end > samples {
            return Err(format!(
                "segment {i} ({}): ends at {}, past the trial's {samples} samples",
                s.activity, s.end
            ));
        }
        if s.activity.is_empty() || s.activity.contains([',', '\n', '\r']) {
            return Err(format!("segment {i}: invalid activity `{}`", s.activity));
        }
        at = s.end;
    }
    if at != samples {
        return Err(format!(
            "segments end at {at}, leaving samples {at}..{samples} unlabelled"
        ));
    }
    Ok(())
}

/// Segments from per-sample labels: one per run of equal (activity, ood).
pub fn segments_from_labels(activity: &[String], ood: &[bool]) -> Vec<Segment> {
    let mut out: Vec<Segment> = Vec::new();
    for (i, (a, &o)) in activity.iter().zip(ood).enumerate() {
        match out.last_mut() {
            Some(s) if s.activity == *a && s.ood == o => s.end = i + 1,
            _ => out.push(Segment {
                start: i,
                end: i + 1,
                activity: a.clone(),
                ood: o,
            }),
        }
    }
    out
}

/// The 16 standard channels written by `exo-sim` (left leg first), with the units and valid
/// ranges of the README table: accel +-4 g (int16 at 8192 LSB/g), gyro +-1000 deg/s (int16 at
/// 32.75 LSB/(deg/s)), ankle angle -90..63 deg (device range), ankle velocity +-2000 deg/s.
pub fn exoboot_channels() -> Vec<ChannelSpec> {
    let mut out = Vec::with_capacity(16);
    for side in ["l", "r"] {
        for ax in ["x", "y", "z"] {
            out.push(ChannelSpec::new(
                format!("{side}_accel_{ax}"),
                "g",
                -4.0,
                4.0,
            ));
        }
        for ax in ["x", "y", "z"] {
            out.push(ChannelSpec::new(
                format!("{side}_gyro_{ax}"),
                "deg/s",
                -1000.0,
                1000.0,
            ));
        }
        out.push(ChannelSpec::new(
            format!("{side}_ankle_angle"),
            "deg",
            -90.0,
            63.0,
        ));
        out.push(ChannelSpec::new(
            format!("{side}_ankle_velocity"),
            "deg/s",
            -2000.0,
            2000.0,
        ));
    }
    out
}
