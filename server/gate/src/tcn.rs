//! Incremental (sample-by-sample) evaluation of the ensembles' causal dilated TCNs.
//!
//! Why native and not an ONNX "step model": a step model would take each stream's whole layer
//! state as an input and return it as an output, i.e. copy ~100 KB per stream per sample in and
//! out of ONNX Runtime (7 branches x (16x19 + 30x38 + 30x76) floats). Here the state stays in
//! place, in per-layer ring buffers, and one new sample costs one output column per layer
//! (~0.32 M multiply-adds for the paper's 7 x 3 x 30 x 20 ensemble, against ~56 M for a full
//! window). Steps of many streams are batched: each weight panel (32 outputs of a layer) is loaded
//! once per block of streams and applied to every stream's taps where they lie in its ring, so a
//! step copies nothing but its new sample and each layer's new output column (see [`kernel`]).
//! The kernel is chosen at load from the CPU (AVX-512, AVX2+FMA, or portable) and can be forced
//! with [`TcnModel::set_kernel`]; `exogate-lab bench` measures them side by side.
//!
//! Exactness: a branch's prediction at a window's last sample depends on the last
//! `1 + (K-1) sum(d)` samples only (134 for K=20, d=1,2,4), fewer than the window (175), so it needs
//! no padding and the incremental output equals the full-window output up to float summation order.
//! [`TcnModel::verify`] (defined in `bundle.rs`, beside the golden check) checks that against
//! the golden scores on load; a bundle that fails runs in full-window mode and says why.
//!
//! Weights come from the bundle's `tcn_weights.npy` (layout in `models/BUNDLE.md` and
//! `models/exogate_train/incremental.py`): per layer `y = scale * relu(conv(x) + bias) + shift`
//! (Conv1d -> ReLU -> BatchNorm1d in eval mode), then a linear head on the last time step, tanh
//! for the gait-phase ensemble.

use std::path::{Path, PathBuf};

use serde::Serialize;

/// The architecture a bundle's manifest describes (its `incremental` entry); it lives with the
/// manifest, this module only reads it.
pub use crate::manifest::TcnSpec;

/// Output lanes of one weight panel: a step computes its outputs 32 at a time (two AVX-512
/// vectors, four AVX2 vectors), zero-padded past the group's last output.
pub const LANES: usize = 32;

/// The implementation of the step kernel, chosen once per model from what the CPU has.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Kernel {
    Scalar,
    Avx2,
    Avx512,
}

impl Kernel {
    /// The fastest kernel this CPU runs.
    pub fn detect() -> Self {
        [Self::Avx512, Self::Avx2]
            .into_iter()
            .find(|k| k.available())
            .unwrap_or(Self::Scalar)
    }

    pub fn available(self) -> bool {
        match self {
            Self::Scalar => true,
            #[cfg(target_arch = "x86_64")]
            Self::Avx2 => {
                std::arch::is_x86_feature_detected!("avx2")
                    && std::arch::is_x86_feature_detected!("fma")
            }
            #[cfg(target_arch = "x86_64")]
            Self::Avx512 => std::arch::is_x86_feature_detected!("avx512f"),
            #[cfg(not(target_arch = "x86_64"))]
            _ => false,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Self::Scalar => "scalar",
            Self::Avx2 => "avx2",
            Self::Avx512 => "avx512",
        }
    }
}

#[derive(Debug, Clone)]
struct Layer {
    cin: usize,
    dilation: usize,
    /// Ring length of this layer's input: (K-1) d + 1.
    span: usize,
    /// Layer 0 is one group of B*F outputs over the C inputs (the branches share the input);
    /// later layers are B groups (one per branch) of F outputs over the group's own F inputs.
    groups: usize,
    gout: usize,
    /// Panels of `LANES` outputs per group: ceil(gout / LANES).
    blocks: usize,
    /// `[groups][blocks][K][cin][LANES]`: for each tap and input channel the weights of 32
    /// outputs side by side, so a step broadcasts one input value against them (no im2col copy:
    /// the kernel reads the taps in place in the ring).
    panels: Vec<f32>,
    /// `[groups][blocks][LANES]` each, zero past the group's outputs.
    bias: Vec<f32>,
    scale: Vec<f32>,
    shift: Vec<f32>,
}

