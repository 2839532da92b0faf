use super::*;

/// A small generator of repeatable values in [-0.5, 0.5).
struct Lcg(u64);
impl Lcg {
    fn next(&mut self) -> f32 {
        self.0 = self
            .0
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((self.0 >> 40) as f32 / (1u64 << 24) as f32) - 0.5
    }
}

fn spec(branches: usize, channels: usize, filters: usize, kernel: usize, d: &[usize]) -> TcnSpec {
    TcnSpec {
        kind: "tcn".into(),
        weights: String::new(),
        branches,
        heads: 2,
        channels,
        filters,
        kernel,
        dilations: d.to_vec(),
        order: "conv_relu_bn".into(),
        tanh: true,
    }
}

/// The ensemble's outputs `[B, H]` at the last sample of `x` (`[T, C]`), straight from the
/// flat weights in f64: causal convolutions with zero left padding, as PyTorch computes them.
fn reference(spec: &TcnSpec, w: &[f32], x: &[f32]) -> Vec<f32> {
    let (b, f, k, h, c) = (
        spec.branches,
        spec.filters,
        spec.kernel,
        spec.heads,
        spec.channels,
    );
    let t_len = x.len() / c;
    let mut pos = 0;
    let mut take = |n: usize| {
        let s: Vec<f64> = w[pos..pos + n].iter().map(|&v| f64::from(v)).collect();
        pos += n;
        s
    };
    let mut out = Vec::new();
    for _ in 0..b {
        let mut cur: Vec<f64> = x.iter().map(|&v| f64::from(v)).collect();
        let mut cin = c;
        for &d in &spec.dilations {
            let (cw, bias, scale, shift) = (take(f * cin * k), take(f), take(f), take(f));
            let mut next = vec![0.0; t_len * f];
            for t in 0..t_len {
                for o in 0..f {
                    let mut acc = bias[o];
                    for j in 0..k {
                        let back = (k - 1 - j) * d;
                        if back > t {
                            continue;
                        }
                        for ci in 0..cin {
                            acc += cw[(o * cin + ci) * k + j] * cur[(t - back) * cin + ci];
                        }
                    }
                    next[t * f + o] = scale[o] * acc.max(0.0) + shift[o];
                }
            }
            cur = next;
            cin = f;
        }
        let (hw, hb) = (take(h * f), take(h));
        for hh in 0..h {
            let mut acc = hb[hh];
            for o in 0..f {
                acc += hw[hh * f + o] * cur[(t_len - 1) * f + o];
            }
            out.push(acc.tanh() as f32);
        }
    }
    out
}

fn kernels() -> Vec<Kernel> {
    [Kernel::Scalar, Kernel::Avx2, Kernel::Avx512]
        .into_iter()
        .filter(|k| k.available())
        .collect()
}

#[test]
fn state_bytes_is_the_size_of_a_new_state() {
    let spec = spec(3, 4, 5, 3, &[1, 2]);
    let n = spec.expected_len();
    let m = TcnModel::from_flat(spec, &vec![0.01; n]).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(m.state_bytes(), m.new_state().bytes());
}

