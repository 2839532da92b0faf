//! The server's controllers: the phase model every controlled stream runs, the torque profiles
//! (a directory beside the model repository, `<profiles>/<name>/<version>.json`), and the
//! server's own limits. A stream that opens a profile gets a [`Controller`] planned here
//! ([`Controllers::plan`]); a new version published through the admin API
//! ([`Controllers::publish`]) reaches the streams that follow that profile, which fade it in.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, RwLock};

use exogate_control::profile::{self, ProfileError, ProfileSet, TorqueProfile};
use exogate_control::{Controller, ControllerConfig, PhaseModel};

use crate::session::{OpenError, OpenRequest};

/// A stream's controller as planned at open.
#[derive(Debug)]
pub struct ControlPlan {
    pub controller: Controller,
    /// The profile whose newest version the stream follows (`None`: pinned to a version).
    pub follow: Option<String>,
}

/// Why a profile cannot be published.
#[derive(Debug, thiserror::Error)]
pub enum PublishError {
    #[error("this server has no profile directory (--profiles)")]
    NoDirectory,
    #[error(transparent)]
    Invalid(#[from] ProfileError),
    #[error("profile {name} v{version} is not newer than v{newest}, the newest published")]
    NotNewer {
        name: String,
        version: u32,
        newest: u32,
    },
    #[error("writing {path}: {source}")]
    Write {
        path: String,
        source: std::io::Error,
    },
}

/// The controllers of a server.
#[derive(Debug)]
pub struct Controllers {
    phase: Option<Arc<PhaseModel>>,
    profiles: RwLock<Arc<ProfileSet>>,
    dir: Option<PathBuf>,
    cfg: ControllerConfig,
    generation: AtomicU64,
}

impl Controllers {
    /// No controller: streams that name a profile are refused.
    pub fn disabled() -> Self {
        Self {
            phase: None,
            profiles: RwLock::new(Arc::new(ProfileSet::default())),
            dir: None,
            cfg: ControllerConfig::default(),
            generation: AtomicU64::new(0),
        }
    }

    /// With `phase` and the profiles of `dir` (files that fail are kept in
    /// [`ProfileSet::refused`], with why).
    pub fn new(
        phase: Option<Arc<PhaseModel>>,
        dir: Option<&Path>,
        cfg: ControllerConfig,
    ) -> Result<Self, ProfileError> {
        let set = match dir {
            Some(d) => ProfileSet::load(d)?,
            None => ProfileSet::default(),
        };
        Ok(Self {
            phase,
            profiles: RwLock::new(Arc::new(set)),
            dir: dir.map(Path::to_path_buf),
            cfg,
            generation: AtomicU64::new(0),
        })
    }

    pub fn phase(&self) -> Option<&Arc<PhaseModel>> {
        self.phase.as_ref()
    }

    pub fn config(&self) -> ControllerConfig {
        self.cfg
    }

    /// The profiles now.
    pub fn profiles(&self) -> Arc<ProfileSet> {
        self.profiles
            .read()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
            .clone()
    }

    /// Bumped by every publish.
    pub fn generation(&self) -> u64 {
        self.generation.load(Ordering::Acquire)
    }

    /// The controller for an `Open` that names a profile (`None` when it names none): the
    /// profile must exist and admit the device (whose id the transport has authenticated, where
    /// it authenticates devices), and the phase model must take the stream's input.
    pub fn plan(
        &self,
        open: &OpenRequest<'_>,
        hop: usize,
    ) -> Result<Option<ControlPlan>, OpenError> {
        if open.profile.is_empty() {
            return Ok(None);
        }
        let (name, version) = profile::parse_ref(open.profile).map_err(OpenError::ProfileRef)?;
        profile::check_name(name).map_err(OpenError::ProfileRef)?;
        let Some(phase) = &self.phase else {
            return Err(OpenError::NoController(open.profile.to_string()));
        };
        let Some(p) = self.profiles().get(name, version) else {
            return Err(OpenError::ProfileNotFound {
                name: name.to_string(),
                version,
            });
        };
        if !p.admits(open.device_id) {
            return Err(OpenError::ProfileDenied {
                profile: p.key(),
                device: open.device_id.to_string(),
            });
        }
        let m = &phase.manifest;
        let names: Vec<&str> = m.channels.iter().map(|c| c.name.as_str()).collect();
        if open
            .channels
            .iter()
            .map(String::as_str)
            .ne(names.iter().copied())
        {
            return Err(OpenError::ControllerInput(format!(
                "the phase model {} takes channels {names:?}",
                phase.key()
            )));
        }
        if (open.sample_rate_hz - m.sample_rate_hz).abs() > 1e-6 * m.sample_rate_hz {
            return Err(OpenError::ControllerInput(format!(
                "the phase model {} runs at {} Hz, the stream at {} Hz",
                phase.key(),
                m.sample_rate_hz,
                open.sample_rate_hz
            )));
        }
        Ok(Some(ControlPlan {
            controller: Controller::new(phase.clone(), p, self.cfg, hop),
            follow: (version == 0).then(|| name.to_string()),
        }))
    }

    /// Publishes a new version of a profile: validated, newer than every published version of
    /// its name, written atomically beside the others, then served; the streams that follow
    /// the profile fade it in.
    pub fn publish(&self, text: &str) -> Result<Arc<TorqueProfile>, PublishError> {
        let dir = self.dir.as_ref().ok_or(PublishError::NoDirectory)?;
        let p = TorqueProfile::parse(text, "the published profile")?;
        let mut guard = self
            .profiles
            .write()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        if let Some(newest) = guard.get(&p.name, 0)
            && newest.version >= p.version
        {
            return Err(PublishError::NotNewer {
                name: p.name.clone(),
                version: p.version,
                newest: newest.version,
            });
        }
        let name_dir = dir.join(&p.name);
        let path = name_dir.join(format!("{}.json", p.version));
        let write = |source| PublishError::Write {
            path: path.display().to_string(),
            source,
        };
        std::fs::create_dir_all(&name_dir).map_err(write)?;
        let tmp = name_dir.join(format!(".{}.json.tmp", p.version));
        let body = serde_json::to_string_pretty(&p).expect("a profile serialises");
        std::fs::write(&tmp, body + "\n").map_err(write)?;
        std::fs::rename(&tmp, &path).map_err(write)?;
        let p = Arc::new(p);
        let mut next = (**guard).clone();
        next.insert(p.clone());
        *guard = Arc::new(next);
        drop(guard);
        self.generation.fetch_add(1, Ordering::AcqRel);
        tracing::info!(profile = %p.key(), "torque profile published");
        Ok(p)
    }
}
