//! The rendezvous hash against the committed fixture `tests/data/rendezvous.json`, which the
//! Python client's tests (`clients/python/tests/test_fleet.py`) check too: both clients send a
//! device to the same box and fail it over in the same order.

#![allow(clippy::unwrap_used)]

use exogate_client::{ClientConfig, endpoint_key, home_index, rendezvous_order, rendezvous_weight};

fn fixture() -> serde_json::Value {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/rendezvous.json");
    serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap()
}

#[test]
fn the_orders_are_the_fixtures() {
    let f = fixture();
    let w = f["weights"]["exo-7 @ 127.0.0.1:50051"].as_str().unwrap();
    assert_eq!(rendezvous_weight("exo-7", "127.0.0.1:50051").to_string(), w);
    let cases = f["cases"].as_array().unwrap();
    let mut checked = 0;
    for case in cases {
        let endpoints: Vec<String> = case["endpoints"]
            .as_array()
            .unwrap()
            .iter()
            .map(|e| e.as_str().unwrap().to_owned())
            .collect();
        // The same boxes as the Python client writes them (host:port), and in another order.
        let bare: Vec<String> = endpoints.iter().map(|e| endpoint_key(e)).collect();
        let mut reversed = endpoints.clone();
        reversed.reverse();
        for (device, want) in case["orders"].as_object().unwrap() {
            let want: Vec<usize> = want
                .as_array()
                .unwrap()
                .iter()
                .map(|i| i.as_u64().unwrap() as usize)
                .collect();
            assert_eq!(rendezvous_order(device, &endpoints), want, "{device:?}");
            assert_eq!(rendezvous_order(device, &bare), want, "{device:?}");
            let n = endpoints.len();
            let rev: Vec<usize> = rendezvous_order(device, &reversed)
                .into_iter()
                .map(|i| n - 1 - i)
                .collect();
            assert_eq!(rev, want, "{device:?}");
            assert_eq!(home_index(device, &endpoints), Some(want[0]));
            if !device.trim().is_empty() {
                let cfg = ClientConfig::fleet(
                    endpoints.clone(),
                    device.as_str(),
                    "m",
                    vec!["a".into()],
                    175.0,
                );
                let order: Vec<&str> = want.iter().map(|&i| endpoints[i].as_str()).collect();
                assert_eq!(cfg.server_order(), order);
            }
            checked += 1;
        }
    }
    assert!(checked >= 60, "{checked}");
}
