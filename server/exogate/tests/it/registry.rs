//! The model registry (`exogate_core::registry`) on temporary repositories made of copies of the
//! bundled models, with the real ONNX Runtime as its backends (the core links none: the server
//! gives it `exogate_ort::OrtBackends`): every load runs the bundle's golden vectors.

#![allow(clippy::unwrap_used)]

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

use exogate_core::events::{EventSink, LifecycleEvent};
use exogate_core::metrics::Metrics;
use exogate_core::registry::*;
use exogate_core::routing::{Arm, Group, ModelPolicy, RoutingConfig, RoutingError, VersionPolicy};
use exogate_gate::bundle::BundleError;
use exogate_ort::{OrtBackends, OrtError};

const GAN: &str = "gan";

fn bundled() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../..")
        .join(BUNDLED_REPOSITORY)
}

/// Copies bundled `<model>/1` to `<repo>/<model>/<version>`, the manifest saying `version`.
fn copy_bundle(repo: &Path, model: &str, version: u32) -> PathBuf {
    let dst = copy_bundle_as_is(repo, model, version);
    let path = dst.join("manifest.json");
    let mut m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    m["version"] = version.into();
    std::fs::write(&path, serde_json::to_string(&m).unwrap()).unwrap();
    dst
}

/// The same, leaving the manifest as it is (it says version 1).
fn copy_bundle_as_is(repo: &Path, model: &str, version: u32) -> PathBuf {
    let src = bundled().join(model).join("1");
    let dst = repo.join(model).join(version.to_string());
    std::fs::create_dir_all(&dst).unwrap();
    for e in std::fs::read_dir(&src).unwrap() {
        let e = e.unwrap();
        std::fs::copy(e.path(), dst.join(e.file_name())).unwrap();
    }
    dst
}

/// Doubles the first golden score of a bundle (float64 `.npy`, format 1.0).
fn corrupt_golden(dir: &Path) {
    let path = dir.join("golden_scores.npy");
    let mut b = std::fs::read(&path).unwrap();
    assert_eq!(&b[..8], b"\x93NUMPY\x01\x00");
    let start = 10 + usize::from(u16::from_le_bytes([b[8], b[9]]));
    assert!(String::from_utf8_lossy(&b[10..start]).contains("<f8"));
    let v = f64::from_le_bytes(b[start..start + 8].try_into().unwrap());
    b[start..start + 8].copy_from_slice(&(v * 2.0 + 0.1).to_le_bytes());
    std::fs::write(&path, b).unwrap();
}

/// Collects the lifecycle events.
#[derive(Debug, Default)]
struct Events(Mutex<Vec<LifecycleEvent>>);

impl EventSink for Events {
    fn lifecycle(&self, event: LifecycleEvent) {
        self.0.lock().unwrap().push(event);
    }
}

impl Events {
    fn take(&self) -> Vec<LifecycleEvent> {
        std::mem::take(&mut *self.0.lock().unwrap())
    }
}

fn open_with(repo: &Path, routing: RoutingConfig) -> (Arc<Registry>, Arc<Events>) {
    exogate_ort::init_default(None).expect("ONNX Runtime (run models/setup-venv.sh)");
    let reg = Registry::open(
        repo,
        &LoadOptions::new(OrtBackends::default()),
        &Metrics::new(),
        routing,
        None,
    )
    .unwrap();
    let events = Arc::new(Events::default());
    reg.set_events(events.clone());
    (reg, events)
}

fn open(repo: &Path) -> (Arc<Registry>, Arc<Events>) {
    open_with(repo, RoutingConfig::default())
}

fn versions(s: &Snapshot, name: &str) -> Vec<u32> {
    s.models
        .get(name)
        .map(|m| m.versions.keys().copied().collect())
        .unwrap_or_default()
}

fn load_event(version: u32, why: &str) -> LifecycleEvent {
    LifecycleEvent::ModelLoad {
        model: GAN.into(),
        version,
        architecture: "gan".into(),
        why: why.into(),
    }
}

fn unload_event(version: u32, why: &str) -> LifecycleEvent {
    LifecycleEvent::ModelUnload {
        model: GAN.into(),
        version,
        why: why.into(),
    }
}

/// Tests run in the crate's directory, two levels below the checkout's root: the default is
/// found by walking up, at run time.
#[test]
fn the_default_repository_is_found_above_the_current_directory() {
    let found = default_repository();
    assert!(found.is_absolute() && found.is_dir(), "{}", found.display());
    assert_eq!(
        found.canonicalize().expect("found"),
        bundled().canonicalize().expect("bundled")
    );
}

