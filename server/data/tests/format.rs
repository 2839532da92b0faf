//! Format tests: round trip, every bad-input error, gzip.

use std::collections::BTreeMap;
use std::path::Path;

use exo_data::{
    ChannelSpec, DataError, Dataset, DatasetWriter, FaultSpec, Labels, Segment, TrialMeta,
    exoboot_channels,
};

fn small_channels() -> Vec<ChannelSpec> {
    vec![
        ChannelSpec::new("a", "g", -4.0, 4.0),
        ChannelSpec::new("b", "deg/s", -1000.0, 1000.0),
        ChannelSpec::new("c", "deg", -90.0, 63.0),
    ]
}

fn labels(n: usize) -> Labels {
    let mut l = Labels::with_capacity(n);
    for i in 0..n {
        if i < n / 2 {
            l.push(
                "walk",
                false,
                Some((i as f32 * 0.1) % 1.0),
                Some((i as f32 * 0.1 + 0.5) % 1.0),
            );
        } else {
            l.push("squat", true, None, None);
        }
    }
    l
}

/// Writes a 3-channel dataset with one labelled trial of `n` rows; returns its dir.
fn write_small(dir: &Path, n: usize, gzip: bool) -> Dataset {
    let mut w = DatasetWriter::create(dir, "test/small", 100.0, small_channels()).expect("create");
    let data: Vec<f32> = (0..n * 3).map(|i| (i as f32 * 0.37).sin() * 2.0).collect();
    let mut meta = TrialMeta::new("s01", "t001");
    meta.condition
        .insert("speed_mps".into(), serde_json::json!(1.2));
    meta.condition
        .insert("actuated".into(), serde_json::json!(true));
    w.write_trial(meta, &data, Some(&labels(n)), gzip)
        .expect("write");
    w.finish().expect("finish")
}

fn trial_file(ds: &Dataset) -> std::path::PathBuf {
    ds.trial_path(0).expect("trial 0")
}

/// Replaces the trial file's text (uncompressed) and returns the load error.
fn load_with(dir: &Path, text: &str) -> DataError {
    let ds = Dataset::open(dir).expect("open");
    std::fs::write(trial_file(&ds), text).expect("rewrite");
    ds.load_trial(0).expect_err("must fail")
}

fn csv_of(ds: &Dataset) -> String {
    std::fs::read_to_string(trial_file(ds)).expect("read")
}

#[test]
fn round_trip_rust_writer_to_reader() {
    let tmp = tempfile::tempdir().expect("tmp");
    let n = 40;
    let ds = write_small(tmp.path(), n, false);
    let ds2 = Dataset::open(tmp.path()).expect("open");
    assert_eq!(ds.index, ds2.index);
    assert_eq!(ds2.index.trials[0].file, "s01_t001.csv");
    assert_eq!(ds2.index.trials[0].samples, n);
    assert_eq!(
        ds2.index.trials[0].segments,
        vec![
            Segment {
                start: 0,
                end: 20,
                activity: "walk".into(),
                ood: false
            },
            Segment {
                start: 20,
                end: 40,
                activity: "squat".into(),
                ood: true
            },
        ]
    );
    let t = ds2.load_trial(0).expect("load");
    assert_eq!(t.channels, 3);
    assert_eq!(t.samples(), n);
    let l = t.labels.as_ref().expect("labels");
    assert_eq!(l.activity[0], "walk");
    assert_eq!(l.activity[n - 1], "squat");
    assert!(l.ood[n - 1] && !l.ood[0]);
    assert_eq!(l.l_phase[n - 1], None);
    assert!((l.l_phase[3].expect("phase") - 0.3).abs() < 2e-4);
    for (i, v) in t.data.iter().enumerate() {
        let orig = (i as f32 * 0.37).sin() * 2.0;
        // precision per unit: g 5 places, deg/s and deg 4 places
        assert!((v - orig).abs() <= 6e-5, "value {i}: {v} vs {orig}");
    }
    assert_eq!(t.column(1).len(), n);
    assert_eq!(t.row(2).len(), 3);
    assert!(t.seq.is_none());
}

