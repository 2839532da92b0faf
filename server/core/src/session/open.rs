//! A stream's `Open`, checked and resolved against the registry: which version gates it (a model
//! pinned or followed, or a routing group's arm), its hop, and the shadows that run beside it.
//! Errors are typed; the transport turns [`OpenError::kind`] into its status.

use std::sync::Arc;

use crate::registry::{LoadedModel, ResolveError, Snapshot};

/// Longest `Open.device_id`, in bytes.
pub const MAX_DEVICE_ID_BYTES: usize = 128;

/// An `Open` as decoded from the wire.
#[derive(Debug, Clone, Copy)]
pub struct OpenRequest<'a> {
    pub device_id: &'a str,
    /// A model name or a routing group's.
    pub model: &'a str,
    /// 0: the model's default (and follow it).
    pub version: u32,
    pub channels: &'a [String],
    pub sample_rate_hz: f64,
    /// 0 is 1.
    pub hop: u32,
    /// The torque profile (`name` or `name@version`; "": no controller).
    pub profile: &'a str,
}

/// What an open cannot be, in the transport's terms.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum OpenErrorKind {
    /// The request itself is malformed.
    Invalid,
    /// The request is well formed but does not fit the model.
    Precondition,
    /// No such model or version.
    NotFound,
    /// A routing group whose primary is not loaded now.
    Unavailable,
    /// The device may not open what it asked for (another user's profile).
    PermissionDenied,
}

#[derive(Debug, thiserror::Error)]
pub enum OpenError {
    #[error("open.device_id is empty")]
    EmptyDeviceId,
    #[error("open.device_id is {0} bytes, at most {MAX_DEVICE_ID_BYTES} are allowed")]
    LongDeviceId(usize),
    #[error("open.device_id holds the non-printable character {0:?}; use printable characters")]
    NonPrintable(char),
    #[error(
        "open.device_id holds {0:?} (U+{cp:04X}): device ids are printable ASCII, so that no id can \
         pass for another (look-alike letters, bidirectional and zero-width characters)",
        cp = u32::from(*.0)
    )]
    NonAscii(char),
    #[error("open.device_id has leading or trailing spaces")]
    Untrimmed,
    #[error("open.{field} is {len} bytes, at most {MAX_NAME_BYTES} are allowed")]
    LongName { field: &'static str, len: usize },
    #[error("open.sample_rate_hz must be a finite positive number, not {0}")]
    SampleRateValue(f64),
    #[error("model {model} v{version} takes {want} channels {names:?}, the stream declares {got}")]
    ChannelCount {
        model: String,
        version: u32,
        want: usize,
        names: Vec<String>,
        got: usize,
    },
    #[error(
        "channel {index} is {got:?}, model {model} v{version} expects {want:?} (order: {names:?})"
    )]
    Channel {
        index: usize,
        /// At most 64 characters of what the stream declared.
        got: String,
        model: String,
        version: u32,
        want: String,
        names: Vec<String>,
    },
    #[error("stream sample rate {got} Hz, model {model} v{version} was trained at {want} Hz")]
    SampleRate {
        got: f64,
        model: String,
        version: u32,
        want: f64,
    },
    #[error("hop {hop} is larger than the window ({window} samples)")]
    Hop { hop: usize, window: usize },
    #[error("{0:?} is a routing group: its versions come from the routing, open.version must be 0")]
    GroupVersion(String),
    #[error(transparent)]
    NotFound(ResolveError),
    #[error("group {group:?}: primary {source}")]
    GroupPrimary {
        group: String,
        #[source]
        source: ResolveError,
    },
    #[error("open.profile: {0}")]
    ProfileRef(String),
    #[error(
        "open.profile {0:?}: this server runs no controller (it was started without a phase model)"
    )]
    NoController(String),
    #[error("torque profile {name:?}{} is not published", if *version == 0 { String::new() } else { format!(" v{version}") })]
    ProfileNotFound { name: String, version: u32 },
    #[error("torque profile {profile} is not for device {device:?}")]
    ProfileDenied { profile: String, device: String },
    #[error("the controller cannot run on this stream: {0}")]
    ControllerInput(String),
}

impl OpenError {
    pub fn kind(&self) -> OpenErrorKind {
        match self {
            Self::EmptyDeviceId
            | Self::LongDeviceId(_)
            | Self::NonPrintable(_)
            | Self::NonAscii(_)
            | Self::Untrimmed
            | Self::LongName { .. }
            | Self::SampleRateValue(_)
            | Self::Hop { .. }
            | Self::GroupVersion(_)
            | Self::ProfileRef(_) => OpenErrorKind::Invalid,
            Self::ChannelCount { .. }
            | Self::Channel { .. }
            | Self::SampleRate { .. }
            | Self::NoController(_)
            | Self::ControllerInput(_) => OpenErrorKind::Precondition,
            Self::NotFound(_) | Self::ProfileNotFound { .. } => OpenErrorKind::NotFound,
            Self::ProfileDenied { .. } => OpenErrorKind::PermissionDenied,
            Self::GroupPrimary { .. } => OpenErrorKind::Unavailable,
        }
    }
}

