//! exo-data: the exogate dataset format (see `README.md` of this crate for the contract).
//!
//! A dataset is a directory with an `index.json` and one CSV file per trial (optionally gzip
//! compressed). [`Dataset::open`] reads and validates the index, [`Dataset::load_trial`] reads one
//! trial file; [`DatasetWriter`] writes a dataset. Nothing here assumes 16 channels or 175 Hz: the
//! channel list and rate come from the index.
//!
//! The crate is laid out by role; everything public is re-exported here, so every item is
//! `exo_data::Item`:
//!
//! - `index`: the index (`index.json`): [`Index`], [`ChannelSpec`], [`TrialMeta`],
//!   [`Segment`], [`FaultSpec`], the format constants ([`FORMAT`], [`LABEL_COLUMNS`], ...), the
//!   checks the index alone allows ([`Index::validate`], [`validate_segments`]),
//!   [`parse_index`], [`segments_from_labels`] and the standard [`exoboot_channels`].
//! - `trial`: a trial in memory: [`Trial`] (samples) and [`Labels`] (per-sample labels).
//! - `read`: [`Dataset`] (open, load trials) and [`read_trial_csv`], which parses a trial file
//!   in named steps (header, column mapping, rows, row count).
//! - `write`: [`DatasetWriter`], [`write_trial_csv`] and the writer's fixed number formats
//!   ([`decimals_for_unit`]).
//! - `error`: [`DataError`], every failure, located by file, line and column.

mod error;
mod index;
mod read;
mod trial;
mod write;

pub use error::DataError;
pub use index::{
    ChannelSpec, FORMAT, FORMAT_VERSION, FaultSpec, Index, LABEL_COLUMNS, SEQ_COLUMN, Segment,
    TrialMeta, exoboot_channels, parse_index, segments_from_labels, validate_segments,
};
pub use read::{Dataset, read_trial_csv};
pub use trial::{Labels, Trial};
pub use write::{DatasetWriter, decimals_for_unit, write_trial_csv};
