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

    /// From keypoints `(percent of cycle, value)` (percent in 0..100): the periodic cubic
    /// Hermite (Catmull-Rom) interpolant, sampled at 400 points, truncated to [`HARMONICS`].
    pub fn from_keypoints(points: &[(f64, f64)]) -> Fourier {
        const N: usize = 400;
        assert!(!points.is_empty(), "no keypoints");
        let mut pts: Vec<(f64, f64)> = points
            .iter()
            .map(|&(p, v)| ((p / 100.0).rem_euclid(1.0), v))
            .collect();
        pts.sort_by(|x, y| x.0.total_cmp(&y.0));
        pts.dedup_by(|a, b| (a.0 - b.0).abs() < 1e-9);
        let n = pts.len();
        if n == 1 {
            return Fourier::constant(pts[0].1);
        }
        // point i with wrap-around: x shifted by whole cycles
        let at = |i: isize| -> (f64, f64) {
            let k = i.rem_euclid(n as isize) as usize;
            let cycles = (i - k as isize) / n as isize;
            (pts[k].0 + cycles as f64, pts[k].1)
        };
        let tangent = |i: isize| -> f64 {
            let (x0, y0) = at(i - 1);
            let (x1, y1) = at(i + 1);
            (y1 - y0) / (x1 - x0)
        };
        let interp = |x: f64| -> f64 {
            // find segment i such that at(i).0 <= x < at(i+1).0
            let mut i: isize = n as isize - 1;
            for (k, p) in pts.iter().enumerate() {
                if p.0 <= x {
                    i = k as isize;
                }
            }
            let (x0, y0) = at(i);
            let (mut x1, y1) = at(i + 1);
            let mut xx = x;
            if x < x0 {
                xx += 1.0; // x before the first point: on the wrap segment
            }
            if x1 <= x0 {
                x1 += 1.0;
            }
            let h = x1 - x0;
            let u = (xx - x0) / h;
            let (m0, m1) = (tangent(i) * h, tangent(i + 1) * h);
            let (u2, u3) = (u * u, u * u * u);
            (2.0 * u3 - 3.0 * u2 + 1.0) * y0
                + (u3 - 2.0 * u2 + u) * m0
                + (-2.0 * u3 + 3.0 * u2) * y1
                + (u3 - u2) * m1
        };
        let samples: Vec<f64> = (0..N).map(|i| interp(i as f64 / N as f64)).collect();
        Fourier::from_samples(&samples)
    }

    /// Low-pass in real frequency for a cycle of `period` s: harmonic k (at k/period Hz) is
    /// scaled by exp(-(f/fc)^2 / 2). Joint kinematics carry little above ~6 Hz (Winter 2009,
    /// ch. 2: 6 Hz cut-off for gait kinematics); without it, the corners of keypoint tables
    /// would put spurious high-frequency content into the (twice differentiated) accelerations.
    pub fn lowpass(&self, period: f64, fc: f64) -> Fourier {
        let mut g = self.clone();
        for k in 0..g.a.len() {
            let f = (k + 1) as f64 / period.max(1e-6);
            let w = (-0.5 * (f / fc) * (f / fc)).exp();
            g.a[k] *= w;
            g.b[k] *= w;
        }
        g
    }

    /// From `n` equally spaced samples over one cycle (sample i at phase i/n), truncated to
    /// [`HARMONICS`] harmonics.
    pub fn from_samples(samples: &[f64]) -> Fourier {
        let n = samples.len();
        let mut f = Fourier {
            a0: samples.iter().sum::<f64>() / n as f64,
            a: vec![0.0; HARMONICS],
            b: vec![0.0; HARMONICS],
        };
        for k in 1..=HARMONICS {
            let (mut sa, mut sb) = (0.0, 0.0);
            for (i, s) in samples.iter().enumerate() {
                let x = std::f64::consts::TAU * (k * i) as f64 / n as f64;
                sa += s * x.cos();
                sb += s * x.sin();
            }
            f.a[k - 1] = 2.0 * sa / n as f64;
            f.b[k - 1] = 2.0 * sb / n as f64;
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
            a: self
                .a
                .iter()
                .zip(&other.a)
                .map(|(x, y)| w_self * x + w_other * y)
                .collect(),
            b: self
                .b
                .iter()
                .zip(&other.b)
                .map(|(x, y)| w_self * x + w_other * y)
                .collect(),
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
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| {
                (lo.min(v), hi.max(v))
            })
    }
}

/// A smooth periodic time warp that moves template phase `template_to` to cycle phase `to`:
/// returns `d` with `psi = phi + d(phi)`. The template runs at a constant rate `template_to/to`
/// through stance and `(1-template_to)/(1-to)` through swing, the rate change smoothed over
/// ~8 % of the cycle, so no part of the cycle is sped up more than the stance/swing ratio asks.
pub fn stance_warp(template_to: f64, to: f64) -> Fourier {
    const N: usize = 400;
    if (template_to - to).abs() < 1e-9 {
        return Fourier::constant(0.0);
    }
    let (s1, s2) = (template_to / to, (1.0 - template_to) / (1.0 - to));
    let raw: Vec<f64> = (0..N)
        .map(|i| {
            if (i as f64 + 0.5) / (N as f64) < to {
                s1
            } else {
                s2
            }
        })
        .collect();
    let w = (0.04 * N as f64) as isize;
    let slope: Vec<f64> = (0..N as isize)
        .map(|i| {
            let mut acc = 0.0;
            for j in -w..=w {
                acc += raw[(i + j).rem_euclid(N as isize) as usize];
            }
            acc / (2 * w + 1) as f64
        })
        .collect();
    let mut psi = 0.0;
    let mut d = Vec::with_capacity(N);
    for (i, s) in slope.iter().enumerate() {
        d.push(psi - i as f64 / N as f64);
        psi += s / N as f64;
    }
    Fourier::from_samples(&d)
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
        let amp = if n == 0 {
            0.0
        } else {
            rms * (2.0 / n as f64).sqrt()
        };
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
