//! The routing config: per group the primaries that gate (a weighted, sticky split of devices) and
//! the shadow models evaluated on the same windows; per model the version policy. Read from a TOML
//! file (`--routing`, reloadable) or set through the admin API.
//!
//! ```toml
//! # Open.model may name a group: the device gets one primary arm by a stable hash of its id.
//! [groups.gait]
//! primaries = [ { model = "ensemble-gait-phase", weight = 90 }, { model = "ensemble-synthetic", weight = 10 } ]
//! shadows = [ { model = "ae-lof", hop = 25 }, { model = "gan", hop = 25 } ]
//!
//! [models.ensemble-gait-phase]
//! versions = { latest = 2 }   # or: versions = [1, 3]; or "all" (the default)
//! default = 2                 # optional: otherwise the highest loaded version
//! ```

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

/// The whole routing file.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RoutingConfig {
    #[serde(default)]
    pub groups: BTreeMap<String, Group>,
    #[serde(default)]
    pub models: BTreeMap<String, ModelPolicy>,
}

/// One routing group: what a device that opens `name` gets.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Group {
    pub primaries: Vec<Arm>,
    #[serde(default)]
    pub shadows: Vec<Shadow>,
}

#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Arm {
    pub model: String,
    /// 0 = follow the model's default version.
    #[serde(default)]
    pub version: u32,
    #[serde(default = "one")]
    pub weight: u32,
}

#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Shadow {
    pub model: String,
    #[serde(default)]
    pub version: u32,
    /// Samples between the shadow's windows (0 = the stream's hop); rounded up to a multiple of
    /// the stream's hop so that every shadow window is also a primary window.
    #[serde(default)]
    pub hop: u32,
}

fn one() -> u32 {
    1
}

/// Per model: which versions on disk are served, and which one is the default.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelPolicy {
    #[serde(default)]
    pub versions: VersionPolicy,
    #[serde(default)]
    pub default: Option<u32>,
}

/// Which versions of a model the repository watch keeps loaded, as model servers do.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum VersionPolicy {
    /// Every version on disk (`"all"`).
    #[default]
    #[serde(with = "all")]
    All,
    /// The newest `latest` versions on disk (`{ latest = N }`).
    Latest { latest: u32 },
    /// Exactly these versions (`[1, 3]`).
    Specific(BTreeSet<u32>),
}

mod all {
    use serde::{Deserialize, Deserializer, Serializer, de::Error};

    pub fn serialize<S: Serializer>(s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str("all")
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<(), D::Error> {
        let s = String::deserialize(d)?;
        if s == "all" {
            Ok(())
        } else {
            Err(D::Error::custom(format!(
                "version policy {s:?}: expected \"all\", {{ latest = N }} or a list of versions"
            )))
        }
    }
}

impl VersionPolicy {
    /// The versions to serve out of those on disk.
    pub fn select(&self, on_disk: &BTreeSet<u32>) -> BTreeSet<u32> {
        match self {
            Self::All => on_disk.clone(),
            Self::Latest { latest } => on_disk
                .iter()
                .rev()
                .take(*latest as usize)
                .copied()
                .collect(),
            Self::Specific(v) => on_disk.intersection(v).copied().collect(),
        }
    }

