//! Torque profiles: one user's assistance, a versioned and validated file beside the model
//! repository (`<profiles>/<name>/<version>.json`).
//!
//! The torque over a stride is the four-parameter curve of Zhang et al. 2017 ("Human-in-the-loop
//! optimization of exoskeleton assistance during walking", *Science* 356:1280): zero until the
//! onset (`peak_time - rise_time`), a rise to the peak torque at `peak_time`, a fall back to zero
//! at `peak_time + fall_time`, zero for the rest of the stride; each piece a cubic with zero slope
//! at both ends. Times are fractions of the stride from heel strike. When a profile leaves the
//! curve out it gets the group means of that study's optimised parameters, [`Spline::ZHANG_2017`]
//! (peak time 52.9 %, rise 26.2 %, fall 9.8 % of the stride). The peak torque, the body mass, the
//! rise rate and the device's cap are the user's and the device's: a profile must name them.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use serde::{Deserialize, Serialize};

/// The `format` string of a profile file.
pub const FORMAT: &str = "exogate-torque-profile";
/// The format version this build reads.
pub const FORMAT_VERSION: u32 = 1;

/// The shape of the torque over one stride (fractions of the stride from heel strike).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Spline {
    /// Where the torque peaks.
    pub peak_time: f64,
    /// From the onset to the peak.
    pub rise_time: f64,
    /// From the peak back to zero.
    pub fall_time: f64,
}

impl Spline {
    /// Zhang et al. 2017, the means of the optimised parameters over their participants.
    pub const ZHANG_2017: Self = Self {
        peak_time: 0.529,
        rise_time: 0.262,
        fall_time: 0.098,
    };

    /// The curve at `phase` (in [0, 1)), in [0, 1] of the peak.
    pub fn at(&self, phase: f64) -> f64 {
        let onset = self.peak_time - self.rise_time;
        let end = self.peak_time + self.fall_time;
        if !(phase > onset && phase < end) {
            return 0.0;
        }
        let smooth = |u: f64| u * u * (3.0 - 2.0 * u);
        if phase <= self.peak_time {
            smooth((phase - onset) / self.rise_time)
        } else {
            1.0 - smooth((phase - self.peak_time) / self.fall_time)
        }
    }
}

impl Default for Spline {
    fn default() -> Self {
        Self::ZHANG_2017
    }
}

/// A scale per leg in [0, 1] (a weaker side, a one-sided device).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LegScale {
    pub left: f64,
    pub right: f64,
}

impl Default for LegScale {
    fn default() -> Self {
        Self {
            left: 1.0,
            right: 1.0,
        }
    }
}

/// The stride periods a profile accepts, in seconds; outside them the leg gets no torque.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StridePeriod {
    pub min: f64,
    pub max: f64,
}

impl Default for StridePeriod {
    /// Jogging (about 0.7 s) to slow walking (about 1.6 s), with a margin.
    fn default() -> Self {
        Self { min: 0.5, max: 2.0 }
    }
}

fn default_max_phase_spread() -> f64 {
    0.05
}

/// One version of one user's profile, as written in its file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TorqueProfile {
    pub format: String,
    pub format_version: u32,
    pub name: String,
    pub version: u32,
    /// The device ids that may open it: exact ids, or a prefix ending in `*` (`"lab-a-*"`).
    pub devices: Vec<String>,
    pub body_mass_kg: f64,
    /// The peak of the curve per kilogram of body mass.
    pub peak_torque_nm_per_kg: f64,
    #[serde(default)]
    pub spline: Spline,
    #[serde(default)]
    pub leg_scale: LegScale,
    /// How fast the commanded torque may rise; falls are never limited.
    pub rise_rate_nm_per_s: f64,
    /// The device's own torque ceiling.
    pub device_cap_nm: f64,
    /// The widest circular spread of the phase model's branches (fraction of a stride) at which
    /// a leg is still assisted.
    #[serde(default = "default_max_phase_spread")]
    pub max_phase_spread: f64,
    #[serde(default)]
    pub stride_period_s: StridePeriod,
    /// Free text for the people who keep the file.
    #[serde(default, skip_serializing_if = "String::is_empty")]
    pub notes: String,
}

/// Why a profile file is refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ProfileError {
    #[error("{path}: {why}")]
    Read { path: String, why: String },
    #[error("{path}: not a torque profile: {why}")]
    Parse { path: String, why: String },
    #[error("{path}: {what}")]
    Invalid { path: String, what: String },
}