#[test]
fn standard_channels_match_the_readme_table() {
    let ch = exoboot_channels();
    assert_eq!(ch.len(), 16);
    assert_eq!(ch[0].name, "l_accel_x");
    assert_eq!(ch[7].name, "l_ankle_velocity");
    assert_eq!(ch[8].name, "r_accel_x");
    assert_eq!(ch[15].name, "r_ankle_velocity");
    assert_eq!(
        (ch[0].unit.as_str(), ch[0].min, ch[0].max),
        ("g", -4.0, 4.0)
    );
    assert_eq!(
        (ch[3].unit.as_str(), ch[3].min, ch[3].max),
        ("deg/s", -1000.0, 1000.0)
    );
    assert_eq!(
        (ch[6].unit.as_str(), ch[6].min, ch[6].max),
        ("deg", -90.0, 63.0)
    );
    assert_eq!(
        (ch[7].unit.as_str(), ch[7].min, ch[7].max),
        ("deg/s", -2000.0, 2000.0)
    );
}

#[test]
fn gzip_round_trip_and_detection() {
    let tmp = tempfile::tempdir().expect("tmp");
    let plain = write_small(&tmp.path().join("plain"), 30, false);
    let gz = write_small(&tmp.path().join("gz"), 30, true);
    assert_eq!(gz.index.trials[0].file, "s01_t001.csv.gz");
    let raw = std::fs::read(trial_file(&gz)).expect("read");
    assert_eq!(&raw[..2], &[0x1f, 0x8b]);
    let a = plain.load_trial(0).expect("plain");
    let b = gz.load_trial(0).expect("gz");
    assert_eq!(a.data, b.data);
    assert_eq!(a.labels, b.labels);
    // the reader detects gzip by content, not by name
    let renamed = tmp.path().join("gz").join("s01_t001.csv.gz");
    let text = csv_of(&plain);
    std::fs::write(&renamed, text).expect("write plain under .gz name");
    assert_eq!(gz.load_trial(0).expect("plain text in .gz").data, a.data);
}

#[test]
fn gzip_output_is_deterministic() {
    let tmp = tempfile::tempdir().expect("tmp");
    let a = write_small(&tmp.path().join("a"), 50, true);
    let b = write_small(&tmp.path().join("b"), 50, true);
    assert_eq!(
        std::fs::read(trial_file(&a)).ok(),
        std::fs::read(trial_file(&b)).ok()
    );
}

#[test]
fn missing_channel_column() {
    let tmp = tempfile::tempdir().expect("tmp");
    let ds = write_small(tmp.path(), 6, false);
    let text: String = csv_of(&ds)
        .lines()
        .map(|l| l.split_once(',').map(|x| x.1).unwrap_or("").to_string() + "\n")
        .collect();
    let e = load_with(tmp.path(), &text);
    assert!(
        matches!(&e, DataError::MissingColumn { column, .. } if column == "a"),
        "{e}"
    );
    let msg = e.to_string();
    assert!(msg.contains("s01_t001.csv") && msg.contains("`a`"), "{msg}");
}

#[test]
fn missing_label_column_when_some_labels_present() {
    let tmp = tempfile::tempdir().expect("tmp");
    let ds = write_small(tmp.path(), 6, false);
    // drop the last column (r_phase)
    let text: String = csv_of(&ds)
        .lines()
        .map(|l| l.rsplit_once(',').map(|x| x.0).unwrap_or("").to_string() + "\n")
        .collect();
    let e = load_with(tmp.path(), &text);
    assert!(
        matches!(&e, DataError::MissingColumn { column, .. } if column == "r_phase"),
        "{e}"
    );
}

