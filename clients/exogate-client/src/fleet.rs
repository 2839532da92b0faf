//! Which gate server a device uses when it is given several: a sticky, stable hash of its device
//! id over the list (rendezvous, or highest-random-weight, hashing), and the order it fails over
//! in.
//!
//! The definition, shared with the Python client (`exogate_client.fleet`) and held equal by a
//! committed fixture (`tests/data/rendezvous.json`) that both test suites check:
//!
//! 1. Each endpoint is reduced to its **key**: surrounding spaces removed, a leading
//!    `scheme://` removed, trailing `/` removed, ASCII-lowercased. So `http://Box-0:50051/`,
//!    `https://box-0:50051` and the Python client's `box-0:50051` are the same box.
//! 2. The **weight** of a box for a device is `mix(fnv1a64(device_id ++ 0x00 ++ key))`:
//!    64-bit FNV-1a over the UTF-8 bytes of the device id, one zero byte and the key's bytes,
//!    then the splitmix64 finaliser (`z ^= z >> 30; z *= 0xBF58476D1CE4E5B9; z ^= z >> 27;
//!    z *= 0x94D049BB133111EB; z ^= z >> 31`, wrapping) so that nearby ids spread.
//! 3. The device's **order** is the boxes by weight, highest first (equal weights: the smaller
//!    key first). The first is its home box.
//!
//! Properties: the order depends only on the set of keys, not on how the list is ordered or
//! written, and it is the same on every machine and run (no randomised hasher). Removing a box
//! moves only the devices whose home it was (each to its second choice); adding one takes to it
//! only the devices that now rank it first, about `1/n` of them.

use std::collections::HashSet;

/// The key a box is hashed under: `endpoint` without spaces at its ends, without a leading
/// `scheme://` and trailing `/`, ASCII-lowercased.
pub fn endpoint_key(endpoint: &str) -> String {
    let e = endpoint.trim();
    let e = e.split_once("://").map_or(e, |(_, rest)| rest);
    e.trim_end_matches('/').to_ascii_lowercase()
}

/// 64-bit FNV-1a.
fn fnv1a64(parts: &[&[u8]]) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for p in parts {
        for &b in *p {
            h ^= u64::from(b);
            h = h.wrapping_mul(0x0000_0100_0000_01b3);
        }
    }
    h
}

