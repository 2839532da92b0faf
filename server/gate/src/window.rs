//! Per-stream ring buffer: frames of 1..n samples in, windows every `hop` samples out, with the
//! input checks a stream needs before anything reaches a model.
//!
//! Checks, in the order they run:
//! - layout: a frame holds a whole number of samples (`values % channels == 0`, at least one);
//! - sequence: a frame whose first sequence number is below the next expected one is reordered or
//!   duplicated (dropped, the buffer kept); one above it leaves a gap of missing samples (a sensor
//!   fault: the buffer restarts from this frame);
//! - values: every value finite and inside its channel's valid range `[min, max]` (otherwise the
//!   frame is invalid input: dropped, and the buffer restarts since the signal is no longer
//!   continuous);
//! - per window: a sample at a channel's rail (`<= min` or `>= max`) is saturation, a channel whose
//!   175 values are all bit-identical is frozen; both are sensor faults (no inference).

use crate::manifest::ChannelSpec;

/// Why a frame or window produced no window to score.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Problem {
    /// A malformed message: wrong length, NaN, out of range, reordered sequence numbers.
    InvalidInput,
    /// The sensors misbehave: frozen channel, saturation, gap in the samples.
    SensorFault,
}

/// What one pushed frame produced, in stream order.
#[derive(Debug, Clone, PartialEq)]
pub enum Item {
    /// A complete raw window, sample-major `[window, channels]`, ending at sample `seq`.
    Window { seq: u64, samples: Vec<f32> },
    /// A problem found at sample `seq`.
    Problem {
        seq: u64,
        problem: Problem,
        detail: String,
    },
}

/// What [`WindowBuffer::push`] did with a frame.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Pushed {
    /// The frame's samples entered the buffer.
    pub accepted: bool,
    /// The buffer restarted (a gap before the frame, or invalid values in it): the signal's
    /// history before this point is gone.
    pub restarted: bool,
}

#[derive(Debug, Clone)]
pub struct WindowBuffer {
    names: Vec<String>,
    lo: Vec<f32>,
    hi: Vec<f32>,
    window: usize,
    hop: usize,
    /// `window` rows of `channels` values; row `head` is the next to write.
    ring: Vec<f32>,
    saturated: Vec<bool>,
    saturated_count: usize,
    head: usize,
    filled: usize,
    since_emit: usize,
    next_seq: Option<u64>,
    /// Whether emitted windows carry a copy of their samples (full-window scoring needs it; the
    /// incremental path has already seen every sample and only needs the window's position).
    copy_windows: bool,
}

impl WindowBuffer {
    pub fn new(channels: &[ChannelSpec], window: usize, hop: usize) -> Self {
        let c = channels.len();
        Self {
            names: channels.iter().map(|c| c.name.clone()).collect(),
            lo: channels.iter().map(|c| c.min as f32).collect(),
            hi: channels.iter().map(|c| c.max as f32).collect(),
            window,
            hop: hop.max(1),
            ring: vec![0.0; window * c],
            saturated: vec![false; window],
            saturated_count: 0,
            head: 0,
            filled: 0,
            since_emit: 0,
            next_seq: None,
            copy_windows: true,
        }
    }

    /// `false`: emitted `Item::Window`s carry no samples (the checks still run on the ring).
    pub fn set_copy_windows(&mut self, on: bool) {
        self.copy_windows = on;
    }

    pub fn channels(&self) -> usize {
        self.names.len()
    }

    /// Samples currently held (at most `window`).
    pub fn filled(&self) -> usize {
        self.filled
    }

    /// Forgets the buffered samples (the next window needs `window` new samples).
    pub fn restart(&mut self) {
        self.filled = 0;
        self.since_emit = 0;
        self.head = 0;
        self.saturated.iter_mut().for_each(|s| *s = false);
        self.saturated_count = 0;
    }

    /// Accounts for a frame of `n` samples starting at `seq` that was refused before it reached
    /// the buffer (too large, faster than real time): its samples are lost, so the buffer
    /// restarts, and the next frame is expected right after it (no second report as a gap).
    pub fn skip(&mut self, seq: u64, n: u64) {
        self.restart();
        let end = seq.saturating_add(n);
        self.next_seq = Some(self.next_seq.map_or(end, |e| e.max(end)));
    }