#[test]
fn file_without_labels_loads() {
    let tmp = tempfile::tempdir().expect("tmp");
    let ds = write_small(tmp.path(), 6, false);
    let text: String = csv_of(&ds)
        .lines()
        .map(|l| l.split(',').take(3).collect::<Vec<_>>().join(",") + "\n")
        .collect();
    std::fs::write(trial_file(&ds), text).expect("write");
    let t = ds.load_trial(0).expect("unlabelled file loads");
    assert!(t.labels.is_none());
    assert_eq!(t.samples(), 6);
}

#[test]
fn channel_outside_the_index() {
    let tmp = tempfile::tempdir().expect("tmp");
    let ds = write_small(tmp.path(), 4, false);
    let text = csv_of(&ds).replacen("a,b,c,", "a,b,c,zz,", 1);
    let text: String = text
        .lines()
        .enumerate()
        .map(|(i, l)| {
            if i == 0 {
                l.to_string() + "\n"
            } else {
                let mut f: Vec<&str> = l.split(',').collect();
                f.insert(3, "1.0");
                f.join(",") + "\n"
            }
        })
        .collect();
    let e = load_with(tmp.path(), &text);
    assert!(
        matches!(&e, DataError::UnknownColumn { column, col: 4, .. } if column == "zz"),
        "{e}"
    );
    assert!(e.to_string().contains(":1:4"), "{e}");
}

#[test]
fn channel_columns_out_of_order_and_duplicates() {
    let tmp = tempfile::tempdir().expect("tmp");
    let ds = write_small(tmp.path(), 4, false);
    let orig = csv_of(&ds);
    let text = orig.replacen("a,b,c,", "b,a,c,", 1);
    let e = load_with(tmp.path(), &text);
    assert!(matches!(&e, DataError::ColumnOrder { col: 1, .. }), "{e}");
    let text = orig.replacen("a,b,c,", "a,b,a,", 1);
    let ds = Dataset::open(tmp.path()).expect("open");
    std::fs::write(trial_file(&ds), text).expect("w");
    let e = ds.load_trial(0).expect_err("dup");
    assert!(
        matches!(&e, DataError::DuplicateColumn { col: 3, .. }),
        "{e}"
    );
}

#[test]
fn ragged_row() {
    let tmp = tempfile::tempdir().expect("tmp");
    let ds = write_small(tmp.path(), 6, false);
    let orig = csv_of(&ds);
    let mut lines: Vec<String> = orig.lines().map(String::from).collect();
    lines[3].push_str(",7");
    let e = load_with(tmp.path(), &(lines.join("\n") + "\n"));
    assert!(
        matches!(
            e,
            DataError::RaggedRow {
                line: 4,
                expected: 7,
                found: 8,
                ..
            }
        ),
        "{e}"
    );
    assert!(e.to_string().contains("s01_t001.csv:4"), "{e}");
    // a short row too
    let mut lines: Vec<String> = orig.lines().map(String::from).collect();
    lines.truncate(5);
    lines[4] = "1.0,2.0".into();
    let e = load_with(tmp.path(), &(lines.join("\n") + "\n"));
    assert!(
        matches!(
            e,
            DataError::RaggedRow {
                line: 5,
                found: 2,
                ..
            }
        ),
        "{e}"
    );
}

#[test]
fn non_numeric_value() {
    let tmp = tempfile::tempdir().expect("tmp");
    let ds = write_small(tmp.path(), 6, false);
    let orig = csv_of(&ds);
    for bad in ["abc", "", "inf", "-infinity", "1.2.3"] {
        let mut lines: Vec<String> = orig.lines().map(String::from).collect();
        let mut f: Vec<String> = lines[2].split(',').map(String::from).collect();
        f[1] = bad.into();
        lines[2] = f.join(",");
        let e = load_with(tmp.path(), &(lines.join("\n") + "\n"));
        assert!(
            matches!(&e, DataError::NonNumeric { line: 3, col: 2, column, value, .. } if column == "b" && value == bad),
            "{bad}: {e}"
        );
        assert!(e.to_string().contains("s01_t001.csv:3:2"), "{e}");
    }
    // NaN is allowed in channel columns
    let mut lines: Vec<String> = orig.lines().map(String::from).collect();
    let mut f: Vec<String> = lines[2].split(',').map(String::from).collect();
    f[1] = "NaN".into();
    lines[2] = f.join(",");
    std::fs::write(trial_file(&ds), lines.join("\n") + "\n").expect("w");
    let t = ds.load_trial(0).expect("NaN ok");
    assert!(t.data[4].is_nan());
}

