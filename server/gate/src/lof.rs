//! Local outlier factor of a latent against a fixed reference set: exactly scikit-learn's
//! `LocalOutlierFactor(n_neighbors=k, novelty=True)`, computed in f64 (METHOD.md; the reference
//! file is `lof_reference.npy`, models/BUNDLE.md).
//!
//! With `N_k(x)` the k nearest reference points of `x` (Euclidean), `kdist[o]` the distance of
//! reference point `o` to its k-th nearest *other* reference point and `lrd[o]` its local
//! reachability density (both from the fit, stored in the bundle):
//!
//! ```text
//! lrd(x) = 1 / (mean_{o in N_k(x)} max(kdist[o], d(x, o)) + 1e-10)
//! LOF(x) = mean_{o in N_k(x)} lrd[o] / lrd(x)          (= -score_samples(x))
//! ```
//!
//! The score grows with OOD-ness (about 1 for inliers). [`LofReference::training_scores`] gives
//! the leave-self-out scores of the reference points themselves (`-negative_outlier_factor_`):
//! the same formula with `x` a reference point, its neighbours taken among the *other* points,
//! and its own stored `lrd` in the denominator.
//!
//! # Nearest neighbours
//! Brute force over the `m` reference points on squared distances, square roots only for the k
//! selected. The k best are kept in a fixed-size buffer sorted by (squared distance, index);
//! a candidate enters only if strictly closer than the current k-th, and its partial sum is
//! abandoned as soon as it exceeds the current k-th (a partial sum of squares only grows), so
//! almost all of the `m * d` work is the distance loop itself. No allocation per query: for
//! `k <= 64` the buffer lives on the stack ([`LofReference::score`]); [`LofReference::score_batch`]
//! and [`LofReference::training_scores`] reuse one buffer for all their queries.
//!
//! Ties: among reference points at exactly the same distance the one with the lower index wins.
//! scikit-learn's neighbour order among exact ties depends on its algorithm (kd-tree or brute);
//! with distinct distances at the k-th / (k+1)-th place (the case for real latents) the neighbour
//! sets are identical, and even with ties the distances are, only which tied point's `lrd` is
//! averaged can differ. In the fit, a point's own index is excluded rather than its first
//! zero-distance match (scikit-learn drops "self or, failing that, the first duplicate"); again
//! this only changes which of several identical points is counted.
//!
//! Distances are summed directly, `sum (x_i - y_i)^2`; scikit-learn's brute force uses the
//! `|x|^2 - 2 x.y + |y|^2` expansion, so distances agree to rounding (relative ~1e-12 for
//! latent-like data), not bit for bit.

use std::path::{Path, PathBuf};

use serde::Serialize;

/// Errors building a [`LofReference`].
#[derive(Debug, thiserror::Error)]
pub enum LofError {
    #[error("LOF reference: dim and k must be >= 1 (dim {dim}, k {k})")]
    ZeroParameter { dim: usize, k: usize },
    #[error("LOF reference: {what} has {got} values, expected {expected}")]
    Shape {
        what: &'static str,
        got: usize,
        expected: usize,
    },
    #[error("LOF reference: {m} points but k = {k} needs at least k + 1 = {}", k + 1)]
    TooFewPoints { m: usize, k: usize },
    #[error("LOF reference: {m} points is more than the {max} supported", max = u32::MAX)]
    TooManyPoints { m: usize },
    #[error("LOF reference: {what}[{index}] = {value} is not a valid value ({why})")]
    BadValue {
        what: &'static str,
        index: usize,
        value: f64,
        why: &'static str,
    },
    #[error(
        "LOF reference inconsistent with its points: {what}[{index}] is {stored}, a fit with \
         k = {k} gives {recomputed}"
    )]
    Inconsistent {
        what: &'static str,
        index: usize,
        stored: f64,
        recomputed: f64,
        k: usize,
    },
    #[error("LOF reference {}: cannot read as a 2-D float64 .npy: {source}", path.display())]
    Read {
        path: PathBuf,
        #[source]
        source: ndarray_npy::ReadNpyError,
    },
    #[error(
        "LOF reference {}: shape [{m}, {cols}], expected [m, {}] (latent_dim {dim} + 2)",
        path.display(),
        dim + 2
    )]
    FileShape {
        path: PathBuf,
        m: usize,
        cols: usize,
        dim: usize,
    },
}

