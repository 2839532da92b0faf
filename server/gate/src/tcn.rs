//! Incremental (sample-by-sample) evaluation of the ensembles' causal dilated TCNs.
//!
//! Why native and not an ONNX "step model": a step model would take each stream's whole layer
//! state as an input and return it as an output, i.e. copy ~100 KB per stream per sample in and
//! out of ONNX Runtime (7 branches x (16x19 + 30x38 + 30x76) floats). Here the state stays in
//! place, in per-layer ring buffers, and one new sample costs one output column per layer
//! (~0.32 M multiply-adds for the paper's 7 x 3 x 30 x 20 ensemble, against ~56 M for a full
//! window). Steps of many streams are batched into one matrix product per layer (and branch).
//!
//! Exactness: a branch's prediction at a window's last sample depends on the last
//! `1 + (K-1) sum(d)` samples only (134 for K=20, d=1,2,4), fewer than the window (175), so it needs
//! no padding and the incremental output equals the full-window output up to float summation order.
//! [`TcnModel::verify`] checks that against the golden scores on load; a bundle that fails runs in
//! full-window mode and says why.
//!
//! Weights come from the bundle's `tcn_weights.npy` (layout in `models/BUNDLE.md` and
//! `models/exogate_train/incremental.py`): per layer `y = scale * relu(conv(x) + bias) + shift`
//! (Conv1d -> ReLU -> BatchNorm1d in eval mode), then a linear head on the last time step, tanh
//! for the gait-phase ensemble.

use std::path::Path;

use serde::{Deserialize, Serialize};

/// The manifest's `incremental` entry.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TcnSpec {
    pub kind: String,
    pub weights: String,
    pub branches: usize,
    pub heads: usize,
    pub channels: usize,
    pub filters: usize,
    pub kernel: usize,
    pub dilations: Vec<usize>,
    pub order: String,
    pub tanh: bool,
}

impl TcnSpec {
    /// Samples one output at the last sample depends on.
    pub fn receptive_field(&self) -> usize {
        1 + (self.kernel - 1) * self.dilations.iter().sum::<usize>()
    }

    fn expected_len(&self) -> usize {
        let (f, k, h) = (self.filters, self.kernel, self.heads);
        let mut cin = self.channels;
        let mut per = 0;
        for _ in &self.dilations {
            per += f * cin * k + 3 * f;
            cin = f;
        }
        self.branches * (per + h * f + h)
    }
}

#[derive(Debug, Clone)]
struct Layer {
    cin: usize,
    dilation: usize,
    /// Ring length of this layer's input: (K-1) d + 1.
    span: usize,
    /// Layer 0: [B*F, C*K] (the input is shared by the branches); later layers: B blocks of
    /// [F, F*K].
    weight: Vec<f32>,
    bias: Vec<f32>,
    scale: Vec<f32>,
    shift: Vec<f32>,
}

/// The weights of one ensemble, ready for batched steps.
#[derive(Debug, Clone)]
pub struct TcnModel {
    pub spec: TcnSpec,
    layers: Vec<Layer>,
    /// [B, H, F]
    head_w: Vec<f32>,
    /// [B, H]
    head_b: Vec<f32>,
}

#[derive(Debug, thiserror::Error)]
pub enum TcnError {
    #[error("incremental spec: {0}")]
    Spec(String),
    #[error("{path}: {message}")]
    Weights { path: String, message: String },
}

/// Per-stream state: the input ring of every layer and the stream's sample counter.
#[derive(Debug, Clone)]
pub struct TcnState {
    t: u64,
    /// rings[l]: [span_l, width_l] with width_0 = C and width_l = B*F for l >= 1.
    rings: Vec<Vec<f32>>,
}

impl TcnState {
    /// State size in bytes (for the memory budget).
    pub fn bytes(&self) -> usize {
        self.rings.iter().map(|r| r.len() * 4).sum::<usize>() + std::mem::size_of::<Self>()
    }

