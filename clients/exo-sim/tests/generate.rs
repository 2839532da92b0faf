//! Split generation: determinism, labels of every activity and fault, readability, subjects.

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;

use exo_data::Dataset;
use exo_sim::{Activity, FaultKind, GenerateConfig, Split, generate_split};

fn cfg(out: &Path, seed: u64, split: Split, subjects: usize, dur: f64) -> GenerateConfig {
    GenerateConfig {
        out: out.to_path_buf(),
        seed,
        split,
        subjects: Some(subjects),
        duration_s: Some(dur),
        faults: false,
        gzip: false,
    }
}

fn dir_bytes(dir: &Path) -> BTreeMap<String, Vec<u8>> {
    let mut m = BTreeMap::new();
    for e in std::fs::read_dir(dir).expect("read_dir") {
        let e = e.expect("entry");
        m.insert(
            e.file_name().to_string_lossy().into_owned(),
            std::fs::read(e.path()).expect("read"),
        );
    }
    m
}

#[test]
fn same_seed_gives_identical_bytes_and_another_seed_differs() {
    let tmp = tempfile::tempdir().expect("tmp");
    for (split, gzip, faults) in [(Split::Train, false, false), (Split::Test, true, true)] {
        let mk = |name: &str, seed: u64| {
            let p = tmp.path().join(format!("{}-{name}", split.name()));
            let mut c = cfg(&p, seed, split, 1, 2.0);
            c.gzip = gzip;
            c.faults = faults;
            generate_split(&c).expect("generate");
            dir_bytes(&p)
        };
        let a = mk("a", 42);
        let b = mk("b", 42);
        let c = mk("c", 43);
        assert_eq!(a.keys().collect::<Vec<_>>(), b.keys().collect::<Vec<_>>());
        for (k, v) in &a {
            assert!(
                b[k] == *v,
                "{k} differs between two runs with the same seed"
            );
        }
        let differing = a.iter().filter(|(k, v)| c.get(*k) != Some(*v)).count();
        assert!(
            differing >= a.len() - 1,
            "seed 43 should change the trial files"
        );
    }
}

fn labels_of(dir: &Path) -> (Dataset, BTreeMap<String, BTreeSet<bool>>) {
    let ds = Dataset::open(dir).expect("open");
    let mut seen: BTreeMap<String, BTreeSet<bool>> = BTreeMap::new();
    for i in 0..ds.len() {
        let t = ds.load_trial(i).expect("load");
        let l = t.labels.as_ref().expect("labels");
        assert_eq!(l.len(), t.samples());
        for (k, a) in l.activity.iter().enumerate() {
            seen.entry(a.clone()).or_default().insert(l.ood[k]);
            let act = Activity::from_name(a).expect("known activity");
            assert_eq!(l.ood[k], act.is_ood(), "{a} has the wrong ood label");
            let cyclic = act.is_cyclic();
            assert_eq!(
                l.l_phase[k].is_some(),
                cyclic,
                "{a}: phase labelled iff cyclic"
            );
            assert_eq!(
                l.r_phase[k].is_some(),
                cyclic,
                "{a}: phase labelled iff cyclic"
            );
        }
        // segments agree with the per-sample labels
        for s in &t.meta.segments {
            for k in s.start..s.end {
                assert_eq!(l.activity[k], s.activity);
                assert_eq!(l.ood[k], s.ood);
            }
        }
    }
    (ds, seen)
}

#[test]
fn every_activity_appears_with_the_right_ood_label() {
    let tmp = tempfile::tempdir().expect("tmp");
    let mut all: BTreeMap<String, BTreeSet<bool>> = BTreeMap::new();
    for split in [Split::Val, Split::Test, Split::Course] {
        let p = tmp.path().join(split.name());
        generate_split(&cfg(
            &p,
            5,
            split,
            1,
            if split == Split::Course { 10.0 } else { 4.0 },
        ))
        .expect("gen");
        let (_, seen) = labels_of(&p);
        for (k, v) in seen {
            all.entry(k).or_default().extend(v);
        }
    }
    for a in Activity::ALL {
        if a == Activity::Chair {
            continue; // composite: labelled as its four parts
        }
        let v = all
            .get(a.name())
            .unwrap_or_else(|| panic!("{} never appears", a.name()));
        assert_eq!(v.len(), 1);
    }
    assert!(all.contains_key("transition"), "course has transitions");
    assert_eq!(all["walk"], BTreeSet::from([false]));
    assert_eq!(all["jog"], BTreeSet::from([false]));
    // the OOD list, by label
    for name in [
        "standing",
        "sitting",
        "sit_to_stand",
        "stand_to_sit",
        "seated_foot_tapping",
        "squat",
        "lunge",
        "toe_raise",
        "jump_in_place",
        "jumping_jack",
        "skipping",
        "backward_walk",
        "side_shuffle",
        "weight_shift",
        "kick",
        "stair_ascent",
        "stair_descent",
        "low_stair_ascent",
        "low_stair_descent",
        "hanging",
        "lying_down",
        "object_pickup",
        "curb_step",
    ] {
        assert_eq!(all.get(name), Some(&BTreeSet::from([true])), "{name}");
    }
}

