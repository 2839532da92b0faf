//! The sensor model and the streaming session generator.
//!
//! A [`Session`] chains stations (activity + condition + duration) with smooth transitions and
//! yields one [`Sample`] at a time at 175 Hz: the 16 ExoBoot channels and per-sample ground truth.
//! Everything is a deterministic function of the subject, the stations and the seed.
//!
//! Sensor model, per leg (boot IMU on the shank, see `METHOD.md` for the axes: +x forward, +y up,
//! +z lateral on both boots, right-hand rule on the right boot and left-hand rule on the left,
//! so each leg is simulated in its own mirrored frame where lateral is +z):
//! - the IMU position is hip (body motion) + thigh + part of the shank; accelerometer = second
//!   time derivative of that position minus gravity (specific force, in g), rotated into the
//!   shank frame, then into the sensor frame by the subject's mounting rotation;
//! - gyro = body-frame angular velocity of the shank (deg/s), then the mounting rotation;
//! - foot-contact impacts (a short transient along the shank) added to accel and gyro;
//! - bias, white noise, quantisation to the device LSB (1/8192 g, 1/32.75 deg/s), clamping at the
//!   rails (+-4 g, +-1000 deg/s);
//! - ankle angle = the joint curve + encoder zero offset + noise, rounded to 1e-4 deg, clamped
//!   to -90..63 deg; ankle velocity = (angle[n] - angle[n-1]) x 175, exactly the finite
//!   difference of the written angles.

use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

use crate::activity::{Activity, Condition, JointNoise, Motion, Vertical, build_motion};
use crate::curve::{SmoothNoise, smoothstep};
use crate::subject::{Subject, rng_for};

/// Sample rate of the ExoBoot stream (METHOD.md).
pub const RATE_HZ: f64 = 175.0;
/// Standard gravity, m/s^2.
pub const G: f64 = 9.80665;
/// Kinematic bandwidth of the motions (the Gaussian's sigma, Hz; see `Fourier::lowpass`):
/// 7.2 Hz puts the -3 dB point at 6 Hz, Winter's cut-off for gait kinematics.
pub const SMOOTH_HZ: f64 = 7.2;
/// Number of channels written by the generator.
pub const CHANNELS: usize = 16;

type V3 = [f64; 3];
type M3 = [[f64; 3]; 3];

fn mat_mul(a: &M3, b: &M3) -> M3 {
    let mut c = [[0.0; 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            c[i][j] = a[i][0] * b[0][j] + a[i][1] * b[1][j] + a[i][2] * b[2][j];
        }
    }
    c
}
fn mat_vec(a: &M3, v: &V3) -> V3 {
    [
        a[0][0] * v[0] + a[0][1] * v[1] + a[0][2] * v[2],
        a[1][0] * v[0] + a[1][1] * v[1] + a[1][2] * v[2],
        a[2][0] * v[0] + a[2][1] * v[1] + a[2][2] * v[2],
    ]
}
fn mat_t_vec(a: &M3, v: &V3) -> V3 {
    [
        a[0][0] * v[0] + a[1][0] * v[1] + a[2][0] * v[2],
        a[0][1] * v[0] + a[1][1] * v[1] + a[2][1] * v[2],
        a[0][2] * v[0] + a[1][2] * v[1] + a[2][2] * v[2],
    ]
}
fn rot_x(a: f64) -> M3 {
    let (s, c) = a.sin_cos();
    [[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]]
}
fn rot_y(a: f64) -> M3 {
    let (s, c) = a.sin_cos();
    [[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]]
}
fn rot_z(a: f64) -> M3 {
    let (s, c) = a.sin_cos();
    [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]
}

const DEG: f64 = std::f64::consts::PI / 180.0;

/// One station of a session.
#[derive(Debug, Clone, PartialEq)]
pub struct Station {
    pub activity: Activity,
    pub condition: Condition,
    pub duration_s: f64,
}

