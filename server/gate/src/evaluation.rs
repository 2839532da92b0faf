//! Offline metrics (METHOD.md, "Evaluation"). OOD is the positive class: `label == true` means OOD,
//! `pred == true` means the gate said OOD (disengage), `p` is p(OOD).
//!
//! Each function follows a reference implementation, checked against it in
//! `tests/numerics.rs` on fixtures written by `tests/fixtures/make_fixtures.py`:
//!
//! - accuracy, precision, recall, F1: scikit-learn's `accuracy_score`, `precision_score`,
//!   `recall_score`, `f1_score` with `pos_label=True, zero_division=0`: a ratio whose denominator
//!   is 0 is **0** (precision with no predicted positive, recall with no positive label, F1 with
//!   neither). Accuracy of an empty input is NaN.
//! - J (Youden): `recall + specificity - 1` (specificity = recall of the negative class). J is
//!   **NaN** when either class is missing from `label` (it says nothing there; [`mean_std`] then
//!   leaves that subject out), the convention of the training pipeline's `binary_metrics`
//!   (models/exogate_train/scoring.py). Note that the pipeline also gives NaN for an undefined
//!   recall, where this module (and sklearn with `zero_division=0`) gives 0.
//! - AUROC: scikit-learn's `roc_auc_score` (tied scores count one half, as the trapezoidal ROC
//!   does), computed from average ranks (Mann-Whitney U). NaN when a class is missing (sklearn
//!   raises there) or a score is NaN (sklearn rejects non-finite scores; infinite ones are ranked
//!   here like any other value).
//! - ECE: torchmetrics' `BinaryCalibrationError(n_bins, norm="l1")`, see [`ece`].
//! - Brier: scikit-learn's `brier_score_loss`: `mean((y - p)^2)`; NaN for an empty input.
//! - [`mean_std`]: numpy's `nanmean` / `nanstd` (ddof 0), for "mean +- std across subjects".

use serde::Serialize;

/// Confusion counts with OOD as the positive class.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize)]
pub struct Confusion {
    /// Predicted OOD, labelled OOD.
    pub tp: u64,
    /// Predicted OOD, labelled ID.
    pub fp: u64,
    /// Predicted ID, labelled ID.
    pub tn: u64,
    /// Predicted ID, labelled OOD.
    pub fn_: u64,
}

impl Confusion {
    /// Number of samples.
    pub fn n(&self) -> u64 {
        self.tp + self.fp + self.tn + self.fn_
    }

    /// `(tp + tn) / n`; NaN when `n == 0`.
    pub fn accuracy(&self) -> f64 {
        (self.tp + self.tn) as f64 / self.n() as f64
    }

    /// `tp / (tp + fp)`; 0 when nothing was predicted OOD.
    pub fn precision(&self) -> f64 {
        ratio0(self.tp, self.tp + self.fp)
    }

    /// `tp / (tp + fn)` (sensitivity); 0 when nothing is labelled OOD.
    pub fn recall(&self) -> f64 {
        ratio0(self.tp, self.tp + self.fn_)
    }

    /// `tn / (tn + fp)`; 0 when nothing is labelled ID.
    pub fn specificity(&self) -> f64 {
        ratio0(self.tn, self.tn + self.fp)
    }

    /// `2 tp / (2 tp + fp + fn)` (= harmonic mean of precision and recall, as sklearn computes it);
    /// 0 when `tp + fp + fn == 0`.
    pub fn f1(&self) -> f64 {
        ratio0(2 * self.tp, 2 * self.tp + self.fp + self.fn_)
    }

    /// Youden's J: `recall + specificity - 1`; NaN when nothing is labelled OOD or nothing is
    /// labelled ID (recall or specificity undefined).
    pub fn j(&self) -> f64 {
        if self.tp + self.fn_ == 0 || self.tn + self.fp == 0 {
            return f64::NAN;
        }
        self.recall() + self.specificity() - 1.0
    }
}

fn ratio0(num: u64, den: u64) -> f64 {
    if den == 0 {
        0.0
    } else {
        num as f64 / den as f64
    }
}