/// The splitmix64 finaliser.
fn mix(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// The weight of the box with key `key` for `device_id` (higher ranks first).
pub fn rendezvous_weight(device_id: &str, key: &str) -> u64 {
    mix(fnv1a64(&[device_id.as_bytes(), &[0], key.as_bytes()]))
}

/// The device's order over `endpoints`: indices into `endpoints`, its home box first, then the
/// boxes it fails over to in turn. Endpoints with the same key are one box (the first listed).
pub fn rendezvous_order<S: AsRef<str>>(device_id: &str, endpoints: &[S]) -> Vec<usize> {
    let mut seen = HashSet::new();
    let mut ranked: Vec<(u64, String, usize)> = endpoints
        .iter()
        .enumerate()
        .filter_map(|(i, e)| {
            let key = endpoint_key(e.as_ref());
            seen.insert(key.clone())
                .then(|| (rendezvous_weight(device_id, &key), key, i))
        })
        .collect();
    ranked.sort_by(|a, b| b.0.cmp(&a.0).then_with(|| a.1.cmp(&b.1)));
    ranked.into_iter().map(|(_, _, i)| i).collect()
}

/// The device's home box: the index of the first in [`rendezvous_order`]; `None` for an empty
/// list.
pub fn home_index<S: AsRef<str>>(device_id: &str, endpoints: &[S]) -> Option<usize> {
    rendezvous_order(device_id, endpoints).first().copied()
}

/// The attempt order after the stream on box `lost` (an index into the endpoints) was lost:
/// the device's `order` with `lost` moved to the end. A device so fails over to the first box of
/// its order that is not the one it lost: its home box when that is up again, else the next.
pub(crate) fn after_loss(order: &[usize], lost: usize) -> Vec<usize> {
    let mut v: Vec<usize> = order.iter().copied().filter(|&i| i != lost).collect();
    if order.contains(&lost) {
        v.push(lost);
    }
    v
}

#[cfg(test)]
mod tests {
    use super::*;

    fn boxes(n: usize) -> Vec<String> {
        (0..n)
            .map(|i| format!("http://exogate-{i}.exogate-headless.exo.svc:50051"))
            .collect()
    }

    #[test]
    fn fnv1a_matches_the_published_test_vectors() {
        assert_eq!(fnv1a64(&[b""]), 0xcbf2_9ce4_8422_2325);
        assert_eq!(fnv1a64(&[b"a"]), 0xaf63_dc4c_8601_ec8c);
        assert_eq!(fnv1a64(&[b"foobar"]), 0x8594_4171_f739_67e8);
        assert_eq!(fnv1a64(&[b"foo", b"bar"]), fnv1a64(&[b"foobar"]));
    }

    #[test]
    fn keys_ignore_scheme_case_and_trailing_slashes() {
        for e in [
            "http://Box-0:50051/",
            "https://box-0:50051",
            " box-0:50051 ",
            "box-0:50051//",
        ] {
            assert_eq!(endpoint_key(e), "box-0:50051", "{e}");
        }
        assert_eq!(
            rendezvous_order("exo-1", &["http://a:1", "http://b:1"]),
            rendezvous_order("exo-1", &["A:1", "b:1/"])
        );
    }

    #[test]
    fn the_order_is_a_permutation_independent_of_the_list_order() {
        let list = boxes(5);
        let mut reversed = list.clone();
        reversed.reverse();
        for d in 0..200 {
            let id = format!("exo-{d}");
            let o = rendezvous_order(&id, &list);
            let mut sorted = o.clone();
            sorted.sort_unstable();
            assert_eq!(sorted, vec![0, 1, 2, 3, 4]);
            let r: Vec<&String> = rendezvous_order(&id, &reversed)
                .into_iter()
                .map(|i| &reversed[i])
                .collect();
            let f: Vec<&String> = o.iter().map(|&i| &list[i]).collect();
            assert_eq!(f, r, "{id}");
            // Sticky: the same answer every time.
            assert_eq!(rendezvous_order(&id, &list), o);
        }
        // Duplicates (after normalisation) are one box.
        assert_eq!(
            rendezvous_order("exo-1", &["http://a:1", "a:1", "http://b:1"]).len(),
            2
        );
        assert_eq!(home_index::<&str>("exo-1", &[]), None);
    }

    #[test]
    fn devices_spread_over_the_boxes() {
        let n = 4;
        let list = boxes(n);
        let devices = 4000;
        let mut homes = vec![0usize; n];
        let mut seconds = vec![0usize; n];
        for d in 0..devices {
            let o = rendezvous_order(&format!("exo-{d:04}"), &list);
            homes[o[0]] += 1;
            seconds[o[1]] += 1;
        }
        // Expected 1000 each; binomial sd ~27: 850..1150 is over 5 sd.
        for (i, (&h, &s)) in homes.iter().zip(&seconds).enumerate() {
            assert!((850..=1150).contains(&h), "box {i}: {homes:?}");
            assert!((850..=1150).contains(&s), "box {i}: {seconds:?}");
        }
    }

    #[test]
    fn removing_a_box_moves_only_its_devices_and_adding_one_takes_about_a_share() {
        let list = boxes(4);
        let key = |l: &[String], id: &str| l[home_index(id, l).unwrap_or(0)].clone();
        let removed = list[2].clone();
        let three: Vec<String> = list.iter().filter(|e| **e != removed).cloned().collect();
        let five = boxes(5);
        let mut moved_to_new = 0;
        for d in 0..2000 {
            let id = format!("exo-{d}");
            let before = key(&list, &id);
            let after = key(&three, &id);
            if before == removed {
                // To its second choice.
                let o = rendezvous_order(&id, &list);
                assert_eq!(after, list[o[1]], "{id}");
            } else {
                assert_eq!(after, before, "{id} moved though its box stayed");
            }
            let grown = key(&five, &id);
            if grown == five[4] {
                moved_to_new += 1;
            } else {
                assert_eq!(grown, before, "{id} moved between old boxes");
            }
        }
        // About 1/5 of 2000 = 400 (sd ~18).
        assert!((320..=480).contains(&moved_to_new), "{moved_to_new}");
    }

    #[test]
    fn after_a_loss_the_lost_box_goes_last() {
        assert_eq!(after_loss(&[2, 0, 1], 2), vec![0, 1, 2]);
        assert_eq!(after_loss(&[2, 0, 1], 0), vec![2, 1, 0]);
        assert_eq!(after_loss(&[0], 0), vec![0]);
    }
}
