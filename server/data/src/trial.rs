//! A trial in memory: its samples ([`Trial`]) and per-sample labels ([`Labels`]), as the reader
//! returns them and the writer takes them.

use crate::TrialMeta;

/// Per-sample labels of a trial (all vectors have one entry per sample).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Labels {
    pub activity: Vec<String>,
    pub ood: Vec<bool>,
    pub l_phase: Vec<Option<f32>>,
    pub r_phase: Vec<Option<f32>>,
}

impl Labels {
    pub fn with_capacity(n: usize) -> Self {
        Labels {
            activity: Vec::with_capacity(n),
            ood: Vec::with_capacity(n),
            l_phase: Vec::with_capacity(n),
            r_phase: Vec::with_capacity(n),
        }
    }
    pub fn len(&self) -> usize {
        self.activity.len()
    }
    pub fn is_empty(&self) -> bool {
        self.activity.is_empty()
    }
    pub fn push(&mut self, activity: &str, ood: bool, l: Option<f32>, r: Option<f32>) {
        self.activity.push(activity.to_string());
        self.ood.push(ood);
        self.l_phase.push(l);
        self.r_phase.push(r);
    }
}

/// One loaded trial.
#[derive(Debug, Clone, PartialEq)]
pub struct Trial {
    pub meta: TrialMeta,
    /// Number of channels (= the index's channel count).
    pub channels: usize,
    /// Row-major `[samples x channels]`.
    pub data: Vec<f32>,
    pub labels: Option<Labels>,
    /// The optional `seq` column: sample index in the recording (a jump means missing samples).
    pub seq: Option<Vec<u64>>,
}

impl Trial {
    pub fn samples(&self) -> usize {
        self.data.len().checked_div(self.channels).unwrap_or(0)
    }
    /// Row `i` (all channels of sample `i`).
    pub fn row(&self, i: usize) -> &[f32] {
        &self.data[i * self.channels..(i + 1) * self.channels]
    }
    /// One channel as a vector.
    pub fn column(&self, c: usize) -> Vec<f32> {
        self.data
            .iter()
            .skip(c)
            .step_by(self.channels.max(1))
            .copied()
            .collect()
    }
}
