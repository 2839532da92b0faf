//! The exogate gate as a transport-free library.
//!
//! Everything between "samples arrive" and "decision leaves" lives here, so the server, the fleet
//! simulator and the evaluation tools share one implementation.
//!
//! # Layering
//!
//! The modules form layers; a module imports (`crate::…`) only from layers below its own, so the
//! module graph has no cycles. The test at the end of this file holds the code to this table.
//!
//! | layer | modules | may import |
//! |---|---|---|
//! | 0 | `median`, `lof`, `infer`, `stats`, `sync`, `evaluation` (offline metrics: AUROC, ECE, Brier, confusion) | nothing of the crate |
//! | 1 | `manifest`: the bundle's `manifest.json`, including the specs it carries ([`manifest::TcnSpec`], [`GateConfig`]) | layer 0 (it uses `median`) |
//! | 2 | `gate`, `window`, `score`, `tcn` | layers 0-1 |
//! | 3 | `bundle`: loading a bundle and verifying it (golden vectors, [`tcn::TcnModel::verify`]) | layers 0-2 |
//! | 4 | `pipeline` | layers 0-3 |
//! | 5 | `intake` | layers 0-4 |
//!
//! Errors are typed per module ([`manifest::ManifestError`], [`score::ScorerError`],
//! [`tcn::TcnSpecError`], [`tcn::TcnError`], [`bundle::TcnVerifyError`], [`BundleError`],
//! [`pipeline::InputMismatch`], [`lof::LofError`], [`infer::InferError`]); an error that wraps
//! another keeps it as its [`source`](std::error::Error::source) and repeats its message, so
//! `to_string()` alone says everything.

pub mod evaluation;
pub mod lof;
pub mod median;

pub mod bundle;
pub mod gate;
pub mod infer;
pub mod intake;
pub mod manifest;
pub mod pipeline;
pub mod score;
pub mod stats;
pub mod sync;
pub mod tcn;
pub mod window;

pub use bundle::{BundleError, GateModel};
pub use gate::{GateConfig, GateDecision, GateOverrides, Reason};
pub use pipeline::{ScoreFailure, Step, StreamGate};

#[cfg(test)]
mod layering {
    /// Each module, its layer (see the crate documentation) and its source.
    const MODULES: [(&str, usize, &str); 14] = [
        ("median", 0, include_str!("median.rs")),
        ("lof", 0, include_str!("lof.rs")),
        ("infer", 0, include_str!("infer.rs")),
        ("stats", 0, include_str!("stats.rs")),
        ("sync", 0, include_str!("sync.rs")),
        ("evaluation", 0, include_str!("evaluation.rs")),
        ("manifest", 1, include_str!("manifest.rs")),
        ("gate", 2, include_str!("gate.rs")),
        ("window", 2, include_str!("window.rs")),
        ("score", 2, include_str!("score.rs")),
        ("tcn", 2, include_str!("tcn.rs")),
        ("bundle", 3, include_str!("bundle.rs")),
        ("pipeline", 4, include_str!("pipeline.rs")),
        ("intake", 5, include_str!("intake.rs")),
    ];

    fn layer(module: &str) -> usize {
        MODULES
            .iter()
            .find(|(name, ..)| *name == module)
            .unwrap_or_else(|| panic!("module {module} is not in the layering table"))
            .1
    }

    /// Every `crate::<module>` path (code, tests and doc links) points to a lower layer.
    #[test]
    fn modules_import_only_from_lower_layers() {
        let mut checked = 0;
        for (module, own, source) in MODULES {
            for (at, _) in source.match_indices("crate::") {
                let rest = &source[at + "crate::".len()..];
                let end = rest
                    .find(|c: char| !(c.is_ascii_lowercase() || c == '_'))
                    .unwrap_or(rest.len());
                let target = &rest[..end];
                assert!(
                    layer(target) < own,
                    "{module} (layer {own}) refers to crate::{target} (layer {})",
                    layer(target)
                );
                checked += 1;
            }
        }
        assert!(checked > 20, "only {checked} crate:: paths found");
    }

    /// The table lists every module file.
    #[test]
    fn the_table_covers_every_module() {
        let lib = include_str!("lib.rs");
        for line in lib.lines() {
            if let Some(name) = line.strip_prefix("pub mod ") {
                layer(name.trim_end_matches(';'));
            }
        }
    }
}
