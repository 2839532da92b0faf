//! Reading a dataset: [`Dataset::open`] reads and validates the index, [`Dataset::load_trial`]
//! opens a trial file (plain or gzip, told apart by its magic bytes) and [`read_trial_csv`]
//! parses it in named steps: the header line (`read_header`), the mapping of its columns onto
//! the index (`map_columns`), the rows (`read_rows`, each by `Columns::parse_row`: channel
//! values, labels, `seq`), and the row count against the index.

use std::fs::File;
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};

use crate::error::io_err;
use crate::{
    ChannelSpec, DataError, Index, LABEL_COLUMNS, Labels, SEQ_COLUMN, Trial, TrialMeta, parse_index,
};

/// An opened dataset: its directory and validated index. Trials load on demand.
#[derive(Debug, Clone)]
pub struct Dataset {
    pub dir: PathBuf,
    pub index: Index,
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

/// A channel value: a finite decimal, or `NaN` (any case) for a missing value.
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
    let header = read_header(&mut source, path)?;
    let cols = map_columns(header, channels, path)?;
    let mut rows = Rows {
        data: Vec::with_capacity(meta.samples * cols.nch),
        labels: cols.labels.map(|_| Labels::with_capacity(meta.samples)),
        seq: cols.seq.map(|_| Vec::with_capacity(meta.samples)),
        count: 0,
    };
    read_rows(&mut source, path, &cols, &mut rows)?;
    if rows.count != meta.samples {
        return Err(DataError::RowCount {
            file: path.to_path_buf(),
            expected: meta.samples,
            found: rows.count,
        });
    }
    Ok(Trial {
        meta: meta.clone(),
        channels: cols.nch,
        data: rows.data,
        labels: rows.labels,
        seq: rows.seq,
    })
}

/// Step 1: the header line, split into trimmed column names (a UTF-8 byte-order mark from
/// spreadsheet exports is dropped). An empty file has no header.
fn read_header(source: &mut impl BufRead, path: &Path) -> Result<Vec<String>, DataError> {
    let mut line = String::new();
    let n = source.read_line(&mut line).map_err(io_err(path))?;
    if n == 0 {
        return Err(DataError::Empty {
            file: path.to_path_buf(),
        });
    }
    Ok(line
        .trim_start_matches('\u{feff}')
        .trim_end_matches(['\n', '\r'])
        .split(',')
        .map(|s| s.trim().to_string())
        .collect())
}

/// Where the header puts each group of columns: the channels first, in the index's order, then
/// optionally the four label columns, then optionally `seq`.
#[derive(Debug)]
struct Columns {
    header: Vec<String>,
    /// The index's channel count: the first `nch` columns.
    nch: usize,
    /// Positions of `activity`, `ood`, `l_phase`, `r_phase` (all four or none).
    labels: Option<[usize; 4]>,
    seq: Option<usize>,
}

/// Step 2: maps the header onto the index. Every column is a channel, a label column or `seq`,
/// and appears once; every channel is there, first and in the index's order; the label columns
/// come all four or none.
fn map_columns(
    header: Vec<String>,
    channels: &[ChannelSpec],
    path: &Path,
) -> Result<Columns, DataError> {
    let mut label_pos: [Option<usize>; 4] = [None; 4];
    let mut seq = None;
    // (column position, channel index) of every channel column.
    let mut channel_cols: Vec<(usize, usize)> = Vec::with_capacity(channels.len());
    for (i, name) in header.iter().enumerate() {
        if header[..i].contains(name) {
            return Err(DataError::DuplicateColumn {
                file: path.to_path_buf(),
                col: i + 1,
                column: name.clone(),
            });
        }
        if let Some(k) = LABEL_COLUMNS.iter().position(|l| l == name) {
            label_pos[k] = Some(i);
        } else if name == SEQ_COLUMN {
            seq = Some(i);
        } else if let Some(ci) = channels.iter().position(|c| &c.name == name) {
            channel_cols.push((i, ci));
        } else {
            return Err(DataError::UnknownColumn {
                file: path.to_path_buf(),
                col: i + 1,
                column: name.clone(),
            });
        }
    }
    check_channel_columns(&header, &channel_cols, channels, path)?;
    let labels = label_columns(label_pos, path)?;
    Ok(Columns {
        header,
        nch: channels.len(),
        labels,
        seq,
    })
}

