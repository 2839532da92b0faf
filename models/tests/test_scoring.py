import itertools

import numpy as np
import pytest
from sklearn.neighbors import LocalOutlierFactor

from exogate_train import scoring
from exogate_train.targets import gait_phase_target, synthetic_target


def test_synthetic_target_matches_direct_correlations(rng):
    x = rng.normal(size=(4, 6, 50))
    x[:, 1] += 0.8 * x[:, 0]
    x[:, 5] = -x[:, 3] + 0.1 * x[:, 2]
    expected = []
    for w in x:
        total = 0.0
        for i, j in itertools.combinations(range(6), 2):
            total += np.corrcoef(w[i], w[j])[0, 1]
        expected.append(total)
    np.testing.assert_allclose(synthetic_target(x), expected, rtol=1e-10, atol=1e-12)
    # invariant to per-channel affine scaling (raw or standardised windows give the same target)
    np.testing.assert_allclose(synthetic_target(x * np.arange(1, 7)[None, :, None] + 3.0), expected, rtol=1e-9)


def test_synthetic_target_constant_channel_counts_zero(rng):
    x = rng.normal(size=(1, 3, 40))
    x[0, 2] = 7.0
    assert synthetic_target(x)[0] == pytest.approx(np.corrcoef(x[0, 0], x[0, 1])[0, 1], abs=1e-12)


def test_gait_phase_target():
    y = gait_phase_target(np.array([0.0, 0.25]), np.array([0.5, 0.75]))
    np.testing.assert_allclose(y, [[0, 0], [1, -1]], atol=1e-12)


def test_ensemble_variance_population(rng):
    b = rng.normal(size=(5, 7, 2))
    expected = [(np.var(b[i, :, 0]) + np.var(b[i, :, 1])) / 2 for i in range(5)]
    np.testing.assert_allclose(scoring.ensemble_variance(b), expected, rtol=1e-12)
    assert scoring.ensemble_variance(np.ones((1, 7, 1)))[0] == 0.0


def test_threshold_is_numpy_linear_percentile(rng):
    s = rng.exponential(size=1001)
    assert scoring.threshold_of(s) == np.percentile(s, 99.5)
    assert scoring.threshold_of(np.arange(201.0)) == pytest.approx(199.0)


def test_median_length_rounds_half_away_from_zero():
    assert scoring.median_length(88, 1, 1) == 88
    assert scoring.median_length(88, 1, 10) == 9
    assert scoring.median_length(5, 1, 2) == 3  # 2.5 -> 3 (Python's round would give 2)
    assert scoring.median_length(88, 1, 1000) == 1


def test_causal_median(rng):
    s = rng.normal(size=30)
    for n in (1, 4, 9):
        f = scoring.causal_median(s, n)
        assert np.isnan(f[: n - 1]).all()
        for i in range(n - 1, 30):
            w = np.sort(s[i - n + 1:i + 1])
            med = w[n // 2] if n % 2 else (w[n // 2 - 1] + w[n // 2]) / 2
            assert f[i] == pytest.approx(med, abs=1e-15)


def test_logistic_and_steepness_fit(rng):
    thr, s_true = 0.5, 8.0
    f = rng.uniform(-1, 2, 20000)
    y = (rng.uniform(size=f.size) < scoring.logistic(f, thr, s_true)).astype(int)
    s = scoring.fit_steepness(f, y, thr)
    assert s == pytest.approx(s_true, rel=0.15)
    # the fit is a minimum of the Brier score
    b = scoring.brier(scoring.logistic(f, thr, s), y)
    for k in (0.8, 1.25):
        assert b <= scoring.brier(scoring.logistic(f, thr, s * k), y)
    assert scoring.logistic(np.array([thr]), thr, 3.0)[0] == 0.5
    assert scoring.logistic(np.array([-1e6, 1e6]), 0.0, 10.0).tolist() == [0.0, 1.0]


def test_lof_reference_matches_sklearn_novelty(rng):
    ref = np.concatenate([rng.normal(size=(300, 5)), rng.normal(3, 0.5, size=(100, 5))])
    lof, table = scoring.fit_lof(ref, k=20)
    assert table.shape == (400, 7) and table.dtype == np.float64
    np.testing.assert_array_equal(table[:, :5], ref)
    np.testing.assert_array_equal(table[:, 5], lof._distances_fit_X_[:, 19])
    np.testing.assert_array_equal(table[:, 6], lof._lrd)
    x = np.concatenate([rng.normal(size=(50, 5)), rng.normal(6, 1, size=(50, 5)), ref[:5]])
    sk = LocalOutlierFactor(n_neighbors=20, novelty=True).fit(ref)
    np.testing.assert_allclose(scoring.lof_scores(x, table, k=20), -sk.score_samples(x), rtol=1e-9)
    np.testing.assert_allclose(scoring.lof_training_scores(lof), -sk.negative_outlier_factor_, rtol=1e-12)
    assert scoring.lof_scores(x[50:60], table).min() > 1.5  # outliers score high


def test_binary_metrics_match_sklearn(rng):
    from sklearn.metrics import f1_score, precision_score, recall_score, roc_auc_score

    y = rng.integers(0, 2, 300)
    p = np.clip(y * 0.6 + rng.uniform(0, 0.5, 300), 0, 1)
    pred = p > 0.5
    m = scoring.binary_metrics(pred, p, y)
    assert m["precision"] == pytest.approx(precision_score(y, pred))
    assert m["recall"] == pytest.approx(recall_score(y, pred))
    assert m["f1"] == pytest.approx(f1_score(y, pred))
    spec = ((~pred) & (y == 0)).sum() / (y == 0).sum()
    assert m["j"] == pytest.approx(recall_score(y, pred) + spec - 1)
    assert m["auroc"] == pytest.approx(roc_auc_score(y, p))
    assert m["brier"] == pytest.approx(np.mean((y - p) ** 2))
    # ECE, 15 equal-width bins, l1 (torchmetrics' docstring example with 2 bins gives 0.29)
    assert scoring.ece_l1(np.array([0.25, 0.25, 0.55, 0.75, 0.75]), np.array([0, 0, 1, 1, 1]), bins=2) == pytest.approx(0.29)
    only_id = scoring.binary_metrics(np.zeros(4, bool), np.zeros(4), np.zeros(4, int))
    assert only_id["precision"] == 0.0 and np.isnan(only_id["j"]) and np.isnan(only_id["auroc"])
