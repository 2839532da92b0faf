//! exo-data: the exogate dataset format (see `README.md` of this crate for the contract).
//!
//! A dataset is a directory with an `index.json` and one CSV file per trial (optionally gzip
//! compressed). [`Dataset::open`] reads and validates the index, [`Dataset::load_trial`] reads one
//! trial file; [`DatasetWriter`] writes a dataset. Nothing here assumes 16 channels or 175 Hz: the
//! channel list and rate come from the index.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufRead, BufReader, BufWriter, Write};
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

/// The `format` value of every index.
pub const FORMAT: &str = "exogate-dataset";
/// The only supported `format_version`.
pub const FORMAT_VERSION: u32 = 1;
/// The per-sample label columns, in the order the writer puts them.
pub const LABEL_COLUMNS: [&str; 4] = ["activity", "ood", "l_phase", "r_phase"];
/// The optional sequence-number column (see README, "Gaps: the `seq` column").
pub const SEQ_COLUMN: &str = "seq";

/// Every error of this crate. Messages name the file and, where it applies, the line (1-based,
/// the header is line 1) and the column (1-based position and name).
#[derive(Debug, thiserror::Error)]
pub enum DataError {
    #[error("{file}: {source}")]
    Io {
        file: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{file}:{line}:{column}: invalid JSON: {msg}")]
    Json {
        file: PathBuf,
        line: usize,
        column: usize,
        msg: String,
    },
    #[error("{file}: invalid index: {msg}")]
    Index { file: PathBuf, msg: String },
    #[error("{file}: empty file, no header line")]
    Empty { file: PathBuf },
    #[error("{file}:1: missing column `{column}`")]
    MissingColumn { file: PathBuf, column: String },
    #[error("{file}:1:{col}: column `{column}` is not in the index (a channel outside the index)")]
    UnknownColumn {
        file: PathBuf,
        col: usize,
        column: String,
    },
    #[error("{file}:1:{col}: duplicate column `{column}`")]
    DuplicateColumn {
        file: PathBuf,
        col: usize,
        column: String,
    },
    #[error(
        "{file}:1:{col}: column `{found}` out of order: the index's channel order expects `{expected}` here"
    )]
    ColumnOrder {
        file: PathBuf,
        col: usize,
        found: String,
        expected: String,
    },
    #[error("{file}:{line}: ragged row: {found} fields, the header has {expected}")]
    RaggedRow {
        file: PathBuf,
        line: usize,
        expected: usize,
        found: usize,
    },
    #[error("{file}:{line}:{col} (`{column}`): non-numeric value `{value}`")]
    NonNumeric {
        file: PathBuf,
        line: usize,
        col: usize,
        column: String,
        value: String,
    },
    #[error("{file}:{line}:{col} (`{column}`): invalid value `{value}`: {reason}")]
    BadValue {
        file: PathBuf,
        line: usize,
        col: usize,
        column: String,
        value: String,
        reason: String,
    },
    #[error("{file}: {found} data rows, the index says {expected} samples")]
    RowCount {
        file: PathBuf,
        expected: usize,
        found: usize,
    },
    #[error("{file}: trial {trial} (`{name}`): bad segments: {msg}")]
    BadSegments {
        file: PathBuf,
        trial: usize,
        name: String,
        msg: String,
    },
    #[error("trial index {index} out of range: the dataset has {count} trials")]
    NoSuchTrial { index: usize, count: usize },
    #[error("{file}: cannot write: {msg}")]
    Write { file: PathBuf, msg: String },
}

