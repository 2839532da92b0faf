//! The crate's one error type, [`DataError`]: every failure of reading, validating or writing a
//! dataset, located by file, line and column where that applies.

use std::path::{Path, PathBuf};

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

/// Maps an I/O error on `file` to [`DataError::Io`].
pub(crate) fn io_err(file: &Path) -> impl FnOnce(std::io::Error) -> DataError + '_ {
    move |source| DataError::Io {
        file: file.to_path_buf(),
        source,
    }
}
