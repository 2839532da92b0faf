//! The two targets' bodies: `stream_request_decode` ([`run_decode`]) and `stream_sequence`
//! ([`run_sequence`], its operations and their decoding).

use super::*;

/// Arbitrary bytes as one `StreamRequest`; if they decode, the message goes through four fresh
/// streams (full-window and incremental, each cold and after a clean warm-up that leaves the
/// gate assisting), every step resolved with a made-up in-distribution score, then one more
/// clean frame.
pub fn run_decode(data: &[u8]) -> Stats {
    let Ok(req) = pb::StreamRequest::decode(data) else {
        return Stats::default();
    };
    let mut total = Stats::default();
    for incremental in [false, true] {
        for warm in [false, true] {
            let mut d = Driver::new(StreamConfig::small(incremental));
            let rate = d.cfg.model.rate_hz;
            let mut now = 0.0;
            let mut next = 0u64;
            let clean = |d: &mut Driver, seq: u64, n: u64, now: f64| {
                let c = d.cfg.model.channels;
                let samples = (seq..seq + n)
                    .flat_map(|t| (0..c).map(move |ch| clean_value(t, ch)))
                    .collect();
                let req = pb::StreamRequest {
                    msg: Some(pb::stream_request::Msg::Frames(pb::Frames { seq, samples })),
                };
                d.on_message(&req, now);
                while d.resolve_one(ScoreChoice::Low).is_some() {}
            };
            if warm {
                for _ in 0..6 {
                    now += 8.0 / rate;
                    clean(&mut d, next, 8, now);
                    next += 8;
                }
                assert!(
                    d.stats.assisting,
                    "the warm-up does not reach assist: {:?}",
                    d.stats
                );
            }
            d.on_message(&req, now);
            while d.resolve_one(ScoreChoice::Low).is_some() {}
            d.check_memory();
            now += 8.0 / rate;
            let after = d.intake.last_seq().saturating_add(1).max(next);
            if after < u64::MAX - 64 {
                clean(&mut d, after, 8, now);
            }
            d.check_memory();
            total.messages += d.stats.messages;
            total.refused += d.stats.refused;
            total.steps += d.stats.steps;
            total.decisions += d.stats.decisions;
            total.assists += d.stats.assists;
        }
    }
    total
}

// ---------------------------------------------------------------------------------------------
// Target `stream_sequence`

/// The stream's configuration, one byte per choice (all zero: 2 channels at 100 Hz, window 8,
/// hop 2, a filter of 2, hold 0.02 s, no ramp, frames of at most 32, burst 0.5 s, full-window,
/// threshold 0.5, every step resolved at once).
#[derive(Debug, Clone, Copy, Arbitrary)]
pub struct Header {
    pub channels: u8,
    pub window: u8,
    pub median: u8,
    pub at_hop: u8,
    pub hop: u8,
    pub rate: u8,
    pub hold: u8,
    pub ramp: u8,
    pub max_frame: u8,
    pub burst: u8,
    pub threshold: u8,
    /// 0: a model without incremental weights; 1: incremental; 2: weights, but full-window.
    pub mode: u8,
    pub lag: u8,
}

pub(crate) fn pick<T: Copy>(x: u8, from: &[T]) -> T {
    from[x as usize % from.len()]
}

impl Header {
    pub const LEN: usize = 13;

    pub fn config(&self) -> StreamConfig {
        let window = pick(self.window, &[8, 4, 2, 16, 3, 5, 32, 12]);
        let mode = self.mode % 3;
        StreamConfig {
            model: ModelSpec {
                channels: pick(self.channels, &[2, 1, 3]),
                window,
                median: pick(self.median, &[3, 1, 2, 4, 6, 9]),
                at_hop: pick(self.at_hop, &[1, 2, 3]),
                rate_hz: pick(self.rate, &[100.0, 175.0, 1000.0, 1.0, 33.3]),
                threshold: pick(self.threshold, &[0.5, 0.0, 1e-3, 100.0, -1.0]),
                version: 1,
                incremental: mode != 0,
                mean_shift: 0.0,
            },
            hop: pick(self.hop, &[2, 1, 3, 4, 5, 8, window, window + 1]),
            gate: GateConfig {
                hold_s: pick(self.hold, &[0.02, 0.0, 0.05, 0.5, 0.011]),
                ramp_s: pick(self.ramp, &[0.0, 0.02, 0.5, 1e-9]),
            },
            limits: IntakeLimits {
                max_frame_samples: pick(self.max_frame, &[32, 1, 2, 4, 8, 16, 64, 5]),
                burst_s: pick(
                    self.burst,
                    &[Some(0.5), None, Some(0.0), Some(0.1), Some(10.0)],
                ),
            },
            incremental: mode == 1,
            lag: pick(self.lag, &[0, 1, 4, 16, 64]),
        }
    }
}