/// The most bytes of `Open.model`, `Open.profile` and each of `Open.channels`.
pub const MAX_NAME_BYTES: usize = 128;

/// Checks an `Open.device_id`: at most [`MAX_DEVICE_ID_BYTES`] printable ASCII bytes, no leading
/// or trailing space (it names the device in logs, Zenoh keys, the dashboard and the profiles it
/// may open). ASCII only: a Cyrillic `а`, a right-to-left override or a zero-width space would
/// let one id pass for another on the dashboard and in the logs.
pub fn check_device_id(id: &str) -> Result<(), OpenError> {
    if id.trim().is_empty() {
        return Err(OpenError::EmptyDeviceId);
    }
    if id.len() > MAX_DEVICE_ID_BYTES {
        return Err(OpenError::LongDeviceId(id.len()));
    }
    if let Some(c) = id
        .chars()
        .find(|c| c.is_control() || c.is_whitespace() && *c != ' ')
    {
        return Err(OpenError::NonPrintable(c));
    }
    if let Some(c) = id.chars().find(|c| !c.is_ascii()) {
        return Err(OpenError::NonAscii(c));
    }
    if id.trim() != id {
        return Err(OpenError::Untrimmed);
    }
    Ok(())
}

/// Checks the parts of an `Open` that need no model: the device id and every float.
pub fn check_open_fields(open: &OpenRequest<'_>) -> Result<(), OpenError> {
    check_device_id(open.device_id)?;
    // Names are echoed in errors, logs and decisions: bounded before anything reads them.
    for (field, v) in [("model", open.model), ("profile", open.profile)] {
        if v.len() > MAX_NAME_BYTES {
            return Err(OpenError::LongName {
                field,
                len: v.len(),
            });
        }
    }
    if let Some(long) = open.channels.iter().find(|c| c.len() > MAX_NAME_BYTES) {
        return Err(OpenError::LongName {
            field: "channels",
            len: long.len(),
        });
    }
    if !open.sample_rate_hz.is_finite() || open.sample_rate_hz <= 0.0 {
        return Err(OpenError::SampleRateValue(open.sample_rate_hz));
    }
    Ok(())
}

/// Checks an `Open` against the model version it names: its hop, at most `max_hop`.
pub fn check_open(
    open: &OpenRequest<'_>,
    loaded: &LoadedModel,
    max_hop: usize,
) -> Result<usize, OpenError> {
    check_open_fields(open)?;
    check_input(open, &loaded.model.manifest, max_hop)
}

/// The model's half of [`check_open`]: channels, rate and hop.
pub fn check_input(
    open: &OpenRequest<'_>,
    m: &exogate_gate::manifest::Manifest,
    max_hop: usize,
) -> Result<usize, OpenError> {
    let want = m.channel_names();
    let names = || want.iter().map(|s| s.to_string()).collect::<Vec<_>>();
    if open.channels.len() != want.len() {
        return Err(OpenError::ChannelCount {
            model: m.name.clone(),
            version: m.version,
            want: want.len(),
            names: names(),
            got: open.channels.len(),
        });
    }
    if let Some((index, (got, w))) = open
        .channels
        .iter()
        .zip(&want)
        .enumerate()
        .find(|(_, (g, w))| g != w)
    {
        return Err(OpenError::Channel {
            index,
            got: got.chars().take(64).collect(),
            model: m.name.clone(),
            version: m.version,
            want: w.to_string(),
            names: names(),
        });
    }
    if (open.sample_rate_hz - m.sample_rate_hz).abs() > 1e-6 * m.sample_rate_hz {
        return Err(OpenError::SampleRate {
            got: open.sample_rate_hz,
            model: m.name.clone(),
            version: m.version,
            want: m.sample_rate_hz,
        });
    }
    let hop = open.hop.max(1) as usize;
    if hop > max_hop {
        return Err(OpenError::Hop {
            hop,
            window: max_hop,
        });
    }
    Ok(hop)
}

/// A shadow of the stream, as planned at open.
#[derive(Debug)]
pub struct ShadowPlan {
    pub loaded: Arc<LoadedModel>,
    pub hop: usize,
}

