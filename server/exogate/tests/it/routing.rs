//! Routing groups against the real server and models: shadows evaluated on the same windows ride
//! along on the primary's decisions and are compared with it (metrics, stats); devices split
//! between primaries by a sticky, weighted hash; routing changes are validated.

#![allow(clippy::unwrap_used)]

use std::collections::BTreeMap;
use std::time::Duration;

use exogate::auth::AdminAuth;
use exogate_core::routing::{Arm, Group, RoutingConfig, Shadow};
use exogate_proto::v1 as pb;
use exogate_testkit::*;
use tonic::Code;

const TOKEN: &str = "routing-test-token-0123456789abc";

fn group(primaries: &[(&str, u32)], shadows: &[(&str, u32)]) -> Group {
    Group {
        primaries: primaries
            .iter()
            .map(|&(m, w)| Arm {
                model: m.into(),
                version: 0,
                weight: w,
            })
            .collect(),
        shadows: shadows
            .iter()
            .map(|&(m, hop)| Shadow {
                model: m.into(),
                version: 0,
                hop,
            })
            .collect(),
    }
}

fn routed_config(groups: BTreeMap<String, Group>) -> exogate::ServerConfig {
    let mut cfg = config(&repository());
    cfg.routing = RoutingConfig {
        groups,
        ..RoutingConfig::default()
    };
    cfg.admin = AdminAuth::new(Some(TOKEN.into()), false).unwrap();
    cfg.telemetry.stats_period = Duration::from_millis(200);
    cfg
}