    /// The buffered samples, oldest first (row-major `filled x channels`).
    pub fn recent_rows(&self) -> Vec<f32> {
        let c = self.channels();
        if self.filled == self.window {
            let split = self.head * c;
            let mut rows = Vec::with_capacity(self.ring.len());
            rows.extend_from_slice(&self.ring[split..]);
            rows.extend_from_slice(&self.ring[..split]);
            rows
        } else {
            // After a restart the ring fills from row 0.
            self.ring[..self.filled * c].to_vec()
        }
    }

    /// Pushes a frame of `samples.len() / channels` samples whose first sample is `seq`.
    pub fn push(&mut self, seq: u64, samples: &[f32], out: &mut Vec<Item>) -> Pushed {
        let c = self.channels();
        let mut pushed = Pushed::default();
        if samples.is_empty() || !samples.len().is_multiple_of(c) {
            out.push(Item::Problem {
                seq,
                problem: Problem::InvalidInput,
                detail: format!(
                    "frame has {} values, not a positive multiple of {c} channels",
                    samples.len()
                ),
            });
            return pushed;
        }
        let n = (samples.len() / c) as u64;
        // The next expected sequence number must exist: a frame may end at u64::MAX - 1 at most.
        if seq.checked_add(n).is_none() {
            out.push(Item::Problem {
                seq,
                problem: Problem::InvalidInput,
                detail: format!(
                    "frame of {n} samples at sample {seq} runs past the last sequence number \
                     (2^64 - 1): dropped, the stream starts over"
                ),
            });
            self.restart();
            self.next_seq = None;
            pushed.restarted = true;
            return pushed;
        }
        if let Some(expected) = self.next_seq {
            if seq < expected {
                out.push(Item::Problem {
                    seq,
                    problem: Problem::InvalidInput,
                    detail: format!(
                        "frame starts at sample {seq} but sample {expected} was expected \
                         (reordered or duplicated frame, dropped)"
                    ),
                });
                return pushed;
            }
            if seq > expected {
                out.push(Item::Problem {
                    seq,
                    problem: Problem::SensorFault,
                    detail: format!(
                        "gap of {} samples before sample {seq} (expected {expected})",
                        seq - expected
                    ),
                });
                self.restart();
                pushed.restarted = true;
            }
        }
        self.next_seq = Some(seq + n);
        if let Some((i, ch, v)) = self.first_invalid(samples) {
            self.restart();
            pushed.restarted = true;
            let name = &self.names[ch];
            let detail = if v.is_finite() {
                format!(
                    "channel {name} is {v} at sample {}, outside its valid range [{}, {}]",
                    seq + i as u64,
                    self.lo[ch],
                    self.hi[ch]
                )
            } else {
                format!("channel {name} is {v} at sample {}", seq + i as u64)
            };
            out.push(Item::Problem {
                seq: seq + i as u64,
                problem: Problem::InvalidInput,
                detail,
            });
            return pushed;
        }
        pushed.accepted = true;
        for (i, row) in samples.chunks_exact(c).enumerate() {
            self.write_row(row);
            if self.filled == self.window && self.since_emit >= self.hop {
                self.since_emit = 0;
                out.push(self.emit(seq + i as u64));
            }
        }
        pushed
    }

    /// Checks a whole window (`[window, channels]`, sample-major) ending at `seq`, as the frames
    /// path would; the window does not touch the ring.
    pub fn check_window(&self, seq: u64, samples: &[f32]) -> Result<(), Item> {
        let c = self.channels();
        if samples.len() != self.window * c {
            return Err(Item::Problem {
                seq,
                problem: Problem::InvalidInput,
                detail: format!(
                    "window has {} values, expected {} samples x {c} channels = {}",
                    samples.len(),
                    self.window,
                    self.window * c
                ),
            });
        }
        if let Some((i, ch, v)) = self.first_invalid(samples) {
            return Err(Item::Problem {
                seq,
                problem: Problem::InvalidInput,
                detail: format!(
                    "channel {} is {v} at window sample {i}, outside its valid range [{}, {}]",
                    self.names[ch], self.lo[ch], self.hi[ch]
                ),
            });
        }
        let saturated = samples.chunks_exact(c).any(|row| self.row_saturated(row));
        self.window_faults(seq, samples, saturated)
    }

    fn first_invalid(&self, samples: &[f32]) -> Option<(usize, usize, f32)> {
        let c = self.channels();
        for (i, row) in samples.chunks_exact(c).enumerate() {
            for (ch, &v) in row.iter().enumerate() {
                // NaN fails both comparisons.
                if v.is_nan() || v < self.lo[ch] || v > self.hi[ch] {
                    return Some((i, ch, v));
                }
            }
        }
        None
    }