/// All metrics of one evaluation (one subject, one model).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct BinaryMetrics {
    pub accuracy: f64,
    pub precision: f64,
    pub recall: f64,
    pub f1: f64,
    /// Youden's J = recall + specificity - 1 (NaN when a class is missing).
    pub j: f64,
    pub auroc: f64,
    /// 15-bin ECE, torchmetrics convention.
    pub ece: f64,
    pub brier: f64,
    /// Number of samples.
    pub n: usize,
    /// Number of samples labelled OOD.
    pub positives: usize,
}

/// Confusion counts of `pred` against `label`.
///
/// # Panics
/// If the lengths differ (a caller bug; silently truncating would hide it).
pub fn confusion(pred: &[bool], label: &[bool]) -> Confusion {
    assert_eq!(
        pred.len(),
        label.len(),
        "confusion: pred and label lengths differ"
    );
    let mut c = Confusion::default();
    for (&p, &y) in pred.iter().zip(label) {
        match (p, y) {
            (true, true) => c.tp += 1,
            (true, false) => c.fp += 1,
            (false, false) => c.tn += 1,
            (false, true) => c.fn_ += 1,
        }
    }
    c
}

/// Area under the ROC curve of `scores` (higher = more OOD) against `label`, as scikit-learn's
/// `roc_auc_score`: ties between a positive and a negative count 1/2. NaN when either class is
/// missing or any score is NaN.
///
/// # Panics
/// If the lengths differ.
pub fn auroc(scores: &[f64], label: &[bool]) -> f64 {
    assert_eq!(
        scores.len(),
        label.len(),
        "auroc: scores and label lengths differ"
    );
    let n_pos = label.iter().filter(|&&y| y).count();
    let n_neg = label.len() - n_pos;
    if n_pos == 0 || n_neg == 0 || scores.iter().any(|s| s.is_nan()) {
        return f64::NAN;
    }
    let mut order: Vec<usize> = (0..scores.len()).collect();
    order.sort_unstable_by(|&a, &b| scores[a].total_cmp(&scores[b]));
    // Sum of the (1-based, tie-averaged) ranks of the positives. Ranks are integers or halves, and
    // sums stay far below 2^53 for any realistic n, so this is exact.
    let mut rank_sum_pos = 0.0_f64;
    let mut i = 0;
    while i < order.len() {
        let mut j = i + 1;
        // -0.0 and 0.0 are the same score: compare with ==, not total_cmp.
        while j < order.len() && scores[order[j]] == scores[order[i]] {
            j += 1;
        }
        let avg_rank = (i + 1 + j) as f64 / 2.0; // mean of ranks i+1 ..= j
        let pos_in_group = order[i..j].iter().filter(|&&k| label[k]).count();
        rank_sum_pos += avg_rank * pos_in_group as f64;
        i = j;
    }
    let (p, n) = (n_pos as f64, n_neg as f64);
    (rank_sum_pos - p * (p + 1.0) / 2.0) / (p * n)
}

/// The bin edges `torch.linspace(0, 1, n_bins + 1, dtype=torch.float64)` produces on the CPU:
/// the first half from 0 (`step * i`), the second half from 1 (`1 - step * (n_bins - i)`, fused
/// multiply-add as torch's AVX2/AVX512 kernels compute it). This differs from `i / n_bins` by one
/// ulp at some edges (for 15 bins: edge 11 is 0.7333333333333334, not 0.7333333333333333), which
/// decides the bin of a probability lying exactly there. Checked against torch for n_bins < 600
/// when the fixtures were made.
fn torch_linspace_edges(n_bins: usize, out: &mut Vec<f64>) {
    out.clear();
    let steps = n_bins + 1;
    let step = 1.0 / n_bins as f64;
    let halfway = steps / 2;
    for i in 0..steps {
        let e = if i < halfway {
            step.mul_add(i as f64, 0.0)
        } else {
            (-step).mul_add((steps - i - 1) as f64, 1.0)
        };
        out.push(e);
    }
}