    /// Forgets the history (after a gap): the next outputs are valid once a receptive field of new
    /// samples has been pushed.
    pub fn reset(&mut self) {
        self.t = 0;
        for r in &mut self.rings {
            r.fill(0.0);
        }
    }

    pub fn samples_seen(&self) -> u64 {
        self.t
    }
}

/// Scratch buffers for batched steps (reused across calls; no allocation in steady state).
#[derive(Debug, Default)]
pub struct TcnScratch {
    cols: Vec<f32>,
    out: Vec<f32>,
}

impl TcnModel {
    pub fn load(dir: &Path, spec: &TcnSpec) -> Result<Self, TcnError> {
        let path = dir.join(&spec.weights);
        let err = |message: String| TcnError::Weights {
            path: path.display().to_string(),
            message,
        };
        let arr: ndarray::Array1<f32> =
            ndarray_npy::read_npy(&path).map_err(|e| err(e.to_string()))?;
        Self::from_flat(
            spec.clone(),
            arr.as_slice().ok_or_else(|| err("not contiguous".into()))?,
        )
        .map_err(|e| err(e.to_string()))
    }

    pub fn from_flat(spec: TcnSpec, w: &[f32]) -> Result<Self, TcnError> {
        if spec.kind != "tcn" || spec.order != "conv_relu_bn" {
            return Err(TcnError::Spec(format!(
                "kind {:?} / order {:?} not supported (tcn / conv_relu_bn)",
                spec.kind, spec.order
            )));
        }
        if spec.branches == 0
            || spec.heads == 0
            || spec.channels == 0
            || spec.filters == 0
            || spec.kernel == 0
            || spec.dilations.is_empty()
            || spec.dilations.contains(&0)
        {
            return Err(TcnError::Spec(format!("degenerate shape {spec:?}")));
        }
        if w.len() != spec.expected_len() {
            return Err(TcnError::Spec(format!(
                "{} weights, the spec implies {}",
                w.len(),
                spec.expected_len()
            )));
        }
        let (b, f, k, h, c) = (
            spec.branches,
            spec.filters,
            spec.kernel,
            spec.heads,
            spec.channels,
        );
        let n_layers = spec.dilations.len();
        let mut layers: Vec<Layer> = spec
            .dilations
            .iter()
            .enumerate()
            .map(|(l, &d)| {
                let cin = if l == 0 { c } else { f };
                Layer {
                    cin,
                    dilation: d,
                    span: (k - 1) * d + 1,
                    weight: Vec::with_capacity(b * f * cin * k),
                    bias: Vec::with_capacity(b * f),
                    scale: Vec::with_capacity(b * f),
                    shift: Vec::with_capacity(b * f),
                }
            })
            .collect();
        let mut head_w = Vec::with_capacity(b * h * f);
        let mut head_b = Vec::with_capacity(b * h);
        let mut pos = 0;
        let mut take = |n: usize| {
            let s = &w[pos..pos + n];
            pos += n;
            s
        };
        for _ in 0..b {
            for layer in layers.iter_mut().take(n_layers) {
                let cin = layer.cin;
                // Stored [F, cin, K]; kept tap-major [F, K, cin] so a step's im2col row is a
                // run of contiguous copies out of the ring.
                let w = take(f * cin * k);
                for o in 0..f {
                    for j in 0..k {
                        for ci in 0..cin {
                            layer.weight.push(w[(o * cin + ci) * k + j]);
                        }
                    }
                }
                layer.bias.extend_from_slice(take(f));
                layer.scale.extend_from_slice(take(f));
                layer.shift.extend_from_slice(take(f));
            }
            head_w.extend_from_slice(take(h * f));
            head_b.extend_from_slice(take(h));
        }
        if w.iter().any(|v| !v.is_finite()) {
            return Err(TcnError::Spec("non-finite weight".into()));
        }
        Ok(Self {
            spec,
            layers,
            head_w,
            head_b,
        })
    }