#[test]
fn bad_label_values() {
    let tmp = tempfile::tempdir().expect("tmp");
    let ds = write_small(tmp.path(), 6, false);
    let orig = csv_of(&ds);
    // columns: a,b,c,activity,ood,l_phase,r_phase
    for (col, bad, nonnum) in [
        (4, "2", false),
        (5, "1.5", false),
        (5, "x", true),
        (6, "NaN", true),
        (3, "", false),
    ] {
        let mut lines: Vec<String> = orig.lines().map(String::from).collect();
        let mut f: Vec<String> = lines[1].split(',').map(String::from).collect();
        f[col] = bad.into();
        lines[1] = f.join(",");
        let e = load_with(tmp.path(), &(lines.join("\n") + "\n"));
        if nonnum {
            assert!(
                matches!(&e, DataError::NonNumeric { line: 2, .. }),
                "{bad}: {e}"
            );
        } else {
            assert!(
                matches!(&e, DataError::BadValue { line: 2, .. }),
                "{bad}: {e}"
            );
        }
        assert!(e.to_string().contains(&format!(":2:{}", col + 1)), "{e}");
    }
}

#[test]
fn wrong_row_count() {
    let tmp = tempfile::tempdir().expect("tmp");
    let ds = write_small(tmp.path(), 6, false);
    let full = csv_of(&ds);
    let lines: Vec<&str> = full.lines().collect();
    let text = lines[..6].join("\n") + "\n"; // header + 5 rows
    let e = load_with(tmp.path(), &text);
    assert!(
        matches!(
            e,
            DataError::RowCount {
                expected: 6,
                found: 5,
                ..
            }
        ),
        "{e}"
    );
    let empty = load_with(tmp.path(), "");
    assert!(matches!(empty, DataError::Empty { .. }), "{empty}");
}

fn rewrite_index(dir: &Path, f: impl FnOnce(&mut serde_json::Value)) -> DataError {
    let p = dir.join("index.json");
    let mut v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&p).expect("r")).expect("json");
    f(&mut v);
    std::fs::write(&p, serde_json::to_string_pretty(&v).expect("s")).expect("w");
    Dataset::open(dir).expect_err("must fail")
}

#[test]
fn bad_segments() {
    let tmp = tempfile::tempdir().expect("tmp");
    write_small(tmp.path(), 40, false);
    let cases: Vec<(serde_json::Value, &str)> = vec![
        (
            serde_json::json!([{"start":0,"end":25,"activity":"walk","ood":false},{"start":20,"end":40,"activity":"squat","ood":true}]),
            "overlaps",
        ),
        (
            serde_json::json!([{"start":0,"end":15,"activity":"walk","ood":false},{"start":20,"end":40,"activity":"squat","ood":true}]),
            "unlabelled",
        ),
        (
            serde_json::json!([{"start":0,"end":20,"activity":"walk","ood":false},{"start":20,"end":45,"activity":"squat","ood":true}]),
            "past the trial",
        ),
        (
            serde_json::json!([{"start":0,"end":20,"activity":"walk","ood":false},{"start":20,"end":30,"activity":"squat","ood":true}]),
            "unlabelled",
        ),
        (
            serde_json::json!([{"start":5,"end":40,"activity":"walk","ood":false}]),
            "unlabelled",
        ),
        (
            serde_json::json!([{"start":0,"end":0,"activity":"walk","ood":false},{"start":0,"end":40,"activity":"walk","ood":false}]),
            "not before",
        ),
        (serde_json::json!([]), "no segments"),
    ];
    for (segs, want) in cases {
        let e = rewrite_index(tmp.path(), |v| v["trials"][0]["segments"] = segs.clone());
        assert!(matches!(e, DataError::BadSegments { trial: 0, .. }), "{e}");
        let msg = e.to_string();
        assert!(
            msg.contains("index.json") && msg.contains(want),
            "{want}: {msg}"
        );
    }
}