/// The fitted LOF reference set; see the module documentation.
#[derive(Debug, Clone, Serialize)]
pub struct LofReference {
    /// `[m x dim]`, row-major.
    points: Vec<f64>,
    dim: usize,
    /// `[m]`: distance to the k-th nearest other reference point.
    k_distance: Vec<f64>,
    /// `[m]`: local reachability density.
    lrd: Vec<f64>,
    k: usize,
}

/// Neighbour buffers up to this k live on the stack in [`LofReference::score`].
const STACK_K: usize = 64;

/// One entry of the k-best buffer: squared distance and reference index.
type Nbr = (f64, u32);

impl LofReference {
    /// Wraps a fitted reference: `points` `[m x dim]` row-major, `k_distance` and `lrd` `[m]`.
    /// Checks sizes, `dim, k >= 1`, `m >= k + 1`, every value finite, `k_distance >= 0`,
    /// `lrd > 0`.
    pub fn new(
        points: Vec<f64>,
        dim: usize,
        k_distance: Vec<f64>,
        lrd: Vec<f64>,
        k: usize,
    ) -> Result<Self, LofError> {
        check_points(&points, dim, k)?;
        let m = points.len() / dim;
        for (what, v) in [("k_distance", &k_distance), ("lrd", &lrd)] {
            if v.len() != m {
                return Err(LofError::Shape {
                    what,
                    got: v.len(),
                    expected: m,
                });
            }
        }
        if let Some((index, &value)) = k_distance
            .iter()
            .enumerate()
            .find(|(_, v)| !(v.is_finite() && **v >= 0.0))
        {
            return Err(LofError::BadValue {
                what: "k_distance",
                index,
                value,
                why: "must be finite and >= 0",
            });
        }
        if let Some((index, &value)) = lrd
            .iter()
            .enumerate()
            .find(|(_, v)| !(v.is_finite() && **v > 0.0))
        {
            return Err(LofError::BadValue {
                what: "lrd",
                index,
                value,
                why: "must be finite and > 0",
            });
        }
        Ok(Self {
            points,
            dim,
            k_distance,
            lrd,
            k,
        })
    }

    /// Reads a bundle's `lof_reference.npy`: float64 `[m, dim + 2]`, columns `0..dim` the point,
    /// `dim` its k-distance, `dim + 1` its lrd (C or Fortran order), then validates as [`new`](Self::new).
    pub fn from_npy(path: &Path, dim: usize, k: usize) -> Result<Self, LofError> {
        let arr: ndarray::Array2<f64> =
            ndarray_npy::read_npy(path).map_err(|source| LofError::Read {
                path: path.to_path_buf(),
                source,
            })?;
        let (m, cols) = arr.dim();
        if cols != dim + 2 {
            return Err(LofError::FileShape {
                path: path.to_path_buf(),
                m,
                cols,
                dim,
            });
        }
        let mut points = Vec::with_capacity(m * dim);
        let mut k_distance = Vec::with_capacity(m);
        let mut lrd = Vec::with_capacity(m);
        for row in arr.rows() {
            points.extend(row.iter().take(dim));
            k_distance.push(row[dim]);
            lrd.push(row[dim + 1]);
        }
        Self::new(points, dim, k_distance, lrd, k)
    }

    /// Fits on `points` `[m x dim]` as scikit-learn's `fit` does: each point's k nearest *other*
    /// points give its k-distance and then its lrd. O(m^2 dim).
    pub fn fit(points: Vec<f64>, dim: usize, k: usize) -> Result<Self, LofError> {
        check_points(&points, dim, k)?;
        let (k_distance, lrd) = fit_stats(&points, dim, k);
        Self::new(points, dim, k_distance, lrd, k)
    }