    /// Bytes of one stream's state ([`TcnState::bytes`] of a new state), without allocating one.
    pub fn state_bytes(&self) -> usize {
        let bf = self.spec.branches * self.spec.filters;
        let floats: usize = self
            .layers
            .iter()
            .enumerate()
            .map(|(l, layer)| layer.span * if l == 0 { self.spec.channels } else { bf })
            .sum();
        floats * 4 + std::mem::size_of::<TcnState>()
    }

    pub fn new_state(&self) -> TcnState {
        let (b, f) = (self.spec.branches, self.spec.filters);
        let rings = self
            .layers
            .iter()
            .enumerate()
            .map(|(l, layer)| {
                let width = if l == 0 { self.spec.channels } else { b * f };
                vec![0.0; layer.span * width]
            })
            .collect();
        TcnState { t: 0, rings }
    }

    /// One step for each of `states`: `inputs` holds one standardised sample (C values) per
    /// state; `out` receives [n, B, H] branch outputs (the `branches` tensor of the ONNX model).
    pub fn step(
        &self,
        states: &mut [&mut TcnState],
        inputs: &[f32],
        out: &mut Vec<f32>,
        scratch: &mut TcnScratch,
    ) {
        let n = states.len();
        let (b, f, k, h, c) = (
            self.spec.branches,
            self.spec.filters,
            self.spec.kernel,
            self.spec.heads,
            self.spec.channels,
        );
        debug_assert_eq!(inputs.len(), n * c);
        // Write the new sample into every stream's layer-0 ring.
        for (s, st) in states.iter_mut().enumerate() {
            let span = self.layers[0].span;
            let slot = (st.t % span as u64) as usize;
            st.rings[0][slot * c..(slot + 1) * c].copy_from_slice(&inputs[s * c..(s + 1) * c]);
        }
        let n_layers = self.layers.len();
        for (l, layer) in self.layers.iter().enumerate() {
            let width = if l == 0 { c } else { b * f };
            // Groups: layer 0 is one group of B*F outputs over C inputs; later layers are B groups
            // of F outputs over the group's own F inputs.
            let (groups, gout) = if l == 0 { (1, b * f) } else { (b, f) };
            let kk = layer.cin * k;
            scratch.out.resize(b * f * n, 0.0);
            for g in 0..groups {
                // im2col: [n, K*cin], row s = stream s's taps, tap-major like the weights.
                scratch.cols.resize(n * kk, 0.0);
                for (s, st) in states.iter().enumerate() {
                    let ring = &st.rings[l];
                    let row = &mut scratch.cols[s * kk..(s + 1) * kk];
                    let span = layer.span as u64;
                    for j in 0..k {
                        let back = ((k - 1 - j) * layer.dilation) as u64;
                        let slot = ((st.t + span - back) % span) as usize;
                        let base = slot * width + g * layer.cin;
                        row[j * layer.cin..(j + 1) * layer.cin]
                            .copy_from_slice(&ring[base..base + layer.cin]);
                    }
                }
                let w = &layer.weight[g * gout * kk..(g + 1) * gout * kk];
                // out[s, g*gout + o] (stream-major [n, B*F]) = sum_q w[o, q] * cols[s, q]
                gemm(
                    gout,
                    kk,
                    n,
                    w,
                    &scratch.cols,
                    &mut scratch.out[g * gout..],
                    b * f,
                );
            }
            // Bias, ReLU, BN affine; write into the next ring (or keep for the head).
            let is_last = l + 1 == n_layers;
            for (s, st) in states.iter_mut().enumerate() {
                let y = &mut scratch.out[s * b * f..(s + 1) * b * f];
                for (o, v) in y.iter_mut().enumerate() {
                    *v = layer.scale[o] * (*v + layer.bias[o]).max(0.0) + layer.shift[o];
                }
                if !is_last {
                    let next_slot = (st.t % self.layers[l + 1].span as u64) as usize;
                    st.rings[l + 1][next_slot * b * f..(next_slot + 1) * b * f].copy_from_slice(y);
                }
            }
        }
        out.clear();
        out.reserve(n * b * h);
        for s in 0..n {
            let y = &scratch.out[s * b * f..(s + 1) * b * f];
            for br in 0..b {
                for hh in 0..h {
                    let w = &self.head_w[(br * h + hh) * f..(br * h + hh + 1) * f];
                    let mut acc = self.head_b[br * h + hh];
                    for (wi, yi) in w.iter().zip(&y[br * f..(br + 1) * f]) {
                        acc += wi * yi;
                    }
                    out.push(if self.spec.tanh { acc.tanh() } else { acc });
                }
            }
        }
        for st in states.iter_mut() {
            st.t += 1;
        }
    }