/// How long before a message arrives (the server's clock since the stream opened).
#[derive(Debug, Clone, Copy, Arbitrary)]
pub enum Dt {
    /// As long as the message's samples take at the sample rate (a real-time device).
    Paced,
    None,
    Samples(u16),
    Millis(u16),
    /// 10^6 s.
    Huge,
    /// 10^12 s (the clock is capped there).
    Enormous,
}

/// Which sequence number a frame starts at.
#[derive(Debug, Clone, Copy, Arbitrary)]
pub enum FrameSeq {
    /// Right after the previous frame.
    Next,
    Zero,
    /// `k + 1` before the next one (a duplicate or reordered frame).
    Back(u8),
    /// `k + 1` samples missing.
    Skip(u8),
    /// `u64::MAX - k`.
    NearMax(u8),
    /// Around 2^53 (past f64's integer precision), plus `k`.
    Big(u8),
    Raw(u64),
}

/// How many samples (and values) a message has.
#[derive(Debug, Clone, Copy, Arbitrary)]
pub enum FrameLen {
    /// The intake's limit.
    MaxFrame,
    /// One hop.
    Hop,
    One,
    /// `k % (2 * max_frame + 1)` samples.
    Any(u16),
    /// Over the limit, up to twice it.
    Oversized(u8),
    /// `k % (max_frame + 1)` samples and a partial one.
    Ragged(u16, u8),
    Empty,
}

/// Which sequence number a whole window ends at.
#[derive(Debug, Clone, Copy, Arbitrary)]
pub enum WindowSeq {
    /// One hop after the previous window (the first: where the frames are).
    NextHop,
    /// At the last frame sample sent.
    AtFrames,
    Same,
    Back(u8),
    Skip(u8),
    Zero,
    NearMax(u8),
    Raw(u64),
}

#[derive(Debug, Clone, Copy, Arbitrary)]
pub enum WindowLen {
    Right,
    Short(u8),
    Long(u8),
    Empty,
    /// A whole window and part of a sample more.
    Ragged(u8),
}

/// The values of a message before its patches.
#[derive(Debug, Clone, Copy, Arbitrary)]
pub enum Fill {
    /// The clean signal at each sample's sequence number.
    Clean,
    /// Clean, but channel `k` holds one value (frozen).
    Frozen(u8),
    /// Every value the same.
    Constant(f32),
    /// Every value from the input.
    Raw,
}

/// A value written over one position.
#[derive(Debug, Clone, Copy, Arbitrary)]
pub enum Special {
    Nan,
    PosInf,
    NegInf,
    /// Exactly at the channel's minimum / maximum (a rail: saturation).
    Min,
    Max,
    /// Just outside the range.
    BelowMin,
    AboveMax,
    /// Just inside it.
    InsideMin,
    InsideMax,
    NegZero,
    Zero,
    /// The same channel's value one sample earlier.
    Repeat,
    Raw(f32),
}

#[derive(Debug, Clone, Copy, Arbitrary)]
pub struct Patch {
    pub at: u16,
    pub value: Special,
}

#[derive(Debug, Clone, Arbitrary)]
pub struct Content {
    pub fill: Fill,
    pub patches: Vec<Patch>,
}

#[derive(Debug, Clone, Arbitrary)]
pub enum Op {
    Frames {
        seq: FrameSeq,
        len: FrameLen,
        content: Content,
        dt: Dt,
    },
    Window {
        seq: WindowSeq,
        len: WindowLen,
        content: Content,
        dt: Dt,
    },
    /// A second `Open`.
    Open(Dt),
    /// A message with no content.
    Empty(Dt),
    Tick(Dt),
    /// Resolve up to `k` steps in flight.
    Resolve(u8),
    /// Move to rebind target `k` (two compatible versions, three incompatible ones).
    Rebind {
        target: u8,
        incremental: bool,
    },
}