#[test]
fn bad_index() {
    let tmp = tempfile::tempdir().expect("tmp");
    write_small(tmp.path(), 10, false);
    let e = rewrite_index(tmp.path(), |v| v["format"] = serde_json::json!("other"));
    assert!(matches!(e, DataError::Index { .. }), "{e}");
    let e = rewrite_index(tmp.path(), |v| {
        v["format"] = serde_json::json!("exogate-dataset");
        v["format_version"] = serde_json::json!(2)
    });
    assert!(e.to_string().contains("format_version"), "{e}");
    let e = rewrite_index(tmp.path(), |v| {
        v["format_version"] = serde_json::json!(1);
        v["channels"][1]["name"] = serde_json::json!("a")
    });
    assert!(e.to_string().contains("duplicate channel"), "{e}");
    let e = rewrite_index(tmp.path(), |v| {
        v["channels"][1]["name"] = serde_json::json!("b");
        v["channels"][1]["min"] = serde_json::json!(5000.0)
    });
    assert!(e.to_string().contains("range"), "{e}");
    // invalid JSON names line and column
    std::fs::write(
        tmp.path().join("index.json"),
        "{\n  \"format\": \"exogate-dataset\",\n  oops\n}",
    )
    .expect("w");
    let e = Dataset::open(tmp.path()).expect_err("bad json");
    assert!(matches!(e, DataError::Json { line: 3, .. }), "{e}");
    assert!(e.to_string().contains("index.json:3:"), "{e}");
}

#[test]
fn unknown_keys_are_kept() {
    let tmp = tempfile::tempdir().expect("tmp");
    write_small(tmp.path(), 10, false);
    let p = tmp.path().join("index.json");
    let mut v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&p).expect("r")).expect("j");
    v["notes"] = serde_json::json!("hello");
    v["trials"][0]["operator"] = serde_json::json!("x");
    std::fs::write(&p, v.to_string()).expect("w");
    let ds = Dataset::open(tmp.path()).expect("open");
    assert_eq!(ds.index.extra["notes"], serde_json::json!("hello"));
    assert_eq!(ds.index.trials[0].extra["operator"], serde_json::json!("x"));
    ds.load_trial(0).expect("load");
}

#[test]
fn seq_column_and_faults_round_trip() {
    let tmp = tempfile::tempdir().expect("tmp");
    let mut w = DatasetWriter::create(tmp.path(), "t", 175.0, small_channels()).expect("c");
    let n = 10;
    let data: Vec<f32> = (0..n * 3).map(|i| i as f32).collect();
    let seq: Vec<u64> = (0..n as u64)
        .map(|i| if i < 5 { i } else { i + 88 })
        .collect();
    let mut meta = TrialMeta::new("s01", "t001");
    meta.faults.push(FaultSpec {
        kind: "gap".into(),
        channel: None,
        start: 5,
        end: 5,
        missing: Some(88),
    });
    w.write_trial_seq(meta, &data, Some(&labels(n)), Some(&seq), false)
        .expect("w");
    let ds = w.finish().expect("f");
    let header = csv_of(&ds)
        .lines()
        .next()
        .map(String::from)
        .unwrap_or_default();
    assert!(header.ends_with(",r_phase,seq"), "{header}");
    let ds = Dataset::open(tmp.path()).expect("o");
    assert_eq!(ds.index.trials[0].faults[0].missing, Some(88));
    let t = ds.load_trial(0).expect("l");
    assert_eq!(t.seq.as_deref(), Some(seq.as_slice()));
    // a seq that goes back is an error naming the line
    let text = csv_of(&ds).replacen(",93\n", ",3\n", 1);
    let e = load_with(tmp.path(), &text);
    assert!(
        matches!(&e, DataError::BadValue { line: 7, column, .. } if column == "seq"),
        "{e}"
    );
}