    /// Recomputes k-distance and lrd from the points (as [`fit`](Self::fit)) and checks the stored
    /// ones against them: `|stored - recomputed| <= rtol * |recomputed|` (1e-9 is ample for a
    /// file written by scikit-learn). Catches a reference fitted with another k than the manifest
    /// says, or columns out of order. O(m^2 dim): about 0.1 s at m = 2000, d = 28.
    pub fn check_consistency(&self, rtol: f64) -> Result<(), LofError> {
        let (k_distance, lrd) = fit_stats(&self.points, self.dim, self.k);
        for (what, stored, fresh) in [
            ("k_distance", &self.k_distance, &k_distance),
            ("lrd", &self.lrd, &lrd),
        ] {
            for (index, (&s, &f)) in stored.iter().zip(fresh).enumerate() {
                // Written so that a NaN comparison fails (cannot happen after `new`, but be safe).
                let ok = (s - f).abs() <= rtol * f.abs();
                if !ok {
                    return Err(LofError::Inconsistent {
                        what,
                        index,
                        stored: s,
                        recomputed: f,
                        k: self.k,
                    });
                }
            }
        }
        Ok(())
    }
    /// LOF of one point `x` (`dim` values): `-score_samples(x)`. NaN when `x` has the wrong
    /// length or a non-finite value (NaN sorts as most-OOD in the median filter, so a broken
    /// latent disengages the gate rather than panicking the server).
    pub fn score(&self, x: &[f64]) -> f64 {
        if self.k <= STACK_K {
            let mut buf = [(0.0, 0u32); STACK_K];
            self.score_with(x, &mut buf[..self.k])
        } else {
            let mut buf = vec![(0.0, 0u32); self.k];
            self.score_with(x, &mut buf)
        }
    }

    /// [`score`](Self::score) of each row of `xs` (`[n x dim]` row-major), one buffer for all.
    ///
    /// # Panics
    /// If `xs.len()` is not a multiple of `dim`.
    pub fn score_batch(&self, xs: &[f64]) -> Vec<f64> {
        // (Not `is_multiple_of`: that needs Rust 1.87, the workspace says 1.85.)
        assert!(
            xs.len() / self.dim * self.dim == xs.len(),
            "score_batch: {} values is not a multiple of dim {}",
            xs.len(),
            self.dim
        );
        let mut buf = vec![(0.0, 0u32); self.k];
        xs.chunks_exact(self.dim)
            .map(|x| self.score_with(x, &mut buf))
            .collect()
    }

    /// Leave-self-out LOF of every reference point (`-negative_outlier_factor_`), in order.
    /// The threshold is the 99.5th percentile of these. O(m^2 dim).
    pub fn training_scores(&self) -> Vec<f64> {
        let mut buf = vec![(0.0, 0u32); self.k];
        (0..self.len())
            .map(|i| {
                let x = &self.points[i * self.dim..(i + 1) * self.dim];
                knn(&self.points, self.dim, x, Some(i), &mut buf);
                let k = self.k as f64;
                buf.iter()
                    .map(|&(_, o)| self.lrd[o as usize] / self.lrd[i])
                    .sum::<f64>()
                    / k
            })
            .collect()
    }

    fn score_with(&self, x: &[f64], buf: &mut [Nbr]) -> f64 {
        if x.len() != self.dim || !x.iter().all(|v| v.is_finite()) {
            return f64::NAN;
        }
        knn(&self.points, self.dim, x, None, buf);
        let k = self.k as f64;
        let reach: f64 = buf
            .iter()
            .map(|&(d2, o)| self.k_distance[o as usize].max(d2.sqrt()))
            .sum();
        let lrd_x = 1.0 / (reach / k + 1e-10);
        buf.iter()
            .map(|&(_, o)| self.lrd[o as usize] / lrd_x)
            .sum::<f64>()
            / k
    }

    /// Number of reference points `m`.
    pub fn len(&self) -> usize {
        self.k_distance.len()
    }

    /// Never true: a reference has at least k + 1 >= 2 points.
    pub fn is_empty(&self) -> bool {
        self.k_distance.is_empty()
    }