#[test]
fn load_unload_and_default_change_new_snapshots_and_report_events() {
    let repo = tempfile::tempdir().unwrap();
    copy_bundle(repo.path(), GAN, 1);
    let (reg, events) = open(repo.path());
    let s1 = reg.snapshot();
    assert_eq!(versions(&s1, GAN), [1]);
    assert_eq!(s1.resolve(GAN, 0).unwrap().model.manifest.version, 1);
    let info = &s1.infos()[0];
    assert_eq!((info.default, info.mode.as_str()), (true, "full-window"));
    assert!(info.golden_max_deviation.is_finite());
    let g = reg.generation();

    // Load v2: the newest serves by default; the old snapshot is untouched.
    copy_bundle(repo.path(), GAN, 2);
    let st = reg.load(GAN, 2).unwrap();
    assert_eq!(st.default_version, 2);
    assert_eq!(reg.generation(), g + 1);
    assert_eq!(events.take(), [load_event(2, "admin")]);
    let s2 = reg.snapshot();
    assert_eq!(versions(&s2, GAN), [1, 2]);
    assert_eq!(versions(&s1, GAN), [1], "a snapshot never changes");
    assert_eq!(s1.resolve(GAN, 0).unwrap().model.manifest.version, 1);
    // Loading it again changes nothing.
    reg.load(GAN, 2).unwrap();
    assert_eq!(reg.generation(), g + 1);
    assert!(events.take().is_empty());

    // Pin v1, then back to the highest.
    let st = reg.set_default(GAN, 1).unwrap();
    assert!(st.default_pinned);
    assert_eq!(
        reg.snapshot()
            .resolve(GAN, 0)
            .unwrap()
            .model
            .manifest
            .version,
        1
    );
    let st = reg.set_default(GAN, 0).unwrap();
    assert!(!st.default_pinned);
    assert_eq!(st.default_version, 2);
    assert_eq!(reg.generation(), g + 3);
    assert_eq!(
        events.take(),
        [
            LifecycleEvent::ModelDefault {
                model: GAN.into(),
                from: 2,
                to: 1
            },
            LifecycleEvent::ModelDefault {
                model: GAN.into(),
                from: 1,
                to: 2
            },
        ]
    );

    // A version in flight outlives its unload.
    let held = reg.snapshot().resolve(GAN, 2).unwrap();
    assert_eq!(reg.unload(GAN, 2).unwrap(), [2]);
    assert_eq!(events.take(), [unload_event(2, "admin")]);
    assert_eq!(
        reg.snapshot()
            .resolve(GAN, 0)
            .unwrap()
            .model
            .manifest
            .version,
        1
    );
    assert_eq!(held.model.manifest.version, 2);
    assert!(held.healthy());
    // An admin unload is not undone by the repository watch.
    assert!(reg.scan().unwrap().is_empty());
    assert_eq!(versions(&reg.snapshot(), GAN), [1]);
    // Unloading all versions removes the model.
    assert_eq!(reg.unload(GAN, 0).unwrap(), [1]);
    assert!(reg.snapshot().is_empty());
    assert_eq!(reg.generation(), g + 5);
    assert_eq!(events.take(), [unload_event(1, "admin")]);
    // Loading it back by hand (0: the newest on disk) works again.
    assert_eq!(reg.load(GAN, 0).unwrap().default_version, 2);
    assert_eq!(events.take(), [load_event(2, "admin")]);
}