impl TorqueProfile {
    /// The profile's peak torque at full scale: body mass × peak per kilogram.
    pub fn peak_nm(&self) -> f64 {
        self.body_mass_kg * self.peak_torque_nm_per_kg
    }

    /// The torque of the curve for `leg` at `phase`, before the gate and the limits.
    pub fn torque_at(&self, leg: Leg, phase: f64) -> f64 {
        let scale = match leg {
            Leg::Left => self.leg_scale.left,
            Leg::Right => self.leg_scale.right,
        };
        self.peak_nm() * scale * self.spline.at(phase)
    }

    /// Whether `device_id` may open this profile.
    pub fn admits(&self, device_id: &str) -> bool {
        self.devices.iter().any(|d| match d.strip_suffix('*') {
            Some(prefix) => device_id.starts_with(prefix),
            None => d == device_id,
        })
    }

    /// `name@version`.
    pub fn key(&self) -> String {
        format!("{}@{}", self.name, self.version)
    }

    /// Parses and validates a profile's JSON; `path` names it in errors.
    pub fn parse(text: &str, path: &str) -> Result<Self, ProfileError> {
        let p: Self = serde_json::from_str(text).map_err(|e| ProfileError::Parse {
            path: path.to_string(),
            why: e.to_string(),
        })?;
        p.validate().map_err(|what| ProfileError::Invalid {
            path: path.to_string(),
            what,
        })?;
        Ok(p)
    }

    /// Every rule a profile must keep, as the first one it breaks.
    pub fn validate(&self) -> Result<(), String> {
        if self.format != FORMAT {
            return Err(format!("format {:?}, expected {FORMAT:?}", self.format));
        }
        if self.format_version != FORMAT_VERSION {
            return Err(format!(
                "format_version {}, this server reads {FORMAT_VERSION}",
                self.format_version
            ));
        }
        check_name(&self.name)?;
        if self.version == 0 {
            return Err("version must be >= 1".into());
        }
        if self.devices.is_empty() {
            return Err("devices is empty: name the device ids that may open this profile".into());
        }
        for d in &self.devices {
            let id = d.strip_suffix('*').unwrap_or(d);
            if id.contains('*') || (id.is_empty() && d != "*") || d.chars().any(char::is_control) {
                return Err(format!(
                    "devices: {d:?} is neither a device id nor a prefix ending in '*'"
                ));
            }
        }
        in_range("body_mass_kg", self.body_mass_kg, 10.0, 250.0)?;
        in_range(
            "peak_torque_nm_per_kg",
            self.peak_torque_nm_per_kg,
            0.0,
            1.5,
        )?;
        let s = &self.spline;
        in_range("spline.peak_time", s.peak_time, 0.0, 1.0)?;
        in_range("spline.rise_time", s.rise_time, 0.0, 1.0)?;
        in_range("spline.fall_time", s.fall_time, 0.0, 1.0)?;
        if s.rise_time <= 0.0 || s.fall_time <= 0.0 {
            return Err("spline: rise_time and fall_time must be > 0".into());
        }
        if s.rise_time > s.peak_time {
            return Err(format!(
                "spline: the onset (peak_time {} - rise_time {}) is before heel strike",
                s.peak_time, s.rise_time
            ));
        }
        if s.peak_time + s.fall_time >= 1.0 {
            return Err(format!(
                "spline: the end (peak_time {} + fall_time {}) is past the stride",
                s.peak_time, s.fall_time
            ));
        }
        in_range("leg_scale.left", self.leg_scale.left, 0.0, 1.0)?;
        in_range("leg_scale.right", self.leg_scale.right, 0.0, 1.0)?;
        in_range("rise_rate_nm_per_s", self.rise_rate_nm_per_s, 0.0, 10_000.0)?;
        if self.rise_rate_nm_per_s <= 0.0 {
            return Err("rise_rate_nm_per_s must be > 0".into());
        }
        in_range("device_cap_nm", self.device_cap_nm, 0.0, 300.0)?;
        in_range("max_phase_spread", self.max_phase_spread, 0.0, 0.5)?;
        if self.max_phase_spread <= 0.0 {
            return Err("max_phase_spread must be > 0".into());
        }
        let sp = &self.stride_period_s;
        in_range("stride_period_s.min", sp.min, 0.2, 5.0)?;
        in_range("stride_period_s.max", sp.max, 0.2, 5.0)?;
        if sp.min >= sp.max {
            return Err(format!(
                "stride_period_s: min {} is not below max {}",
                sp.min, sp.max
            ));
        }
        Ok(())
    }
}