    /// Latent dimension.
    pub fn dim(&self) -> usize {
        self.dim
    }

    /// Number of neighbours.
    pub fn k(&self) -> usize {
        self.k
    }

    /// Reference points, `[m x dim]` row-major.
    pub fn points(&self) -> &[f64] {
        &self.points
    }

    /// Stored k-distances `[m]`.
    pub fn k_distance(&self) -> &[f64] {
        &self.k_distance
    }

    /// Stored local reachability densities `[m]`.
    pub fn lrd(&self) -> &[f64] {
        &self.lrd
    }
}

/// k-distance and lrd of every point of a (checked) reference, as scikit-learn's `fit`.
fn fit_stats(points: &[f64], dim: usize, k: usize) -> (Vec<f64>, Vec<f64>) {
    let m = points.len() / dim;
    let mut buf = vec![(0.0, 0u32); k];
    // Neighbour lists [m x k] and distances, then k_distance = last distance of each row.
    let mut nbr_idx = vec![0u32; m * k];
    let mut nbr_dist = vec![0.0; m * k];
    for i in 0..m {
        knn(
            points,
            dim,
            &points[i * dim..(i + 1) * dim],
            Some(i),
            &mut buf,
        );
        for (j, &(d2, o)) in buf.iter().enumerate() {
            nbr_idx[i * k + j] = o;
            nbr_dist[i * k + j] = d2.sqrt();
        }
    }
    let k_distance: Vec<f64> = (0..m).map(|i| nbr_dist[i * k + k - 1]).collect();
    let lrd: Vec<f64> = (0..m)
        .map(|i| {
            let reach: f64 = (0..k)
                .map(|j| {
                    let o = nbr_idx[i * k + j] as usize;
                    k_distance[o].max(nbr_dist[i * k + j])
                })
                .sum();
            1.0 / (reach / k as f64 + 1e-10)
        })
        .collect();
    (k_distance, lrd)
}

fn check_points(points: &[f64], dim: usize, k: usize) -> Result<(), LofError> {
    if dim == 0 || k == 0 {
        return Err(LofError::ZeroParameter { dim, k });
    }
    if points.len() / dim * dim != points.len() {
        return Err(LofError::Shape {
            what: "points",
            got: points.len(),
            expected: points.len().div_ceil(dim) * dim,
        });
    }
    let m = points.len() / dim;
    if m < k + 1 {
        return Err(LofError::TooFewPoints { m, k });
    }
    if u32::try_from(m).is_err() {
        return Err(LofError::TooManyPoints { m });
    }
    if let Some((index, &value)) = points.iter().enumerate().find(|(_, v)| !v.is_finite()) {
        return Err(LofError::BadValue {
            what: "points",
            index,
            value,
            why: "must be finite",
        });
    }
    Ok(())
}

/// Fills `buf` (length k, k <= m - [skip is Some]) with the k nearest rows of `points` to `x`,
/// ascending by (squared distance, index), skipping row `skip`. `x` must be finite.
fn knn(points: &[f64], dim: usize, x: &[f64], skip: Option<usize>, buf: &mut [Nbr]) {
    let k = buf.len();
    debug_assert!(k >= 1);
    let mut filled = 0usize;
    let mut worst = f64::INFINITY; // squared distance of the current k-th (inf until filled)
    for (j, y) in points.chunks_exact(dim).enumerate() {
        if Some(j) == skip {
            continue;
        }
        let Some(d2) = sq_dist_bounded(x, y, worst) else {
            continue;
        };
        // Insert keeping (d2, index) order: after all entries with distance <= d2 (indices are
        // visited ascending, so equal distances stay in index order).
        let len = filled.min(k);
        let at = buf[..len].partition_point(|&(d, _)| d <= d2);
        if at >= k {
            continue; // only possible when equal to the k-th: the lower index keeps its place
        }
        let end = if filled < k { filled } else { k - 1 };
        buf.copy_within(at..end, at + 1);
        buf[at] = (d2, j as u32);
        if filled < k {
            filled += 1;
        }
        if filled == k {
            worst = buf[k - 1].0;
        }
    }
    debug_assert_eq!(filled, k, "knn: fewer than k candidate points");
}

