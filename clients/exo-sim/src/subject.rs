//! Seeded subjects: anthropometry, gait style, sensor mounting and sensor errors.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

/// Derives an independent seed from a base seed and a list of tags (splitmix64 over FNV-1a of
/// the tags): the same inputs give the same seed on every platform.
pub fn derive_seed(seed: u64, tags: &[&str]) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325 ^ seed;
    for t in tags {
        for b in t.bytes().chain(std::iter::once(0xff)) {
            h ^= b as u64;
            h = h.wrapping_mul(0x0000_0100_0000_01b3);
        }
    }
    splitmix64(h ^ seed.rotate_left(17))
}

fn splitmix64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9e37_79b9_7f4a_7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// A seeded RNG for a list of tags.
pub fn rng_for(seed: u64, tags: &[&str]) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(derive_seed(seed, tags))
}

fn normal(rng: &mut impl Rng, mean: f64, sd: f64, lo: f64, hi: f64) -> f64 {
    Normal::new(mean, sd)
        .map(|d| d.sample(rng))
        .unwrap_or(mean)
        .clamp(lo, hi)
}

/// Per-leg parameters (index 0 = left, 1 = right).
#[derive(Debug, Clone, PartialEq)]
pub struct LegParams {
    /// Mounting rotation of the boot IMU relative to the shank, radians about x, y, z
    /// (a few degrees: strapping a boot is never exact).
    pub mount_rot: [f64; 3],
    /// Accelerometer bias per axis (g).
    pub accel_bias: [f64; 3],
    /// Gyro bias per axis (deg/s).
    pub gyro_bias: [f64; 3],
    /// Encoder zero offset of the ankle angle (deg): the neutral calibration is never exact.
    pub angle_offset: f64,
    /// Amplitude scale of this leg's joint excursions (gait asymmetry).
    pub amp: f64,
}

/// A subject drawn from a seed.
#[derive(Debug, Clone, PartialEq)]
pub struct Subject {
    pub id: String,
    pub seed: u64,
    /// Leg length (greater trochanter to floor), m. Adults 0.80-1.00 m (Winter 2009 anthropometry:
    /// leg ~0.53 x height, heights 1.55-1.90 m).
    pub leg_length: f64,
    /// Thigh and shank lengths, m (Winter: thigh 0.245 H, shank 0.246 H).
    pub thigh: f64,
    pub shank: f64,
    /// Distance of the boot IMU from the knee along the shank, m (the ExoBoot actuator housing
    /// sits on the shank above the boot, ~15-25 cm above the ankle).
    pub imu_from_knee: f64,
    /// Multiplies the cadence of the population model (individual style, +-4 %).
    pub cadence_factor: f64,
    /// Multiplies the ankle range of motion (inter-subject SD of peak ankle angles is ~3-5 deg
    /// on a ~30 deg range in Winter's normative data, i.e. ~10-15 %).
    pub rom_scale: f64,
    /// Multiplies hip and knee excursions.
    pub joint_scale: f64,
    /// Shift of the stance fraction (share of the cycle), +-0.02.
    pub stance_shift: f64,
    /// Phase offset of the right leg from exactly half a cycle (step-time asymmetry, ~1-2 %).
    pub right_phase_offset: f64,
    /// Scale of heel-strike impacts (shoe, cuff tightness, walking style).
    pub impact_scale: f64,
    /// White-noise SD of the accelerometer (g) and gyro (deg/s).
    pub accel_noise: f64,
    pub gyro_noise: f64,
    pub legs: [LegParams; 2],
}

impl Subject {
    /// Draws a subject from `seed` and its `id` (the id is part of the seed).
    pub fn from_seed(id: &str, seed: u64) -> Subject {
        let mut rng = rng_for(seed, &["subject", id]);
        let r = &mut rng;
        let leg_length = normal(r, 0.90, 0.045, 0.80, 1.00);
        let height = leg_length / 0.53;
        let thigh = 0.245 * height;
        let shank = 0.246 * height;
        let imu_from_knee = shank * r.random_range(0.45..0.60);
        let asym = normal(r, 0.0, 0.03, -0.06, 0.06);
        let mut legs = Vec::with_capacity(2);
        for side in 0..2 {
            let deg = std::f64::consts::PI / 180.0;
            let mount_rot = [
                normal(r, 0.0, 2.5, -6.0, 6.0) * deg,
                normal(r, 0.0, 4.0, -8.0, 8.0) * deg,
                normal(r, 0.0, 3.0, -6.0, 6.0) * deg,
            ];
            // MEMS IMU (ICM/MPU class) after factory calibration: accel bias ~+-30 mg,
            // gyro bias ~+-2 deg/s.
            let accel_bias = [0.0; 3].map(|_: f64| normal(r, 0.0, 0.015, -0.04, 0.04));
            let gyro_bias = [0.0; 3].map(|_: f64| normal(r, 0.0, 1.0, -3.0, 3.0));
            legs.push(LegParams {
                mount_rot,
                accel_bias,
                gyro_bias,
                angle_offset: normal(r, 0.0, 1.5, -4.0, 4.0),
                amp: if side == 0 {
                    1.0 - asym / 2.0
                } else {
                    1.0 + asym / 2.0
                },
            });
        }
        let legs: [LegParams; 2] = [legs[0].clone(), legs[1].clone()];
        Subject {
            id: id.to_string(),
            seed,
            leg_length,
            thigh,
            shank,
            imu_from_knee,
            cadence_factor: normal(r, 1.0, 0.025, 0.94, 1.06),
            rom_scale: normal(r, 1.0, 0.05, 0.88, 1.08),
            joint_scale: normal(r, 1.0, 0.05, 0.90, 1.10),
            stance_shift: normal(r, 0.0, 0.008, -0.02, 0.02),
            right_phase_offset: normal(r, 0.0, 0.008, -0.02, 0.02),
            impact_scale: r.random_range(0.7..1.3),
            accel_noise: r.random_range(0.006..0.015),
            gyro_noise: r.random_range(0.3..0.9),
            legs,
        }
    }

    /// Walking cadence (steps/min) at treadmill speed `v` m/s. Population model: ~110 steps/min
    /// at 1.2 m/s for a 0.90 m leg, cadence ~ v^0.45 (the step-length/cadence split of
    /// Grieve & Gear 1966 and Dean 1965: both grow with speed, cadence roughly with its square
    /// root; Kirtley 1985), and shorter legs step faster (~ leg^-0.5, pendulum scaling).
    pub fn walk_cadence(&self, v: f64) -> f64 {
        110.0
            * (v.max(0.2) / 1.2).powf(0.45)
            * (0.90 / self.leg_length).sqrt()
            * self.cadence_factor
    }

    /// Jogging cadence (steps/min): ~155 at 1.8 m/s to ~168 at 3.0 m/s (recreational runners
    /// raise speed mostly with stride length; Cavanagh & Kram 1989, Heiderscheit 2011 ~160-170).
    pub fn jog_cadence(&self, v: f64) -> f64 {
        155.0
            * (v.max(1.0) / 1.8).powf(0.16)
            * (0.90 / self.leg_length).powf(0.3)
            * self.cadence_factor
    }
}