fn open_group(group: &str, device: &str, hop: u32) -> pb::StreamRequest {
    let mut m = open_msg(group, channels(), 175.0, hop);
    if let Some(pb::stream_request::Msg::Open(o)) = &mut m.msg {
        o.device_id = device.into();
    }
    m
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn shadows_run_on_the_same_windows_and_ride_along_without_gating() {
    let groups = [(
        "gait".to_string(),
        group(&[(MODEL, 1)], &[("ae-lof", 25), ("gan", 20)]),
    )]
    .into();
    let server = start(routed_config(groups)).await;
    let mut c = client(&server).await;
    let hop = 5u64;
    let mut s = open(&mut c, open_group("gait", "exo-ab", hop as u32))
        .await
        .unwrap();
    let n = 175 * 4;
    for t in (0..n).step_by(hop as usize) {
        s.tx.send(frames(t, synthetic(t, hop))).await.unwrap();
    }
    let mut decisions = Vec::new();
    loop {
        let d = s.next().await;
        let last = d.seq >= n - 1;
        decisions.push(d);
        if last {
            break;
        }
    }
    // A few more frames so that late shadow results still find a decision to ride on.
    for t in (n..n + 175).step_by(hop as usize) {
        s.tx.send(frames(t, synthetic(t, hop))).await.unwrap();
    }
    loop {
        let d = s.next().await;
        let last = d.seq >= n + 174;
        decisions.push(d);
        if last {
            break;
        }
    }
    drop(s);
    assert!(
        decisions
            .iter()
            .all(|d| d.model == MODEL && d.group == "gait")
    );
    let primary: BTreeMap<u64, bool> = decisions.iter().map(|d| (d.seq, d.assist)).collect();
    let mut per_shadow: BTreeMap<String, Vec<u64>> = BTreeMap::new();
    for d in &decisions {
        for sh in &d.shadows {
            assert!(
                sh.seq <= d.seq,
                "a shadow rides on a later or the same decision"
            );
            // Shadow hops are rounded up to multiples of the stream's hop: every shadow window
            // is a primary window.
            assert!(
                primary.contains_key(&sh.seq),
                "shadow {} at seq {} is not a primary window",
                sh.model,
                sh.seq
            );
            assert_eq!(
                sh.agrees_with_primary,
                primary[&sh.seq] == sh.would_assist,
                "{sh:?}"
            );
            per_shadow.entry(sh.model.clone()).or_default().push(sh.seq);
        }
    }
    for (model, hop_want) in [("ae-lof", 25), ("gan", 20)] {
        let seqs = &per_shadow[model];
        assert!(seqs.len() >= 20, "{model}: {} results", seqs.len());
        assert!(
            seqs.windows(2)
                .all(|w| w[1] > w[0] && (w[1] - w[0]) % hop_want == 0),
            "{model}: in order, {hop_want} samples apart: {seqs:?}"
        );
    }
    // Shadow windows ran on background-priority threads (nice 10), not the primaries' ones.
    let mut shadow_threads = Vec::new();
    for t in std::fs::read_dir("/proc/self/task").unwrap() {
        let dir = t.unwrap().path();
        let comm = std::fs::read_to_string(dir.join("comm")).unwrap_or_default();
        let stat = std::fs::read_to_string(dir.join("stat")).unwrap_or_default();
        let Some((_, rest)) = stat.rsplit_once(')') else {
            continue;
        };
        let nice: i32 = rest.split_whitespace().nth(16).unwrap().parse().unwrap();
        if comm.starts_with("shadow-") {
            assert_eq!(nice, 10, "{comm}");
            shadow_threads.push(comm.trim().to_string());
        } else if comm.starts_with("infer-") {
            assert_eq!(nice, 0, "{comm}");
        }
    }
    // (Other tests of this binary may run their own servers' threads beside these.)
    for want in ["shadow-ae-lof", "shadow-gan"] {
        assert!(
            shadow_threads.iter().any(|t| t.starts_with(want)),
            "{want} in {shadow_threads:?}"
        );
    }
    // Shadows are counted with their role, and compared.
    tokio::time::sleep(Duration::from_millis(600)).await;
    let (_, metrics) = http_get(server.http_addr, "/metrics").await;
    assert!(
        metrics.contains(r#"model="ae-lof",outcome="#) && metrics.contains(r#"role="shadow""#),
        "{metrics}"
    );
    for shadow in ["ae-lof@1", "gan@1"] {
        let needle =
            format!("exogate_shadow_agreement_ratio{{primary=\"{MODEL}@1\",shadow=\"{shadow}\"}}");
        assert!(metrics.contains(&needle), "{needle} in {metrics}");
    }
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn devices_split_between_primaries_by_a_sticky_hash() {
    let g = group(&[(MODEL, 1), ("ensemble-synthetic", 1)], &[]);
    let groups: BTreeMap<String, Group> = [("ab".to_string(), g.clone())].into();
    let server = start(routed_config(groups)).await;
    let mut c = client(&server).await;
    let mut arms = BTreeMap::new();
    for i in 0..8 {
        let device = format!("exo-{i}");
        for _ in 0..2 {
            let mut s = open(&mut c, open_group("ab", &device, 25)).await.unwrap();
            s.tx.send(frames(0, synthetic(0, 175))).await.unwrap();
            let d = s.next().await;
            assert_eq!(d.model, g.arm_for("ab", &device).model, "{device}");
            assert_eq!(
                *arms.entry(device.clone()).or_insert(d.model.clone()),
                d.model,
                "sticky"
            );
        }
    }
    assert!(
        arms.values().any(|m| m == MODEL) && arms.values().any(|m| m == "ensemble-synthetic"),
        "8 devices over two equal arms: {arms:?}"
    );
    // A group's versions come from the routing.
    let mut first = open_group("ab", "exo-x", 25);
    if let Some(pb::stream_request::Msg::Open(o)) = &mut first.msg {
        o.version = 1;
    }
    let err = match open(&mut c, first).await {
        Ok(mut s) => s.rx.message().await.unwrap_err(),
        Err(e) => e,
    };
    assert_eq!(err.code(), Code::InvalidArgument);
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn routing_changes_are_validated_before_they_apply() {
    let server = start(routed_config(BTreeMap::new())).await;
    let mut admin =
        pb::models_client::ModelsClient::connect(format!("http://{}", server.grpc_addr))
            .await
            .unwrap();
    let req = |groups: Vec<pb::RouteGroup>| {
        let mut r = tonic::Request::new(pb::SetRoutingRequest {
            routing: Some(pb::Routing { groups }),
        });
        r.metadata_mut()
            .insert("authorization", format!("Bearer {TOKEN}").parse().unwrap());
        r
    };
    let arm = |m: &str, w: u32| pb::RouteArm {
        model: m.into(),
        version: 0,
        weight: w,
    };
    for (bad, why) in [
        (
            vec![pb::RouteGroup {
                name: "g".into(),
                primaries: vec![arm("no-such-model", 1)],
                shadows: vec![],
            }],
            "no-such-model",
        ),
        (
            vec![pb::RouteGroup {
                name: "g".into(),
                primaries: vec![arm(MODEL, 0)],
                shadows: vec![],
            }],
            "weight 0",
        ),
        (
            vec![pb::RouteGroup {
                name: "g".into(),
                primaries: vec![],
                shadows: vec![],
            }],
            "no primary",
        ),
    ] {
        let err = admin.set_routing(req(bad)).await.unwrap_err();
        assert_eq!(err.code(), Code::InvalidArgument);
        assert!(err.message().contains(why), "{}", err.message());
    }
    assert!(
        server.registry.snapshot().groups.is_empty(),
        "nothing applied"
    );
    let good = vec![pb::RouteGroup {
        name: "g".into(),
        primaries: vec![arm(MODEL, 3)],
        shadows: vec![pb::RouteShadow {
            model: "gan".into(),
            version: 0,
            hop: 25,
        }],
    }];
    let r = admin
        .set_routing(req(good.clone()))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(r.groups, good);
    let (code, body) = http_get(server.http_addr, "/v1/routing").await;
    assert_eq!(code, 200);
    let v: serde_json::Value = serde_json::from_str(&body).unwrap();
    assert_eq!(v["groups"]["g"]["shadows"][0]["model"], "gan");
    // The new group serves at once.
    let mut c = client(&server).await;
    let mut s = open(&mut c, open_group("g", "exo-new", 25)).await.unwrap();
    s.tx.send(frames(0, synthetic(0, 175))).await.unwrap();
    assert_eq!(s.next().await.group, "g");
    server.stop().await.unwrap();
}
