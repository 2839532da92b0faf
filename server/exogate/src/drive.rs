//! A stream's work driven by its response body: no task of its own, no channel to the body.
//!
//! A gRPC response stream is polled by hyper's task for that HTTP/2 stream. [`Driven`] is that
//! response stream: when hyper asks for the next decision it hands out what the stream's run has
//! put in its [`Outbox`], and with an empty outbox it polls the run itself (the stream task's
//! loop: read the inbound stream, submit steps, turn results into decisions). A decision thus
//! costs one task's wake-up and no channel, where a spawned stream task costs two tasks and a
//! channel hop between them (measured by the bench's transport floor: ~5 us a decision at 128
//! devices, ~12 us at 64; see BENCHMARKS.md).
//!
//! What this changes for a stream:
//! - its run goes only as fast as its client reads: while HTTP/2 flow control holds the
//!   response (the client reads nothing), hyper does not poll the body and the run waits too
//!   (a spawned task went on until its channel filled, for decisions nobody read);
//! - when hyper drops the body (the client reset the stream, the connection died) the run is
//!   dropped where it waits: the stream's cleanup is the `end` value [`Driven`] holds, dropped
//!   when the run ends whichever way;
//! - a panic in the run is caught at the poll: the run is dropped and the outbox gets the
//!   stream's last words (built by `on_panic`), after what the run had sent; `end` is dropped
//!   after them (the run's own locals are dropped by the unwinding, before).
//!
//! **When a message came.** The run is polled with a waker of [`Driven`]'s that forwards to
//! hyper's and records the first wake since the run last found its input empty (the run reads
//! its input through [`Outbox::poll_input`]); [`Outbox::arrival`] is that instant: no message the run reads before its
//! input is empty again came before it, and none came long after it (the wake is the one that
//! brought the first of them). A message's deadline counts from there, not from when the run got
//! to it: the time between is the stream's task waiting to run on a busy worker, or held because
//! its client stopped reading (HTTP/2 flow control: hyper does not poll a body it cannot send,
//! and the device's frames pile up in the stream's buffer meanwhile). Without it a device that
//! stalled its reads for seconds had the samples held meanwhile scored as fresh when it read
//! again. (The instant is conservative: a wake for something else, such as a result, between the
//! input running empty and the next message counts too.)

use std::collections::VecDeque;
use std::fmt;
use std::future::Future;
use std::panic::AssertUnwindSafe;
use std::pin::Pin;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::task::{Context, Poll, Wake, Waker};
use std::time::{Duration, Instant};

use exogate_core::batcher::panic_text;
use exogate_gate::sync::lock;
use futures::Stream;

/// Where a run puts its items: taken by the [`Driven`] stream that polls the run.
pub struct Outbox<T> {
    queue: Arc<Mutex<VecDeque<T>>>,
    clock: Arc<WakeClock>,
    cap: usize,
}

/// The run's first wake since it last found its input empty.
struct WakeClock {
    epoch: Instant,
    /// Nanoseconds from `epoch` to the first wake since the input was last found empty;
    /// [`NO_WAKE`]: none.
    first_wake: AtomicU64,
}

const NO_WAKE: u64 = u64::MAX;

impl WakeClock {
    fn woken(&self) {
        let at = u64::try_from(self.epoch.elapsed().as_nanos()).unwrap_or(NO_WAKE - 1);
        self.first_wake.fetch_min(at, Ordering::AcqRel);
    }
}

impl<T> Clone for Outbox<T> {
    fn clone(&self) -> Self {
        Self {
            queue: self.queue.clone(),
            clock: self.clock.clone(),
            cap: self.cap,
        }
    }
}

impl<T> fmt::Debug for Outbox<T> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Outbox")
            .field("held", &lock(&self.queue).len())
            .field("cap", &self.cap)
            .finish()
    }
}

