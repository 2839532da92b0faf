//! The causal median filter applied to raw scores before the threshold (METHOD.md, "Median filter").
//!
//! The filter keeps the last `len` scores. Until `len` scores have been pushed it is in warm-up and
//! [`MedianFilter::push`] returns `None` (the gate is disengaged); afterwards every push returns the
//! median of the last `len` scores, the mean of the two middle values when `len` is even (numpy's
//! `np.median`).
//!
//! Implementation: a ring buffer of the window in arrival order plus the same values kept sorted.
//! A push after warm-up removes the oldest value from the sorted copy and inserts the new one, both
//! found by binary search, so a push costs O(log len) comparisons plus one memmove of at most `len`
//! values (88 at hop 1), and never allocates: both buffers are allocated once in [`MedianFilter::new`].
//!
//! NaN: the caller never passes NaN, but the filter must not panic on it. A NaN score is stored as
//! `+inf` ("as OOD as it gets", which fails safe: the gate disengages); it then takes part in the
//! median like any other `+inf`. Infinite scores are kept as they are. The only way to get a NaN
//! out is an even `len` whose two middle values are `-inf` and `+inf` (numpy gives NaN there too).

use serde::Serialize;

/// Causal median over the last `len` scores; see the module documentation.
#[derive(Debug, Clone, Serialize)]
pub struct MedianFilter {
    len: usize,
    /// The window in arrival order; `ring[head]` is the oldest once the filter is warm.
    ring: Vec<f64>,
    head: usize,
    /// The same values as `ring`, ascending (never NaN).
    sorted: Vec<f64>,
}

impl MedianFilter {
    /// A filter over the last `len` scores. `len` must be at least 1; 0 is treated as 1 (a
    /// pass-through filter) rather than panicking.
    pub fn new(len: usize) -> Self {
        let len = len.max(1);
        Self {
            len,
            ring: Vec::with_capacity(len),
            head: 0,
            sorted: Vec::with_capacity(len),
        }
    }

    /// The filter for a stream decided every `hop` samples, from the bundle's
    /// `median_filter: {length, at_hop}`: `len = max(1, round(length * at_hop / hop))`, rounding
    /// half away from zero (computed exactly in integers, so 88 / 16 = 5.5 gives 6).
    /// E.g. `length = 88, at_hop = 1`: hop 1 -> 88, hop 5 -> 18, hop 10 -> 9, hop 16 -> 6.
    /// `hop = 0` is treated as 1 rather than dividing by zero.
    pub fn for_hop(length: usize, at_hop: usize, hop: usize) -> Self {
        Self::new(hop_len(length, at_hop, hop))
    }

    /// Pushes one score. Returns `None` during warm-up (fewer than `len` scores pushed since
    /// creation or the last [`reset`](Self::reset)), then the median of the last `len` scores.
    pub fn push(&mut self, score: f64) -> Option<f64> {
        let v = if score.is_nan() { f64::INFINITY } else { score };
        if self.ring.len() < self.len {
            self.ring.push(v);
            let at = self.sorted.partition_point(|&s| s < v);
            self.sorted.insert(at, v);
            if self.ring.len() < self.len {
                return None;
            }
        } else {
            let old = std::mem::replace(&mut self.ring[self.head], v);
            self.head = (self.head + 1) % self.len;
            // `old` is in `sorted` (same value, never NaN): the first element not below it is an
            // element equal to it (for +-0 possibly the other zero, which is the same value).
            let from = self.sorted.partition_point(|&s| s < old);
            let to = self.sorted.partition_point(|&s| s < v);
            // Replace sorted[from] by v, keeping the order, with a single shift.
            if to > from {
                // v goes after the removed slot: shift (from, to) left by one.
                self.sorted.copy_within(from + 1..to, from);
                self.sorted[to - 1] = v;
            } else {
                // v goes at or before the removed slot: shift [to, from) right by one.
                self.sorted.copy_within(to..from, to + 1);
                self.sorted[to] = v;
            }
        }
        Some(self.median())
    }

