use super::*;
use crate::testutil::{profile, profile_json};

#[test]
fn the_curve_is_zhang_2017_by_default_and_zero_outside_its_support() {
    let p = profile();
    assert_eq!(p.spline, Spline::ZHANG_2017);
    let s = p.spline;
    assert_eq!(s.at(0.0), 0.0);
    assert_eq!(s.at(s.peak_time - s.rise_time), 0.0);
    assert!((s.at(s.peak_time) - 1.0).abs() < 1e-12);
    assert_eq!(s.at(s.peak_time + s.fall_time), 0.0);
    assert_eq!(s.at(0.9), 0.0);
    // Rising then falling, never outside [0, 1].
    let mut prev = 0.0;
    for i in 0..=1000 {
        let phase = i as f64 / 1000.0;
        let v = s.at(phase);
        assert!((0.0..=1.0).contains(&v), "{phase}: {v}");
        if phase <= s.peak_time {
            assert!(v >= prev - 1e-12, "rises until the peak");
        } else {
            assert!(v <= prev + 1e-12, "falls after the peak");
        }
        prev = v;
    }
    assert!(
        (p.torque_at(Leg::Left, s.peak_time) - 28.0).abs() < 1e-9,
        "70 kg x 0.4 N·m/kg"
    );
}

#[test]
fn a_profile_breaking_a_rule_is_refused_with_the_rule() {
    let cases: [(&str, serde_json::Value, &str); 9] = [
        ("format", serde_json::json!("something-else"), "format"),
        ("version", serde_json::json!(0), "version"),
        ("devices", serde_json::json!([]), "devices is empty"),
        ("body_mass_kg", serde_json::json!(-3.0), "body_mass_kg"),
        (
            "peak_torque_nm_per_kg",
            serde_json::json!(9.0),
            "peak_torque_nm_per_kg",
        ),
        (
            "rise_rate_nm_per_s",
            serde_json::json!(0.0),
            "rise_rate_nm_per_s",
        ),
        ("device_cap_nm", serde_json::json!(1e9), "device_cap_nm"),
        (
            "stride_period_s",
            serde_json::json!({"min": 2.0, "max": 1.0}),
            "stride_period_s",
        ),
        (
            "spline",
            serde_json::json!({"peak_time": 0.2, "rise_time": 0.3, "fall_time": 0.1}),
            "onset",
        ),
    ];
    for (field, value, says) in cases {
        let mut j = profile_json();
        j[field] = value;
        let err = TorqueProfile::parse(&j.to_string(), "p1/1.json").expect_err(field);
        assert!(err.to_string().contains(says), "{field}: {err}");
    }
    let mut j = profile_json();
    j["unknown_field"] = serde_json::json!(1);
    assert!(matches!(
        TorqueProfile::parse(&j.to_string(), "x"),
        Err(ProfileError::Parse { .. })
    ));
    let mut j = profile_json();
    j["device_cap_nm"] = serde_json::json!(f64::NAN);
    assert!(
        TorqueProfile::parse(&j.to_string(), "x").is_err(),
        "NaN is refused"
    );
}

#[test]
fn devices_are_exact_ids_or_prefixes() {
    let p = profile();
    assert!(p.admits("exo-1"));
    assert!(!p.admits("exo-10"));
    assert!(p.admits("lab-7"));
    assert!(!p.admits("xlab-7"));
}

#[test]
fn a_directory_loads_every_version_and_refuses_what_is_wrong() {
    let dir = tempfile::tempdir().expect("tempdir");
    let p1 = dir.path().join("p1");
    std::fs::create_dir(&p1).expect("mkdir");
    std::fs::write(p1.join("1.json"), profile_json().to_string()).expect("write");
    let mut v2 = profile_json();
    v2["version"] = serde_json::json!(2);
    v2["peak_torque_nm_per_kg"] = serde_json::json!(0.3);
    std::fs::write(p1.join("2.json"), v2.to_string()).expect("write");
    // The file says version 2, its name says 3.
    std::fs::write(p1.join("3.json"), v2.to_string()).expect("write");
    std::fs::write(p1.join("4.json"), "{ not json").expect("write");
    let set = ProfileSet::load(dir.path()).expect("load");
    assert_eq!(set.get("p1", 1).expect("v1").version, 1);
    assert_eq!(set.get("p1", 0).expect("newest").version, 2);
    assert!(set.get("p1", 3).is_none());
    assert_eq!(set.refused.len(), 2, "{:?}", set.refused);
    assert!(
        set.refused
            .iter()
            .any(|e| e.to_string().contains("lies at p1/3.json"))
    );
    assert_eq!(parse_ref("p1@2"), Ok(("p1", 2)));
    assert_eq!(parse_ref("p1"), Ok(("p1", 0)));
    assert!(parse_ref("p1@x").is_err());
}