/// What an `Open` resolved to.
#[derive(Debug)]
pub struct OpenPlan {
    pub device_id: String,
    /// The routing group opened ("" for a model).
    pub group: String,
    pub primary: Arc<LoadedModel>,
    /// The model whose default the stream follows (`None`: pinned to a version).
    pub follow: Option<String>,
    pub hop: usize,
    /// The shadows that fit the stream (the others are logged and skipped). Their background
    /// threads start on first use: a transport starts them (blocking work) before the first frame.
    pub shadows: Vec<ShadowPlan>,
    /// The stream's controller, planned by the transport ([`crate::controllers::Controllers::plan`])
    /// when the `Open` names a torque profile.
    pub control: Option<crate::controllers::ControlPlan>,
}

/// Resolves an `Open` in `snapshot`: the device's arm of a routing group, or the model it names;
/// checked against the primary; the group's shadows that fit.
pub fn plan_open(snapshot: &Snapshot, open: &OpenRequest<'_>) -> Result<OpenPlan, OpenError> {
    check_open_fields(open)?;
    let (group, model, version, shadows) = match snapshot.groups.get(open.model) {
        Some(g) => {
            if open.version != 0 {
                return Err(OpenError::GroupVersion(open.model.to_string()));
            }
            let arm = g.arm_for(open.model, open.device_id);
            (
                open.model.to_string(),
                arm.model.clone(),
                arm.version,
                g.shadows.clone(),
            )
        }
        None => (
            String::new(),
            open.model.to_string(),
            open.version,
            Vec::new(),
        ),
    };
    let primary = snapshot.resolve(&model, version).map_err(|e| {
        if group.is_empty() {
            OpenError::NotFound(e)
        } else {
            OpenError::GroupPrimary {
                group: group.clone(),
                source: e,
            }
        }
    })?;
    let hop = check_open(open, &primary, primary.model.window())?;
    let mut planned = Vec::new();
    for s in &shadows {
        let loaded = match snapshot.resolve(&s.model, s.version) {
            Ok(l) => l,
            Err(e) => {
                tracing::warn!(group = %group, %e, "shadow not loaded: skipped for this stream");
                continue;
            }
        };
        if let Err(e) = check_open(open, &loaded, loaded.model.window()) {
            tracing::warn!(group = %group, shadow = %s.model, e = %e, "shadow does not fit the stream: skipped");
            continue;
        }
        let want = (s.hop as usize).max(hop);
        let shadow_hop = (want.div_ceil(hop) * hop).min(loaded.model.window());
        planned.push(ShadowPlan {
            loaded,
            hop: shadow_hop,
        });
    }
    Ok(OpenPlan {
        device_id: open.device_id.to_string(),
        group,
        follow: (version == 0).then_some(model),
        primary,
        hop,
        shadows: planned,
        control: None,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn device_ids_are_printable_bounded_and_trimmed() {
        assert!(check_device_id("exo-7 left").is_ok());
        assert!(check_device_id(&"x".repeat(MAX_DEVICE_ID_BYTES)).is_ok());
        for (bad, why) in [
            ("", "empty"),
            ("   ", "empty"),
            (
                &"x".repeat(MAX_DEVICE_ID_BYTES + 1) as &str,
                "bytes, at most",
            ),
            ("exo\n7", "non-printable"),
            ("exo\t7", "non-printable"),
            ("exo\u{7}", "non-printable"),
            (" exo", "leading or trailing"),
            ("exo ", "leading or trailing"),
            // Look-alikes: a Cyrillic a, a right-to-left override, a zero-width space, a BOM,
            // a combining accent.
            ("ex\u{430}-1", "U+0430"),
            ("exo-\u{202E}1", "U+202E"),
            ("exo\u{200B}-1", "U+200B"),
            ("\u{FEFF}exo", "U+FEFF"),
            ("exe\u{301}", "printable ASCII"),
        ] {
            let e = check_device_id(bad).expect_err(bad);
            assert_eq!(e.kind(), OpenErrorKind::Invalid, "{bad:?}");
            assert!(e.to_string().contains(why), "{bad:?}: {e}");
        }
    }

    #[test]
    fn open_fields_need_a_finite_positive_rate() {
        let open = |rate: f64| OpenRequest {
            device_id: "exo-1",
            model: "",
            version: 0,
            channels: &[],
            sample_rate_hz: rate,
            hop: 0,
            profile: "",
        };
        assert!(check_open_fields(&open(175.0)).is_ok());
        let long = "m".repeat(MAX_NAME_BYTES + 1);
        let e = check_open_fields(&OpenRequest {
            model: &long,
            ..open(175.0)
        })
        .expect_err("a long model name");
        assert_eq!(e.kind(), OpenErrorKind::Invalid);
        assert_eq!(
            e.to_string(),
            "open.model is 129 bytes, at most 128 are allowed"
        );
        for rate in [0.0, -175.0, f64::NAN, f64::INFINITY] {
            let e = check_open_fields(&open(rate)).expect_err("refused");
            assert_eq!(e.kind(), OpenErrorKind::Invalid);
            assert!(e.to_string().contains("sample_rate_hz"), "{e}");
        }
    }
}
