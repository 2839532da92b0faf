//! Summary statistics shared by the server, the benchmark and the fleet report, so that a "p99"
//! means the same thing in BENCHMARKS.md, the dashboard and the fleet report.

/// Quantile `q` (0 ..= 1, clamped) of `sorted` (ascending), or `None` when it is empty.
///
/// The convention is numpy's default, `np.quantile(x, q)` / `np.percentile(x, 100 q)` with
/// `method="linear"` (Hyndman and Fan's type 7): the value at position `h = (n - 1) q` of the
/// sorted sample, linearly interpolated between `sorted[floor(h)]` and `sorted[floor(h) + 1]`.
/// So the median of an even count is the mean of the middle two, `q = 0` is the minimum and
/// `q = 1` the maximum, and a p99 of fewer than 100 values lies between the two largest. The
/// interpolation is numpy's own (`a + (b - a) t` below `t = 0.5`, `b - (b - a)(1 - t)` from it),
/// so the result equals numpy's to the bit.
pub fn quantile(sorted: &[f64], q: f64) -> Option<f64> {
    let n = sorted.len();
    if n == 0 {
        return None;
    }
    debug_assert!(
        sorted
            .windows(2)
            .all(|p| p[1].partial_cmp(&p[0]) != Some(std::cmp::Ordering::Less)),
        "quantile of unsorted values"
    );
    let h = (n - 1) as f64 * q.clamp(0.0, 1.0);
    let lo = (h.floor() as usize).min(n - 1);
    let hi = (lo + 1).min(n - 1);
    let t = h - lo as f64;
    let (a, b) = (sorted[lo], sorted[hi]);
    let d = b - a;
    Some(if t >= 0.5 {
        b - d * (1.0 - t)
    } else {
        a + d * t
    })
}

#[cfg(test)]
mod tests {
    use super::quantile;

    #[test]
    fn hand_computed() {
        let v = [1.0, 2.0, 3.0, 4.0];
        // h = 3 q: 0.5 -> 1.5 (between 2 and 3), 0.25 -> 0.75, 1/3 -> 1 exactly.
        assert_eq!(quantile(&v, 0.5), Some(2.5));
        assert_eq!(quantile(&v, 0.25), Some(1.75));
        assert_eq!(quantile(&v, 0.0), Some(1.0));
        assert_eq!(quantile(&v, 1.0), Some(4.0));
        assert_eq!(quantile(&v, 1.0 / 3.0), Some(2.0));
        // Out of range clamps; one value is every quantile; none has none.
        assert_eq!(quantile(&v, -1.0), Some(1.0));
        assert_eq!(quantile(&v, 2.0), Some(4.0));
        assert_eq!(quantile(&[7.0], 0.99), Some(7.0));
        assert_eq!(quantile(&[], 0.5), None);
        // 1..=100: p50 = 50.5, p99 at h = 98.01 -> 99.01.
        let w: Vec<f64> = (1..=100).map(f64::from).collect();
        assert_eq!(quantile(&w, 0.5), Some(50.5));
        assert_eq!(quantile(&w, 0.99), Some(99.01));
    }

    /// `np.percentile(np.array([3.0, 1.0, 4.0, 1.5, 9.0, 2.6, 5.0]), [0, 10, 25, 50, 90, 99, 100])`
    /// and `np.percentile(np.arange(1.0, 101.0), [50, 90, 99])` (numpy 2.4, reprs as printed).
    #[test]
    fn matches_numpy_percentile() {
        let mut v = [3.0, 1.0, 4.0, 1.5, 9.0, 2.6, 5.0];
        v.sort_by(f64::total_cmp);
        for (q, want) in [
            (0.0, 1.0),
            (0.10, 1.3),
            (0.25, 2.05),
            (0.50, 3.0),
            (0.90, 6.600000000000001),
            (0.99, 8.759999999999998),
            (1.0, 9.0),
        ] {
            assert_eq!(quantile(&v, q), Some(want), "q = {q}");
        }
        let w: Vec<f64> = (1..=100).map(f64::from).collect();
        for (q, want) in [(0.50, 50.5), (0.90, 90.10000000000001), (0.99, 99.01)] {
            assert_eq!(quantile(&w, q), Some(want), "q = {q}");
        }
    }
}