/// One generated sample.
#[derive(Debug, Clone, PartialEq)]
pub struct Sample {
    /// Sample index in the session (0, 1, 2, ...).
    pub seq: u64,
    /// Time, s.
    pub t: f64,
    /// The 16 channels, left leg first (see `exo_data::exoboot_channels`).
    pub values: [f32; CHANNELS],
    /// Ground-truth label of this sample.
    pub activity: Activity,
    pub ood: bool,
    /// Gait phase in [0, 1) from heel strike, `None` where the movement is not cyclic.
    pub l_phase: Option<f32>,
    pub r_phase: Option<f32>,
}

/// Blendable per-leg kinematic state (angles deg, positions m).
#[derive(Debug, Clone, Copy, Default)]
struct LegState {
    alpha_t: f64,
    alpha_s: f64,
    abd: f64,
    axial: f64,
    ankle: f64,
    body: V3,
}

impl LegState {
    fn blend(&self, wa: f64, o: &LegState, wb: f64) -> LegState {
        LegState {
            alpha_t: wa * self.alpha_t + wb * o.alpha_t,
            alpha_s: wa * self.alpha_s + wb * o.alpha_s,
            abd: wa * self.abd + wb * o.abd,
            axial: wa * self.axial + wb * o.axial,
            ankle: wa * self.ankle + wb * o.ankle,
            body: [
                wa * self.body[0] + wb * o.body[0],
                wa * self.body[1] + wb * o.body[1],
                wa * self.body[2] + wb * o.body[2],
            ],
        }
    }
}

/// A station ready to evaluate.
#[derive(Debug, Clone)]
struct StationRt {
    station: Station,
    start: f64,
    end: f64,
    motion: Motion,
    phase0: f64,
    freq_noise: SmoothNoise,
    joint: [JointNoise; 2],
    sway: [SmoothNoise; 3],
}

impl StationRt {
    /// Left-leg cycle phase (unwrapped) at session time `t`.
    fn phase(&self, t: f64) -> f64 {
        let tl = t - self.start;
        self.phase0 + (tl + self.freq_noise.integral(tl)) / self.motion.period
    }
    fn freq(&self, t: f64) -> f64 {
        (1.0 + self.freq_noise.eval(t - self.start)) / self.motion.period
    }

    fn vertical(&self, phi: f64) -> f64 {
        match &self.motion.vertical {
            Vertical::Curve(f) => f.eval(phi),
            Vertical::Hop(flights) => hop_height(flights, phi.rem_euclid(1.0), self.motion.period),
        }
    }

    fn leg_state(&self, t: f64, leg: usize) -> LegState {
        let m = &self.motion;
        let phi_l = self.phase(t);
        let phi = phi_l + m.offsets[leg];
        let psi = phi + m.warp.eval(phi);
        let c = &m.legs[leg];
        let jn = &self.joint[leg];
        let tl = t - self.start;
        let pitch = m.pitch.eval(phi_l);
        let hip = c.hip.eval(psi) + jn.hip.eval(tl);
        // The knee does not hyperextend past ~-2 deg: a smooth (softplus) floor, not a clamp,
        // so the accelerations stay finite.
        let knee = soft_floor(c.knee.eval(psi) + jn.knee.eval(tl), -2.0, 1.5);
        let ankle = c.ankle.eval(psi) + jn.ankle.eval(tl);
        let side = if leg == 0 { -1.0 } else { 1.0 };
        let alpha_t = pitch + hip;
        LegState {
            alpha_t,
            alpha_s: alpha_t - knee,
            abd: c.abd.eval(psi) + jn.abd.eval(tl),
            axial: c.axial.eval(psi) + jn.axial.eval(tl),
            ankle,
            body: [
                m.fore.eval(phi_l) + self.sway[0].eval(tl),
                self.vertical(phi_l) + self.sway[1].eval(tl),
                // lateral (+ right) seen in this leg's frame (+ = its lateral side)
                side * (m.lateral.eval(phi_l) + self.sway[2].eval(tl)),
            ],
        }
    }