/// Every channel of the index has a column, and the channel columns come first, in the index's
/// order (so the label and `seq` columns come after them).
fn check_channel_columns(
    header: &[String],
    channel_cols: &[(usize, usize)],
    channels: &[ChannelSpec],
    path: &Path,
) -> Result<(), DataError> {
    if let Some(c) = channels.iter().find(|c| !header.contains(&c.name)) {
        return Err(DataError::MissingColumn {
            file: path.to_path_buf(),
            column: c.name.clone(),
        });
    }
    if let Some(&(i, _)) = channel_cols.iter().find(|&&(i, ci)| i != ci) {
        return Err(DataError::ColumnOrder {
            file: path.to_path_buf(),
            col: i + 1,
            found: header[i].clone(),
            expected: channels
                .get(i)
                .map(|c| c.name.clone())
                .unwrap_or_else(|| "a label column".into()),
        });
    }
    Ok(())
}

/// The positions of the four label columns: none of them (an unlabelled trial), or all four.
fn label_columns(pos: [Option<usize>; 4], path: &Path) -> Result<Option<[usize; 4]>, DataError> {
    if pos.iter().all(Option::is_none) {
        return Ok(None);
    }
    let mut out = [0; 4];
    for (k, p) in pos.iter().enumerate() {
        out[k] = p.ok_or_else(|| DataError::MissingColumn {
            file: path.to_path_buf(),
            column: LABEL_COLUMNS[k].to_string(),
        })?;
    }
    Ok(Some(out))
}

/// What the data rows fill in.
#[derive(Debug)]
struct Rows {
    /// Row-major channel values.
    data: Vec<f32>,
    labels: Option<Labels>,
    seq: Option<Vec<u64>>,
    count: usize,
}

/// Step 3: every data row to the end of the file. A blank last line is tolerated; a blank line
/// with rows after it is a ragged row.
fn read_rows(
    source: &mut impl BufRead,
    path: &Path,
    cols: &Columns,
    rows: &mut Rows,
) -> Result<(), DataError> {
    let mut line = String::new();
    let mut lineno = 1usize;
    loop {
        line.clear();
        if source.read_line(&mut line).map_err(io_err(path))? == 0 {
            return Ok(());
        }
        lineno += 1;
        let text = line.trim_end_matches(['\n', '\r']);
        if text.is_empty() {
            let mut rest = String::new();
            source.read_to_string(&mut rest).map_err(io_err(path))?;
            if rest.trim().is_empty() {
                return Ok(());
            }
            return Err(DataError::RaggedRow {
                file: path.to_path_buf(),
                line: lineno,
                expected: cols.header.len(),
                found: 0,
            });
        }
        let at = Loc {
            file: path,
            line: lineno,
        };
        cols.parse_row(text, at, rows)?;
        rows.count += 1;
    }
}

/// A data line of the file, for error messages.
#[derive(Debug, Clone, Copy)]
struct Loc<'a> {
    file: &'a Path,
    line: usize,
}

impl Loc<'_> {
    /// `value` in the column at position `p` (0-based) is not a number.
    fn non_numeric(self, p: usize, column: &str, value: &str) -> DataError {
        DataError::NonNumeric {
            file: self.file.to_path_buf(),
            line: self.line,
            col: p + 1,
            column: column.to_string(),
            value: value.to_string(),
        }
    }

    /// `value` in the column at position `p` (0-based) is not allowed there.
    fn bad_value(self, p: usize, column: &str, value: &str, reason: String) -> DataError {
        DataError::BadValue {
            file: self.file.to_path_buf(),
            line: self.line,
            col: p + 1,
            column: column.to_string(),
            value: value.to_string(),
            reason,
        }
    }
}