#[test]
fn train_is_id_only_on_a_treadmill_within_the_ranges() {
    let tmp = tempfile::tempdir().expect("tmp");
    generate_split(&cfg(tmp.path(), 42, Split::Train, 2, 3.0)).expect("gen");
    let (ds, seen) = labels_of(tmp.path());
    assert_eq!(
        seen.keys().cloned().collect::<Vec<_>>(),
        vec!["jog".to_string(), "walk".to_string()]
    );
    let mut actuated = BTreeSet::new();
    for t in &ds.index.trials {
        let c = &t.condition;
        assert_eq!(c["setting"], "treadmill");
        let v = c["speed_mps"].as_f64().expect("speed");
        let inc = c["incline_deg"].as_f64().expect("incline");
        match t.segments[0].activity.as_str() {
            "walk" => assert!((0.6..=1.8).contains(&v), "walk {v}"),
            "jog" => assert!((1.8..=3.0).contains(&v), "jog {v}"),
            a => panic!("{a} in train"),
        }
        assert!((-10.0..=10.0).contains(&inc));
        actuated.insert(c["actuated"].as_bool().expect("bool"));
    }
    assert_eq!(actuated.len(), 2, "both actuated and unactuated");
    assert_eq!(ds.index.trials.len(), 18);
    assert_eq!(ds.index.sample_rate_hz, 175.0);
    assert_eq!(ds.index.channels, exo_data::exoboot_channels());
}

#[test]
fn subject_ids_do_not_overlap_between_splits() {
    let tmp = tempfile::tempdir().expect("tmp");
    let mut ids: Vec<BTreeSet<String>> = Vec::new();
    for split in [Split::Train, Split::Val, Split::Test, Split::Course] {
        let p = tmp.path().join(split.name());
        let r = generate_split(&cfg(&p, 1, split, 2, 2.0)).expect("gen");
        ids.push(r.subjects.into_iter().collect());
    }
    for i in 0..ids.len() {
        for j in i + 1..ids.len() {
            assert!(ids[i].is_disjoint(&ids[j]), "{:?} vs {:?}", ids[i], ids[j]);
        }
    }
}

#[test]
fn ood_share_of_test_and_course_is_like_the_paper() {
    let tmp = tempfile::tempdir().expect("tmp");
    let t = generate_split(&cfg(&tmp.path().join("t"), 42, Split::Test, 1, 3.0)).expect("gen");
    let share = t.ood_samples as f64 / t.samples as f64;
    assert!((0.76..=0.85).contains(&share), "test OOD share {share}");
    let c = generate_split(&cfg(&tmp.path().join("c"), 42, Split::Course, 1, 20.0)).expect("gen");
    let share = c.ood_samples as f64 / c.samples as f64;
    assert!((0.52..=0.62).contains(&share), "course OOD share {share}");
}

#[test]
fn every_fault_kind_appears_with_its_signature() {
    let tmp = tempfile::tempdir().expect("tmp");
    let mut c = cfg(tmp.path(), 9, Split::Val, 1, 6.0);
    c.faults = true;
    generate_split(&c).expect("gen");
    let ds = Dataset::open(tmp.path()).expect("open");
    let mut kinds = BTreeSet::new();
    for i in 0..ds.len() {
        let t = ds.load_trial(i).expect("load");
        let meta = &t.meta;
        assert_eq!(meta.faults.len(), 1, "one fault per trial");
        let f = &meta.faults[0];
        kinds.insert(f.kind.clone());
        let ch = f.channel.as_ref().and_then(|c| ds.index.channel_index(c));
        let spec = ch.map(|c| &ds.index.channels[c]);
        let vals: Vec<f32> = ch
            .map(|c| (f.start..f.end).map(|r| t.row(r)[c]).collect())
            .unwrap_or_default();
        match f.kind.as_str() {
            "dropout_zero" => assert!(vals.iter().all(|&v| v == 0.0)),
            "dropout_nan" => assert!(vals.iter().all(|v| v.is_nan())),
            "frozen" => assert!(vals.iter().all(|&v| v == vals[0]) && vals.len() > 50),
            "spikes" => {
                let s = spec.expect("channel");
                let big = vals
                    .iter()
                    .filter(|&&v| (v as f64).abs() >= 0.6 * s.max.abs().min(s.min.abs()))
                    .count();
                assert!(big >= 1, "spikes present");
            }
            "saturation" => {
                let s = spec.expect("channel");
                let at_rail = vals
                    .iter()
                    .filter(|&&v| v as f64 == s.min || v as f64 == s.max)
                    .count();
                assert!(
                    at_rail * 4 >= vals.len(),
                    "{at_rail} of {} at a rail",
                    vals.len()
                );
            }
            "gap" => {
                let seq = t.seq.as_ref().expect("gap trials have seq");
                let missing = f.missing.expect("missing");
                assert_eq!(seq[f.start] - seq[f.start - 1], missing as u64 + 1);
                assert_eq!(seq.len() + missing, seq[seq.len() - 1] as usize + 1);
                assert_eq!(t.samples(), meta.samples);
            }
            k => panic!("unknown fault {k}"),
        }
        // outside faults, natural data never reaches a rail
        for r in 0..t.samples() {
            if r >= f.start && r < f.end {
                continue;
            }
            for (c, s) in ds.index.channels.iter().enumerate() {
                let v = t.row(r)[c] as f64;
                if Some(c) == ch && f.kind == "spikes" {
                    continue;
                }
                assert!(
                    v > s.min && v < s.max,
                    "row {r} {}: {v} at or past a rail ({:?})",
                    s.name,
                    f
                );
            }
        }
    }
    let want: BTreeSet<String> = FaultKind::ALL
        .iter()
        .map(|k| k.name().to_string())
        .collect();
    assert_eq!(kinds, want);
}