/// Squared distance, or None once a partial sum exceeds `bound` (then the full one would too).
/// A distance equal to `bound` is returned (the caller keeps the lower index on ties).
#[inline]
fn sq_dist_bounded(x: &[f64], y: &[f64], bound: f64) -> Option<f64> {
    const CHUNK: usize = 8;
    let mut acc = 0.0;
    let mut xc = x.chunks_exact(CHUNK);
    let mut yc = y.chunks_exact(CHUNK);
    for (a, b) in (&mut xc).zip(&mut yc) {
        // Four independent accumulators so the loop pipelines / vectorises.
        let mut s = [0.0; 4];
        for l in 0..4 {
            let d0 = a[l] - b[l];
            let d1 = a[l + 4] - b[l + 4];
            s[l] = d0 * d0 + d1 * d1; // no mul_add: without target FMA it is a libm call
        }
        acc += (s[0] + s[1]) + (s[2] + s[3]);
        if acc > bound {
            return None;
        }
    }
    for (a, b) in xc.remainder().iter().zip(yc.remainder()) {
        let d = a - b;
        acc += d * d;
    }
    if acc > bound { None } else { Some(acc) }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Deterministic pseudo-random points (xorshift), values in [-1, 1).
    fn pts(n: usize, seed: u64) -> Vec<f64> {
        let mut s = seed | 1;
        (0..n)
            .map(|_| {
                s ^= s << 13;
                s ^= s >> 7;
                s ^= s << 17;
                (s >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0
            })
            .collect()
    }

    /// Straightforward reference: full sort of all distances.
    fn naive_knn(points: &[f64], dim: usize, x: &[f64], skip: Option<usize>, k: usize) -> Vec<Nbr> {
        let mut all: Vec<Nbr> = points
            .chunks_exact(dim)
            .enumerate()
            .filter(|(j, _)| Some(*j) != skip)
            .map(|(j, y)| {
                let d2: f64 = x.iter().zip(y).map(|(a, b)| (a - b) * (a - b)).sum();
                (d2, j as u32)
            })
            .collect();
        all.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        all.truncate(k);
        all
    }

    #[test]
    fn knn_matches_naive() {
        for &(m, dim, k) in &[
            (50, 3, 5),
            (200, 28, 20),
            (21, 28, 20),
            (30, 7, 1),
            (64, 9, 10),
        ] {
            let p = pts(m * dim, 12345 + m as u64);
            let q = pts(10 * dim, 999);
            let mut buf = vec![(0.0, 0u32); k];
            for x in q.chunks_exact(dim) {
                knn(&p, dim, x, None, &mut buf);
                let want = naive_knn(&p, dim, x, None, k);
                for (a, b) in buf.iter().zip(&want) {
                    assert_eq!(a.1, b.1);
                    assert!((a.0 - b.0).abs() <= 1e-12 * b.0);
                }
            }
            for i in 0..m.min(20) {
                knn(&p, dim, &p[i * dim..(i + 1) * dim], Some(i), &mut buf);
                let want = naive_knn(&p, dim, &p[i * dim..(i + 1) * dim], Some(i), k);
                assert_eq!(
                    buf.iter().map(|b| b.1).collect::<Vec<_>>(),
                    want.iter().map(|b| b.1).collect::<Vec<_>>()
                );
            }
        }
    }

    #[test]
    fn knn_ties_lower_index_first() {
        // Points on a line at integer positions, duplicates included; query at 0.
        let p = vec![2.0, 1.0, -1.0, 1.0, 0.0, -2.0, 0.0];
        let mut buf = vec![(0.0, 0u32); 4];
        knn(&p, 1, &[0.0], None, &mut buf);
        assert_eq!(
            buf.iter().map(|b| b.1).collect::<Vec<_>>(),
            vec![4, 6, 1, 2]
        );
        knn(&p, 1, &[0.0], Some(4), &mut buf);
        assert_eq!(
            buf.iter().map(|b| b.1).collect::<Vec<_>>(),
            vec![6, 1, 2, 3]
        );
    }

    #[test]
    fn fit_then_scores_consistent() {
        let (m, dim, k) = (120, 5, 10);
        let p = pts(m * dim, 77);
        let lof = LofReference::fit(p.clone(), dim, k).expect("fit");
        assert_eq!((lof.len(), lof.dim(), lof.k()), (m, dim, k));
        // score() of a point far away is large, of the centre about 1.
        assert!(lof.score(&[10.0; 5]) > 5.0);
        let centre = lof.score(&[0.0; 5]);
        assert!(centre > 0.5 && centre < 1.5, "{centre}");
        // batch == single
        let q = pts(7 * dim, 5);
        let batch = lof.score_batch(&q);
        for (i, x) in q.chunks_exact(dim).enumerate() {
            assert_eq!(batch[i], lof.score(x));
        }
        // training scores are finite and average about 1
        let t = lof.training_scores();
        assert_eq!(t.len(), m);
        let mean = t.iter().sum::<f64>() / m as f64;
        assert!(mean > 0.8 && mean < 1.3, "{mean}");
        // the heap path (k > STACK_K) agrees with the stack path's formula
        let big = LofReference::fit(pts(100 * 2, 3), 2, 70).expect("fit");
        let x = [0.1, -0.2];
        assert_eq!(big.score(&x), big.score_batch(&x)[0]);
    }

    #[test]
    fn bad_inputs() {
        let lof = LofReference::fit(pts(30 * 2, 1), 2, 3).expect("fit");
        assert!(lof.score(&[0.0]).is_nan());
        assert!(lof.score(&[0.0, f64::NAN]).is_nan());
        assert!(lof.score(&[f64::INFINITY, 0.0]).is_nan());
        assert!(matches!(
            LofReference::fit(pts(3 * 2, 1), 2, 3),
            Err(LofError::TooFewPoints { m: 3, k: 3 })
        ));
        assert!(LofReference::fit(pts(4 * 2, 1), 2, 3).is_ok());
        assert!(matches!(
            LofReference::fit(pts(7, 1), 2, 3),
            Err(LofError::Shape { .. })
        ));
        assert!(matches!(
            LofReference::fit(vec![], 0, 3),
            Err(LofError::ZeroParameter { .. })
        ));
        assert!(matches!(
            LofReference::fit(pts(8, 1), 2, 0),
            Err(LofError::ZeroParameter { .. })
        ));
        let mut p = pts(8, 1);
        p[5] = f64::NAN;
        assert!(matches!(
            LofReference::fit(p, 2, 3),
            Err(LofError::BadValue {
                what: "points",
                index: 5,
                ..
            })
        ));
        let p = pts(8, 1);
        assert!(matches!(
            LofReference::new(p.clone(), 2, vec![1.0; 3], vec![1.0; 4], 3),
            Err(LofError::Shape {
                what: "k_distance",
                ..
            })
        ));
        assert!(matches!(
            LofReference::new(p.clone(), 2, vec![1.0; 4], vec![1.0, 0.0, 1.0, 1.0], 3),
            Err(LofError::BadValue {
                what: "lrd",
                index: 1,
                ..
            })
        ));
        assert!(matches!(
            LofReference::new(p, 2, vec![1.0, -1.0, 1.0, 1.0], vec![1.0; 4], 3),
            Err(LofError::BadValue {
                what: "k_distance",
                index: 1,
                ..
            })
        ));
    }

    #[test]
    fn duplicates_do_not_blow_up() {
        // More duplicates than k: k-distance 0, lrd 1e10, as in scikit-learn.
        let mut p = vec![0.5; 6 * 2];
        p.extend(pts(20 * 2, 9));
        let lof = LofReference::fit(p, 2, 3).expect("fit");
        assert_eq!(lof.k_distance()[0], 0.0);
        assert!((lof.lrd()[0] - 1e10).abs() < 1.0);
        assert!((lof.score(&[0.5, 0.5]) - 1.0).abs() < 1e-12);
        assert!(lof.training_scores().iter().all(|s| s.is_finite()));
    }
}