    pub fn describe(&self) -> String {
        match self {
            Self::All => "all".into(),
            Self::Latest { latest } => format!("latest {latest}"),
            Self::Specific(v) => format!("versions {:?}", v.iter().collect::<Vec<_>>()),
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum RoutingError {
    #[error("cannot read the routing file {path}: {source}")]
    Read {
        path: String,
        source: std::io::Error,
    },
    #[error("routing file {path}: {source}")]
    Parse {
        path: String,
        source: Box<toml::de::Error>,
    },
    #[error("routing: model {model:?}: latest = 0 would serve nothing")]
    LatestZero { model: String },
    #[error("routing: model {model:?}: the version list must name versions >= 1")]
    NoVersions { model: String },
    #[error("routing: model {model:?}: default = 0 is not a version")]
    DefaultZero { model: String },
    #[error("routing: a group has an empty name")]
    EmptyGroupName,
    #[error("routing: group {group:?} has no primary")]
    NoPrimary { group: String },
    #[error("routing: group {group:?}: primary {model} has weight 0")]
    ZeroWeight { group: String, model: String },
    #[error("routing: group {group:?}: weights sum past {}", u32::MAX)]
    WeightOverflow { group: String },
    #[error("routing: group {group:?}: shadow {model} v{version} is listed twice")]
    DuplicateShadow {
        group: String,
        model: String,
        version: u32,
    },
    /// A routing message names a group twice.
    #[error("routing: group {group:?} is given twice")]
    DuplicateGroup { group: String },
}

impl RoutingConfig {
    pub fn from_file(path: &Path) -> Result<Self, RoutingError> {
        let text = std::fs::read_to_string(path).map_err(|source| RoutingError::Read {
            path: path.display().to_string(),
            source,
        })?;
        let cfg: Self = toml::from_str(&text).map_err(|source| RoutingError::Parse {
            path: path.display().to_string(),
            source: Box::new(source),
        })?;
        cfg.check_shape()?;
        Ok(cfg)
    }

    /// Checks that need no loaded models: weights, names, policies.
    pub fn check_shape(&self) -> Result<(), RoutingError> {
        check_groups(&self.groups)?;
        for (name, p) in &self.models {
            if let VersionPolicy::Latest { latest: 0 } = p.versions {
                return Err(RoutingError::LatestZero {
                    model: name.clone(),
                });
            }
            if let VersionPolicy::Specific(v) = &p.versions
                && (v.is_empty() || v.contains(&0))
            {
                return Err(RoutingError::NoVersions {
                    model: name.clone(),
                });
            }
            if p.default == Some(0) {
                return Err(RoutingError::DefaultZero {
                    model: name.clone(),
                });
            }
        }
        Ok(())
    }
}

/// Shape checks of routing groups.
pub fn check_groups(groups: &BTreeMap<String, Group>) -> Result<(), RoutingError> {
    for (name, g) in groups {
        if name.trim().is_empty() {
            return Err(RoutingError::EmptyGroupName);
        }
        if g.primaries.is_empty() {
            return Err(RoutingError::NoPrimary {
                group: name.clone(),
            });
        }
        for a in &g.primaries {
            if a.weight == 0 {
                return Err(RoutingError::ZeroWeight {
                    group: name.clone(),
                    model: a.model.clone(),
                });
            }
        }
        let total: u64 = g.primaries.iter().map(|a| u64::from(a.weight)).sum();
        if total > u64::from(u32::MAX) {
            return Err(RoutingError::WeightOverflow {
                group: name.clone(),
            });
        }
        let mut seen = BTreeSet::new();
        for s in &g.shadows {
            if !seen.insert((&s.model, s.version)) {
                return Err(RoutingError::DuplicateShadow {
                    group: name.clone(),
                    model: s.model.clone(),
                    version: s.version,
                });
            }
        }
    }
    Ok(())
}

impl Group {
    /// The primary arm of `device_id`: a stable hash (SHA-256 of group and device id, so the same
    /// device always lands on the same arm, across restarts and builds) into the weights.
    pub fn arm_for(&self, group: &str, device_id: &str) -> &Arm {
        let total: u64 = self.primaries.iter().map(|a| u64::from(a.weight)).sum();
        let mut point = stable_hash(group, device_id) % total.max(1);
        for a in &self.primaries {
            let w = u64::from(a.weight);
            if point < w {
                return a;
            }
            point -= w;
        }
        &self.primaries[self.primaries.len() - 1]
    }
}

/// SHA-256 of `group \0 device`, first 8 bytes big-endian.
pub fn stable_hash(group: &str, device: &str) -> u64 {
    let mut h = Sha256::new();
    h.update(group.as_bytes());
    h.update([0]);
    h.update(device.as_bytes());
    let d = h.finalize();
    let mut b = [0u8; 8];
    b.copy_from_slice(&d[..8]);
    u64::from_be_bytes(b)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg(text: &str) -> RoutingConfig {
        let c: RoutingConfig = toml::from_str(text).expect("parses");
        c.check_shape().expect("valid");
        c
    }

    #[test]
    fn the_documented_example_parses() {
        let c = cfg(r#"
[groups.gait]
primaries = [ { model = "ensemble-gait-phase", weight = 90 }, { model = "ensemble-synthetic", weight = 10 } ]
shadows = [ { model = "ae-lof", hop = 25 }, { model = "gan", hop = 25 } ]

[models.ensemble-gait-phase]
versions = { latest = 2 }
default = 2

[models.gan]
versions = [1, 3]

[models.ae-lof]
versions = "all"
"#);
        let g = &c.groups["gait"];
        assert_eq!(g.primaries.len(), 2);
        assert_eq!(g.shadows[1].hop, 25);
        assert_eq!(
            c.models["ensemble-gait-phase"].versions,
            VersionPolicy::Latest { latest: 2 }
        );
        assert_eq!(c.models["ensemble-gait-phase"].default, Some(2));
        assert_eq!(
            c.models["gan"].versions,
            VersionPolicy::Specific([1, 3].into())
        );
        assert_eq!(c.models["ae-lof"].versions, VersionPolicy::All);
    }

    #[test]
    fn the_shipped_routing_file_parses() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../deploy/routing/default.toml");
        let c = RoutingConfig::from_file(&path).expect("deploy/routing/default.toml");
        assert_eq!(c.groups["ensemble-gait-phase"].shadows.len(), 3);
        assert_eq!(c.groups["gait-ab"].primaries.len(), 2);
    }

    #[test]
    fn bad_configs_are_refused_with_a_reason() {
        for (text, want) in [
            ("[groups.g]\nprimaries = []\n", "no primary"),
            (
                "[groups.g]\nprimaries = [{ model = \"a\", weight = 0 }]\n",
                "weight 0",
            ),
            ("[models.a]\nversions = { latest = 0 }\n", "latest = 0"),
            ("[models.a]\nversions = []\n", "versions >= 1"),
            (
                "[groups.g]\nprimaries = [{ model = \"a\" }]\nshadows = [{ model = \"b\" }, { model = \"b\" }]\n",
                "twice",
            ),
        ] {
            let c: RoutingConfig = toml::from_str(text).expect("parses");
            let e = c.check_shape().expect_err(text).to_string();
            assert!(e.contains(want), "{text}: {e}");
        }
        assert!(toml::from_str::<RoutingConfig>("[models.a]\nversions = \"newest\"\n").is_err());
        assert!(toml::from_str::<RoutingConfig>("[groups.g]\nprimary = []\n").is_err());
    }

    #[test]
    fn policies_select_versions() {
        let disk: BTreeSet<u32> = [1, 2, 3, 5].into();
        assert_eq!(VersionPolicy::All.select(&disk), disk);
        assert_eq!(
            VersionPolicy::Latest { latest: 2 }.select(&disk),
            [3, 5].into()
        );
        assert_eq!(
            VersionPolicy::Specific([2, 4].into()).select(&disk),
            [2].into()
        );
    }

    #[test]
    fn arms_are_sticky_and_follow_the_weights() {
        let g = Group {
            primaries: vec![
                Arm {
                    model: "a".into(),
                    version: 0,
                    weight: 3,
                },
                Arm {
                    model: "b".into(),
                    version: 0,
                    weight: 1,
                },
            ],
            shadows: vec![],
        };
        let mut a = 0;
        for i in 0..4000 {
            let id = format!("exo-{i}");
            let arm = g.arm_for("gait", &id);
            assert_eq!(arm, g.arm_for("gait", &id), "sticky");
            if arm.model == "a" {
                a += 1;
            }
        }
        // 3:1 split, within a few percent on 4000 devices.
        assert!((2850..=3150).contains(&a), "{a} of 4000 on arm a");
        // Stable across builds and machines: the value Python's hashlib gives for the same bytes.
        assert_eq!(stable_hash("gait", "exo-0"), 5_933_805_978_181_275_876);
        assert_ne!(stable_hash("gait", "exo-0"), stable_hash("gait2", "exo-0"));
    }
}