#[test]
fn other_channel_sets_and_rates_load() {
    let tmp = tempfile::tempdir().expect("tmp");
    let ch = vec![ChannelSpec::new("emg", "mV", -5.0, 5.0)];
    let mut w = DatasetWriter::create(tmp.path(), "emg", 1000.0, ch).expect("c");
    let mut meta = TrialMeta::new("p1", "r1");
    meta.segments = vec![Segment {
        start: 0,
        end: 3,
        activity: "rest".into(),
        ood: true,
    }];
    meta.condition = BTreeMap::new();
    w.write_trial(meta, &[0.1, 0.2, -0.3], None, false)
        .expect("w");
    let ds = w.finish().expect("f");
    assert_eq!(csv_of(&ds), "emg\n0.100000\n0.200000\n-0.300000\n");
    let t = Dataset::open(tmp.path())
        .expect("o")
        .load_trial(0)
        .expect("l");
    assert_eq!(t.channels, 1);
    assert_eq!(t.samples(), 3);
}

#[test]
fn writer_rejects_bad_input() {
    let tmp = tempfile::tempdir().expect("tmp");
    let mut w = DatasetWriter::create(tmp.path(), "t", 100.0, small_channels()).expect("c");
    let e = w
        .write_trial(TrialMeta::new("s", "t"), &[1.0, 2.0], None, false)
        .expect_err("ragged");
    assert!(matches!(e, DataError::Write { .. }), "{e}");
    let e = w
        .write_trial(
            TrialMeta::new("s", "t"),
            &[1.0, f32::INFINITY, 0.0],
            Some(&labels(1)),
            false,
        )
        .expect_err("inf");
    assert!(e.to_string().contains("infinite"), "{e}");
    let e = w
        .write_trial(TrialMeta::new("s", "t"), &[1.0, 2.0, 3.0], None, false)
        .expect_err("no segments");
    assert!(e.to_string().contains("segments"), "{e}");
    let reserved = DatasetWriter::create(
        tmp.path().join("r"),
        "t",
        100.0,
        vec![ChannelSpec::new("ood", "x", 0.0, 1.0)],
    );
    assert!(reserved.is_err());
    let mut l = labels(1);
    l.l_phase[0] = Some(1.0);
    let e = w
        .write_trial(TrialMeta::new("s", "t"), &[1.0, 2.0, 3.0], Some(&l), false)
        .expect_err("phase 1.0");
    assert!(e.to_string().contains("phase"), "{e}");
}

#[test]
fn negative_zero_and_phase_formatting() {
    let tmp = tempfile::tempdir().expect("tmp");
    let mut w = DatasetWriter::create(tmp.path(), "t", 100.0, small_channels()).expect("c");
    let mut l = Labels::default();
    l.push("walk", false, Some(0.99999), Some(0.0));
    w.write_trial(
        TrialMeta::new("s", "t"),
        &[-0.000001, -0.0, 12.34565],
        Some(&l),
        false,
    )
    .expect("w");
    let ds = w.finish().expect("f");
    let row = csv_of(&ds)
        .lines()
        .nth(1)
        .map(String::from)
        .unwrap_or_default();
    assert_eq!(row, "0.00000,0.0000,12.3456,walk,0,0.9999,0.0000");
}

#[test]
fn crlf_and_byte_order_mark_are_accepted() {
    let tmp = tempfile::tempdir().expect("tmp");
    let ds = write_small(tmp.path(), 5, false);
    let want = ds.load_trial(0).expect("load");
    let text = format!("\u{feff}{}", csv_of(&ds).replace('\n', "\r\n"));
    std::fs::write(trial_file(&ds), text).expect("w");
    let got = ds.load_trial(0).expect("crlf + bom");
    assert_eq!(got.data, want.data);
    assert_eq!(got.labels, want.labels);
}