    /// Pushes `samples` (standardised, row-major `n x C`) into one state; returns the branch
    /// outputs `[B, H]` at the last sample.
    pub fn advance(
        &self,
        state: &mut TcnState,
        samples: &[f32],
        scratch: &mut TcnScratch,
    ) -> Vec<f32> {
        let c = self.spec.channels;
        let mut out = Vec::new();
        for row in samples.chunks_exact(c) {
            self.step(&mut [&mut *state], row, &mut out, scratch);
        }
        out
    }
}

/// Tolerance of the incremental-vs-full-window check: relative 1e-4 with an absolute floor of 1e-7
/// (scores near zero).
pub fn within_tolerance(got: f64, want: f64) -> bool {
    (got - want).abs() <= 1e-4 * want.abs().max(1e-3)
}

impl TcnModel {
    /// Streams each golden window (raw, channel-major `[C, W]`) sample by sample through a fresh
    /// state and compares the ensemble-variance score at its last sample with the golden
    /// (full-window ONNX) score. Returns the largest relative deviation, or why it is refused.
    pub fn verify(&self, model: &crate::bundle::GateModel) -> Result<f64, String> {
        let m = &model.manifest;
        let c = m.channels.len();
        let w = m.window;
        if self.spec.channels != c {
            return Err(format!(
                "incremental weights take {} channels, the model {c}",
                self.spec.channels
            ));
        }
        match &m.score {
            crate::manifest::ScoreSpec::EnsembleVariance {
                branches, heads, ..
            } => {
                if *branches != self.spec.branches || *heads != self.spec.heads {
                    return Err(format!(
                        "incremental weights have {} x {} outputs, the score head {branches} x {heads}",
                        self.spec.branches, self.spec.heads
                    ));
                }
            }
            _ => return Err("incremental mode needs the ensemble_variance head".into()),
        }
        if self.spec.receptive_field() > w {
            return Err(format!(
                "receptive field {} exceeds the window {w}: streaming would not equal the padded window",
                self.spec.receptive_field()
            ));
        }
        let g = &model.golden;
        let mut scratch = TcnScratch::default();
        let mut worst: f64 = 0.0;
        for (i, win) in g.inputs.chunks_exact(c * w).enumerate() {
            let mut state = self.new_state();
            let mut samples = vec![0.0f32; c * w];
            for t in 0..w {
                for ch in 0..c {
                    samples[t * c + ch] = (win[ch * w + t] - model.mean[ch]) * model.inv_std[ch];
                }
            }
            let out = self.advance(&mut state, &samples, &mut scratch);
            let got = crate::score::ensemble_variance(&out, self.spec.branches, self.spec.heads);
            let want = g.scores[i];
            if !within_tolerance(got, want) {
                return Err(format!(
                    "golden window {i}: incremental score {got:.6e}, full-window {want:.6e} (beyond 1e-4 relative)"
                ));
            }
            worst = worst.max((got - want).abs() / want.abs().max(1e-3));
        }
        Ok(worst)
    }
}

