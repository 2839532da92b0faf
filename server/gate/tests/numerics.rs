//! The gate's numerics against the reference libraries' own output (scikit-learn, torchmetrics,
//! numpy) on fixed data: `tests/fixtures/*.json`, written by `tests/fixtures/make_fixtures.py`
//! (run with the project venv; see its docstring). Floats in the fixtures are exact f64 reprs;
//! non-finite values are the strings "NaN", "inf", "-inf".

use std::path::{Path, PathBuf};

use exogate_gate::evaluation::{self as metrics, Confusion};
use exogate_gate::lof::LofReference;
use exogate_gate::median::MedianFilter;
use serde_json::Value;

fn fixture_path(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests")
        .join("fixtures")
        .join(name)
}

fn load(name: &str) -> Value {
    let text = std::fs::read_to_string(fixture_path(name))
        .unwrap_or_else(|e| panic!("cannot read fixture {name}: {e}"));
    serde_json::from_str(&text).unwrap_or_else(|e| panic!("fixture {name} is not JSON: {e}"))
}

fn f(v: &Value) -> f64 {
    match v {
        Value::Number(n) => n.as_f64().expect("f64"),
        Value::String(s) if s == "NaN" => f64::NAN,
        Value::String(s) if s == "inf" => f64::INFINITY,
        Value::String(s) if s == "-inf" => f64::NEG_INFINITY,
        other => panic!("not a float: {other}"),
    }
}

fn fs(v: &Value) -> Vec<f64> {
    v.as_array().expect("array").iter().map(f).collect()
}

fn bs(v: &Value) -> Vec<bool> {
    v.as_array()
        .expect("array")
        .iter()
        .map(|b| b.as_bool().expect("bool"))
        .collect()
}

fn us(v: &Value) -> usize {
    usize::try_from(v.as_u64().expect("integer")).expect("usize")
}

fn name(v: &Value) -> &str {
    v["name"].as_str().expect("name")
}

/// |got - want| <= rel * |want| (+ a tiny absolute floor for values at 0); NaN == NaN.
#[track_caller]
fn close(got: f64, want: f64, rel: f64, what: &str) {
    let ok = (got.is_nan() && want.is_nan())
        || got == want
        || (got - want).abs() <= rel * want.abs() + 1e-15;
    assert!(
        ok,
        "{what}: got {got:e}, want {want:e} (rel err {:e})",
        ((got - want) / want).abs()
    );
}

#[track_caller]
fn close_all(got: &[f64], want: &[f64], rel: f64, what: &str) {
    assert_eq!(got.len(), want.len(), "{what}: length");
    for (i, (&g, &w)) in got.iter().zip(want).enumerate() {
        close(g, w, rel, &format!("{what}[{i}]"));
    }
}

// ------------------------------------------------------------------------------------------------
// LOF vs sklearn LocalOutlierFactor(n_neighbors=k, novelty=True)
// ------------------------------------------------------------------------------------------------

const LOF_REL: f64 = 1e-6;

fn lof_cases() -> Vec<Value> {
    load("lof.json")["cases"].as_array().expect("cases").clone()
}

/// Checks a reference (however built) against one sklearn case.
fn check_lof(lof: &LofReference, case: &Value, what: &str) {
    let dim = us(&case["dim"]);
    assert_eq!(lof.len(), us(&case["m"]), "{what}: m");
    assert_eq!(lof.dim(), dim, "{what}: dim");
    assert_eq!(lof.k(), us(&case["k"]), "{what}: k");
    let queries = fs(&case["queries"]);
    let want = fs(&case["query_scores"]);
    close_all(
        &lof.score_batch(&queries),
        &want,
        LOF_REL,
        &format!("{what} score_batch"),
    );
    for (i, x) in queries.chunks_exact(dim).enumerate() {
        close(
            lof.score(x),
            want[i],
            LOF_REL,
            &format!("{what} score[{i}]"),
        );
    }
    close_all(
        &lof.training_scores(),
        &fs(&case["training_scores"]),
        LOF_REL,
        &format!("{what} training_scores"),
    );
}

#[test]
fn lof_fit_matches_sklearn() {
    for case in lof_cases() {
        let what = format!("fit {}", name(&case));
        let lof =
            LofReference::fit(fs(&case["points"]), us(&case["dim"]), us(&case["k"])).expect("fit");
        close_all(
            lof.k_distance(),
            &fs(&case["k_distance"]),
            LOF_REL,
            &format!("{what} k_distance"),
        );
        close_all(
            lof.lrd(),
            &fs(&case["lrd"]),
            LOF_REL,
            &format!("{what} lrd"),
        );
        check_lof(&lof, &case, &what);
    }
}