/// Expected calibration error, exactly torchmetrics' `BinaryCalibrationError(n_bins, norm="l1")`
/// on float64 tensors (torchmetrics 1.9, `_binning_bucketize` / `_ce_compute`):
///
/// - the confidence is `p` itself (p(OOD), not `max(p, 1 - p)`), the "accuracy" is the label;
/// - if any `p` lies outside `[0, 1]` (or is NaN) the whole input is taken as logits and passed
///   through a sigmoid first, as torchmetrics does;
/// - edges are `torch.linspace(0, 1, n_bins + 1)` (see `torch_linspace_edges`), bins are
///   left-closed `[e_i, e_{i+1})`, and `p == 1.0` falls in an extra (n_bins + 1)-th bin of its own
///   (torch.bucketize(right=True) - 1 with n_bins + 1 edges);
/// - ECE = sum over bins of `|mean(label) - mean(p)| * count / n`.
///
/// NaN when the input is empty or contains NaN; `n_bins == 0` is treated as 1.
///
/// # Panics
/// If the lengths differ.
pub fn ece(p: &[f64], label: &[bool], bins: usize) -> f64 {
    assert_eq!(p.len(), label.len(), "ece: p and label lengths differ");
    if p.is_empty() || p.iter().any(|v| v.is_nan()) {
        return f64::NAN;
    }
    let n_bins = bins.max(1);
    let logits = p.iter().any(|&v| !(0.0..=1.0).contains(&v));
    let mut edges = Vec::with_capacity(n_bins + 1);
    torch_linspace_edges(n_bins, &mut edges);
    let mut count = vec![0.0_f64; n_bins + 1];
    let mut conf = vec![0.0_f64; n_bins + 1];
    let mut acc = vec![0.0_f64; n_bins + 1];
    for (&v, &y) in p.iter().zip(label) {
        let c = if logits { 1.0 / (1.0 + (-v).exp()) } else { v };
        // bucketize(right=True) - 1: (number of edges <= c) - 1. c >= 0 = edges[0], so >= 0.
        let b = edges.partition_point(|&e| e <= c).saturating_sub(1);
        count[b] += 1.0;
        conf[b] += c;
        if y {
            acc[b] += 1.0;
        }
    }
    let total = p.len() as f64;
    let mut e = 0.0;
    for b in 0..=n_bins {
        if count[b] > 0.0 {
            e += ((acc[b] / count[b]) - (conf[b] / count[b])).abs() * (count[b] / total);
        }
    }
    e
}

/// Brier score `mean((y - p)^2)` (scikit-learn's `brier_score_loss`). NaN for an empty input.
///
/// # Panics
/// If the lengths differ.
pub fn brier(p: &[f64], label: &[bool]) -> f64 {
    assert_eq!(p.len(), label.len(), "brier: p and label lengths differ");
    let sum: f64 = p
        .iter()
        .zip(label)
        .map(|(&v, &y)| {
            let d = f64::from(u8::from(y)) - v;
            d * d
        })
        .sum();
    sum / p.len() as f64
}

/// Every metric of one evaluation: `pred` the gate's decisions, `p` its p(OOD), `label` the truth.
/// ECE with 15 bins. See the module documentation for the conventions.
///
/// # Panics
/// If the lengths differ.
pub fn binary_metrics(pred: &[bool], p: &[f64], label: &[bool]) -> BinaryMetrics {
    let c = confusion(pred, label);
    BinaryMetrics {
        accuracy: c.accuracy(),
        precision: c.precision(),
        recall: c.recall(),
        f1: c.f1(),
        j: c.j(),
        auroc: auroc(p, label),
        ece: ece(p, label, 15),
        brier: brier(p, label),
        n: label.len(),
        positives: label.iter().filter(|&&y| y).count(),
    }
}

/// Mean and standard deviation (ddof 0).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct MeanStd {
    pub mean: f64,
    pub std: f64,
}