fn io_err(file: &Path) -> impl FnOnce(std::io::Error) -> DataError + '_ {
    move |source| DataError::Io {
        file: file.to_path_buf(),
        source,
    }
}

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
        if self.format != FORMAT {
            return Err(bad(format!(
                "`format` is `{}`, expected `{FORMAT}`",
                self.format
            )));
        }
        if self.format_version != FORMAT_VERSION {
            return Err(bad(format!(
                "`format_version` is {}, only {FORMAT_VERSION} is supported",
                self.format_version
            )));
        }
        if !(self.sample_rate_hz.is_finite() && self.sample_rate_hz > 0.0) {
            return Err(bad(format!(
                "`sample_rate_hz` must be positive, got {}",
                self.sample_rate_hz
            )));
        }
        if self.channels.is_empty() {
            return Err(bad("`channels` is empty".into()));
        }
        let reserved: Vec<&str> = LABEL_COLUMNS
            .iter()
            .copied()
            .chain(std::iter::once(SEQ_COLUMN))
            .collect();
        for (i, c) in self.channels.iter().enumerate() {
            if c.name.is_empty() || c.name.contains([',', '"', '\n', '\r']) {
                return Err(bad(format!("channel {i}: invalid name `{}`", c.name)));
            }
            if reserved.contains(&c.name.as_str()) {
                return Err(bad(format!(
                    "channel {i}: `{}` is a reserved label column name",
                    c.name
                )));
            }
            if self.channels[..i].iter().any(|d| d.name == c.name) {
                return Err(bad(format!("duplicate channel `{}`", c.name)));
            }
            if !(c.min.is_finite() && c.max.is_finite() && c.min < c.max) {
                return Err(bad(format!(
                    "channel `{}`: range [{}, {}] is not a finite min < max",
                    c.name, c.min, c.max
                )));
            }
        }
        for (ti, t) in self.trials.iter().enumerate() {
            if t.file.is_empty() {
                return Err(bad(format!("trial {ti}: empty `file`")));
            }
            if Path::new(&t.file).is_absolute() || t.file.split(['/', '\\']).any(|p| p == "..") {
                return Err(bad(format!(
                    "trial {ti}: `file` must be relative to the dataset directory: `{}`",
                    t.file
                )));
            }
            if self.trials[..ti].iter().any(|u| u.file == t.file) {
                return Err(bad(format!("trial {ti}: duplicate file `{}`", t.file)));
            }
            for (k, v) in &t.condition {
                if !(v.is_string() || v.is_number() || v.is_boolean()) {
                    return Err(bad(format!(
                        "trial {ti}: condition `{k}` must be a string, number or bool"
                    )));
                }
            }
            validate_segments(&t.segments, t.samples).map_err(|msg| DataError::BadSegments {
                file: file.to_path_buf(),
                trial: ti,
                name: t.file.clone(),
                msg,
            })?;
        }
        Ok(())
    }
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

/// Per-sample labels of a trial (all vectors have one entry per sample).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Labels {
    pub activity: Vec<String>,
    pub ood: Vec<bool>,
    pub l_phase: Vec<Option<f32>>,
    pub r_phase: Vec<Option<f32>>,
}

impl Labels {
    pub fn with_capacity(n: usize) -> Self {
        Labels {
            activity: Vec::with_capacity(n),
            ood: Vec::with_capacity(n),
            l_phase: Vec::with_capacity(n),
            r_phase: Vec::with_capacity(n),
        }
    }
    pub fn len(&self) -> usize {
        self.activity.len()
    }
    pub fn is_empty(&self) -> bool {
        self.activity.is_empty()
    }
    pub fn push(&mut self, activity: &str, ood: bool, l: Option<f32>, r: Option<f32>) {
        self.activity.push(activity.to_string());
        self.ood.push(ood);
        self.l_phase.push(l);
        self.r_phase.push(r);
    }
}

/// One loaded trial.
#[derive(Debug, Clone, PartialEq)]
pub struct Trial {
    pub meta: TrialMeta,
    /// Number of channels (= the index's channel count).
    pub channels: usize,
    /// Row-major `[samples x channels]`.
    pub data: Vec<f32>,
    pub labels: Option<Labels>,
    /// The optional `seq` column: sample index in the recording (a jump means missing samples).
    pub seq: Option<Vec<u64>>,
}

impl Trial {
    pub fn samples(&self) -> usize {
        self.data.len().checked_div(self.channels).unwrap_or(0)
    }
    /// Row `i` (all channels of sample `i`).
    pub fn row(&self, i: usize) -> &[f32] {
        &self.data[i * self.channels..(i + 1) * self.channels]
    }
    /// One channel as a vector.
    pub fn column(&self, c: usize) -> Vec<f32> {
        self.data
            .iter()
            .skip(c)
            .step_by(self.channels.max(1))
            .copied()
            .collect()
    }
}

/// An opened dataset: its directory and validated index. Trials load on demand.
#[derive(Debug, Clone)]
pub struct Dataset {
    pub dir: PathBuf,
    pub index: Index,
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

impl Dataset {
    /// Reads and validates `DIR/index.json`.
    pub fn open(dir: impl AsRef<Path>) -> Result<Dataset, DataError> {
        let dir = dir.as_ref().to_path_buf();
        let file = dir.join("index.json");
        let text = std::fs::read_to_string(&file).map_err(io_err(&file))?;
        let index = parse_index(&text, &file)?;
        Ok(Dataset { dir, index })
    }