    /// Impact acceleration (g, along the shank transient direction) for `leg` at time `t`.
    fn impact(&self, t: f64, leg: usize) -> f64 {
        let m = &self.motion;
        let f = self.freq(t).max(1e-3);
        let phi_l = self.phase(t);
        let mut a = 0.0;
        for &(p, g) in &m.impacts {
            let tau = (phi_l + m.offsets[leg] - p).rem_euclid(1.0) / f;
            a += g * impact_shape(tau);
        }
        for &(p, g, l) in &m.impacts_leg {
            if l == leg {
                let tau = (phi_l - p).rem_euclid(1.0) / f;
                a += g * impact_shape(tau);
            }
        }
        a
    }

    fn label(&self, t: f64) -> Activity {
        self.motion.label_at(self.phase(t))
    }

    fn phases(&self, t: f64) -> (Option<f32>, Option<f32>) {
        if !self.station.activity.is_cyclic() {
            return (None, None);
        }
        let p = self.phase(t);
        let fr = |x: f64| {
            let v = x.rem_euclid(1.0) as f32;
            if v >= 1.0 { 0.0 } else { v }
        };
        (Some(fr(p)), Some(fr(p + self.motion.offsets[1])))
    }
}

/// Identity up to `knee`, then a tanh approach to `knee + span` (the cuff and the anti-alias
/// filter round off the largest peaks). Keeps natural movement off the rails (+-4 g,
/// +-1000 deg/s), which only the `saturation` fault reaches. Real shank IMUs with a +-4 g
/// range do clip during running impacts: this is a deliberate simplification so that a value
/// at a rail always means a fault.
fn soft_limit(x: f64, knee: f64, span: f64) -> f64 {
    let a = x.abs();
    if a <= knee {
        x
    } else {
        x.signum() * (knee + span * ((a - knee) / span).tanh())
    }
}

/// Smooth lower bound: ~x well above `lo`, -> `lo` below it (softplus with width `w`).
fn soft_floor(x: f64, lo: f64, w: f64) -> f64 {
    let z = (x - lo) / w;
    if z > 30.0 {
        x
    } else {
        lo + w * z.exp().ln_1p()
    }
}

/// Height of the body during hopping at cycle phase `x` in [0, 1): ballistic flights, ground
/// contacts whose end velocities match the flights' landing and takeoff speeds.
fn hop_height(flights: &[(f64, f64)], x: f64, period: f64) -> f64 {
    let n = flights.len();
    if n == 0 {
        return 0.0;
    }
    for &(a, b) in flights {
        if x >= a && x < b {
            let tf = (b - a) * period;
            let v0 = G * tf / 2.0;
            let tau = (x - a) * period;
            return v0 * tau - G * tau * tau / 2.0;
        }
    }
    // In contact: find the previous landing and the next takeoff.
    let mut prev = n - 1;
    for (i, &(_, b)) in flights.iter().enumerate() {
        if b <= x {
            prev = i;
        }
    }
    let next = (prev + 1) % n;
    let (pa, pb) = flights[prev];
    let (na, nb) = flights[next];
    let tc = (na - pb).rem_euclid(1.0) * period;
    let tau = (x - pb).rem_euclid(1.0) * period;
    let vin = G * (pb - pa) * period / 2.0;
    let vout = G * (nb - na) * period / 2.0;
    if tc <= 0.0 {
        return 0.0;
    }
    // Half-sine dip (ground force ~ half-sine) plus a full-sine correction so that the velocity
    // matches both the landing (-vin) and the next takeoff (+vout): C1 everywhere.
    let u = tau / tc;
    let pi = std::f64::consts::PI;
    let d = (vout - vin) / 2.0;
    -(vin + vout) / 2.0 * tc / pi * (pi * u).sin() + d * tc / (2.0 * pi) * (2.0 * pi * u).sin()
}

/// Shape of a foot-contact transient at `tau` s after contact: an alpha-function pulse peaking
/// at 1 after 6 ms with a smaller rebound (the shock of heel strike reaches the shank in a few
/// ms and rings for ~30 ms; Lafortune 1991, Shorten & Winslow 1992).
fn impact_shape(tau: f64) -> f64 {
    let alpha = |x: f64, tp: f64| {
        if x <= 0.0 || x > 12.0 * tp {
            0.0
        } else {
            (x / tp) * (1.0 - x / tp).exp()
        }
    };
    alpha(tau, 0.006) - 0.35 * alpha(tau - 0.016, 0.008)
}

