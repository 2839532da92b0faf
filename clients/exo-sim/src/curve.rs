//! Smooth periodic curves and smooth random perturbations, both analytic functions of their
//! argument so that the sensor model can differentiate them numerically at any time.

use rand::Rng;

/// A periodic curve over the cycle phase (period 1) as a truncated Fourier series.
#[derive(Debug, Clone, PartialEq)]
pub struct Fourier {
    pub a0: f64,
    pub a: Vec<f64>,
    pub b: Vec<f64>,
}

/// Harmonics kept when a curve is built from keypoints: enough for the push-off of the ankle
/// (12 harmonics of a 1.1 s stride = 11 Hz, human joint angles carry little above 6-10 Hz, Winter
/// 2009 ch. 2 uses a 6 Hz low-pass for kinematics), few enough to smooth keypoint corners.
pub const HARMONICS: usize = 12;

impl Fourier {
    pub fn constant(v: f64) -> Fourier {
        Fourier {
            a0: v,
            a: vec![0.0; HARMONICS],
            b: vec![0.0; HARMONICS],
        }
    }

    /// From keypoints `(percent of cycle, value)` (sorted, percent in 0..=100): the periodic
    /// piecewise-linear interpolant, sampled at 400 points, truncated to [`HARMONICS`] harmonics.
    pub fn from_keypoints(points: &[(f64, f64)]) -> Fourier {
        const N: usize = 400;
        assert!(!points.is_empty(), "no keypoints");
        let mut pts: Vec<(f64, f64)> = points.iter().map(|&(p, v)| (p / 100.0, v)).collect();
        pts.sort_by(|x, y| x.0.total_cmp(&y.0));
        let first = pts[0];
        let last = pts[pts.len() - 1];
        let interp = |x: f64| -> f64 {
            // wrap-around segment between last and first (+1)
            if x < first.0 || x >= last.0 {
                let span = first.0 + 1.0 - last.0;
                if span <= 0.0 {
                    return first.1;
                }
                let u = if x >= last.0 { x - last.0 } else { x + 1.0 - last.0 };
                return last.1 + (first.1 - last.1) * u / span;
            }
            for w in pts.windows(2) {
                if x >= w[0].0 && x < w[1].0 {
                    let span = w[1].0 - w[0].0;
                    if span <= 0.0 {
                        return w[1].1;
                    }
                    return w[0].1 + (w[1].1 - w[0].1) * (x - w[0].0) / span;
                }
            }
            last.1
        };
        let samples: Vec<f64> = (0..N).map(|i| interp(i as f64 / N as f64)).collect();
        let mut f = Fourier {
            a0: samples.iter().sum::<f64>() / N as f64,
            a: vec![0.0; HARMONICS],
            b: vec![0.0; HARMONICS],
        };
        for k in 1..=HARMONICS {
            let (mut sa, mut sb) = (0.0, 0.0);
            for (i, s) in samples.iter().enumerate() {
                let x = std::f64::consts::TAU * (k * i) as f64 / N as f64;
                sa += s * x.cos();
                sb += s * x.sin();
            }
            f.a[k - 1] = 2.0 * sa / N as f64;
            f.b[k - 1] = 2.0 * sb / N as f64;
        }
        f
    }

    /// Value at phase `x` (any real; period 1).
    pub fn eval(&self, x: f64) -> f64 {
        let th = std::f64::consts::TAU * x;
        let (s1, c1) = th.sin_cos();
        let (mut s, mut c) = (s1, c1);
        let mut v = self.a0;
        for k in 0..self.a.len() {
            v += self.a[k] * c + self.b[k] * s;
            let ns = s * c1 + c * s1;
            let nc = c * c1 - s * s1;
            s = ns;
            c = nc;
        }
        v
    }

    /// `w_self * self + w_other * other` (coefficient-wise: the blend of the two curves).
    pub fn blend(&self, w_self: f64, other: &Fourier, w_other: f64) -> Fourier {
        Fourier {
            a0: w_self * self.a0 + w_other * other.a0,
            a: self.a.iter().zip(&other.a).map(|(x, y)| w_self * x + w_other * y).collect(),
            b: self.b.iter().zip(&other.b).map(|(x, y)| w_self * x + w_other * y).collect(),
        }
    }