    pub fn len(&self) -> usize {
        self.index.trials.len()
    }
    pub fn is_empty(&self) -> bool {
        self.index.trials.is_empty()
    }

    /// The path of trial `i`'s file.
    pub fn trial_path(&self, i: usize) -> Option<PathBuf> {
        self.index.trials.get(i).map(|t| self.dir.join(&t.file))
    }

    /// Loads trial `i` (0-based position in the index).
    pub fn load_trial(&self, i: usize) -> Result<Trial, DataError> {
        let meta = self.index.trials.get(i).ok_or(DataError::NoSuchTrial {
            index: i,
            count: self.index.trials.len(),
        })?;
        let path = self.dir.join(&meta.file);
        let f = File::open(&path).map_err(io_err(&path))?;
        let mut reader = BufReader::with_capacity(1 << 16, f);
        let gz = {
            let head = reader.fill_buf().map_err(io_err(&path))?;
            head.len() >= 2 && head[0] == 0x1f && head[1] == 0x8b
        };
        let source: Box<dyn BufRead> = if gz {
            Box::new(BufReader::with_capacity(
                1 << 16,
                flate2::bufread::MultiGzDecoder::new(reader),
            ))
        } else {
            Box::new(reader)
        };
        read_trial_csv(source, &path, meta, &self.index.channels)
    }