impl<T> Outbox<T> {
    /// An outbox that holds at most `cap` items (at least one) before a send waits.
    pub fn new(cap: usize) -> Self {
        Self {
            queue: Arc::new(Mutex::new(VecDeque::with_capacity(cap.max(1)))),
            clock: Arc::new(WakeClock {
                epoch: Instant::now(),
                first_wake: AtomicU64::new(NO_WAKE),
            }),
            cap: cap.max(1),
        }
    }

    /// Polls the run's input with `poll`: when it finds the input empty, the next message's
    /// [`arrival`](Self::arrival) is the first wake from then on. (The clock is cleared before
    /// the poll and put back if the poll finds a message: a wake between the input's check and
    /// the clearing is not lost.)
    pub fn poll_input<R>(&self, poll: impl FnOnce() -> Poll<R>) -> Poll<R> {
        let since = self.clock.first_wake.swap(NO_WAKE, Ordering::AcqRel);
        let p = poll();
        if p.is_ready() {
            self.clock.first_wake.fetch_min(since, Ordering::AcqRel);
        }
        p
    }

    /// When the messages the run reads now came, at the earliest: its first wake since
    /// [`poll_input`](Self::poll_input) last found the input empty; now if there was none (a run
    /// not polled by a [`Driven`], or before its first wait).
    pub fn arrival(&self) -> Instant {
        match self.clock.first_wake.load(Ordering::Acquire) {
            NO_WAKE => Instant::now(),
            n => self.clock.epoch + Duration::from_nanos(n),
        }
    }

    /// Puts `item` out. Ready at once while the outbox holds fewer than its cap; otherwise it
    /// waits for the stream to hand the held items out (the stream polls the run again only
    /// once its outbox is empty, so a full outbox needs no wake-up of its own).
    pub fn send(&self, item: T) -> Sending<'_, T> {
        Sending {
            outbox: self,
            item: Some(item),
        }
    }

    fn pop(&self) -> Option<T> {
        lock(&self.queue).pop_front()
    }

    fn is_empty(&self) -> bool {
        lock(&self.queue).is_empty()
    }

    fn extend(&self, items: impl IntoIterator<Item = T>) {
        lock(&self.queue).extend(items);
    }
}

/// [`Outbox::send`]'s future.
pub struct Sending<'a, T> {
    outbox: &'a Outbox<T>,
    item: Option<T>,
}

impl<T> Unpin for Sending<'_, T> {}

impl<T> fmt::Debug for Sending<'_, T> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Sending")
            .field("sent", &self.item.is_none())
            .finish_non_exhaustive()
    }
}

impl<T> Future for Sending<'_, T> {
    type Output = ();

    fn poll(mut self: Pin<&mut Self>, _cx: &mut Context<'_>) -> Poll<()> {
        let this = &mut *self;
        let mut queue = lock(&this.outbox.queue);
        if queue.len() >= this.outbox.cap {
            return Poll::Pending;
        }
        if let Some(item) = this.item.take() {
            queue.push_back(item);
        }
        Poll::Ready(())
    }
}

type Run = Pin<Box<dyn Future<Output = ()> + Send + 'static>>;
type OnPanic<T> = Box<dyn FnOnce(&str) -> Vec<T> + Send + 'static>;

/// The waker a run is polled with: notes the wake in the run's outbox and wakes the task that
/// polls the [`Driven`] stream.
struct Wakes {
    clock: Arc<WakeClock>,
    task: Mutex<Waker>,
}

impl Wake for Wakes {
    fn wake(self: Arc<Self>) {
        self.wake_by_ref();
    }

    fn wake_by_ref(self: &Arc<Self>) {
        self.clock.woken();
        lock(&self.task).wake_by_ref();
    }
}

/// The response stream that drives its run (see the module's text).
pub struct Driven<T> {
    outbox: Outbox<T>,
    run: Option<Run>,
    on_panic: Option<OnPanic<T>>,
    end: Option<Box<dyn std::any::Any + Send>>,
    wakes: Arc<Wakes>,
    waker: Waker,
}