/// Mean and population std (ddof 0) of the non-NaN entries (numpy's `nanmean`, `nanstd`); both
/// NaN when no entry is left. Infinite entries are kept (and make the result infinite or NaN).
pub fn mean_std(values: &[f64]) -> MeanStd {
    let (mut n, mut sum) = (0usize, 0.0_f64);
    for &v in values.iter().filter(|v| !v.is_nan()) {
        n += 1;
        sum += v;
    }
    if n == 0 {
        return MeanStd {
            mean: f64::NAN,
            std: f64::NAN,
        };
    }
    let mean = sum / n as f64;
    let ss: f64 = values
        .iter()
        .filter(|v| !v.is_nan())
        .map(|&v| (v - mean) * (v - mean))
        .sum();
    MeanStd {
        mean,
        std: (ss / n as f64).sqrt(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn edges_15() {
        let mut e = Vec::new();
        torch_linspace_edges(15, &mut e);
        assert_eq!(e.len(), 16);
        assert_eq!(e[0], 0.0);
        assert_eq!(e[15], 1.0);
        assert_eq!(e[11], 0.7333333333333334);
        assert_eq!(e[10], 0.6666666666666666);
        torch_linspace_edges(1, &mut e);
        assert_eq!(e, vec![0.0, 1.0]);
    }

    #[test]
    fn ece_doc_example() {
        // torchmetrics' docstring: tensor(0.2900) with n_bins = 2.
        let p = [0.25, 0.25, 0.55, 0.75, 0.75];
        let y = [false, false, true, true, true];
        assert!((ece(&p, &y, 2) - 0.29).abs() < 1e-12);
    }

    #[test]
    fn ece_degenerate() {
        assert!(ece(&[], &[], 15).is_nan());
        assert!(ece(&[0.5, f64::NAN], &[true, false], 15).is_nan());
        assert_eq!(ece(&[0.0, 1.0], &[false, true], 15), 0.0);
        assert_eq!(ece(&[1.0, 1.0], &[false, false], 15), 1.0);
        assert_eq!(ece(&[0.3], &[true], 0), ece(&[0.3], &[true], 1));
    }

    #[test]
    fn auroc_basics() {
        assert_eq!(auroc(&[0.1, 0.9], &[false, true]), 1.0);
        assert_eq!(auroc(&[0.9, 0.1], &[false, true]), 0.0);
        assert_eq!(auroc(&[0.5, 0.5], &[false, true]), 0.5);
        assert_eq!(auroc(&[-0.0, 0.0], &[false, true]), 0.5);
        assert_eq!(
            auroc(&[f64::NEG_INFINITY, f64::INFINITY], &[false, true]),
            1.0
        );
        assert!(auroc(&[0.1, 0.9], &[true, true]).is_nan());
        assert!(auroc(&[0.1, 0.9], &[false, false]).is_nan());
        assert!(auroc(&[], &[]).is_nan());
        assert!(auroc(&[f64::NAN, 0.9], &[false, true]).is_nan());
    }

    #[test]
    fn zero_division() {
        let c = confusion(&[false, false], &[false, false]);
        assert_eq!((c.precision(), c.recall(), c.f1()), (0.0, 0.0, 0.0));
        assert_eq!(c.specificity(), 1.0);
        assert!(c.j().is_nan());
        assert_eq!(c.accuracy(), 1.0);
        let c = confusion(&[true, false], &[true, true]);
        assert_eq!((c.recall(), c.specificity()), (0.5, 0.0));
        assert!(c.j().is_nan());
        let c = confusion(&[true, false], &[true, false]);
        assert_eq!(c.j(), 1.0);
        let c = confusion(&[], &[]);
        assert!(c.accuracy().is_nan());
        assert!(c.j().is_nan());
        let m = binary_metrics(&[], &[], &[]);
        assert_eq!((m.n, m.positives), (0, 0));
        assert!(m.brier.is_nan() && m.ece.is_nan() && m.auroc.is_nan());
    }

    #[test]
    fn mean_std_nan() {
        let m = mean_std(&[1.0, f64::NAN, 3.0]);
        assert_eq!((m.mean, m.std), (2.0, 1.0));
        let m = mean_std(&[f64::NAN]);
        assert!(m.mean.is_nan() && m.std.is_nan());
        let m = mean_std(&[]);
        assert!(m.mean.is_nan() && m.std.is_nan());
    }
}