#[test]
fn lof_from_stored_reference_matches_sklearn() {
    for case in lof_cases() {
        let what = format!("new {}", name(&case));
        let lof = LofReference::new(
            fs(&case["points"]),
            us(&case["dim"]),
            fs(&case["k_distance"]),
            fs(&case["lrd"]),
            us(&case["k"]),
        )
        .expect("new");
        check_lof(&lof, &case, &what);
        lof.check_consistency(1e-9)
            .unwrap_or_else(|e| panic!("{what}: sklearn's own fit flagged: {e}"));
    }
}

#[test]
fn lof_consistency_check_catches_wrong_k_and_columns() {
    let case = lof_cases()
        .into_iter()
        .find(|c| name(c) == "latent_d28_k20_m500")
        .expect("d28 case");
    let (p, kd, lrd) = (
        fs(&case["points"]),
        fs(&case["k_distance"]),
        fs(&case["lrd"]),
    );
    // The manifest says k = 10 but the file was fitted with k = 20.
    let wrong_k = LofReference::new(p.clone(), 28, kd.clone(), lrd.clone(), 10).expect("new");
    let err = wrong_k.check_consistency(1e-9).expect_err("wrong k");
    assert!(err.to_string().contains("k = 10"), "{err}");
    // k-distance and lrd columns swapped.
    let swapped = LofReference::new(p, 28, lrd, kd, 20).expect("new");
    assert!(swapped.check_consistency(1e-9).is_err());
}

#[test]
fn lof_fixture_covers_the_served_shape() {
    let cases = lof_cases();
    assert!(
        cases
            .iter()
            .any(|c| us(&c["dim"]) == 28 && us(&c["k"]) == 20 && us(&c["m"]) >= 500)
    );
    assert!(cases.iter().any(|c| us(&c["m"]) == us(&c["k"]) + 1));
    // Queries include far outliers: the scores span well above 1.
    let big = cases.iter().find(|c| us(&c["dim"]) == 28).expect("d28");
    assert!(fs(&big["query_scores"]).iter().any(|&s| s > 3.0));
}

#[test]
fn lof_from_npy_c_and_fortran_order() {
    let small = lof_cases()
        .into_iter()
        .find(|c| name(c) == "small_d3_k5")
        .expect("small case");
    for file in ["lof_small_c.npy", "lof_small_f.npy"] {
        let lof = LofReference::from_npy(&fixture_path(file), 3, 5).expect(file);
        assert_eq!(
            lof.points(),
            fs(&small["points"]).as_slice(),
            "{file}: points exact"
        );
        assert_eq!(
            lof.k_distance(),
            fs(&small["k_distance"]).as_slice(),
            "{file}: k_distance exact"
        );
        assert_eq!(lof.lrd(), fs(&small["lrd"]).as_slice(), "{file}: lrd exact");
        check_lof(&lof, &small, file);
    }
}

#[test]
fn lof_from_npy_rejects_bad_files() {
    let path = fixture_path("lof_small_c.npy");
    // Wrong latent dimension -> wrong width.
    let err = LofReference::from_npy(&path, 4, 5).expect_err("width");
    assert!(err.to_string().contains("shape [40, 5]"), "{err}");
    // k too large for m = 40.
    let err = LofReference::from_npy(&path, 3, 40).expect_err("k");
    assert!(err.to_string().contains("at least"), "{err}");
    // Missing file.
    let err = LofReference::from_npy(&fixture_path("nope.npy"), 3, 5).expect_err("missing");
    assert!(err.to_string().contains("nope.npy"), "{err}");
    // float32 file and 1-D file.
    let dir = tempfile::tempdir().expect("tempdir");
    let p32 = dir.path().join("f32.npy");
    ndarray_npy::write_npy(&p32, &ndarray::Array2::<f32>::zeros((10, 5))).expect("write");
    assert!(LofReference::from_npy(&p32, 3, 5).is_err());
    let p1 = dir.path().join("1d.npy");
    ndarray_npy::write_npy(&p1, &ndarray::Array1::<f64>::zeros(50)).expect("write");
    assert!(LofReference::from_npy(&p1, 3, 5).is_err());
    // NaN in the lrd column.
    let mut a: ndarray::Array2<f64> = ndarray_npy::read_npy(&path).expect("read");
    a[[7, 4]] = f64::NAN;
    let pn = dir.path().join("nan.npy");
    ndarray_npy::write_npy(&pn, &a).expect("write");
    let err = LofReference::from_npy(&pn, 3, 5).expect_err("nan");
    assert!(err.to_string().contains("lrd[7]"), "{err}");
}

// ------------------------------------------------------------------------------------------------
// Metrics vs sklearn / torchmetrics / numpy
// ------------------------------------------------------------------------------------------------

const MET_REL: f64 = 1e-12;