    fn row_saturated(&self, row: &[f32]) -> bool {
        row.iter()
            .enumerate()
            .any(|(ch, &v)| v <= self.lo[ch] || v >= self.hi[ch])
    }

    fn write_row(&mut self, row: &[f32]) {
        let c = self.channels();
        let sat = self.row_saturated(row);
        if self.saturated[self.head] {
            self.saturated_count -= 1;
        }
        self.saturated[self.head] = sat;
        if sat {
            self.saturated_count += 1;
        }
        self.ring[self.head * c..(self.head + 1) * c].copy_from_slice(row);
        self.head = (self.head + 1) % self.window;
        self.filled = (self.filled + 1).min(self.window);
        self.since_emit = self.since_emit.saturating_add(1);
    }

    fn emit(&self, seq: u64) -> Item {
        // The ring holds exactly the window (in rotated order, which the frozen-channel check does
        // not depend on), so the checks need no copy.
        if let Err(problem) = self.window_faults(seq, &self.ring, self.saturated_count > 0) {
            return problem;
        }
        let mut samples = Vec::new();
        if self.copy_windows {
            // Oldest sample first: rows head..window then 0..head.
            let split = self.head * self.channels();
            samples.reserve_exact(self.ring.len());
            samples.extend_from_slice(&self.ring[split..]);
            samples.extend_from_slice(&self.ring[..split]);
        }
        Item::Window { seq, samples }
    }

    fn window_faults(&self, seq: u64, samples: &[f32], saturated: bool) -> Result<(), Item> {
        if saturated {
            return Err(Item::Problem {
                seq,
                problem: Problem::SensorFault,
                detail: "a channel is saturated (at its rail) within the window".into(),
            });
        }
        if let Some(ch) = frozen_channel(samples, self.channels()) {
            return Err(Item::Problem {
                seq,
                problem: Problem::SensorFault,
                detail: format!(
                    "channel {} is frozen (constant over the {}-sample window)",
                    self.names[ch], self.window
                ),
            });
        }
        Ok(())
    }
}