    /// `scale * (self - pivot) + pivot + shift`.
    pub fn scaled(&self, scale: f64, pivot: f64, shift: f64) -> Fourier {
        Fourier {
            a0: scale * (self.a0 - pivot) + pivot + shift,
            a: self.a.iter().map(|x| x * scale).collect(),
            b: self.b.iter().map(|x| x * scale).collect(),
        }
    }

    /// The same curve read backwards in time, shifted: `g(x) = f(shift - x)`.
    pub fn reversed(&self, shift: f64) -> Fourier {
        // f(s - x) = a0 + sum a_k cos(k(s-x)) + b_k sin(k(s-x))
        //          = a0 + sum (a_k cos ks + b_k sin ks) cos kx + (a_k sin ks - b_k cos ks) sin kx
        let mut g = Fourier::constant(self.a0);
        for k in 0..self.a.len() {
            let ks = std::f64::consts::TAU * (k + 1) as f64 * shift;
            let (sn, cs) = ks.sin_cos();
            g.a[k] = self.a[k] * cs + self.b[k] * sn;
            g.b[k] = self.a[k] * sn - self.b[k] * cs;
        }
        g
    }

    /// Minimum and maximum over a cycle (sampled at 1000 points).
    pub fn range(&self) -> (f64, f64) {
        (0..1000)
            .map(|i| self.eval(i as f64 / 1000.0))
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| (lo.min(v), hi.max(v)))
    }
}

/// A smooth random perturbation: a sum of sinusoids with random frequencies and phases, an
/// analytic function of time (so it can be evaluated at t +- h for derivatives).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct SmoothNoise {
    comps: Vec<(f64, f64, f64)>,
}

impl SmoothNoise {
    /// `n` components with frequencies uniform in `[f_lo, f_hi]` Hz; RMS about `rms`.
    pub fn new(rng: &mut impl Rng, n: usize, f_lo: f64, f_hi: f64, rms: f64) -> SmoothNoise {
        let amp = if n == 0 { 0.0 } else { rms * (2.0 / n as f64).sqrt() };
        let comps = (0..n)
            .map(|_| {
                let f = rng.random_range(f_lo..=f_hi);
                let p = rng.random_range(0.0..std::f64::consts::TAU);
                let a = amp * rng.random_range(0.6..1.4);
                (a, f, p)
            })
            .collect();
        SmoothNoise { comps }
    }

    pub fn zero() -> SmoothNoise {
        SmoothNoise { comps: Vec::new() }
    }

    pub fn eval(&self, t: f64) -> f64 {
        self.comps
            .iter()
            .map(|&(a, f, p)| a * (std::f64::consts::TAU * f * t + p).sin())
            .sum()
    }

    /// Integral from 0 to t (used for the stride-to-stride variation of the gait frequency).
    pub fn integral(&self, t: f64) -> f64 {
        self.comps
            .iter()
            .map(|&(a, f, p)| {
                let w = std::f64::consts::TAU * f;
                a / w * (p.cos() - (w * t + p).cos())
            })
            .sum()
    }
}

/// C1 smooth step from 0 at `x <= 0` to 1 at `x >= 1`.
pub fn smoothstep(x: f64) -> f64 {
    let x = x.clamp(0.0, 1.0);
    x * x * (3.0 - 2.0 * x)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fourier_follows_keypoints_and_reverses() {
        let f = Fourier::from_keypoints(&[(0.0, 0.0), (25.0, 10.0), (50.0, 0.0), (75.0, -10.0)]);
        assert!((f.eval(0.25) - 10.0).abs() < 0.8, "{}", f.eval(0.25));
        assert!((f.eval(1.25) - f.eval(0.25)).abs() < 1e-9);
        let g = f.reversed(0.3);
        for x in [0.0, 0.1, 0.77] {
            assert!((g.eval(x) - f.eval(0.3 - x)).abs() < 1e-9);
        }
    }

    #[test]
    fn noise_integral_matches_numeric() {
        use rand::SeedableRng;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let n = SmoothNoise::new(&mut rng, 4, 0.1, 0.5, 1.0);
        let (mut acc, dt) = (0.0, 1e-4);
        for i in 0..20000 {
            acc += n.eval((i as f64 + 0.5) * dt) * dt;
        }
        assert!((acc - n.integral(2.0)).abs() < 1e-6);
    }
}