#[test]
fn confusion_metrics_match_sklearn() {
    let m = load("metrics.json");
    for case in m["confusion"].as_array().expect("confusion") {
        let what = name(case);
        let c = metrics::confusion(&bs(&case["pred"]), &bs(&case["label"]));
        let want = Confusion {
            tp: case["tp"].as_u64().expect("tp"),
            fp: case["fp"].as_u64().expect("fp"),
            tn: case["tn"].as_u64().expect("tn"),
            fn_: case["fn"].as_u64().expect("fn"),
        };
        assert_eq!(c, want, "{what}: counts");
        close(
            c.accuracy(),
            f(&case["accuracy"]),
            MET_REL,
            &format!("{what} accuracy"),
        );
        close(
            c.precision(),
            f(&case["precision"]),
            MET_REL,
            &format!("{what} precision"),
        );
        close(
            c.recall(),
            f(&case["recall"]),
            MET_REL,
            &format!("{what} recall"),
        );
        close(c.f1(), f(&case["f1"]), MET_REL, &format!("{what} f1"));
        close(c.j(), f(&case["j"]), MET_REL, &format!("{what} j"));
    }
}

#[test]
fn auroc_matches_sklearn() {
    let m = load("metrics.json");
    for case in m["auroc"].as_array().expect("auroc") {
        let got = metrics::auroc(&fs(&case["scores"]), &bs(&case["label"]));
        close(got, f(&case["auroc"]), MET_REL, name(case));
    }
}

#[test]
fn ece_matches_torchmetrics() {
    let m = load("metrics.json");
    for case in m["ece"].as_array().expect("ece") {
        let (p, y) = (fs(&case["p"]), bs(&case["label"]));
        for (bins, want) in case["ece"].as_object().expect("ece map") {
            let bins: usize = bins.parse().expect("bins");
            close(
                metrics::ece(&p, &y, bins),
                f(want),
                MET_REL,
                &format!("{} bins {bins}", name(case)),
            );
        }
    }
}

#[test]
fn ece_fixture_hits_edges_and_extremes() {
    let m = load("metrics.json");
    let edges = m["ece"]
        .as_array()
        .expect("ece")
        .iter()
        .find(|c| name(c) == "on_edges")
        .expect("on_edges");
    let p = fs(&edges["p"]);
    assert!(p.contains(&0.0) && p.contains(&1.0));
    // Both spellings of the 15-bin edge 11: torch's linspace value and the correctly rounded 11/15.
    assert!(p.contains(&0.7333333333333334) && p.contains(&(11.0 / 15.0)));
}

#[test]
fn brier_matches_sklearn() {
    let m = load("metrics.json");
    for case in m["brier"].as_array().expect("brier") {
        let got = metrics::brier(&fs(&case["p"]), &bs(&case["label"]));
        close(got, f(&case["brier"]), MET_REL, name(case));
    }
}

#[test]
fn binary_metrics_match_references() {
    let m = load("metrics.json");
    let c = &m["binary_metrics"];
    let (pred, p, y) = (bs(&c["pred"]), fs(&c["p"]), bs(&c["label"]));
    let got = metrics::binary_metrics(&pred, &p, &y);
    for (g, key) in [
        (got.accuracy, "accuracy"),
        (got.precision, "precision"),
        (got.recall, "recall"),
        (got.f1, "f1"),
        (got.j, "j"),
        (got.auroc, "auroc"),
        (got.ece, "ece"),
        (got.brier, "brier"),
    ] {
        close(g, f(&c[key]), MET_REL, key);
    }
    assert_eq!(got.n, us(&c["n"]));
    assert_eq!(got.positives, us(&c["positives"]));
    // Serialises (the evaluation tools write it as JSON).
    let json = serde_json::to_value(&got).expect("serialize");
    assert!(json["auroc"].is_number());
}

#[test]
fn mean_std_matches_numpy() {
    let m = load("metrics.json");
    for case in m["mean_std"].as_array().expect("mean_std") {
        let got = metrics::mean_std(&fs(&case["values"]));
        close(
            got.mean,
            f(&case["mean"]),
            MET_REL,
            &format!("{} mean", name(case)),
        );
        close(
            got.std,
            f(&case["std"]),
            MET_REL,
            &format!("{} std", name(case)),
        );
    }
}

// ------------------------------------------------------------------------------------------------
// Median filter vs numpy.median on sliding windows
// ------------------------------------------------------------------------------------------------