/// `c[j * ldc + i] = sum_q a[i, q] * b[j, q]` for `i < m`, `j < n`: weights `a` row-major
/// `[m, kk]`, one im2col row per stream in `b` (`[n, kk]`), the result stream-major with row
/// stride `ldc`.
fn gemm(m: usize, kk: usize, n: usize, a: &[f32], b: &[f32], c: &mut [f32], ldc: usize) {
    assert!(a.len() >= m * kk && b.len() >= n * kk && m <= ldc);
    assert!(n == 0 || c.len() >= (n - 1) * ldc + m);
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
        avx2::gemm(m, kk, n, a, b, c, ldc);
        return;
    }
    for j in 0..n {
        let col = &b[j * kk..(j + 1) * kk];
        for i in 0..m {
            c[j * ldc + i] = dot(&a[i * kk..(i + 1) * kk], col);
        }
    }
}

fn dot(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0.0f32; 8];
    let (ca, ra) = a.split_at(a.len() - a.len() % 8);
    let (cb, rb) = b.split_at(ca.len());
    for (x, y) in ca.chunks_exact(8).zip(cb.chunks_exact(8)) {
        for l in 0..8 {
            acc[l] += x[l] * y[l];
        }
    }
    let mut sum = acc.iter().sum::<f32>();
    for (x, y) in ra.iter().zip(rb) {
        sum += x * y;
    }
    sum
}

/// A register-blocked kernel with AVX2 and FMA: two weight rows against four streams at a time,
/// eight lanes along `kk`.
#[cfg(target_arch = "x86_64")]
#[allow(unsafe_code)]
mod avx2 {
    use std::arch::x86_64::*;

    pub fn gemm(m: usize, kk: usize, n: usize, a: &[f32], b: &[f32], c: &mut [f32], ldc: usize) {
        assert!(a.len() >= m * kk && b.len() >= n * kk && m <= ldc);
        assert!(n == 0 || c.len() >= (n - 1) * ldc + m);
        // SAFETY: the caller checked at run time that the CPU has AVX2 and FMA; the loads below
        // read a[i * kk + q .. + 8] with i < m, q + 8 <= kk and b[j * kk + q .. + 8] with j < n,
        // inside the slices by the asserts above; c is written through safe indexing.
        unsafe { gemm_inner(m, kk, n, a, b, c, ldc) }
    }

    #[target_feature(enable = "avx2,fma")]
    fn hsum(v: __m256) -> f32 {
        let hi = _mm256_extractf128_ps(v, 1);
        let lo = _mm256_castps256_ps128(v);
        let s = _mm_add_ps(hi, lo);
        let s = _mm_add_ps(s, _mm_movehl_ps(s, s));
        let s = _mm_add_ss(s, _mm_shuffle_ps(s, s, 1));
        _mm_cvtss_f32(s)
    }

    #[target_feature(enable = "avx2,fma")]
    unsafe fn gemm_inner(
        m: usize,
        kk: usize,
        n: usize,
        a: &[f32],
        b: &[f32],
        c: &mut [f32],
        ldc: usize,
    ) {
        let k8 = kk - kk % 8;
        let ap = a.as_ptr();
        let bp = b.as_ptr();
        let tail = |i: usize, j: usize| -> f32 {
            let mut t = 0.0;
            for q in k8..kk {
                t += a[i * kk + q] * b[j * kk + q];
            }
            t
        };
        // SAFETY: see `gemm`.
        unsafe {
            let mut j = 0;
            while j + 4 <= n {
                let mut i = 0;
                while i + 2 <= m {
                    let mut acc = [_mm256_setzero_ps(); 8];
                    let mut q = 0;
                    while q < k8 {
                        let a0 = _mm256_loadu_ps(ap.add(i * kk + q));
                        let a1 = _mm256_loadu_ps(ap.add((i + 1) * kk + q));
                        for s in 0..4 {
                            let bv = _mm256_loadu_ps(bp.add((j + s) * kk + q));
                            acc[s] = _mm256_fmadd_ps(a0, bv, acc[s]);
                            acc[4 + s] = _mm256_fmadd_ps(a1, bv, acc[4 + s]);
                        }
                        q += 8;
                    }
                    for s in 0..4 {
                        c[(j + s) * ldc + i] = hsum(acc[s]) + tail(i, j + s);
                        c[(j + s) * ldc + i + 1] = hsum(acc[4 + s]) + tail(i + 1, j + s);
                    }
                    i += 2;
                }
                while i < m {
                    for s in 0..4 {
                        c[(j + s) * ldc + i] = row_dot(ap, bp, i, j + s, kk, k8) + tail(i, j + s);
                    }
                    i += 1;
                }
                j += 4;
            }
            while j < n {
                for i in 0..m {
                    c[j * ldc + i] = row_dot(ap, bp, i, j, kk, k8) + tail(i, j);
                }
                j += 1;
            }
        }
    }

