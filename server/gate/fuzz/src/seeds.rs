//! The seed corpus: hand-written inputs that reach the interesting states.

use super::*;

/// The committed seed corpus, `(target, file name, bytes)`: a few small valid inputs per target
/// (the `seed_corpus_is_current` test checks the files against this, and writes them with
/// `EXOGATE_FUZZ_WRITE_CORPUS=1`).
pub fn seeds() -> Vec<(&'static str, &'static str, Vec<u8>)> {
    let enc = |msg: pb::stream_request::Msg| pb::StreamRequest { msg: Some(msg) }.encode_to_vec();
    let frames = |seq: u64, n: u64, edit: &dyn Fn(&mut Vec<f32>)| {
        let mut samples: Vec<f32> = (seq..seq + n)
            .flat_map(|t| (0..2).map(move |ch| clean_value(t, ch)))
            .collect();
        edit(&mut samples);
        enc(pb::stream_request::Msg::Frames(pb::Frames { seq, samples }))
    };
    let window = |seq: u64, n: u64| {
        let data = (seq + 1 - n..=seq)
            .flat_map(|t| (0..2).map(move |ch| clean_value(t, ch)))
            .collect();
        enc(pb::stream_request::Msg::Window(pb::Window { seq, data }))
    };
    let (_, hi) = channel_range(1);
    let mut out = vec![
        (
            "stream_request_decode",
            "frames_next",
            frames(48, 4, &|_| {}),
        ),
        (
            "stream_request_decode",
            "frames_nan",
            frames(48, 4, &|v| v[3] = f32::NAN),
        ),
        (
            "stream_request_decode",
            "frames_rail",
            frames(48, 4, &|v| v[5] = hi as f32),
        ),
        (
            "stream_request_decode",
            "frames_gap",
            frames(100, 8, &|_| {}),
        ),
        (
            "stream_request_decode",
            "frames_reordered",
            frames(40, 8, &|_| {}),
        ),
        (
            "stream_request_decode",
            "frames_ragged",
            frames(48, 2, &|v| v.truncate(3)),
        ),
        (
            "stream_request_decode",
            "frames_over_budget",
            frames(48, 60, &|_| {}),
        ),
        (
            "stream_request_decode",
            "frames_oversized",
            frames(48, 65, &|_| {}),
        ),
        ("stream_request_decode", "window_first", window(7, 8)),
        ("stream_request_decode", "window_short", window(7, 5)),
        (
            "stream_request_decode",
            "open",
            enc(pb::stream_request::Msg::Open(pb::Open {
                device_id: "exo-1".into(),
                model: "fuzz".into(),
                version: 1,
                channels: vec!["c0".into(), "c1".into()],
                sample_rate_hz: 100.0,
                hop: 2,
                profile: String::new(),
            })),
        ),
        ("stream_request_decode", "empty", Vec::new()),
    ];
    // Sequences: a header, then zeros (each zero operation is a clean, paced frame of the
    // intake's limit at the next sequence number, and each zero score is in distribution).
    let seq = |header: [u8; Header::LEN]| {
        let mut v = header.to_vec();
        v.resize(Header::LEN + 400, 0);
        v
    };
    let h = |edit: &dyn Fn(&mut [u8; Header::LEN])| {
        let mut b = [0u8; Header::LEN];
        edit(&mut b);
        seq(b)
    };
    out.extend([
        ("stream_sequence", "clean_full_window", h(&|_| {})),
        ("stream_sequence", "clean_incremental", h(&|b| b[11] = 1)),
        (
            "stream_sequence",
            "clean_weights_full_window",
            h(&|b| b[11] = 2),
        ),
        ("stream_sequence", "clean_lag16", h(&|b| b[12] = 3)),
        (
            "stream_sequence",
            "clean_3ch_w16_hop1_incremental",
            h(&|b| {
                b[0] = 2; // 3 channels
                b[1] = 3; // window 16
                b[4] = 1; // hop 1
                b[8] = 6; // frames of 64
                b[11] = 1;
            }),
        ),
        (
            "stream_sequence",
            "clean_1ch_w4_ramp",
            h(&|b| {
                b[0] = 1; // 1 channel
                b[1] = 1; // window 4
                b[7] = 2; // ramp 0.5 s
                b[6] = 1; // no hold
            }),
        ),
    ]);
    out
}
