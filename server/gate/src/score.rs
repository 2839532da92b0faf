//! Scoring heads: raw uncertainty scores from network outputs. Higher = more out of distribution.

use std::sync::Arc;

use crate::infer::{InferError, Tensor};
use crate::lof::LofReference;
use crate::manifest::ScoreSpec;

/// Why a scoring head cannot be bound to its parameters.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ScorerError {
    #[error("the lof head needs its reference")]
    MissingLofReference,
    #[error(
        "lof reference has dim {dim} and k {k}, the manifest says {latent_dim} and {manifest_k}"
    )]
    LofMismatch {
        dim: usize,
        k: usize,
        latent_dim: usize,
        manifest_k: usize,
    },
}

/// A scoring head bound to its parameters (and, for LOF, its reference set).
#[derive(Debug, Clone)]
pub enum Scorer {
    EnsembleVariance {
        output: String,
        branches: usize,
        heads: usize,
    },
    Lof {
        output: String,
        reference: Arc<LofReference>,
    },
    OneMinusD {
        output: String,
    },
}

impl Scorer {
    pub fn new(spec: &ScoreSpec, lof: Option<Arc<LofReference>>) -> Result<Self, ScorerError> {
        Ok(match spec {
            ScoreSpec::EnsembleVariance {
                output,
                branches,
                heads,
            } => Self::EnsembleVariance {
                output: output.clone(),
                branches: *branches,
                heads: *heads,
            },
            ScoreSpec::Lof {
                output,
                latent_dim,
                k,
                ..
            } => {
                let reference = lof.ok_or(ScorerError::MissingLofReference)?;
                if reference.dim() != *latent_dim || reference.k() != *k {
                    return Err(ScorerError::LofMismatch {
                        dim: reference.dim(),
                        k: reference.k(),
                        latent_dim: *latent_dim,
                        manifest_k: *k,
                    });
                }
                Self::Lof {
                    output: output.clone(),
                    reference,
                }
            }
            ScoreSpec::OneMinusD { output } => Self::OneMinusD {
                output: output.clone(),
            },
        })
    }

    pub fn output(&self) -> &str {
        match self {
            Self::EnsembleVariance { output, .. }
            | Self::Lof { output, .. }
            | Self::OneMinusD { output } => output,
        }
    }

    fn per_item(&self) -> Vec<usize> {
        match self {
            Self::EnsembleVariance {
                branches, heads, ..
            } => vec![*branches, *heads],
            Self::Lof { reference, .. } => vec![reference.dim()],
            Self::OneMinusD { .. } => vec![1],
        }
    }

    /// Raw scores of a batch of `batch` windows from the network's outputs.
    pub fn scores(&self, outputs: &[Tensor], batch: usize) -> Result<Vec<f64>, InferError> {
        let name = self.output();
        let t = outputs
            .iter()
            .find(|t| t.name == name)
            .ok_or_else(|| InferError::MissingOutput(name.to_string()))?;
        let mut expected = vec![batch];
        expected.extend(self.per_item());
        if t.shape != expected || t.data.len() != expected.iter().product::<usize>() {
            return Err(InferError::Shape {
                name: name.to_string(),
                got: t.shape.clone(),
                expected,
            });
        }
        Ok(match self {
            Self::EnsembleVariance {
                branches, heads, ..
            } => t
                .data
                .chunks_exact(branches * heads)
                .map(|item| ensemble_variance(item, *branches, *heads))
                .collect(),
            Self::Lof { reference, .. } => {
                let xs: Vec<f64> = t.data.iter().map(|&v| f64::from(v)).collect();
                reference.score_batch(&xs)
            }
            Self::OneMinusD { .. } => t.data.iter().map(|&d| 1.0 - f64::from(d)).collect(),
        })
    }
}

/// Mean over heads of the population variance (ddof 0) across branches, in f64.
/// `item` is `[branches, heads]` row-major.
pub fn ensemble_variance(item: &[f32], branches: usize, heads: usize) -> f64 {
    let b = branches as f64;
    let mut total = 0.0;
    for h in 0..heads {
        let mean = (0..branches)
            .map(|i| f64::from(item[i * heads + h]))
            .sum::<f64>()
            / b;
        let var = (0..branches)
            .map(|i| {
                let d = f64::from(item[i * heads + h]) - mean;
                d * d
            })
            .sum::<f64>()
            / b;
        total += var;
    }
    total / heads as f64
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ensemble_variance_is_population_variance_averaged_over_heads() {
        // head 0: 1,2,3 -> var 2/3 ; head 1: 0,0,0 -> 0
        let item = [1.0, 0.0, 2.0, 0.0, 3.0, 0.0];
        let v = ensemble_variance(&item, 3, 2);
        assert!((v - (2.0 / 3.0) / 2.0).abs() < 1e-12, "{v}");
    }

    #[test]
    fn scores_check_the_output_shape() {
        let s = Scorer::OneMinusD { output: "d".into() };
        let bad = [Tensor {
            name: "d".into(),
            shape: vec![2, 2],
            data: vec![0.0; 4],
        }];
        assert!(matches!(s.scores(&bad, 2), Err(InferError::Shape { .. })));
        let good = [Tensor {
            name: "d".into(),
            shape: vec![2, 1],
            data: vec![0.25, 1.0],
        }];
        assert_eq!(s.scores(&good, 2).unwrap_or_default(), vec![0.75, 0.0]);
        let missing = [Tensor {
            name: "x".into(),
            shape: vec![2, 1],
            data: vec![0.0; 2],
        }];
        assert!(matches!(
            s.scores(&missing, 2),
            Err(InferError::MissingOutput(_))
        ));
    }

    #[test]
    fn a_lof_head_without_its_reference_or_with_another_is_refused() {
        let spec = ScoreSpec::Lof {
            output: "latent".into(),
            latent_dim: 2,
            k: 3,
            reference: "lof_reference.npy".into(),
            subsample: None,
        };
        assert_eq!(
            Scorer::new(&spec, None).err(),
            Some(ScorerError::MissingLofReference)
        );
        let points: Vec<f64> = (0..12).map(|i| f64::from(i) * 0.37 % 1.0).collect();
        let reference = Arc::new(LofReference::fit(points, 3, 2).unwrap_or_else(|e| panic!("{e}")));
        let e = Scorer::new(&spec, Some(reference)).expect_err("dim 3 / k 2");
        assert_eq!(
            e,
            ScorerError::LofMismatch {
                dim: 3,
                k: 2,
                latent_dim: 2,
                manifest_k: 3
            }
        );
        assert_eq!(
            e.to_string(),
            "lof reference has dim 3 and k 2, the manifest says 2 and 3"
        );
    }
}