#[test]
fn without_faults_data_is_finite_and_inside_the_rails() {
    let tmp = tempfile::tempdir().expect("tmp");
    for split in [Split::Train, Split::Test] {
        let p = tmp.path().join(split.name());
        generate_split(&cfg(&p, 3, split, 1, 3.0)).expect("gen");
        let ds = Dataset::open(&p).expect("open");
        for i in 0..ds.len() {
            let t = ds.load_trial(i).expect("load");
            assert!(t.seq.is_none() && t.meta.faults.is_empty());
            // ankle velocity in the files is the finite difference of the written angles x 175
            for (ang, vel) in [(6usize, 7usize), (14, 15)] {
                for r in 1..t.samples() {
                    let fd =
                        (t.row(r)[ang] as f64 - t.row(r - 1)[ang] as f64) * ds.index.sample_rate_hz;
                    let v = t.row(r)[vel] as f64;
                    assert!(
                        (fd - v).abs() < 2e-3,
                        "{} row {r}: {v} vs {fd}",
                        t.meta.file
                    );
                }
            }
            for r in 0..t.samples() {
                for (c, s) in ds.index.channels.iter().enumerate() {
                    let v = t.row(r)[c] as f64;
                    assert!(
                        v.is_finite() && v > s.min && v < s.max,
                        "{} row {r} {}: {v}",
                        t.meta.file,
                        s.name
                    );
                }
            }
        }
    }
}

#[test]
fn streaming_course_and_stream_faults() {
    use exo_sim::{FaultyStream, StreamFault, Subject, course_session};
    let subj = Subject::from_seed("c01", 42);
    let session = course_session(&subj, 42, 0.25);
    let n = session.len();
    assert!(n > 8000, "{n}");
    let faults = vec![
        StreamFault {
            kind: FaultKind::Gap,
            channel: 0,
            start: 1000,
            end: 1100,
        },
        StreamFault {
            kind: FaultKind::DropoutNan,
            channel: 3,
            start: 2000,
            end: 2100,
        },
        StreamFault {
            kind: FaultKind::Frozen,
            channel: 6,
            start: 3000,
            end: 3100,
        },
        StreamFault {
            kind: FaultKind::Saturation,
            channel: 9,
            start: 4000,
            end: 4100,
        },
    ];
    let out: Vec<_> = FaultyStream::new(session, faults, &exo_data::exoboot_channels()).collect();
    assert_eq!(out.len() as u64, n - 100);
    let jumps: Vec<u64> = out
        .windows(2)
        .filter(|w| w[1].seq != w[0].seq + 1)
        .map(|w| w[0].seq)
        .collect();
    assert_eq!(jumps, vec![999]);
    let at = |seq: u64| out.iter().find(|s| s.seq == seq).expect("sample");
    assert!(at(2050).values[3].is_nan());
    assert_eq!(at(3000).values[6], at(3099).values[6]);
    assert!(at(4050).values[9].abs() == 4.0);
    let acts: BTreeSet<&str> = out.iter().map(|s| s.activity.name()).collect();
    assert!(acts.contains("walk") && acts.contains("jog") && acts.contains("transition"));
}

#[test]
fn short_trials_get_their_fault_too() {
    let tmp = tempfile::tempdir().expect("tmp");
    let mut c = cfg(tmp.path(), 3, Split::Train, 1, 1.0);
    c.faults = true;
    generate_split(&c).expect("gen");
    let ds = Dataset::open(tmp.path()).expect("open");
    for (i, t) in ds.index.trials.iter().enumerate() {
        assert_eq!(t.faults.len(), 1, "{}", t.file);
        ds.load_trial(i).expect("load");
    }
}