impl Columns {
    /// Step 4: one data row (`text`, without its line end): as many fields as the header, then
    /// the channel values, the labels, `seq`.
    fn parse_row(&self, text: &str, at: Loc<'_>, rows: &mut Rows) -> Result<(), DataError> {
        let fields: Vec<&str> = text.split(',').collect();
        if fields.len() != self.header.len() {
            return Err(DataError::RaggedRow {
                file: at.file.to_path_buf(),
                line: at.line,
                expected: self.header.len(),
                found: fields.len(),
            });
        }
        for (c, f) in fields[..self.nch].iter().enumerate() {
            let v = parse_channel_value(f.trim())
                .ok_or_else(|| at.non_numeric(c, &self.header[c], f))?;
            rows.data.push(v);
        }
        if let (Some(labels), Some(pos)) = (rows.labels.as_mut(), self.labels) {
            self.parse_labels(&fields, pos, at, labels)?;
        }
        if let (Some(seq), Some(p)) = (rows.seq.as_mut(), self.seq) {
            parse_seq(fields[p], p, at, seq)?;
        }
        Ok(())
    }

    /// The label fields: a non-empty activity, `ood` 0 or 1, each gait phase empty (not
    /// labelled) or a finite decimal in [0, 1).
    fn parse_labels(
        &self,
        fields: &[&str],
        pos: [usize; 4],
        at: Loc<'_>,
        labels: &mut Labels,
    ) -> Result<(), DataError> {
        let bad = |k: usize, reason: &str| {
            let p = pos[k];
            at.bad_value(p, &self.header[p], fields[p], reason.to_string())
        };
        let activity = fields[pos[0]].trim();
        if activity.is_empty() {
            return Err(bad(0, "empty activity"));
        }
        let ood = match fields[pos[1]].trim() {
            "0" => false,
            "1" => true,
            _ => return Err(bad(1, "ood must be 0 or 1")),
        };
        let mut phase = [None, None];
        for (j, k) in [2usize, 3].into_iter().enumerate() {
            phase[j] = self.parse_phase(fields, pos[k], at)?;
        }
        labels.push(activity, ood, phase[0], phase[1]);
        Ok(())
    }

    /// The gait phase in the column at position `p`: `None` when empty.
    fn parse_phase(
        &self,
        fields: &[&str],
        p: usize,
        at: Loc<'_>,
    ) -> Result<Option<f32>, DataError> {
        let s = fields[p].trim();
        if s.is_empty() {
            return Ok(None);
        }
        match s.parse::<f32>() {
            Ok(v) if v.is_finite() && s.as_bytes()[0] != b'i' && s.as_bytes()[0] != b'I' => {
                if !(0.0..1.0).contains(&v) {
                    let reason = "gait phase must be in [0, 1)".to_string();
                    return Err(at.bad_value(p, &self.header[p], fields[p], reason));
                }
                Ok(Some(v))
            }
            _ => Err(at.non_numeric(p, &self.header[p], s)),
        }
    }
}

/// The `seq` field (at position `p`): an integer above the previous row's.
fn parse_seq(field: &str, p: usize, at: Loc<'_>, seq: &mut Vec<u64>) -> Result<(), DataError> {
    let s = field.trim();
    let v: u64 = s.parse().map_err(|_| at.non_numeric(p, SEQ_COLUMN, s))?;
    if let Some(&last) = seq.last()
        && v <= last
    {
        let reason = format!("seq must increase strictly (previous {last})");
        return Err(at.bad_value(p, SEQ_COLUMN, s, reason));
    }
    seq.push(v);
    Ok(())
}