/// A continuous session: stations with transitions. An iterator of [`Sample`]s.
#[derive(Debug, Clone)]
pub struct Session {
    subject: Subject,
    stations: Vec<StationRt>,
    transition_s: f64,
    total: u64,
    next: u64,
    rng: ChaCha8Rng,
    prev_angle: [Option<f64>; 2],
    mount: [M3; 2],
    /// Slow bias drift per leg: accel x,y,z (g) then gyro x,y,z (deg/s).
    drift: [[SmoothNoise; 6]; 2],
}

/// Numerical-derivative step for accelerations and rates: a quarter sample.
const H: f64 = 1.0 / (4.0 * RATE_HZ);

impl Session {
    /// Builds a session. `transition_s` is the length of the blend between stations (centered
    /// on each boundary); `seed` drives every random draw of the session.
    pub fn new(subject: &Subject, stations: &[Station], transition_s: f64, seed: u64) -> Session {
        let rng = rng_for(seed, &["session", &subject.id]);
        let mut rts: Vec<StationRt> = Vec::with_capacity(stations.len());
        let mut start = 0.0;
        for (k, st) in stations.iter().enumerate() {
            let mut srng = rng_for(seed, &["station", &subject.id, &k.to_string()]);
            let mut motion = build_motion(st.activity, &st.condition, subject, &mut srng);
            // A composite task (the chair loop) shows all its parts even in a short station.
            if !motion.sub_labels.is_empty() && st.duration_s > 0.0 && st.duration_s < motion.period
            {
                motion.period = st.duration_s.max(4.0);
            }
            let motion = motion.smoothed(SMOOTH_HZ);
            let freq_noise = SmoothNoise::new(&mut srng, 4, 0.05, 0.4, motion.freq_var);
            let joint = [
                JointNoise::new(&mut srng, motion.joint_noise_deg, st.activity.noise_band()),
                JointNoise::new(&mut srng, motion.joint_noise_deg, st.activity.noise_band()),
            ];
            let sway = [
                SmoothNoise::new(&mut srng, 4, 0.1, 0.8, motion.sway_m),
                SmoothNoise::new(&mut srng, 4, 0.1, 0.8, motion.sway_m * 0.5),
                SmoothNoise::new(&mut srng, 4, 0.1, 0.8, motion.sway_m),
            ];
            let end = start + st.duration_s.max(0.0);
            let mut rt = StationRt {
                station: st.clone(),
                start,
                end,
                motion,
                phase0: 0.0,
                freq_noise,
                joint,
                sway,
            };
            // Gaits start at a random phase, other tasks at their rest pose (phase 0). A gait
            // following a gait continues its phase so the blend stays a gait.
            if st.activity.is_cyclic() {
                rt.phase0 = match rts.last() {
                    Some(p) if p.station.activity.is_cyclic() => p.phase(start),
                    _ => srng.random_range(0.0..1.0),
                };
            }
            rts.push(rt);
            start = end;
        }
        let total = (start * RATE_HZ).round() as u64;
        let mount = [0, 1].map(|l| {
            let r = subject.legs[l].mount_rot;
            mat_mul(&mat_mul(&rot_x(r[0]), &rot_y(r[1])), &rot_z(r[2]))
        });
        // Slow sensor bias drift (warm-up/temperature): ~4 mg and ~0.3 deg/s RMS over minutes
        // (typical MEMS IMU bias instability).
        let mut drng = rng_for(seed, &["drift", &subject.id]);
        let drift = [0, 1].map(|_| {
            std::array::from_fn(|a| {
                let rms = if a < 3 { 0.004 } else { 0.3 };
                SmoothNoise::new(&mut drng, 3, 0.002, 0.02, rms)
            })
        });
        Session {
            subject: subject.clone(),
            stations: rts,
            transition_s,
            total,
            next: 0,
            rng,
            prev_angle: [None, None],
            mount,
            drift,
        }
    }

    /// Number of samples the session yields in all.
    pub fn len(&self) -> u64 {
        self.total
    }
    pub fn is_empty(&self) -> bool {
        self.total == 0
    }