impl Layer {
    fn panel(&self, g: usize, ob: usize) -> kernel::Panel<'_> {
        let p = g * self.blocks + ob;
        let len = self.panel_len();
        kernel::Panel {
            w: &self.panels[p * len..(p + 1) * len],
            bias: &self.bias[p * LANES..(p + 1) * LANES],
            scale: &self.scale[p * LANES..(p + 1) * LANES],
            shift: &self.shift[p * LANES..(p + 1) * LANES],
            cin: self.cin,
        }
    }

    /// Floats in one panel.
    fn panel_len(&self) -> usize {
        self.panels.len() / (self.groups * self.blocks)
    }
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
    kernel: Kernel,
}

/// Why a spec and its flat weights do not make a model ([`TcnModel::from_flat`]).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum TcnSpecError {
    #[error("incremental spec: kind {kind:?} / order {order:?} not supported (tcn / conv_relu_bn)")]
    UnsupportedKind { kind: String, order: String },
    #[error("incremental spec: degenerate shape {0:?}")]
    Degenerate(Box<TcnSpec>),
    #[error("incremental spec: {got} weights, the spec implies {expected}")]
    WeightCount { got: usize, expected: usize },
    #[error("incremental spec: non-finite weight")]
    NonFinite,
}

/// Why incremental weights cannot be used: the spec, the weights file, or the CPU.
#[derive(Debug, thiserror::Error)]
pub enum TcnError {
    #[error(transparent)]
    Spec(#[from] TcnSpecError),
    #[error("{}: {source}", path.display())]
    Read {
        path: PathBuf,
        #[source]
        source: ndarray_npy::ReadNpyError,
    },
    #[error("{}: not contiguous", path.display())]
    NotContiguous { path: PathBuf },
    /// The weights file was read but does not fit its spec.
    #[error("{}: {source}", path.display())]
    Weights {
        path: PathBuf,
        #[source]
        source: TcnSpecError,
    },
    #[error("the {0} kernel needs CPU features this machine lacks")]
    Unsupported(&'static str),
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
    /// Per stream and tap: the offset of the tap's column in the stream's ring.
    taps: Vec<usize>,
    /// [n, B*F] outputs of the current layer.
    out: Vec<f32>,
}

impl TcnModel {
    /// Reads the bundle's weights file (`spec.weights` in `dir`) and lays it out for the kernels.
    pub fn load(dir: &Path, spec: &TcnSpec) -> Result<Self, TcnError> {
        let path = dir.join(&spec.weights);
        let arr: ndarray::Array1<f32> = match ndarray_npy::read_npy(&path) {
            Ok(arr) => arr,
            Err(source) => return Err(TcnError::Read { path, source }),
        };
        let Some(w) = arr.as_slice() else {
            return Err(TcnError::NotContiguous { path });
        };
        Self::layout(spec.clone(), w).map_err(|source| TcnError::Weights { path, source })
    }

    /// Lays out `w`, the flat weights in `tcn_weights.npy` order, for the kernels.
    pub fn from_flat(spec: TcnSpec, w: &[f32]) -> Result<Self, TcnError> {
        Ok(Self::layout(spec, w)?)
    }

    fn layout(spec: TcnSpec, w: &[f32]) -> Result<Self, TcnSpecError> {
        if spec.kind != "tcn" || spec.order != "conv_relu_bn" {
            return Err(TcnSpecError::UnsupportedKind {
                kind: spec.kind,
                order: spec.order,
            });
        }
        if spec.branches == 0
            || spec.heads == 0
            || spec.channels == 0
            || spec.filters == 0
            || spec.kernel == 0
            || spec.dilations.is_empty()
            || spec.dilations.contains(&0)
        {
            return Err(TcnSpecError::Degenerate(Box::new(spec)));
        }
        if w.len() != spec.expected_len() {
            return Err(TcnSpecError::WeightCount {
                got: w.len(),
                expected: spec.expected_len(),
            });
        }
        if w.iter().any(|v| !v.is_finite()) {
            return Err(TcnSpecError::NonFinite);
        }
        let (b, f, k, h, c) = (
            spec.branches,
            spec.filters,
            spec.kernel,
            spec.heads,
            spec.channels,
        );
        let n_layers = spec.dilations.len();
        // The flat array, branch by branch: per layer conv weight [F, cin, K], bias, BN scale,
        // BN shift ([F] each); then the head [H, F] and its bias [H].
        let mut conv: Vec<Vec<&[f32]>> = vec![Vec::with_capacity(b); n_layers];
        let mut affine: Vec<[Vec<f32>; 3]> = vec![Default::default(); n_layers];
        let mut head_w = Vec::with_capacity(b * h * f);
        let mut head_b = Vec::with_capacity(b * h);
        let mut pos = 0;
        let mut take = |n: usize| {
            let s = &w[pos..pos + n];
            pos += n;
            s
        };
        for _ in 0..b {
            for l in 0..n_layers {
                let cin = if l == 0 { c } else { f };
                conv[l].push(take(f * cin * k));
                for a in &mut affine[l] {
                    a.extend_from_slice(take(f));
                }
            }
            head_w.extend_from_slice(take(h * f));
            head_b.extend_from_slice(take(h));
        }
        let layers = spec
            .dilations
            .iter()
            .enumerate()
            .map(|(l, &d)| {
                let cin = if l == 0 { c } else { f };
                let (groups, gout) = if l == 0 { (1, b * f) } else { (b, f) };
                let blocks = gout.div_ceil(LANES);
                let per_panel = k * cin * LANES;
                let mut panels = vec![0.0; groups * blocks * per_panel];
                let mut epi = [
                    vec![0.0; groups * blocks * LANES],
                    vec![0.0; groups * blocks * LANES],
                    vec![0.0; groups * blocks * LANES],
                ];
                for g in 0..groups {
                    for o_local in 0..gout {
                        // The output's branch and filter.
                        let global = g * gout + o_local;
                        let (br, o) = (global / f, global % f);
                        let (ob, lane) = (o_local / LANES, o_local % LANES);
                        let panel = &mut panels[(g * blocks + ob) * per_panel..][..per_panel];
                        for j in 0..k {
                            for ci in 0..cin {
                                panel[(j * cin + ci) * LANES + lane] =
                                    conv[l][br][(o * cin + ci) * k + j];
                            }
                        }
                        for (dst, src) in epi.iter_mut().zip(&affine[l]) {
                            dst[(g * blocks + ob) * LANES + lane] = src[global];
                        }
                    }
                }
                let [bias, scale, shift] = epi;
                Layer {
                    cin,
                    dilation: d,
                    span: (k - 1) * d + 1,
                    groups,
                    gout,
                    blocks,
                    panels,
                    bias,
                    scale,
                    shift,
                }
            })
            .collect();
        Ok(Self {
            spec,
            layers,
            head_w,
            head_b,
            kernel: Kernel::detect(),
        })
    }

    /// The kernel the steps run on.
    pub fn kernel(&self) -> Kernel {
        self.kernel
    }

    /// Runs the steps on `kernel` instead of the detected one (tests and benchmarks compare them).
    pub fn set_kernel(&mut self, kernel: Kernel) -> Result<(), TcnError> {
        if !kernel.available() {
            return Err(TcnError::Unsupported(kernel.name()));
        }
        self.kernel = kernel;
        Ok(())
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
        let c = self.spec.channels;
        assert_eq!(
            inputs.len(),
            states.len() * c,
            "one {c}-channel sample per state"
        );
        // Streams go through the layers in blocks of STEP_BLOCK: each weight panel is applied to
        // a block's taps while they are in L1 instead of re-reading all the batch's taps for
        // every panel. Measured on AMD EPYC (AVX2): batch 256 +33 % (31k -> 42k samples/s). What
        // kept batch 64 at 50k (against 77-84k at 16) was the ~34 KB of ring state each stream's
        // step reads, which 64 streams evict from L2 between two steps of one stream: the first
        // read of every tap missed. The kernel now prefetches the next register block's taps
        // while one computes (`kernel::prefetch_taps`; `examples/step_kernel.rs`, best of 7 on
        // AMD EPYC: batch 64 hot 27-31 -> 14-19 us a sample, batch 256 31 -> 18-25, cold 64
        // 30-40 -> 25-29). Each stream's arithmetic is the same in any block.
        out.clear();
        for (block, rows) in states
            .chunks_mut(STEP_BLOCK)
            .zip(inputs.chunks(STEP_BLOCK * c))
        {
            self.step_block(block, rows, out, scratch);
        }
    }

    /// One block of streams through every layer; appends their outputs to `out`.
    fn step_block(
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
        let bf = b * f;
        assert_eq!(inputs.len(), n * c, "one {c}-channel sample per state");
        // Write the new sample into every stream's layer-0 ring.
        for (s, st) in states.iter_mut().enumerate() {
            let span = self.layers[0].span;
            let slot = (st.t % span as u64) as usize;
            st.rings[0][slot * c..(slot + 1) * c].copy_from_slice(&inputs[s * c..(s + 1) * c]);
        }
        scratch.out.clear();
        scratch.out.resize(n * bf, 0.0);
        let n_layers = self.layers.len();
        for (l, layer) in self.layers.iter().enumerate() {
            let width = if l == 0 { c } else { bf };
            // Where each stream's taps sit in its ring: tap j is the column (K-1-j) d samples
            // back.
            scratch.taps.clear();
            for st in states.iter() {
                let span = layer.span as u64;
                for j in 0..k {
                    let back = ((k - 1 - j) * layer.dilation) as u64;
                    scratch
                        .taps
                        .push(((st.t + span - back) % span) as usize * width);
                }
            }
            {
                // A block holds at most STEP_BLOCK streams: their rings on the stack, no
                // allocation per layer (measurable for small models stepped one stream at a
                // time, as the controller's phase model is).
                let mut block_rings: [&[f32]; STEP_BLOCK] = [&[]; STEP_BLOCK];
                for (slot, st) in block_rings.iter_mut().zip(states.iter()) {
                    *slot = &st.rings[l][..];
                }
                let rings = &block_rings[..n];
                for g in 0..layer.groups {
                    for ob in 0..layer.blocks {
                        let o0 = g * layer.gout + ob * LANES;
                        kernel::run(
                            self.kernel,
                            &layer.panel(g, ob),
                            kernel::Io {
                                rings,
                                taps: &scratch.taps,
                                k,
                                in_off: g * layer.cin,
                                next_in_off: if ob + 1 < layer.blocks {
                                    Some(g * layer.cin)
                                } else if g + 1 < layer.groups {
                                    Some((g + 1) * layer.cin)
                                } else {
                                    None
                                },
                                out: &mut scratch.out,
                                ldo: bf,
                                o0,
                                valid: LANES.min(layer.gout - ob * LANES),
                            },
                        );
                    }
                }
            }
            if l + 1 < n_layers {
                let span = self.layers[l + 1].span as u64;
                for (s, st) in states.iter_mut().enumerate() {
                    let slot = (st.t % span) as usize;
                    st.rings[l + 1][slot * bf..(slot + 1) * bf]
                        .copy_from_slice(&scratch.out[s * bf..(s + 1) * bf]);
                }
            }
        }
        out.reserve(n * b * h);
        for s in 0..n {
            let y = &scratch.out[s * bf..(s + 1) * bf];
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

/// Streams per block of [`TcnModel::step`]: the batch size where the step kernel is fastest per
/// stream on AMD EPYC (AVX2). AVX2's register blocks (2 streams) divide it; AVX-512's (12) run a
/// block as 12 + 4.
pub const STEP_BLOCK: usize = 16;

/// Tolerance of the incremental-vs-full-window check: relative 1e-4 with an absolute floor of 1e-7
/// (scores near zero).
pub fn within_tolerance(got: f64, want: f64) -> bool {
    (got - want).abs() <= 1e-4 * want.abs().max(1e-3)
}

/// The step kernel: one panel of [`LANES`] outputs of a causal convolution for a batch of
/// streams, reading each stream's taps in place in its ring, fused with the layer's bias, ReLU and
/// BatchNorm affine. The SIMD kernels broadcast one input value against a row of 32 weights and
/// accumulate into registers held per stream (12 streams x 2 vectors with AVX-512, 2 x 4 with
/// AVX2): no horizontal sums, and each weight row is loaded once per block of streams.
#[allow(unsafe_code, clippy::needless_range_loop)] // register arrays are indexed by stream
mod kernel {
    use super::{Kernel, LANES};

    pub struct Panel<'a> {
        /// `[K][cin][LANES]`
        pub w: &'a [f32],
        pub bias: &'a [f32],
        pub scale: &'a [f32],
        pub shift: &'a [f32],
        pub cin: usize,
    }

    /// Where a panel's inputs and outputs are: stream `s` reads tap `j` at
    /// `rings[s][taps[s * k + j] + in_off..][..cin]` and writes its outputs to
    /// `out[s * ldo + o0..][..valid]`.
    pub struct Io<'a, 'r> {
        pub rings: &'a [&'r [f32]],
        pub taps: &'a [usize],
        pub k: usize,
        pub in_off: usize,
        /// The input offset of the next panel over the same rings and taps, if any: its first
        /// streams' inputs are prefetched during this panel's last block.
        pub next_in_off: Option<usize>,
        pub out: &'a mut [f32],
        pub ldo: usize,
        pub o0: usize,
        pub valid: usize,
    }

    pub fn run(kernel: Kernel, p: &Panel<'_>, io: Io<'_, '_>) {
        let (n, k, cin) = (io.rings.len(), io.k, p.cin);
        assert_eq!(io.taps.len(), n * k);
        assert_eq!(p.w.len(), k * cin * LANES);
        assert!(p.bias.len() == LANES && p.scale.len() == LANES && p.shift.len() == LANES);
        assert!(io.valid >= 1 && io.valid <= LANES && io.o0 + io.valid <= io.ldo);
        assert!(n == 0 || io.out.len() >= (n - 1) * io.ldo + io.o0 + io.valid);
        for (s, ring) in io.rings.iter().enumerate() {
            for &t in &io.taps[s * k..(s + 1) * k] {
                assert!(t + io.in_off + cin <= ring.len(), "tap outside the ring");
                if let Some(off) = io.next_in_off {
                    assert!(
                        t + off + cin <= ring.len(),
                        "next panel's tap outside the ring"
                    );
                }
            }
        }
        debug_assert!(kernel.available());
        match kernel {
            Kernel::Scalar => scalar(p, io),
            // SAFETY: a model's kernel is `Kernel::detect()` or one `set_kernel` checked with
            // `available()`: the CPU has the features. Every read and write the kernels make is
            // inside the bounds asserted above.
            #[cfg(target_arch = "x86_64")]
            Kernel::Avx512 => unsafe { avx512::run(p, io) },
            #[cfg(target_arch = "x86_64")]
            Kernel::Avx2 => unsafe { avx2::run(p, io) },
            #[cfg(not(target_arch = "x86_64"))]
            _ => scalar(p, io),
        }
    }

    fn scalar(p: &Panel<'_>, io: Io<'_, '_>) {
        let (k, cin) = (io.k, p.cin);
        for (s, ring) in io.rings.iter().enumerate() {
            let mut acc = [0.0f32; LANES];
            for j in 0..k {
                let x = &ring[io.taps[s * k + j] + io.in_off..][..cin];
                // Rows of a fixed length, so the compiler vectorises the 32 lanes.
                let (wj, _) = p.w[j * cin * LANES..(j + 1) * cin * LANES].as_chunks::<LANES>();
                for (&xv, wrow) in x.iter().zip(wj) {
                    for l in 0..LANES {
                        acc[l] += wrow[l] * xv;
                    }
                }
            }
            let dst = &mut io.out[s * io.ldo + io.o0..][..io.valid];
            for (i, d) in dst.iter_mut().enumerate() {
                *d = p.scale[i] * (acc[i] + p.bias[i]).max(0.0) + p.shift[i];
            }
        }
    }

    /// Where tap `j` of each of the block's `B` streams starts.
    ///
    /// # Safety
    /// `taps[s * k + j] + in_off` is inside `rings[s]` (checked by `run`).
    #[cfg(target_arch = "x86_64")]
    #[inline(always)]
    unsafe fn tap_ptrs<const B: usize>(
        rings: &[&[f32]],
        taps: &[usize],
        k: usize,
        j: usize,
        in_off: usize,
    ) -> [*const f32; B] {
        let mut x = [std::ptr::null::<f32>(); B];
        for s in 0..B {
            // SAFETY: see above.
            x[s] = unsafe { rings[s].as_ptr().add(taps[s * k + j] + in_off) };
        }
        x
    }

    /// Prefetches the `cin` inputs at every tap of `rings` (`HINT`: `_MM_HINT_T0` to L1,
    /// `_MM_HINT_T1` to L2).
    #[cfg(target_arch = "x86_64")]
    #[inline(always)]
    fn prefetch_taps<const HINT: i32>(rings: &[&[f32]], taps: &[usize], in_off: usize, cin: usize) {
        use std::arch::x86_64::_mm_prefetch;
        let k = taps.len() / rings.len().max(1);
        for (s, ring) in rings.iter().enumerate() {
            for &t in &taps[s * k..(s + 1) * k] {
                let x = &ring[t + in_off..t + in_off + cin];
                // Every cache line the inputs touch (16 floats a line; the last one too when
                // the inputs straddle a line boundary).
                for i in (0..cin).step_by(16).chain(std::iter::once(cin - 1)) {
                    // SAFETY: a prefetch of an address inside `x`; it reads nothing.
                    unsafe { _mm_prefetch::<HINT>(x.as_ptr().add(i).cast()) };
                }
            }
        }
    }

    /// One block of streams for a SIMD kernel: the panel, the block's rings and taps, K, the input
    /// offset, the block's first output row and the row stride, and the kernel's store masks.
    #[cfg(target_arch = "x86_64")]
    type BlockArgs<'a, M> = (
        &'a Panel<'a>,
        &'a [&'a [f32]],
        &'a [usize],
        usize,
        usize,
        *mut f32,
        usize,
        M,
    );

    /// Dispatches blocks of up to `$max` streams to `$block::<N>` (registers are sized at
    /// compile time), prefetching the next block's taps (`$hint`) before each block.
    macro_rules! blocks {
        ($block:ident, $max:expr, $hint:expr, $p:expr, $io:expr, $masks:expr) => {{
            let n = $io.rings.len();
            let out = $io.out.as_mut_ptr();
            let mut s = 0;
            while s < n {
                let nb = (n - s).min($max);
                let rings = &$io.rings[s..s + nb];
                let taps = &$io.taps[s * $io.k..(s + nb) * $io.k];
                let dst = out.add(s * $io.ldo + $io.o0);
                // The next block's taps, towards L1 while this block computes: with many
                // streams their rings are cold (evicted by the other streams' steps and the
                // server's other work), and a tap's first miss would stall the FMA chain.
                // After the last block: the first block's taps of the next panel.
                let next = s + nb;
                let (next, next_off) = if next < n {
                    (next, Some($io.in_off))
                } else {
                    (0, $io.next_in_off)
                };
                if let Some(off) = next_off {
                    let nn = (n - next).min($max);
                    super::prefetch_taps::<{ $hint }>(
                        &$io.rings[next..next + nn],
                        &$io.taps[next * $io.k..(next + nn) * $io.k],
                        off,
                        $p.cin,
                    );
                }
                let a = ($p, rings, taps, $io.k, $io.in_off, dst, $io.ldo, $masks);
                match nb {
                    1 => $block::<1>(a),
                    2 => $block::<2>(a),
                    3 => $block::<3>(a),
                    4 => $block::<4>(a),
                    5 => $block::<5>(a),
                    6 => $block::<6>(a),
                    7 => $block::<7>(a),
                    8 => $block::<8>(a),
                    9 => $block::<9>(a),
                    10 => $block::<10>(a),
                    11 => $block::<11>(a),
                    _ => $block::<12>(a),
                }
                s += nb;
            }
        }};
    }

    #[cfg(target_arch = "x86_64")]
    mod avx512 {
        use super::{BlockArgs, Io, LANES, Panel};
        use std::arch::x86_64::*;

        type Args<'a> = BlockArgs<'a, (__mmask16, __mmask16)>;

        /// # Safety
        /// AVX-512F present; `io` checked by `kernel::run`.
        #[target_feature(enable = "avx512f")]
        pub unsafe fn run(p: &Panel<'_>, io: Io<'_, '_>) {
            let lanes = |v: usize| -> __mmask16 {
                if v >= 16 {
                    0xffff
                } else {
                    ((1u32 << v) - 1) as u16
                }
            };
            let m0 = lanes(io.valid);
            let m1 = lanes(io.valid.saturating_sub(16));
            // SAFETY: see `kernel::run`.
            // The next block's taps to L2, not L1: 12 streams' taps (up to 720 lines) would
            // evict the panel's weights from L1.
            unsafe { blocks!(block, 12, _MM_HINT_T1, p, io, (m0, m1)) }
        }

        #[target_feature(enable = "avx512f")]
        #[inline]
        unsafe fn block<const B: usize>(a: Args<'_>) {
            let (p, rings, taps, k, in_off, dst, ldo, (m0, m1)) = a;
            let cin = p.cin;
            // SAFETY: reads of w inside [K][cin][LANES], of the rings inside the asserted taps,
            // masked stores inside the asserted output rows.
            unsafe {
                let w = p.w.as_ptr();
                let mut acc0 = [_mm512_setzero_ps(); B];
                let mut acc1 = [_mm512_setzero_ps(); B];
                for j in 0..k {
                    let x = super::tap_ptrs::<B>(rings, taps, k, j, in_off);
                    let wj = w.add(j * cin * LANES);
                    for ci in 0..cin {
                        let w0 = _mm512_loadu_ps(wj.add(ci * LANES));
                        let w1 = _mm512_loadu_ps(wj.add(ci * LANES + 16));
                        for s in 0..B {
                            let v = _mm512_set1_ps(*x[s].add(ci));
                            acc0[s] = _mm512_fmadd_ps(w0, v, acc0[s]);
                            acc1[s] = _mm512_fmadd_ps(w1, v, acc1[s]);
                        }
                    }
                }
                let zero = _mm512_setzero_ps();
                let ld = |v: &[f32], h: usize| _mm512_loadu_ps(v.as_ptr().add(16 * h));
                let (b0, b1) = (ld(p.bias, 0), ld(p.bias, 1));
                let (c0, c1) = (ld(p.scale, 0), ld(p.scale, 1));
                let (h0, h1) = (ld(p.shift, 0), ld(p.shift, 1));
                for s in 0..B {
                    let y0 =
                        _mm512_fmadd_ps(c0, _mm512_max_ps(_mm512_add_ps(acc0[s], b0), zero), h0);
                    let y1 =
                        _mm512_fmadd_ps(c1, _mm512_max_ps(_mm512_add_ps(acc1[s], b1), zero), h1);
                    let d = dst.add(s * ldo);
                    _mm512_mask_storeu_ps(d, m0, y0);
                    _mm512_mask_storeu_ps(d.add(16), m1, y1);
                }
            }
        }
    }

    #[cfg(target_arch = "x86_64")]
    mod avx2 {
        use super::{BlockArgs, Io, LANES, Panel};
        use std::arch::x86_64::*;

        type Args<'a> = BlockArgs<'a, [__m256i; 4]>;

        /// # Safety
        /// AVX2 and FMA present; `io` checked by `kernel::run`.
        #[target_feature(enable = "avx2,fma")]
        pub unsafe fn run(p: &Panel<'_>, io: Io<'_, '_>) {
            let idx = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
            let mask = |v: usize| {
                let left = io.valid.saturating_sub(8 * v) as i32;
                _mm256_cmpgt_epi32(_mm256_set1_epi32(left), idx)
            };
            let masks = [mask(0), mask(1), mask(2), mask(3)];
            // SAFETY: see `kernel::run`.
            // 2 streams' taps (up to 120 lines) fit in L1 beside the panel's weight rows.
            unsafe { blocks!(block, 2, _MM_HINT_T0, p, io, masks) }
        }

        #[target_feature(enable = "avx2,fma")]
        #[inline]
        unsafe fn block<const B: usize>(a: Args<'_>) {
            let (p, rings, taps, k, in_off, dst, ldo, masks) = a;
            let cin = p.cin;
            // SAFETY: as in the AVX-512 kernel.
            unsafe {
                let w = p.w.as_ptr();
                let mut acc = [[_mm256_setzero_ps(); 4]; B];
                for j in 0..k {
                    let x = super::tap_ptrs::<B>(rings, taps, k, j, in_off);
                    let wj = w.add(j * cin * LANES);
                    for ci in 0..cin {
                        let wv = [
                            _mm256_loadu_ps(wj.add(ci * LANES)),
                            _mm256_loadu_ps(wj.add(ci * LANES + 8)),
                            _mm256_loadu_ps(wj.add(ci * LANES + 16)),
                            _mm256_loadu_ps(wj.add(ci * LANES + 24)),
                        ];
                        for s in 0..B {
                            let v = _mm256_set1_ps(*x[s].add(ci));
                            for q in 0..4 {
                                acc[s][q] = _mm256_fmadd_ps(wv[q], v, acc[s][q]);
                            }
                        }
                    }
                }
                let zero = _mm256_setzero_ps();
                for q in 0..4 {
                    let bq = _mm256_loadu_ps(p.bias.as_ptr().add(8 * q));
                    let cq = _mm256_loadu_ps(p.scale.as_ptr().add(8 * q));
                    let hq = _mm256_loadu_ps(p.shift.as_ptr().add(8 * q));
                    for s in 0..B {
                        let y = _mm256_fmadd_ps(
                            cq,
                            _mm256_max_ps(_mm256_add_ps(acc[s][q], bq), zero),
                            hq,
                        );
                        _mm256_maskstore_ps(dst.add(s * ldo + 8 * q), masks[q], y);
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod kernel_tests;