#[test]
fn lifecycle_errors_say_what_is_wrong_and_change_nothing() {
    let repo = tempfile::tempdir().unwrap();
    copy_bundle(repo.path(), GAN, 1);
    let (reg, events) = open(repo.path());
    let g = reg.generation();
    let kind = |e: LifecycleError| (e.kind(), e.to_string());
    use LifecycleErrorKind::*;
    assert_eq!(
        kind(reg.load(GAN, 9).unwrap_err()),
        (
            NotFound,
            format!("no bundle at {}", repo.path().join("gan/9").display())
        )
    );
    assert_eq!(
        kind(reg.load("absent", 0).unwrap_err()),
        (
            NotFound,
            format!(
                "no version of \"absent\" in the repository {}",
                repo.path().display()
            )
        )
    );
    assert!(matches!(
        reg.load("../gan", 1),
        Err(LifecycleError::BadName(_))
    ));
    assert_eq!(
        kind(reg.unload(GAN, 7).unwrap_err()),
        (NotFound, "model \"gan\" has no version 7".into())
    );
    assert_eq!(
        kind(reg.set_default("absent", 1).unwrap_err()),
        (NotFound, "unknown model \"absent\"".into())
    );
    assert_eq!(
        kind(reg.reload_routing().unwrap_err()),
        (Invalid, "the server was started without --routing".into())
    );
    let group = |model: &str| {
        BTreeMap::from([(
            "g".to_string(),
            Group {
                primaries: vec![Arm {
                    model: model.into(),
                    version: 0,
                    weight: 1,
                }],
                shadows: Vec::new(),
            },
        )])
    };
    let e = reg.set_groups(group("absent")).unwrap_err();
    assert!(matches!(
        &e,
        LifecycleError::GroupArm { group, role: "primary", source: ResolveError::UnknownModel(m) }
            if group == "g" && m == "absent"
    ));
    assert_eq!(
        e.to_string(),
        "group \"g\": primary unknown model \"absent\""
    );
    assert_eq!(e.kind(), Invalid);
    let mut zero = group(GAN);
    zero.get_mut("g").unwrap().primaries[0].weight = 0;
    assert!(matches!(
        reg.set_groups(zero),
        Err(LifecycleError::Routing(RoutingError::ZeroWeight { .. }))
    ));
    assert_eq!(reg.generation(), g, "no failed call published anything");
    assert!(events.take().is_empty());
    // A group that fits is applied.
    reg.set_groups(group(GAN)).unwrap();
    assert_eq!(reg.generation(), g + 1);
    assert_eq!(
        events.take(),
        [LifecycleEvent::Routing {
            groups: vec!["g".into()]
        }]
    );
}

#[test]
fn broken_bundles_are_refused_with_their_typed_reason_and_the_rest_serve() {
    let repo = tempfile::tempdir().unwrap();
    copy_bundle(repo.path(), GAN, 1);
    // v2: its golden scores do not match the network.
    corrupt_golden(&copy_bundle(repo.path(), GAN, 2));
    // v3: its manifest says version 1.
    copy_bundle_as_is(repo.path(), GAN, 3);
    // v4: its network is not ONNX.
    let v4 = copy_bundle(repo.path(), GAN, 4);
    std::fs::write(v4.join("model.onnx"), b"not an onnx file").unwrap();
    // v5: no network at all.
    let v5 = copy_bundle(repo.path(), GAN, 5);
    std::fs::remove_file(v5.join("model.onnx")).unwrap();
    let (reg, events) = open(repo.path());
    let s = reg.snapshot();
    assert_eq!(versions(&s, GAN), [1], "the good version serves");
    let reason = |v: u32| -> &LoadError {
        let dir = repo.path().join(GAN).join(v.to_string());
        &s.refused.iter().find(|r| r.path == dir).unwrap().reason
    };
    assert_eq!(s.refused.len(), 4);
    assert!(
        matches!(
            reason(2),
            LoadError::Bundle(BundleError::Golden { index: 0, .. })
        ),
        "{}",
        reason(2)
    );
    assert!(reason(2).to_string().contains("golden vector 0"));
    assert!(matches!(
        reason(3),
        LoadError::Misplaced {
            manifest_version: 1,
            version: 3,
            ..
        }
    ));
    assert!(
        reason(3)
            .to_string()
            .ends_with("manifest says gan version 1, but the bundle sits at gan/3")
    );
    assert!(
        matches!(
            reason(4),
            LoadError::Backend(e) if matches!(e.downcast_ref(), Some(OrtError::Session { .. }))
        ),
        "{}",
        reason(4)
    );
    assert!(matches!(
        reason(5),
        LoadError::Bundle(BundleError::MissingOnnx { .. })
    ));
    // The refusal serialises as its message.
    let json = serde_json::to_value(&s.refused[0]).unwrap();
    assert_eq!(json["reason"], s.refused[0].reason.to_string());

    // An admin load of a refused bundle fails with the same typed reason, keeping its source.
    let g = reg.generation();
    let e = reg.load(GAN, 2).unwrap_err();
    assert_eq!(e.kind(), LifecycleErrorKind::Refused);
    let LifecycleError::Refused {
        version: 2, reason, ..
    } = &e
    else {
        panic!("{e:?}")
    };
    assert!(matches!(
        **reason,
        LoadError::Bundle(BundleError::Golden { .. })
    ));
    assert!(e.to_string().starts_with("gan v2 refused: "), "{e}");
    assert!(std::error::Error::source(&e).is_some());
    // Recorded (the generation moves, for List), serving unchanged; one refusal per bundle.
    assert_eq!(reg.generation(), g + 1);
    assert_eq!(versions(&reg.snapshot(), GAN), [1]);
    assert_eq!(reg.snapshot().refused.len(), 4);
    match events.take().as_slice() {
        [
            LifecycleEvent::ModelRefused {
                version: 2, reason, ..
            },
        ] => {
            assert!(reason.contains("golden vector 0"), "{reason}")
        }
        other => panic!("{other:?}"),
    }
    // The watch does not retry a refused bundle that has not changed.
    assert!(reg.scan().unwrap().is_empty());
    // Mended, it loads.
    std::fs::copy(
        bundled().join("gan/1/golden_scores.npy"),
        repo.path().join("gan/2/golden_scores.npy"),
    )
    .unwrap();
    let st = reg.load(GAN, 2).unwrap();
    assert_eq!(st.default_version, 2);
    assert_eq!(reg.snapshot().refused.len(), 3);
}