/// The device side of a sequence: its clock and where its frames and windows are.
#[derive(Debug, Default)]
pub(crate) struct Device {
    pub(crate) now_s: f64,
    pub(crate) frames_next: u64,
    pub(crate) last_frame: Option<u64>,
    pub(crate) last_window: Option<u64>,
}

pub(crate) const MAX_OPS: usize = 4096;
pub(crate) const MAX_CLOCK_S: f64 = 1e12;

impl Device {
    pub(crate) fn tick(&mut self, dt: Dt, samples: usize, rate: f64) {
        let dt = match dt {
            Dt::Paced => samples as f64 / rate,
            Dt::None => 0.0,
            Dt::Samples(k) => f64::from(k) / rate,
            Dt::Millis(k) => f64::from(k) / 1000.0,
            Dt::Huge => 1e6,
            Dt::Enormous => 1e12,
        };
        self.now_s = (self.now_s + dt).min(MAX_CLOCK_S);
    }
}

pub(crate) fn fill(
    content: &Content,
    rows: usize,
    c: usize,
    first: u64,
    extra: usize,
    u: &mut Unstructured<'_>,
) -> Vec<f32> {
    let len = rows * c + extra;
    let mut v = Vec::with_capacity(len);
    for i in 0..len {
        let (t, ch) = (first.wrapping_add((i / c) as u64), i % c);
        v.push(match content.fill {
            Fill::Clean => clean_value(t, ch),
            Fill::Frozen(k) if ch == k as usize % c => clean_value(first, ch),
            Fill::Frozen(_) => clean_value(t, ch),
            Fill::Constant(x) => x,
            Fill::Raw => u.arbitrary().unwrap_or(0.0),
        });
    }
    for p in content.patches.iter().take(8) {
        if v.is_empty() {
            break;
        }
        let at = p.at as usize % v.len();
        let ch = at % c;
        let (lo, hi) = channel_range(ch);
        let (lo, hi) = (lo as f32, hi as f32);
        v[at] = match p.value {
            Special::Nan => f32::NAN,
            Special::PosInf => f32::INFINITY,
            Special::NegInf => f32::NEG_INFINITY,
            Special::Min => lo,
            Special::Max => hi,
            Special::BelowMin => lo.next_down(),
            Special::AboveMax => hi.next_up(),
            Special::InsideMin => lo.next_up(),
            Special::InsideMax => hi.next_down(),
            Special::NegZero => -0.0,
            Special::Zero => 0.0,
            Special::Repeat if at >= c => v[at - c],
            Special::Repeat => v[at],
            Special::Raw(x) => x,
        };
    }
    v
}

/// `EXOGATE_FUZZ_TRACE=1`: print each operation of a sequence and each decision (to read a crash
/// input).
pub(crate) fn trace() -> bool {
    static ON: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *ON.get_or_init(|| std::env::var_os("EXOGATE_FUZZ_TRACE").is_some())
}