/// The first channel whose values are all bit-identical across the sample-major window.
fn frozen_channel(samples: &[f32], c: usize) -> Option<usize> {
    let first = &samples[..c];
    (0..c).find(|&ch| {
        samples
            .chunks_exact(c)
            .all(|row| row[ch].to_bits() == first[ch].to_bits())
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn specs(c: usize) -> Vec<ChannelSpec> {
        (0..c)
            .map(|i| ChannelSpec {
                name: format!("ch{i}"),
                unit: "u".into(),
                min: -10.0,
                max: 10.0,
            })
            .collect()
    }

    /// A varying, valid sample for time step `t`.
    fn sample(t: u64, c: usize) -> Vec<f32> {
        (0..c)
            .map(|ch| ((t as f32) * 0.37 + ch as f32).sin() * 3.0)
            .collect()
    }

    fn windows(items: &[Item]) -> Vec<u64> {
        items
            .iter()
            .filter_map(|i| match i {
                Item::Window { seq, .. } => Some(*seq),
                Item::Problem { .. } => None,
            })
            .collect()
    }

    #[test]
    fn emits_every_hop_after_the_first_full_window() {
        let mut b = WindowBuffer::new(&specs(2), 5, 2);
        let mut out = Vec::new();
        for t in 0..12 {
            b.push(t, &sample(t, 2), &mut out);
        }
        assert_eq!(windows(&out), vec![4, 6, 8, 10]);
    }

    #[test]
    fn multi_sample_frames_give_the_same_windows_in_order() {
        let mut a = WindowBuffer::new(&specs(3), 4, 1);
        let mut b = WindowBuffer::new(&specs(3), 4, 1);
        let (mut oa, mut ob) = (Vec::new(), Vec::new());
        let all: Vec<f32> = (0..10).flat_map(|t| sample(t, 3)).collect();
        for t in 0..10u64 {
            a.push(t, &sample(t, 3), &mut oa);
        }
        b.push(0, &all[..9], &mut ob);
        b.push(3, &all[9..], &mut ob);
        assert_eq!(oa, ob);
        // The window ending at sample 5 holds samples 2..=5, oldest first.
        let Some(Item::Window { samples, .. }) =
            oa.iter().find(|i| matches!(i, Item::Window { seq: 5, .. }))
        else {
            panic!("no window at 5: {oa:?}");
        };
        assert_eq!(samples[..], all[2 * 3..6 * 3]);
    }

    #[test]
    fn ragged_frame_is_invalid_input_and_keeps_the_buffer() {
        let mut b = WindowBuffer::new(&specs(2), 3, 1);
        let mut out = Vec::new();
        b.push(0, &sample(0, 2), &mut out);
        b.push(1, &[1.0, 2.0, 3.0], &mut out);
        assert!(matches!(
            out[0],
            Item::Problem {
                problem: Problem::InvalidInput,
                ..
            }
        ));
        assert_eq!(b.filled(), 1);
        b.push(1, &[], &mut out);
        assert_eq!(out.len(), 2);
    }

    #[test]
    fn nan_and_out_of_range_name_channel_and_sample() {
        let mut b = WindowBuffer::new(&specs(2), 3, 1);
        let mut out = Vec::new();
        b.push(7, &[0.5, 0.5, 0.5, f32::NAN], &mut out);
        let Item::Problem {
            seq,
            problem,
            detail,
        } = &out[0]
        else {
            panic!()
        };
        assert_eq!((*seq, *problem), (8, Problem::InvalidInput));
        assert!(detail.contains("ch1") && detail.contains("NaN"), "{detail}");
        b.push(9, &[11.0, 0.0], &mut out);
        let Item::Problem { detail, .. } = &out[1] else {
            panic!()
        };
        assert!(detail.contains("outside its valid range"), "{detail}");
        // The bad frames advanced the expected sequence: no gap reported for sample 10.
        b.push(10, &[0.1, 0.2], &mut out);
        assert_eq!(out.len(), 2);
    }

    #[test]
    fn gap_and_reorder_are_detected() {
        let mut b = WindowBuffer::new(&specs(1), 3, 1);
        let mut out = Vec::new();
        for t in 0..4 {
            b.push(t, &sample(t, 1), &mut out);
        }
        assert_eq!(windows(&out), vec![2, 3]);
        b.push(2, &sample(2, 1), &mut out); // duplicate
        assert!(matches!(
            out.last(),
            Some(Item::Problem {
                problem: Problem::InvalidInput,
                ..
            })
        ));
        b.push(9, &sample(9, 1), &mut out); // gap of 5
        let Some(Item::Problem {
            problem, detail, ..
        }) = out.last()
        else {
            panic!()
        };
        assert_eq!(*problem, Problem::SensorFault);
        assert!(detail.contains("gap of 5"), "{detail}");
        assert_eq!(
            b.filled(),
            1,
            "the buffer restarts from the frame after the gap"
        );
    }

    #[test]
    fn saturation_and_frozen_channel_are_sensor_faults() {
        let mut b = WindowBuffer::new(&specs(2), 4, 1);
        let mut out = Vec::new();
        for t in 0..4u64 {
            let mut s = sample(t, 2);
            if t == 1 {
                s[0] = 10.0; // at the rail
            }
            b.push(t, &s, &mut out);
        }
        assert!(
            matches!(&out[0], Item::Problem { problem: Problem::SensorFault, detail, .. } if detail.contains("saturated"))
        );
        // Once the saturated sample leaves the window, windows flow again.
        for t in 4..6u64 {
            b.push(t, &sample(t, 2), &mut out);
        }
        assert!(matches!(out.last(), Some(Item::Window { seq: 5, .. })));
        let mut f = WindowBuffer::new(&specs(2), 4, 1);
        let mut out = Vec::new();
        for t in 0..4u64 {
            f.push(t, &[1.5, sample(t, 2)[1]], &mut out);
        }
        assert!(
            matches!(&out[0], Item::Problem { problem: Problem::SensorFault, detail, .. } if detail.contains("ch0 is frozen"))
        );
    }

    #[test]
    fn whole_windows_are_checked_like_frames() {
        let b = WindowBuffer::new(&specs(2), 3, 1);
        let good: Vec<f32> = (0..3).flat_map(|t| sample(t, 2)).collect();
        assert!(b.check_window(2, &good).is_ok());
        assert!(b.check_window(2, &good[..4]).is_err());
        let mut nan = good.clone();
        nan[3] = f32::NAN;
        assert!(matches!(
            b.check_window(2, &nan),
            Err(Item::Problem {
                problem: Problem::InvalidInput,
                ..
            })
        ));
    }
}