    #[target_feature(enable = "avx2,fma")]
    unsafe fn row_dot(
        ap: *const f32,
        bp: *const f32,
        i: usize,
        j: usize,
        kk: usize,
        k8: usize,
    ) -> f32 {
        // SAFETY: see `gemm`: i < m, j < n, q + 8 <= k8 <= kk.
        unsafe {
            let mut acc = _mm256_setzero_ps();
            let mut q = 0;
            while q < k8 {
                acc = _mm256_fmadd_ps(
                    _mm256_loadu_ps(ap.add(i * kk + q)),
                    _mm256_loadu_ps(bp.add(j * kk + q)),
                    acc,
                );
                q += 8;
            }
            hsum(acc)
        }
    }
}

#[cfg(test)]
mod kernel_tests {
    use super::*;

    fn reference(m: usize, kk: usize, n: usize, a: &[f32], b: &[f32]) -> Vec<f32> {
        let mut c = vec![0.0; n * m];
        for j in 0..n {
            for i in 0..m {
                let mut s = 0.0f64;
                for q in 0..kk {
                    s += f64::from(a[i * kk + q]) * f64::from(b[j * kk + q]);
                }
                c[j * m + i] = s as f32;
            }
        }
        c
    }

    #[test]
    fn state_bytes_is_the_size_of_a_new_state() {
        let spec = TcnSpec {
            kind: "tcn".into(),
            weights: String::new(),
            branches: 3,
            heads: 2,
            channels: 4,
            filters: 5,
            kernel: 3,
            dilations: vec![1, 2],
            order: "conv_relu_bn".into(),
            tanh: true,
        };
        let n = spec.expected_len();
        let m = TcnModel::from_flat(spec, &vec![0.01; n]).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(m.state_bytes(), m.new_state().bytes());
    }

    #[test]
    fn gemm_matches_a_plain_triple_loop_on_odd_shapes() {
        for (m, kk, n) in [
            (1, 1, 1),
            (3, 13, 5),
            (30, 600, 9),
            (210, 320, 4),
            (7, 24, 3),
        ] {
            let a: Vec<f32> = (0..m * kk)
                .map(|i| ((i * 7919) % 97) as f32 / 97.0 - 0.5)
                .collect();
            let b: Vec<f32> = (0..n * kk)
                .map(|i| ((i * 104729) % 89) as f32 / 89.0 - 0.5)
                .collect();
            let mut c = vec![f32::NAN; n * m];
            gemm(m, kk, n, &a, &b, &mut c, m);
            let want = reference(m, kk, n, &a, &b);
            for (x, y) in c.iter().zip(&want) {
                assert!(
                    (x - y).abs() <= 1e-4 * (1.0 + y.abs()),
                    "{m}x{kk}x{n}: {x} vs {y}"
                );
            }
        }
    }

    /// `cargo test -p exogate-gate --release -- --ignored --nocapture kernel_speed`
    #[test]
    #[ignore = "a measurement, not a test"]
    fn kernel_speed() {
        let (m, kk, n) = (30, 600, 256);
        let a = vec![0.01f32; m * kk];
        let b = vec![0.02f32; n * kk];
        let mut c = vec![0.0; n * m];
        let t = std::time::Instant::now();
        let reps = 200;
        for _ in 0..reps {
            gemm(m, kk, n, &a, &b, &mut c, m);
        }
        let macs = (m * kk * n * reps) as f64;
        eprintln!("{:.1} GMAC/s", macs / t.elapsed().as_secs_f64() / 1e9);
    }
}