    fn median(&self) -> f64 {
        let n = self.sorted.len();
        let mid = n / 2;
        if n % 2 == 1 {
            self.sorted[mid]
        } else {
            (self.sorted[mid - 1] + self.sorted[mid]) / 2.0
        }
    }

    /// Whether `len` scores have been pushed since creation or the last reset (the next push returns
    /// `Some`). Note that `push` returns `Some` already for the push that makes the filter warm.
    pub fn is_warm(&self) -> bool {
        self.ring.len() == self.len
    }

    /// The window length (number of scores the median is taken over).
    pub fn len(&self) -> usize {
        self.len
    }

    /// Never true: a filter always has a window of at least one score. (Present for clippy's
    /// `len_without_is_empty`; use [`is_warm`](Self::is_warm) for the warm-up state.)
    pub fn is_empty(&self) -> bool {
        false
    }

    /// Forgets all scores: back to warm-up, keeping `len` and the buffers' capacity.
    pub fn reset(&mut self) {
        self.ring.clear();
        self.sorted.clear();
        self.head = 0;
    }
}

/// `max(1, round_half_away(length * at_hop / hop))` in exact integer arithmetic.
pub fn hop_len(length: usize, at_hop: usize, hop: usize) -> usize {
    let num = length as u128 * at_hop as u128;
    let den = hop.max(1) as u128;
    // Round half away from zero (all non-negative): up when the remainder is at least half.
    let (q, r) = (num / den, num % den);
    let rounded = q + u128::from(2 * r >= den);
    usize::try_from(rounded).unwrap_or(usize::MAX).max(1)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn naive(window: &[f64]) -> f64 {
        let mut w: Vec<f64> = window
            .iter()
            .map(|&v| if v.is_nan() { f64::INFINITY } else { v })
            .collect();
        w.sort_by(f64::total_cmp);
        let n = w.len();
        if n % 2 == 1 {
            w[n / 2]
        } else {
            (w[n / 2 - 1] + w[n / 2]) / 2.0
        }
    }

    #[test]
    fn hop_rounding() {
        assert_eq!(hop_len(88, 1, 1), 88);
        assert_eq!(hop_len(88, 1, 5), 18); // 17.6
        assert_eq!(hop_len(88, 1, 10), 9); // 8.8
        assert_eq!(hop_len(88, 1, 16), 6); // 5.5, half away from zero
        assert_eq!(hop_len(88, 1, 176), 1); // 0.5 -> 1
        assert_eq!(hop_len(88, 1, 177), 1); // 0.497 -> 0 -> max 1
        assert_eq!(hop_len(88, 1, 1000), 1);
        assert_eq!(hop_len(5, 1, 2), 3); // 2.5 -> 3 (banker's rounding would give 2)
        assert_eq!(hop_len(88, 2, 2), 88);
        assert_eq!(hop_len(44, 2, 1), 88);
        assert_eq!(hop_len(88, 1, 0), 88);
        assert_eq!(hop_len(0, 1, 1), 1);
        assert_eq!(hop_len(usize::MAX, usize::MAX, 1), usize::MAX);
    }

    #[test]
    fn matches_naive_on_pseudo_random_with_ties() {
        // xorshift, values on a coarse grid so that ties are frequent.
        let mut s: u64 = 0x9E37_79B9_7F4A_7C15;
        let mut xs = Vec::new();
        for _ in 0..2000 {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            xs.push((s % 7) as f64 - 3.0);
        }
        xs[100] = f64::NAN;
        xs[500] = f64::NEG_INFINITY;
        xs[501] = f64::INFINITY;
        xs[900] = -0.0;
        for len in [1, 2, 3, 4, 5, 8, 9, 18, 88] {
            let mut f = MedianFilter::new(len);
            for (i, &x) in xs.iter().enumerate() {
                let got = f.push(x);
                if i + 1 < len {
                    assert_eq!(got, None);
                } else {
                    let want = naive(&xs[i + 1 - len..=i]);
                    let got = got.expect("warm");
                    assert!(
                        got == want || (got.is_nan() && want.is_nan()),
                        "len {len} i {i}: {got} vs {want}"
                    );
                }
            }
        }
    }
}