    /// Stations active at time t with their weights (one, or two in a transition).
    fn weights(&self, t: f64) -> Vec<(usize, f64)> {
        let n = self.stations.len();
        let k = self
            .stations
            .iter()
            .position(|s| t < s.end)
            .unwrap_or(n.saturating_sub(1));
        let hw = self.transition_s / 2.0;
        let s = &self.stations[k];
        if hw > 0.0 {
            if k > 0 && t < s.start + hw {
                let w = smoothstep((t - (s.start - hw)) / (2.0 * hw));
                return vec![(k - 1, 1.0 - w), (k, w)];
            }
            if k + 1 < n && t >= s.end - hw {
                let w = smoothstep((t - (s.end - hw)) / (2.0 * hw));
                return vec![(k, 1.0 - w), (k + 1, w)];
            }
        }
        vec![(k, 1.0)]
    }

    fn state(&self, ws: &[(usize, f64)], t: f64, leg: usize) -> LegState {
        let mut acc: Option<LegState> = None;
        for &(k, w) in ws {
            let s = self.stations[k].leg_state(t, leg);
            acc = Some(match acc {
                None => s.blend(w, &s, 0.0),
                Some(a) => a.blend(1.0, &s, w),
            });
        }
        acc.unwrap_or_default()
    }

    /// IMU position (m, leg frame) and shank orientation for a leg state.
    fn kinematics(&self, s: &LegState) -> (V3, M3) {
        let frontal = rot_x(-s.abd * DEG);
        let r_thigh = mat_mul(&frontal, &rot_z(s.alpha_t * DEG));
        let r_shank = mat_mul(
            &mat_mul(&frontal, &rot_z(s.alpha_s * DEG)),
            &rot_y(s.axial * DEG),
        );
        let knee = mat_vec(&r_thigh, &[0.0, -self.subject.thigh, 0.0]);
        let imu = mat_vec(&r_shank, &[0.0, -self.subject.imu_from_knee, 0.0]);
        (
            [
                s.body[0] + knee[0] + imu[0],
                s.body[1] + knee[1] + imu[1],
                s.body[2] + knee[2] + imu[2],
            ],
            r_shank,
        )
    }

    fn gauss(&mut self) -> f64 {
        StandardNormal.sample(&mut self.rng)
    }

