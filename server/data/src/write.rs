//! Writing a dataset: [`write_trial_csv`] formats one trial file (fixed decimals per unit, so
//! the output is byte-identical for the same values), [`DatasetWriter`] checks each trial, writes
//! its file (plain or gzip) and finally the index.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use crate::error::io_err;
use crate::{
    ChannelSpec, DataError, Dataset, FORMAT, FORMAT_VERSION, Index, LABEL_COLUMNS, Labels,
    SEQ_COLUMN, TrialMeta, segments_from_labels, validate_segments,
};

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

/// A channel value with `decimals` places; `NaN` for a missing value, and no "-0.0000": a value
/// that rounds to zero is written without sign.
fn push_value(line: &mut String, v: f32, decimals: usize) {
    use std::fmt::Write as _;
    if v.is_nan() {
        line.push_str("NaN");
        return;
    }
    let start = line.len();
    let _ = write!(line, "{:.decimals$}", v as f64);
    if line.as_bytes()[start] == b'-' && line[start + 1..].bytes().all(|b| b == b'0' || b == b'.') {
        line.remove(start);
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
            push_value(&mut line, data[r * nch + c], d);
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
        let rows = check_samples(data, labels, seq, self.index.channels.len()).map_err(werr)?;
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
        write_file(&path, &self.index.channels, data, labels, seq, gzip)?;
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

/// Checks a trial's samples before anything is written: whole rows of `nch` channels, no
/// infinite value, labels (one per row, valid activity names, phases in [0, 1)) and `seq` (one
/// per row, strictly increasing). Returns the row count.
fn check_samples(
    data: &[f32],
    labels: Option<&Labels>,
    seq: Option<&[u64]>,
    nch: usize,
) -> Result<usize, String> {
    if data.len().checked_rem(nch) != Some(0) {
        return Err(format!(
            "{} values is not a multiple of {nch} channels",
            data.len()
        ));
    }
    let rows = data.len() / nch;
    if data.iter().any(|v| v.is_infinite()) {
        return Err("infinite value in data".into());
    }
    if let Some(l) = labels {
        if l.activity.len() != rows
            || l.ood.len() != rows
            || l.l_phase.len() != rows
            || l.r_phase.len() != rows
        {
            return Err(format!("labels do not have {rows} entries"));
        }
        if let Some(a) = l
            .activity
            .iter()
            .find(|a| a.is_empty() || a.contains([',', '\n', '\r']))
        {
            return Err(format!("invalid activity label `{a}`"));
        }
        if l.l_phase
            .iter()
            .chain(&l.r_phase)
            .flatten()
            .any(|p| !(0.0..1.0).contains(p))
        {
            return Err("gait phase outside [0, 1)".into());
        }
    }
    if let Some(s) = seq {
        if s.len() != rows {
            return Err(format!("seq does not have {rows} entries"));
        }
        if s.windows(2).any(|w| w[1] <= w[0]) {
            return Err("seq must increase strictly".into());
        }
    }
    Ok(rows)
}

/// Writes one trial file at `path`, gzip-compressed (level 6, no timestamp: the bytes depend on
/// the data only) or plain.
fn write_file(
    path: &Path,
    channels: &[ChannelSpec],
    data: &[f32],
    labels: Option<&Labels>,
    seq: Option<&[u64]>,
    gzip: bool,
) -> Result<(), DataError> {
    let f = File::create(path).map_err(io_err(path))?;
    let buf = BufWriter::with_capacity(1 << 16, f);
    let res = if gzip {
        let mut enc = flate2::GzBuilder::new()
            .mtime(0)
            .write(buf, flate2::Compression::new(6));
        write_trial_csv(&mut enc, channels, data, labels, seq)
            .and_then(|_| enc.finish())
            .and_then(|mut b| b.flush())
    } else {
        let mut buf = buf;
        write_trial_csv(&mut buf, channels, data, labels, seq).and_then(|_| buf.flush())
    };
    res.map_err(io_err(path))
}