    /// Loads every trial, in index order.
    pub fn load_all(&self) -> Result<Vec<Trial>, DataError> {
        (0..self.len()).map(|i| self.load_trial(i)).collect()
    }
}

fn parse_channel_value(s: &str) -> Option<f32> {
    if s.eq_ignore_ascii_case("nan") {
        return Some(f32::NAN);
    }
    // Rust's float parser also takes "inf"/"infinity"/"nan" spellings: only finite decimals pass.
    let first = s.as_bytes().first()?;
    if !(first.is_ascii_digit() || matches!(first, b'-' | b'+' | b'.')) {
        return None;
    }
    let v: f32 = s.parse().ok()?;
    v.is_finite().then_some(v)
}

/// Reads a trial CSV from any buffered source (`path` is used in errors). Checks the header
/// against the index's channels, every row's field count, numeric values, labels, and the row
/// count against `meta.samples`.
pub fn read_trial_csv(
    mut source: impl BufRead,
    path: &Path,
    meta: &TrialMeta,
    channels: &[ChannelSpec],
) -> Result<Trial, DataError> {
    let file = path.to_path_buf();
    let mut line = String::new();
    let n = source.read_line(&mut line).map_err(io_err(path))?;
    if n == 0 {
        return Err(DataError::Empty { file });
    }
    let header: Vec<String> = line
        .trim_start_matches('\u{feff}') // a UTF-8 byte-order mark from spreadsheet exports
        .trim_end_matches(['\n', '\r'])
        .split(',')
        .map(|s| s.trim().to_string())
        .collect();
    // Header: channels in index order, then optional label group, then optional seq.
    let nch = channels.len();
    let mut label_pos: [Option<usize>; 4] = [None; 4];
    let mut seq_pos: Option<usize> = None;
    let mut channel_cols: Vec<(usize, usize)> = Vec::with_capacity(nch);
    for (i, name) in header.iter().enumerate() {
        if header[..i].contains(name) {
            return Err(DataError::DuplicateColumn {
                file,
                col: i + 1,
                column: name.clone(),
            });
        }
        if let Some(k) = LABEL_COLUMNS.iter().position(|l| l == name) {
            label_pos[k] = Some(i);
        } else if name == SEQ_COLUMN {
            seq_pos = Some(i);
        } else if let Some(ci) = channels.iter().position(|c| &c.name == name) {
            channel_cols.push((i, ci));
        } else {
            return Err(DataError::UnknownColumn {
                file,
                col: i + 1,
                column: name.clone(),
            });
        }
    }
    for c in channels {
        if !header.contains(&c.name) {
            return Err(DataError::MissingColumn {
                file,
                column: c.name.clone(),
            });
        }
    }
    // All channels present: they must be the first columns, in the index's order.
    for (i, ci) in channel_cols {
        if i != ci {
            return Err(DataError::ColumnOrder {
                file,
                col: i + 1,
                found: header[i].clone(),
                expected: channels
                    .get(i)
                    .map(|c| c.name.clone())
                    .unwrap_or_else(|| "a label column".into()),
            });
        }
    }
    let has_labels = label_pos.iter().any(Option::is_some);
    if has_labels {
        for (k, p) in label_pos.iter().enumerate() {
            if p.is_none() {
                return Err(DataError::MissingColumn {
                    file,
                    column: LABEL_COLUMNS[k].to_string(),
                });
            }
        }
    }
    // Label and seq columns come after the channels (channel positions are checked above).
    let ncols = header.len();
    let mut data = Vec::with_capacity(meta.samples * nch);
    let mut labels = has_labels.then(|| Labels::with_capacity(meta.samples));
    let mut seq = seq_pos.map(|_| Vec::with_capacity(meta.samples));
    let mut rows = 0usize;
    let mut lineno = 1usize;
    loop {
        line.clear();
        let n = source.read_line(&mut line).map_err(io_err(path))?;
        if n == 0 {
            break;
        }
        lineno += 1;
        let text = line.trim_end_matches(['\n', '\r']);
        if text.is_empty() {
            // A blank last line is tolerated; a blank line in the middle is ragged.
            let mut rest = String::new();
            source.read_to_string(&mut rest).map_err(io_err(path))?;
            if rest.trim().is_empty() {
                break;
            }
            return Err(DataError::RaggedRow {
                file,
                line: lineno,
                expected: ncols,
                found: 0,
            });
        }
        let fields: Vec<&str> = text.split(',').collect();
        if fields.len() != ncols {
            return Err(DataError::RaggedRow {
                file,
                line: lineno,
                expected: ncols,
                found: fields.len(),
            });
        }
        for (c, f) in fields[..nch].iter().enumerate() {
            match parse_channel_value(f.trim()) {
                Some(v) => data.push(v),
                None => {
                    return Err(DataError::NonNumeric {
                        file,
                        line: lineno,
                        col: c + 1,
                        column: header[c].clone(),
                        value: f.to_string(),
                    });
                }
            }
        }
        if let Some(lab) = labels.as_mut() {
            let bad = |k: usize, reason: &str| {
                let p = label_pos[k].unwrap_or(0);
                DataError::BadValue {
                    file: file.clone(),
                    line: lineno,
                    col: p + 1,
                    column: header[p].clone(),
                    value: fields[p].to_string(),
                    reason: reason.to_string(),
                }
            };
            let act = fields[label_pos[0].unwrap_or(0)].trim();
            if act.is_empty() {
                return Err(bad(0, "empty activity"));
            }
            let ood = match fields[label_pos[1].unwrap_or(0)].trim() {
                "0" => false,
                "1" => true,
                _ => return Err(bad(1, "ood must be 0 or 1")),
            };
            let mut phase = [None, None];
            for (j, k) in [2usize, 3].into_iter().enumerate() {
                let p = label_pos[k].unwrap_or(0);
                let s = fields[p].trim();
                if s.is_empty() {
                    continue;
                }
                match s.parse::<f32>() {
                    Ok(v)
                        if v.is_finite() && s.as_bytes()[0] != b'i' && s.as_bytes()[0] != b'I' =>
                    {
                        if !(0.0..1.0).contains(&v) {
                            return Err(bad(k, "gait phase must be in [0, 1)"));
                        }
                        phase[j] = Some(v);
                    }
                    _ => {
                        return Err(DataError::NonNumeric {
                            file,
                            line: lineno,
                            col: p + 1,
                            column: header[p].clone(),
                            value: s.to_string(),
                        });
                    }
                }
            }
            lab.activity.push(act.to_string());
            lab.ood.push(ood);
            lab.l_phase.push(phase[0]);
            lab.r_phase.push(phase[1]);
        }
        if let (Some(sq), Some(p)) = (seq.as_mut(), seq_pos) {
            let s = fields[p].trim();
            let v: u64 = s.parse().map_err(|_| DataError::NonNumeric {
                file: file.clone(),
                line: lineno,
                col: p + 1,
                column: SEQ_COLUMN.to_string(),
                value: s.to_string(),
            })?;
            if let Some(&last) = sq.last()
                && v <= last
            {
                return Err(DataError::BadValue {
                    file,
                    line: lineno,
                    col: p + 1,
                    column: SEQ_COLUMN.to_string(),
                    value: s.to_string(),
                    reason: format!("seq must increase strictly (previous {last})"),
                });
            }
            sq.push(v);
        }
        rows += 1;
    }
    if rows != meta.samples {
        return Err(DataError::RowCount {
            file,
            expected: meta.samples,
            found: rows,
        });
    }
    Ok(Trial {
        meta: meta.clone(),
        channels: nch,
        data,
        labels,
        seq,
    })
}

/// Decimal places the writer uses for a unit. Fixed so that output is byte-identical:
/// `g` 5 (the device LSB is 1/8192 g = 1.2e-4 g), `deg/s` 4 (LSB 1/32.75 = 0.031 deg/s; 4 places
/// also keep `ankle_velocity` = difference of 4-place angles x 175 exact), `deg` 4, anything else 6.
pub fn decimals_for_unit(unit: &str) -> usize {
    match unit {
        "g" => 5,
        "deg/s" | "deg" => 4,
        _ => 6,
    }
}

/// Gait phase is written with 4 decimals, truncated (never rounded up to 1.0).
fn fmt_phase(out: &mut String, p: Option<f32>) {
    use std::fmt::Write as _;
    if let Some(p) = p {
        let v = ((p as f64) * 10000.0).floor().clamp(0.0, 9999.0) / 10000.0;
        let _ = write!(out, "{v:.4}");
    }
}

/// Writes one trial CSV (header, rows) to `w`.
pub fn write_trial_csv(
    w: &mut impl Write,
    channels: &[ChannelSpec],
    data: &[f32],
    labels: Option<&Labels>,
    seq: Option<&[u64]>,
) -> std::io::Result<()> {
    use std::fmt::Write as _;
    let nch = channels.len();
    let mut head: Vec<&str> = channels.iter().map(|c| c.name.as_str()).collect();
    if labels.is_some() {
        head.extend(LABEL_COLUMNS);
    }
    if seq.is_some() {
        head.push(SEQ_COLUMN);
    }
    writeln!(w, "{}", head.join(","))?;
    let dec: Vec<usize> = channels
        .iter()
        .map(|c| decimals_for_unit(&c.unit))
        .collect();
    let rows = data.len() / nch.max(1);
    let mut line = String::with_capacity(256);
    for r in 0..rows {
        line.clear();
        for (c, &d) in dec.iter().enumerate() {
            if c > 0 {
                line.push(',');
            }
            let v = data[r * nch + c];
            if v.is_nan() {
                line.push_str("NaN");
            } else {
                let start = line.len();
                let _ = write!(line, "{:.d$}", v as f64);
                // No "-0.0000": a value that rounds to zero is written without sign.
                if line.as_bytes()[start] == b'-'
                    && line[start + 1..].bytes().all(|b| b == b'0' || b == b'.')
                {
                    line.remove(start);
                }
            }
        }
        if let Some(l) = labels {
            line.push(',');
            line.push_str(&l.activity[r]);
            line.push_str(if l.ood[r] { ",1," } else { ",0," });
            fmt_phase(&mut line, l.l_phase[r]);
            line.push(',');
            fmt_phase(&mut line, l.r_phase[r]);
        }
        if let Some(s) = seq {
            let _ = write!(line, ",{}", s[r]);
        }
        line.push('\n');
        w.write_all(line.as_bytes())?;
    }
    Ok(())
}

/// Writes a dataset: trial files as they come, `index.json` on [`DatasetWriter::finish`].
#[derive(Debug)]
pub struct DatasetWriter {
    dir: PathBuf,
    index: Index,
}

impl DatasetWriter {
    /// Creates `dir` (and parents) and starts an empty index.
    pub fn create(
        dir: impl AsRef<Path>,
        dataset_id: impl Into<String>,
        sample_rate_hz: f64,
        channels: Vec<ChannelSpec>,
    ) -> Result<DatasetWriter, DataError> {
        let dir = dir.as_ref().to_path_buf();
        std::fs::create_dir_all(&dir).map_err(io_err(&dir))?;
        let index = Index {
            format: FORMAT.to_string(),
            format_version: FORMAT_VERSION,
            dataset_id: dataset_id.into(),
            sample_rate_hz,
            channels,
            trials: Vec::new(),
            generator: None,
            extra: BTreeMap::new(),
        };
        // Validate the header part now (no trials yet).
        index.validate(&dir.join("index.json"))?;
        Ok(DatasetWriter { dir, index })
    }