#[test]
fn version_policies_choose_what_the_watch_loads_and_unloads() {
    let repo = tempfile::tempdir().unwrap();
    for v in [1, 2, 3] {
        copy_bundle(repo.path(), GAN, v);
    }
    let policy = |versions: VersionPolicy, default: Option<u32>| RoutingConfig {
        models: BTreeMap::from([(GAN.to_string(), ModelPolicy { versions, default })]),
        ..RoutingConfig::default()
    };
    // The newest two, v2 pinned as the default.
    let (reg, events) = open_with(
        repo.path(),
        policy(VersionPolicy::Latest { latest: 2 }, Some(2)),
    );
    let s = reg.snapshot();
    assert_eq!(versions(&s, GAN), [2, 3]);
    assert_eq!(s.status(GAN).unwrap().policy, "latest 2");
    assert_eq!(s.resolve(GAN, 0).unwrap().model.manifest.version, 2);
    assert!(s.status(GAN).unwrap().default_pinned);
    // A new version on disk: the watch loads it and drops the oldest the policy loaded.
    let g = reg.generation();
    copy_bundle(repo.path(), GAN, 4);
    let report = reg.scan().unwrap();
    assert_eq!(report.loaded, [(GAN.to_string(), 4)]);
    assert_eq!(report.unloaded, [(GAN.to_string(), 2)]);
    assert_eq!(reg.generation(), g + 1, "one scan, one change");
    assert_eq!(
        events.take(),
        [
            load_event(4, "repository"),
            unload_event(2, "version policy")
        ]
    );
    let s = reg.snapshot();
    assert_eq!(versions(&s, GAN), [3, 4]);
    // The pinned default left: the highest serves, the pin is kept for its return.
    assert_eq!(s.models[GAN].default, 4);
    assert_eq!(s.models[GAN].pinned_default, Some(2));
    // Nothing changed on disk: nothing changes.
    assert!(reg.scan().unwrap().is_empty());
    assert_eq!(reg.generation(), g + 1);
    // A version loaded by hand stays when the policy does not want it.
    reg.load(GAN, 1).unwrap();
    assert!(reg.scan().unwrap().is_empty());
    assert_eq!(versions(&reg.snapshot(), GAN), [1, 3, 4]);
    // A version leaving the disk is unloaded by the watch.
    std::fs::remove_dir_all(repo.path().join("gan/4")).unwrap();
    let report = reg.scan().unwrap();
    assert_eq!(report.unloaded, [(GAN.to_string(), 4)]);
    assert_eq!(report.loaded, [(GAN.to_string(), 2)]);
    assert_eq!(versions(&reg.snapshot(), GAN), [1, 2, 3]);
    assert_eq!(
        reg.snapshot().models[GAN].default,
        2,
        "the pin applies again"
    );

    // A list of versions.
    let repo2 = tempfile::tempdir().unwrap();
    for v in [1, 2, 3] {
        copy_bundle(repo2.path(), GAN, v);
    }
    let (reg, _) = open_with(
        repo2.path(),
        policy(VersionPolicy::Specific(BTreeSet::from([1, 3])), None),
    );
    assert_eq!(versions(&reg.snapshot(), GAN), [1, 3]);
    assert_eq!(reg.snapshot().models[GAN].default, 3);
}