    fn make_sample(&mut self, i: u64) -> Sample {
        let t = i as f64 / RATE_HZ;
        let ws = self.weights(t);
        let mut values = [0f32; CHANNELS];
        for leg in 0..2 {
            let sm = self.state(&ws, t - H, leg);
            let s0 = self.state(&ws, t, leg);
            let sp = self.state(&ws, t + H, leg);
            let (pm, rm) = self.kinematics(&sm);
            let (p0, r0) = self.kinematics(&s0);
            let (pp, rp) = self.kinematics(&sp);
            let mut f_world = [0.0; 3];
            for a in 0..3 {
                f_world[a] = (pp[a] - 2.0 * p0[a] + pm[a]) / (H * H) / G;
            }
            f_world[1] += 1.0;
            let mut f_body = mat_t_vec(&r0, &f_world);
            // omega_body = vee(R^T dR/dt)
            let mut dr = [[0.0; 3]; 3];
            for a in 0..3 {
                for b in 0..3 {
                    dr[a][b] = (rp[a][b] - rm[a][b]) / (2.0 * H);
                }
            }
            let mut w = [[0.0; 3]; 3];
            for a in 0..3 {
                for b in 0..3 {
                    w[a][b] = r0[0][a] * dr[0][b] + r0[1][a] * dr[1][b] + r0[2][a] * dr[2][b];
                }
            }
            let mut omega = [
                (w[2][1] - w[1][2]) / 2.0 / DEG,
                (w[0][2] - w[2][0]) / 2.0 / DEG,
                (w[1][0] - w[0][1]) / 2.0 / DEG,
            ];
            // Foot-contact transient: mostly along the shank (+y, upwards deceleration of the
            // leg), some backwards (-x); the shank rings in rotation too.
            let imp: f64 = ws
                .iter()
                .map(|&(k, wt)| wt * self.stations[k].impact(t, leg))
                .sum();
            if imp != 0.0 {
                f_body[0] += -0.45 * imp;
                f_body[1] += imp;
                f_body[2] += 0.12 * imp;
                omega[2] += -20.0 * imp;
                omega[0] += 6.0 * imp;
            }
            let fs = mat_t_vec(&self.mount[leg], &f_body);
            let gs = mat_t_vec(&self.mount[leg], &omega);
            let lp = self.subject.legs[leg].clone();
            let (an, gn) = (self.subject.accel_noise, self.subject.gyro_noise);
            let base = leg * 8;
            for a in 0..3 {
                let v = soft_limit(fs[a], 3.0, 0.85)
                    + lp.accel_bias[a]
                    + self.drift[leg][a].eval(t)
                    + an * self.gauss();
                values[base + a] = ((v * 8192.0).round() / 8192.0).clamp(-4.0, 4.0) as f32;
            }
            for a in 0..3 {
                let v = soft_limit(gs[a], 850.0, 120.0)
                    + lp.gyro_bias[a]
                    + self.drift[leg][3 + a].eval(t)
                    + gn * self.gauss();
                values[base + 3 + a] = ((v * 32.75).round() / 32.75).clamp(-1000.0, 1000.0) as f32;
            }
            let q = |x: f64| ((x + lp.angle_offset).clamp(-90.0, 63.0) * 1e4).round() / 1e4;
            let angle = q(s0.ankle + 0.02 * self.gauss());
            let prev = match self.prev_angle[leg] {
                Some(p) => p,
                None => {
                    let ws1 = self.weights((t - 1.0 / RATE_HZ).max(0.0));
                    q(self.state(&ws1, t - 1.0 / RATE_HZ, leg).ankle)
                }
            };
            self.prev_angle[leg] = Some(angle);
            let vel = (((angle - prev) * RATE_HZ) * 1e4).round() / 1e4;
            values[base + 6] = angle as f32;
            values[base + 7] = vel.clamp(-2000.0, 2000.0) as f32;
        }
        // Labels.
        let (activity, ood, ph) = self.label(&ws, t);
        Sample {
            seq: i,
            t,
            values,
            activity,
            ood,
            l_phase: ph.0,
            r_phase: ph.1,
        }
    }

    fn label(&self, ws: &[(usize, f64)], t: f64) -> (Activity, bool, (Option<f32>, Option<f32>)) {
        if ws.len() == 1 {
            let s = &self.stations[ws[0].0];
            let a = s.label(t);
            return (a, a.is_ood(), s.phases(t));
        }
        let (a, b) = (&self.stations[ws[0].0], &self.stations[ws[1].0]);
        let (la, lb) = (a.label(t), b.label(t));
        let dominant = if ws[1].1 >= 0.5 { b } else { a };
        if la == lb {
            return (la, la.is_ood(), dominant.phases(t));
        }
        if !la.is_ood() && !lb.is_ood() {
            // Walking <-> jogging, or a change of speed or slope: still walking or jogging.
            let l = dominant.label(t);
            return (l, false, dominant.phases(t));
        }
        (Activity::Transition, true, (None, None))
    }

    /// The stations (with their start and end times) of this session.
    pub fn schedule(&self) -> Vec<(f64, f64, Station)> {
        self.stations
            .iter()
            .map(|s| (s.start, s.end, s.station.clone()))
            .collect()
    }

    /// Toe-off (cycle phase) of the station active at time `t`, if it is a gait.
    pub fn toe_off_at(&self, t: f64) -> Option<f64> {
        self.stations
            .iter()
            .find(|s| t < s.end)
            .and_then(|s| s.motion.toe_off)
    }
}

impl Iterator for Session {
    type Item = Sample;
    fn next(&mut self) -> Option<Sample> {
        if self.next >= self.total {
            return None;
        }
        let i = self.next;
        self.next += 1;
        Some(self.make_sample(i))
    }

    fn size_hint(&self) -> (usize, Option<usize>) {
        let n = (self.total - self.next) as usize;
        (n, Some(n))
    }
}