    /// Provenance written as the index's `generator`.
    pub fn set_generator(&mut self, generator: serde_json::Value) {
        self.index.generator = Some(generator);
    }

    pub fn index(&self) -> &Index {
        &self.index
    }

    /// Writes one trial without a `seq` column. See [`DatasetWriter::write_trial_seq`].
    pub fn write_trial(
        &mut self,
        meta: TrialMeta,
        data: &[f32],
        labels: Option<&Labels>,
        gzip: bool,
    ) -> Result<(), DataError> {
        self.write_trial_seq(meta, data, labels, None, gzip)
    }

    /// Writes one trial file and records it in the index. `meta.samples` is set from `data`;
    /// an empty `meta.file` becomes `{subject}_{trial}.csv` (`.csv.gz` with `gzip`). When
    /// `meta.segments` is empty and labels are given, segments are derived from the per-sample
    /// (activity, ood) runs. Only NaN may be non-finite in `data`.
    pub fn write_trial_seq(
        &mut self,
        mut meta: TrialMeta,
        data: &[f32],
        labels: Option<&Labels>,
        seq: Option<&[u64]>,
        gzip: bool,
    ) -> Result<(), DataError> {
        let nch = self.index.channels.len();
        if meta.file.is_empty() {
            meta.file = format!(
                "{}_{}.csv{}",
                meta.subject,
                meta.trial,
                if gzip { ".gz" } else { "" }
            );
        }
        let path = self.dir.join(&meta.file);
        let werr = |msg: String| DataError::Write {
            file: path.clone(),
            msg,
        };
        if data.len().checked_rem(nch) != Some(0) {
            return Err(werr(format!(
                "{} values is not a multiple of {nch} channels",
                data.len()
            )));
        }
        let rows = data.len() / nch;
        if data.iter().any(|v| v.is_infinite()) {
            return Err(werr("infinite value in data".into()));
        }
        if let Some(l) = labels {
            if l.activity.len() != rows
                || l.ood.len() != rows
                || l.l_phase.len() != rows
                || l.r_phase.len() != rows
            {
                return Err(werr(format!("labels do not have {rows} entries")));
            }
            if let Some(a) = l
                .activity
                .iter()
                .find(|a| a.is_empty() || a.contains([',', '\n', '\r']))
            {
                return Err(werr(format!("invalid activity label `{a}`")));
            }
            if l.l_phase
                .iter()
                .chain(&l.r_phase)
                .flatten()
                .any(|p| !(0.0..1.0).contains(p))
            {
                return Err(werr("gait phase outside [0, 1)".into()));
            }
        }
        if let Some(s) = seq {
            if s.len() != rows {
                return Err(werr(format!("seq does not have {rows} entries")));
            }
            if s.windows(2).any(|w| w[1] <= w[0]) {
                return Err(werr("seq must increase strictly".into()));
            }
        }
        meta.samples = rows;
        if meta.segments.is_empty()
            && let Some(l) = labels
        {
            meta.segments = segments_from_labels(&l.activity, &l.ood);
        }
        validate_segments(&meta.segments, rows).map_err(werr)?;
        if self.index.trials.iter().any(|t| t.file == meta.file) {
            return Err(werr(
                "a trial with this file name was already written".into(),
            ));
        }
        let f = File::create(&path).map_err(io_err(&path))?;
        let buf = BufWriter::with_capacity(1 << 16, f);
        let res = if gzip {
            let mut enc = flate2::GzBuilder::new()
                .mtime(0)
                .write(buf, flate2::Compression::new(6));
            write_trial_csv(&mut enc, &self.index.channels, data, labels, seq)
                .and_then(|_| enc.finish())
                .and_then(|mut b| b.flush())
        } else {
            let mut buf = buf;
            write_trial_csv(&mut buf, &self.index.channels, data, labels, seq)
                .and_then(|_| buf.flush())
        };
        res.map_err(io_err(&path))?;
        self.index.trials.push(meta);
        Ok(())
    }

    /// Writes `index.json` (pretty JSON, keys in a fixed order) and returns the opened dataset.
    pub fn finish(self) -> Result<Dataset, DataError> {
        let file = self.dir.join("index.json");
        self.index.validate(&file)?;
        let mut text = serde_json::to_string_pretty(&self.index).map_err(|e| DataError::Write {
            file: file.clone(),
            msg: e.to_string(),
        })?;
        text.push('\n');
        std::fs::write(&file, text).map_err(io_err(&file))?;
        Ok(Dataset {
            dir: self.dir,
            index: self.index,
        })
    }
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