#[test]
fn median_matches_numpy_sliding_windows() {
    let m = load("median.json");
    let scores = fs(&m["scores"]);
    for case in m["cases"].as_array().expect("cases") {
        let len = us(&case["len"]);
        let want = fs(&case["medians"]);
        assert_eq!(want.len(), scores.len() - len + 1);
        let mut filt = MedianFilter::new(len);
        assert_eq!(filt.len(), len);
        let mut got = Vec::new();
        for (i, &s) in scores.iter().enumerate() {
            let out = filt.push(s);
            if i + 1 < len {
                assert_eq!(out, None, "len {len}: warm-up at push {i}");
                assert!(!filt.is_warm());
            } else {
                assert!(filt.is_warm());
                got.push(out.expect("warm"));
            }
        }
        // Medians of exact values: equal bit for bit except the even-count mean (one rounding).
        close_all(&got, &want, 1e-15, &format!("median len {len}"));

        // After reset: warm-up again, then the same outputs for the same input.
        filt.reset();
        assert!(!filt.is_warm());
        let again: Vec<f64> = scores.iter().filter_map(|&s| filt.push(s)).collect();
        assert_eq!(again, got, "len {len}: after reset");
    }
}

#[test]
fn median_warm_up_length() {
    for len in [1, 2, 9, 18, 88] {
        let mut f = MedianFilter::new(len);
        for i in 0..len - 1 {
            assert_eq!(f.push(i as f64), None);
            assert!(!f.is_warm());
        }
        assert!(
            f.push(0.0).is_some(),
            "len {len}: the len-th push is the first output"
        );
        assert!(f.is_warm());
    }
}

#[test]
fn median_even_count_is_mean_of_middle_two() {
    let mut f = MedianFilter::new(4);
    for v in [4.0, 1.0, 3.0] {
        assert_eq!(f.push(v), None);
    }
    assert_eq!(f.push(2.0), Some(2.5)); // [4, 1, 3, 2]
    assert_eq!(f.push(10.0), Some(2.5)); // [1, 3, 2, 10]
    assert_eq!(f.push(10.0), Some(6.5)); // [3, 2, 10, 10]
    let mut f = MedianFilter::new(2);
    assert_eq!(f.push(1.0), None);
    assert_eq!(f.push(2.0), Some(1.5));
    // (a + b) / 2 as numpy's mean computes it: [2, MAX] -> MAX / 2, [MAX, MAX] overflows to inf.
    assert_eq!(f.push(f64::MAX), Some(f64::MAX / 2.0));
    assert_eq!(f.push(f64::MAX), Some(f64::INFINITY));
}

#[test]
fn median_equal_values() {
    let mut f = MedianFilter::new(88);
    let out: Vec<f64> = (0..300).filter_map(|_| f.push(0.25)).collect();
    assert_eq!(out.len(), 300 - 87);
    assert!(out.iter().all(|&v| v == 0.25));
}

#[test]
fn median_nan_is_plus_infinity() {
    let mut f = MedianFilter::new(3);
    assert_eq!(f.push(f64::NAN), None);
    assert_eq!(f.push(1.0), None);
    assert_eq!(f.push(2.0), Some(2.0)); // [inf, 1, 2]
    assert_eq!(f.push(f64::NAN), Some(2.0)); // [1, 2, inf]
    assert_eq!(f.push(f64::NAN), Some(f64::INFINITY)); // [2, inf, inf]
    assert_eq!(f.push(0.0), Some(f64::INFINITY)); // [inf, inf, 0]
    assert_eq!(f.push(0.0), Some(0.0)); // [inf, 0, 0]
    // Even count with -inf and a NaN (= +inf) in the middle: NaN out, like numpy; no panic.
    let mut f = MedianFilter::new(2);
    f.push(f64::NEG_INFINITY);
    assert!(f.push(f64::NAN).expect("warm").is_nan());
    assert_eq!(f.push(1.0), Some(f64::INFINITY)); // [inf, 1]: (inf + 1) / 2
}

#[test]
fn median_for_hop_rounding() {
    for (hop, want) in [
        (1, 88),
        (2, 44),
        (3, 29),  // 29.33
        (5, 18),  // 17.6
        (7, 13),  // 12.57
        (10, 9),  // 8.8
        (16, 6),  // 5.5: half away from zero
        (48, 2),  // 1.83
        (64, 1),  // 1.375
        (176, 1), // 0.5 -> 1
        (200, 1), // 0.44 -> 0 -> max(1, .)
    ] {
        assert_eq!(MedianFilter::for_hop(88, 1, hop).len(), want, "hop {hop}");
    }
    assert_eq!(MedianFilter::for_hop(5, 1, 2).len(), 3); // 2.5 -> 3, not banker's 2
    assert_eq!(MedianFilter::for_hop(44, 2, 1).len(), 88);
    assert_eq!(MedianFilter::for_hop(88, 10, 10).len(), 88);
    assert_eq!(MedianFilter::new(0).len(), 1);
    let mut pass = MedianFilter::new(1);
    assert_eq!(pass.push(3.5), Some(3.5));
}