fn in_range(what: &str, v: f64, lo: f64, hi: f64) -> Result<(), String> {
    if v.is_finite() && v >= lo && v <= hi {
        Ok(())
    } else {
        Err(format!("{what} = {v} is outside [{lo}, {hi}]"))
    }
}

/// A profile name: what a directory may be called and a key may hold.
pub fn check_name(name: &str) -> Result<(), String> {
    let ok = !name.is_empty()
        && name.len() <= 64
        && name
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.'))
        && !name.starts_with('.');
    if ok {
        Ok(())
    } else {
        Err(format!(
            "name {name:?}: 1-64 characters of [A-Za-z0-9._-], not starting with '.'"
        ))
    }
}

/// Which leg.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Leg {
    Left,
    Right,
}

impl Leg {
    pub const BOTH: [Leg; 2] = [Leg::Left, Leg::Right];

    pub fn as_str(self) -> &'static str {
        match self {
            Leg::Left => "left",
            Leg::Right => "right",
        }
    }
}

/// Every profile of a directory, each version validated; what failed is kept with its reason.
#[derive(Debug, Clone, Default)]
pub struct ProfileSet {
    /// name -> version -> profile.
    profiles: BTreeMap<String, BTreeMap<u32, Arc<TorqueProfile>>>,
    /// Files that did not load, with why.
    pub refused: Vec<ProfileError>,
}

impl ProfileSet {
    /// Reads `<dir>/<name>/<version>.json` for every name and version. A file that fails is
    /// refused with its reason (it does not stop the others); a file whose name or version
    /// differs from its path is refused too.
    pub fn load(dir: &Path) -> Result<Self, ProfileError> {
        let mut set = Self::default();
        let entries = std::fs::read_dir(dir).map_err(|e| ProfileError::Read {
            path: dir.display().to_string(),
            why: e.to_string(),
        })?;
        let mut names: Vec<PathBuf> = entries
            .filter_map(Result::ok)
            .map(|e| e.path())
            .filter(|p| p.is_dir())
            .collect();
        names.sort();
        for name_dir in names {
            let Some(name) = name_dir.file_name().and_then(|n| n.to_str()) else {
                continue;
            };
            if name.starts_with('.') {
                continue;
            }
            let Ok(files) = std::fs::read_dir(&name_dir) else {
                continue;
            };
            let mut files: Vec<PathBuf> = files
                .filter_map(Result::ok)
                .map(|e| e.path())
                .filter(|p| p.extension().is_some_and(|e| e == "json"))
                .collect();
            files.sort();
            for f in files {
                match Self::load_file(&f, name) {
                    Ok(p) => set.insert(Arc::new(p)),
                    Err(e) => set.refused.push(e),
                }
            }
        }
        Ok(set)
    }

    fn load_file(path: &Path, dir_name: &str) -> Result<TorqueProfile, ProfileError> {
        let shown = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|e| ProfileError::Read {
            path: shown.clone(),
            why: e.to_string(),
        })?;
        let p = TorqueProfile::parse(&text, &shown)?;
        let stem = path.file_stem().and_then(|s| s.to_str()).unwrap_or("");
        if p.name != dir_name || stem != p.version.to_string() {
            return Err(ProfileError::Invalid {
                path: shown,
                what: format!(
                    "the file says {} but lies at {dir_name}/{stem}.json",
                    p.key()
                ),
            });
        }
        Ok(p)
    }

    /// Adds (or replaces) one version.
    pub fn insert(&mut self, p: Arc<TorqueProfile>) {
        self.profiles
            .entry(p.name.clone())
            .or_default()
            .insert(p.version, p);
    }

    /// `name` at `version` (0: its newest).
    pub fn get(&self, name: &str, version: u32) -> Option<Arc<TorqueProfile>> {
        let versions = self.profiles.get(name)?;
        if version == 0 {
            versions.values().next_back().cloned()
        } else {
            versions.get(&version).cloned()
        }
    }

    /// Every profile, by name then version.
    pub fn iter(&self) -> impl Iterator<Item = &Arc<TorqueProfile>> {
        self.profiles.values().flat_map(|v| v.values())
    }

    pub fn is_empty(&self) -> bool {
        self.profiles.is_empty()
    }
}

/// Splits `name[@version]` (no version or `@0`: the newest).
pub fn parse_ref(s: &str) -> Result<(&str, u32), String> {
    match s.split_once('@') {
        None => Ok((s, 0)),
        Some((name, v)) => v
            .parse::<u32>()
            .map(|v| (name, v))
            .map_err(|_| format!("profile {s:?}: the version after '@' is not a number")),
    }
}

#[cfg(test)]
#[path = "profile_tests.rs"]
mod tests;