/// The fuzzer's bytes as a stream: a [`Header`], then operations until the bytes run out, the
/// score of each step drawn from the same bytes as it is resolved.
pub fn run_sequence(data: &[u8]) -> Stats {
    let mut u = Unstructured::new(data);
    let Ok(header) = Header::arbitrary(&mut u) else {
        return Stats::default();
    };
    let mut d = Driver::new(header.config());
    if trace() {
        eprintln!("stream: {:?}", d.cfg);
    }
    let (c, w, hop) = (d.cfg.model.channels, d.cfg.model.window, d.cfg.hop.max(1));
    let rate = d.cfg.model.rate_hz;
    let max_frame = d.cfg.limits.max_frame_samples;
    let mut dev = Device::default();
    for _ in 0..MAX_OPS {
        if u.is_empty() {
            break;
        }
        let Ok(op) = Op::arbitrary(&mut u) else { break };
        if trace() {
            eprintln!("op: {op:?}");
        }
        match op {
            Op::Frames {
                seq,
                len,
                content,
                dt,
            } => {
                let seq = match seq {
                    FrameSeq::Next => dev.frames_next,
                    FrameSeq::Zero => 0,
                    FrameSeq::Back(k) => dev.frames_next.saturating_sub(u64::from(k) + 1),
                    FrameSeq::Skip(k) => dev.frames_next.saturating_add(u64::from(k) + 1),
                    FrameSeq::NearMax(k) => u64::MAX - u64::from(k),
                    FrameSeq::Big(k) => (1u64 << 53) - 32 + u64::from(k),
                    FrameSeq::Raw(x) => x,
                };
                let (rows, extra) = match len {
                    FrameLen::MaxFrame => (max_frame, 0),
                    FrameLen::Hop => (hop, 0),
                    FrameLen::One => (1, 0),
                    FrameLen::Any(k) => (k as usize % (2 * max_frame + 1), 0),
                    FrameLen::Oversized(k) => (max_frame + 1 + k as usize % max_frame, 0),
                    FrameLen::Ragged(k, e) => (
                        k as usize % (max_frame + 1),
                        if c > 1 { 1 + e as usize % (c - 1) } else { 0 },
                    ),
                    FrameLen::Empty => (0, 0),
                };
                let samples = fill(&content, rows, c, seq, extra, &mut u);
                dev.tick(dt, rows, rate);
                dev.frames_next = seq.saturating_add(rows as u64);
                dev.last_frame = Some(seq.saturating_add(rows.saturating_sub(1) as u64));
                let req = pb::StreamRequest {
                    msg: Some(pb::stream_request::Msg::Frames(pb::Frames { seq, samples })),
                };
                d.on_message(&req, dev.now_s);
            }
            Op::Window {
                seq,
                len,
                content,
                dt,
            } => {
                let seq = match seq {
                    WindowSeq::NextHop => dev
                        .last_window
                        .map_or((w - 1) as u64, |l| l.saturating_add(hop as u64)),
                    WindowSeq::AtFrames => dev.last_frame.unwrap_or((w - 1) as u64),
                    WindowSeq::Same => dev.last_window.unwrap_or(0),
                    WindowSeq::Back(k) => dev
                        .last_window
                        .unwrap_or(0)
                        .saturating_sub(u64::from(k) + 1),
                    WindowSeq::Skip(k) => dev
                        .last_window
                        .unwrap_or(0)
                        .saturating_add(hop as u64 + u64::from(k) + 1),
                    WindowSeq::Zero => 0,
                    WindowSeq::NearMax(k) => u64::MAX - u64::from(k),
                    WindowSeq::Raw(x) => x,
                };
                let (rows, extra) = match len {
                    WindowLen::Right => (w, 0),
                    WindowLen::Short(k) => (w.saturating_sub(1 + k as usize % w), 0),
                    WindowLen::Long(k) => (w + 1 + k as usize % w, 0),
                    WindowLen::Empty => (0, 0),
                    WindowLen::Ragged(e) => (w, 1 + e as usize % c.saturating_sub(1).max(1)),
                };
                let first = seq.wrapping_sub(rows.saturating_sub(1) as u64);
                let data = fill(&content, rows, c, first, extra, &mut u);
                dev.tick(dt, hop, rate);
                dev.last_window = Some(seq);
                let req = pb::StreamRequest {
                    msg: Some(pb::stream_request::Msg::Window(pb::Window { seq, data })),
                };
                d.on_message(&req, dev.now_s);
            }
            Op::Open(dt) => {
                dev.tick(dt, 0, rate);
                let req = pb::StreamRequest {
                    msg: Some(pb::stream_request::Msg::Open(pb::Open::default())),
                };
                d.on_message(&req, dev.now_s);
            }
            Op::Empty(dt) => {
                dev.tick(dt, 0, rate);
                d.on_message(&pb::StreamRequest { msg: None }, dev.now_s);
            }
            Op::Tick(dt) => dev.tick(dt, hop, rate),
            Op::Resolve(k) => {
                for _ in 0..k {
                    let choice = ScoreChoice::draw(&mut u);
                    if d.resolve_one(choice).is_none() {
                        break;
                    }
                }
            }
            Op::Rebind {
                target,
                incremental,
            } => d.rebind(target as usize, incremental, &mut u),
        }
        d.resolve_to_lag(&mut u);
        d.check_memory();
    }
    d.resolve_all(&mut u);
    d.check_memory();
    d.stats
}