impl<T> fmt::Debug for Driven<T> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Driven")
            .field("outbox", &self.outbox)
            .field("running", &self.run.is_some())
            .finish_non_exhaustive()
    }
}

impl<T> Driven<T> {
    /// `run` puts its items into `outbox`; `on_panic` gets the panic's text and gives the items
    /// to send after it; `end` is dropped when the run ends: done, panicked (after `on_panic`)
    /// or dropped with this stream.
    pub fn new(
        outbox: Outbox<T>,
        run: impl Future<Output = ()> + Send + 'static,
        on_panic: impl FnOnce(&str) -> Vec<T> + Send + 'static,
        end: impl Send + 'static,
    ) -> Self {
        let wakes = Arc::new(Wakes {
            clock: outbox.clock.clone(),
            task: Mutex::new(Waker::noop().clone()),
        });
        Self {
            outbox,
            run: Some(Box::pin(run)),
            on_panic: Some(Box::new(on_panic)),
            end: Some(Box::new(end)),
            waker: Waker::from(wakes.clone()),
            wakes,
        }
    }

    fn finish(&mut self) {
        self.run = None;
        self.on_panic = None;
        self.end = None;
    }
}

impl<T> Stream for Driven<T> {
    type Item = T;

    fn poll_next(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<Option<T>> {
        let this = &mut *self;
        loop {
            if let Some(item) = this.outbox.pop() {
                return Poll::Ready(Some(item));
            }
            let Some(run) = this.run.as_mut() else {
                return Poll::Ready(None);
            };
            {
                let mut task = lock(&this.wakes.task);
                if !task.will_wake(cx.waker()) {
                    task.clone_from(cx.waker());
                }
            }
            let mut run_cx = Context::from_waker(&this.waker);
            match std::panic::catch_unwind(AssertUnwindSafe(|| run.as_mut().poll(&mut run_cx))) {
                // Pending with items out: hand them out, then poll the run again.
                Ok(Poll::Pending) if this.outbox.is_empty() => return Poll::Pending,
                Ok(Poll::Pending) => {}
                Ok(Poll::Ready(())) => this.finish(),
                Err(panic) => {
                    if let Some(on_panic) = this.on_panic.take() {
                        this.outbox.extend(on_panic(&panic_text(&*panic)));
                    }
                    this.finish();
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]

    use super::*;
    use futures::StreamExt;
    use std::sync::atomic::{AtomicBool, Ordering};

    /// Sets its flag when dropped: a run's cleanup.
    struct Guard(Arc<AtomicBool>);

    impl Drop for Guard {
        fn drop(&mut self) {
            self.0.store(true, Ordering::SeqCst);
        }
    }

    #[tokio::test]
    async fn a_run_sends_past_its_cap_in_order_and_the_stream_ends_with_it() {
        let out = Outbox::new(4);
        let o = out.clone();
        let (tx, rx) = tokio::sync::oneshot::channel::<()>();
        let run = async move {
            for i in 0..10 {
                o.send(i).await;
            }
            rx.await.unwrap();
            o.send(10).await;
        };
        let mut s = Driven::new(out, run, |_| vec![-1], ());
        let mut got = Vec::new();
        for _ in 0..10 {
            got.push(s.next().await.unwrap());
        }
        assert_eq!(got, (0..10).collect::<Vec<_>>());
        // The run waits on something outside: the stream is pending, then wakes with it.
        assert!(futures::poll!(s.next()).is_pending());
        tx.send(()).unwrap();
        assert_eq!(s.next().await, Some(10));
        assert_eq!(s.next().await, None);
        assert_eq!(s.next().await, None, "an ended stream stays ended");
    }

    #[tokio::test]
    async fn a_panic_sends_what_was_sent_then_the_last_words_then_ends() {
        let (local, ended) = (
            Arc::new(AtomicBool::new(false)),
            Arc::new(AtomicBool::new(false)),
        );
        let out = Outbox::new(8);
        let o = out.clone();
        let guard = Guard(local.clone());
        let run = async move {
            let _guard = guard;
            o.send(1).await;
            tokio::task::yield_now().await;
            panic!("boom");
        };
        let seen = Arc::new(Mutex::new(None));
        let s2 = seen.clone();
        let e2 = ended.clone();
        let on_panic = move |what: &str| {
            *s2.lock().unwrap() = Some((what.to_string(), e2.load(Ordering::SeqCst)));
            vec![98, 99]
        };
        let s = Driven::new(out, run, on_panic, Guard(ended.clone()));
        let got: Vec<i32> = s.collect().await;
        assert_eq!(got, [1, 98, 99]);
        assert!(local.load(Ordering::SeqCst), "the run's locals are dropped");
        assert!(ended.load(Ordering::SeqCst), "the end is dropped");
        let (what, ended_before) = seen.lock().unwrap().clone().unwrap();
        assert!(what.contains("boom"), "{what}");
        assert!(!ended_before, "the last words come before the end");
    }

    #[tokio::test]
    async fn the_end_is_dropped_when_the_run_is_done_before_its_items_are_taken() {
        let ended = Arc::new(AtomicBool::new(false));
        let out = Outbox::new(8);
        let o = out.clone();
        let run = async move {
            o.send(1).await;
            o.send(2).await;
        };
        let mut s = Driven::new(out, run, |_| Vec::new(), Guard(ended.clone()));
        assert_eq!(s.next().await, Some(1));
        assert!(
            ended.load(Ordering::SeqCst),
            "the run is done: its slot is free"
        );
        assert_eq!(s.next().await, Some(2));
        assert_eq!(s.next().await, None);
    }

    #[tokio::test]
    async fn messages_count_from_the_wake_that_brought_them_not_from_when_the_run_got_to_them() {
        let out = Outbox::new(8);
        let o = out.clone();
        let (tx, mut rx) = tokio::sync::mpsc::unbounded_channel::<u32>();
        // The run reads its input as the stream's loop does.
        let run = async move {
            loop {
                let m = std::future::poll_fn(|cx| o.poll_input(|| rx.poll_recv(cx))).await;
                let Some(m) = m else { break };
                o.send((m, o.arrival().elapsed())).await;
            }
        };
        let mut s = Driven::new(out.clone(), run, |_| Vec::new(), ());
        assert!(futures::poll!(s.next()).is_pending());
        tx.send(1).unwrap(); // the wake
        std::thread::sleep(Duration::from_millis(50)); // the task held, not polled
        tx.send(2).unwrap(); // buffered behind the first: read before the input is empty
        let (m, waited) = s.next().await.unwrap();
        assert_eq!(m, 1);
        assert!(waited >= Duration::from_millis(50), "{waited:?}");
        let (m, waited) = s.next().await.unwrap();
        assert_eq!(m, 2);
        assert!(
            waited >= Duration::from_millis(50),
            "the same arrival: {waited:?}"
        );
        // The input ran empty: the next message counts from its own wake.
        assert!(futures::poll!(s.next()).is_pending());
        tx.send(3).unwrap();
        let (m, waited) = s.next().await.unwrap();
        assert_eq!(m, 3);
        assert!(waited < Duration::from_millis(40), "{waited:?}");
        drop(tx);
        assert_eq!(s.next().await, None);
    }

    #[tokio::test]
    async fn dropping_the_stream_drops_the_run_where_it_waits() {
        let cleaned = Arc::new(AtomicBool::new(false));
        let out = Outbox::new(8);
        let o = out.clone();
        let run = async move {
            o.send(1).await;
            std::future::pending::<()>().await;
        };
        let mut s = Driven::new(out, run, |_| Vec::new(), Guard(cleaned.clone()));
        assert_eq!(s.next().await, Some(1));
        assert!(futures::poll!(s.next()).is_pending());
        assert!(!cleaned.load(Ordering::SeqCst));
        drop(s);
        assert!(
            cleaned.load(Ordering::SeqCst),
            "the client is gone: cleanup ran"
        );
    }
}