/// Every kernel, on shapes whose outputs are not a multiple of the panel width (5, 37, 30
/// filters; 210 outputs in layer 0 of the paper's shape), with batches of 1 to 15 streams at
/// different positions in their rings, equals the f64 reference convolution.
#[test]
fn steps_match_the_reference_convolution_on_every_kernel() {
    for (sp, steps) in [
        (spec(3, 4, 5, 3, &[1, 2, 3]), 23),
        (spec(2, 3, 37, 2, &[1, 4]), 12),
        (spec(7, 16, 30, 20, &[1, 2, 4]), 140),
    ] {
        let mut rng = Lcg(sp.filters as u64);
        let flat: Vec<f32> = (0..sp.expected_len()).map(|_| rng.next()).collect();
        let c = sp.channels;
        let per = sp.branches * sp.heads;
        let batches: &[usize] = if sp.kernel == 20 {
            &[13]
        } else {
            &[1, 2, 5, 12, 15]
        };
        for &n in batches {
            // Stream s starts s samples early, so the batch's rings sit at different slots.
            let history: Vec<Vec<f32>> = (0..n)
                .map(|s| (0..(s + steps) * c).map(|_| rng.next()).collect())
                .collect();
            let want: Vec<Vec<f32>> = history.iter().map(|x| reference(&sp, &flat, x)).collect();
            for kernel in kernels() {
                let mut model =
                    TcnModel::from_flat(sp.clone(), &flat).unwrap_or_else(|e| panic!("{e}"));
                model.set_kernel(kernel).unwrap_or_else(|e| panic!("{e}"));
                let mut states: Vec<_> = (0..n).map(|_| model.new_state()).collect();
                let (mut scratch, mut out) = (TcnScratch::default(), Vec::new());
                for (s, st) in states.iter_mut().enumerate() {
                    model.advance(st, &history[s][..s * c], &mut scratch);
                }
                for t in 0..steps {
                    let x: Vec<f32> = (0..n)
                        .flat_map(|s| history[s][(s + t) * c..(s + t + 1) * c].iter().copied())
                        .collect();
                    let mut refs: Vec<_> = states.iter_mut().collect();
                    model.step(&mut refs, &x, &mut out, &mut scratch);
                }
                for (s, want) in want.iter().enumerate() {
                    for (got, want) in out[s * per..(s + 1) * per].iter().zip(want) {
                        assert!(
                            (got - want).abs() <= 2e-5 * (1.0 + want.abs()),
                            "{kernel:?} {sp:?} stream {s} of {n}: {got} vs {want}"
                        );
                    }
                }
            }
        }
    }
}

#[test]
fn an_unavailable_kernel_is_refused() {
    let sp = spec(1, 1, 1, 1, &[1]);
    let n = sp.expected_len();
    let mut m = TcnModel::from_flat(sp, &vec![0.1; n]).unwrap_or_else(|e| panic!("{e}"));
    for k in [Kernel::Scalar, Kernel::Avx2, Kernel::Avx512] {
        assert_eq!(m.set_kernel(k).is_ok(), k.available(), "{k:?}");
    }
    assert!(Kernel::detect().available());
}

#[test]
fn bad_weights_give_their_variants() {
    let sp = spec(2, 3, 4, 2, &[1, 2]);
    let n = sp.expected_len();
    let e = TcnModel::from_flat(sp.clone(), &vec![0.1; n - 1]).expect_err("short");
    assert!(
        matches!(e, TcnError::Spec(TcnSpecError::WeightCount { got, expected }) if got == n - 1 && expected == n),
        "{e:?}"
    );
    let mut w = vec![0.1; n];
    w[3] = f32::NAN;
    assert!(matches!(
        TcnModel::from_flat(sp.clone(), &w),
        Err(TcnError::Spec(TcnSpecError::NonFinite))
    ));
    let mut other = sp.clone();
    other.order = "bn_relu_conv".into();
    let e = TcnModel::from_flat(other, &vec![0.1; n]).expect_err("order");
    assert_eq!(
        e.to_string(),
        r#"incremental spec: kind "tcn" / order "bn_relu_conv" not supported (tcn / conv_relu_bn)"#
    );
    let mut other = sp.clone();
    other.dilations = vec![1, 0];
    assert!(matches!(
        TcnModel::from_flat(other, &vec![0.1; n]),
        Err(TcnError::Spec(TcnSpecError::Degenerate(_)))
    ));
    // From a file: the spec's error is the source, behind the file's path.
    let dir = tempfile::tempdir().expect("tempdir");
    let file = ndarray::Array1::<f32>::from_elem(n + 1, 0.1);
    ndarray_npy::write_npy(dir.path().join("w.npy"), &file).expect("write");
    let mut sp = sp;
    sp.weights = "w.npy".into();
    let e = TcnModel::load(dir.path(), &sp).expect_err("one weight too many");
    let TcnError::Weights { path, source } = &e else {
        panic!("{e:?}")
    };
    assert_eq!(path, &dir.path().join("w.npy"));
    assert!(
        matches!(source, TcnSpecError::WeightCount { .. }),
        "{source:?}"
    );
    assert!(
        std::error::Error::source(&e).is_some_and(|s| s.is::<TcnSpecError>()),
        "the spec error is the source"
    );
    assert!(
        e.to_string().ends_with(&format!(
            "w.npy: incremental spec: {} weights, the spec implies {n}",
            n + 1
        )),
        "{e}"
    );
}
