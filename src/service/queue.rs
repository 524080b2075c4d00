//! What both model threads share, below both: a bounded queue that forms batches of requests
//! and carries a map update's images at a lower priority ([`Inbox`], [`Outbox`]), what a thread
//! answers, what the backbone threads (`batcher`) send the keypoint threads (`refiner`) for a
//! refined query ([`Global`]), and how a caught panic is reported. Neither thread's module
//! imports the other.

use std::collections::VecDeque;
use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::mpsc::{Receiver, RecvTimeoutError, SyncSender, TryRecvError, TrySendError};
use std::time::{Duration, Instant};

use super::error::ServeError;

/// How batches form.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct BatchConfig {
    /// Most images per backbone pass.
    pub max_batch: usize,
    /// Longest a first request waits for company before its batch starts.
    pub max_wait: Duration,
    /// Jobs the queue holds.
    pub capacity: usize,
}

impl Default for BatchConfig {
    fn default() -> Self {
        Self {
            max_batch: 8,
            max_wait: Duration::from_micros(1000),
            capacity: 64,
        }
    }
}

/// A computed pose with the time each stage took.
#[derive(Debug, Clone)]
pub struct Answer {
    /// The map's answer: pose, status, coarse pose and neighbours, evidence, its own stages'
    /// times.
    pub answer: crate::map::Answer,
    /// Waiting in the queue.
    pub queue: Duration,
    /// The backbone pass of the whole batch.
    pub extract: Duration,
    /// Images in the backbone pass.
    pub batch_size: usize,
    /// The XFeat pass of the batch the request rode in, network and detection (zero when not
    /// refined).
    pub keypoints: crate::local::ExtractTimings,
    /// Waiting in the keypoint queue (it is entered when the backbone's is).
    pub refine_queue: Duration,
    /// After the XFeat pass, waiting for the backbone's share ([`Global`]).
    pub refine_wait: Duration,
}

/// The backbone's share of a refined query, which the keypoint thread needs for the query's
/// search, graph step and pose. A refined request goes to both model threads when it is decoded,
/// so its XFeat pass runs beside its backbone pass; the backbone thread sends this (or why not)
/// to the keypoint thread, which answers the client.
#[derive(Debug)]
pub struct Global {
    /// The pooled backbone features.
    pub features: Vec<f32>,
    /// The feature-map cells, for a graph-pose map.
    pub cells: Option<Vec<f32>>,
    /// Waiting in the backbone's queue.
    pub queue: Duration,
    /// The backbone pass of the whole batch.
    pub extract: Duration,
    /// Images in the backbone pass.
    pub batch_size: usize,
}

/// Where the backbone thread sends a refined query's [`Global`].
pub type GlobalSender = tokio::sync::oneshot::Sender<Result<Global, ServeError>>;

/// A batch: `first` and whatever joins it within `max_wait`, up to `max_batch` jobs (what is
/// already queued joins without waiting). Both model threads batch this way.
pub fn gather<T>(rx: &Receiver<T>, first: T, config: BatchConfig) -> Vec<T> {
    let mut jobs = vec![first];
    let until = Instant::now() + config.max_wait;
    while jobs.len() < config.max_batch.max(1) {
        if let Ok(j) = rx.try_recv() {
            jobs.push(j);
            continue;
        }
        let now = Instant::now();
        if now >= until {
            break;
        }
        match rx.recv_timeout(until - now) {
            Ok(j) => jobs.push(j),
            Err(RecvTimeoutError::Timeout | RecvTimeoutError::Disconnected) => break,
        }
    }
    jobs
}

/// What a caught panic says.
pub fn panic_message(panic: &(dyn std::any::Any + Send)) -> String {
    panic
        .downcast_ref::<&str>()
        .map(|s| s.to_string())
        .or_else(|| panic.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "unknown panic".into())
}

/// Side work (a map update's images) one model queue holds at most besides its requests: an
/// update waits for each image's answer, so more would only sit in the queue.
pub const SIDE_SLOTS: usize = 2;

/// What a model thread's queue carries: requests, or side work that runs only while no request
/// is queued.
pub enum Work<J, S> {
    /// A request.
    Job(J),
    /// A map update's image.
    Side(S),
}

/// What a model thread does next.
pub enum Next<J, S> {
    /// A batch of requests.
    Batch(Vec<J>),
    /// One piece of side work (no request was waiting).
    Side(S),
}

/// The sending side of a model queue.
pub struct Outbox<J, S> {
    tx: SyncSender<Work<J, S>>,
    side: Arc<AtomicUsize>,
    capacity: usize,
}

/// The receiving side, owned by the model thread.
pub struct Inbox<J, S> {
    rx: Receiver<Work<J, S>>,
    deferred: VecDeque<S>,
    side: Arc<AtomicUsize>,
    /// Requests in flight in the whole service, when known: a batch waits for company only
    /// while more are in flight than it holds (see [`Inbox::with_company`]).
    in_flight: Option<prometheus_client::metrics::gauge::Gauge>,
}

/// A queue for `capacity` requests and [`SIDE_SLOTS`] pieces of side work.
pub fn queue<J, S>(capacity: usize) -> (Outbox<J, S>, Inbox<J, S>) {
    let (tx, rx) = std::sync::mpsc::sync_channel(capacity.max(1) + SIDE_SLOTS);
    let side = Arc::new(AtomicUsize::new(0));
    (
        Outbox {
            tx,
            side: side.clone(),
            capacity,
        },
        Inbox {
            rx,
            deferred: VecDeque::new(),
            side,
            in_flight: None,
        },
    )
}

impl<J, S> Outbox<J, S> {
    /// Enqueues a request, or gives it back at once when the queue is full.
    pub fn submit(&self, job: J) -> Result<(), TrySendError<J>> {
        self.tx.try_send(Work::Job(job)).map_err(|e| match e {
            TrySendError::Full(Work::Job(j)) => TrySendError::Full(j),
            TrySendError::Disconnected(Work::Job(j)) => TrySendError::Disconnected(j),
            _ => unreachable!("a request was sent"),
        })
    }

    /// Enqueues side work, refused (RESOURCE_EXHAUSTED, saying why) when the side slots or the
    /// queue are full: requests come first.
    pub fn submit_side(&self, work: S) -> Result<(), ServeError> {
        let busy = || {
            ServeError::Busy(format!(
                "the model queue (capacity {}) is taken by requests or another update's images; a map update yields to queries, retry it later",
                self.capacity
            ))
        };
        if self.side.fetch_add(1, Ordering::AcqRel) >= SIDE_SLOTS {
            self.side.fetch_sub(1, Ordering::AcqRel);
            return Err(busy());
        }
        self.tx.try_send(Work::Side(work)).map_err(|e| {
            self.side.fetch_sub(1, Ordering::AcqRel);
            match e {
                TrySendError::Full(_) => busy(),
                TrySendError::Disconnected(_) => {
                    ServeError::Unavailable("the model thread has stopped".into())
                }
            }
        })
    }
}

impl<J, S> Inbox<J, S> {
    /// Batches wait for company only while `in_flight` (requests admitted and not yet
    /// answered) exceeds what the batch holds. With nobody else in flight no request can
    /// join, so a lone request starts at once instead of waiting out `max_wait` at every
    /// queue (1 ms each, two queues, at concurrency 1); under load the window is as before.
    pub fn with_company(mut self, in_flight: prometheus_client::metrics::gauge::Gauge) -> Self {
        self.in_flight = Some(in_flight);
        self
    }

    /// True when no other request in flight could join a batch of `held`.
    fn alone(&self, held: usize) -> bool {
        self.in_flight
            .as_ref()
            .is_some_and(|g| g.get() <= i64::try_from(held).unwrap_or(i64::MAX))
    }

    /// The next batch of requests (`gather`ed as `config` says), or side work when no request
    /// is queued; None when every sender is gone and nothing is left.
    pub fn next(&mut self, config: BatchConfig) -> Option<Next<J, S>> {
        loop {
            match self.rx.try_recv() {
                Ok(Work::Job(j)) => return Some(Next::Batch(self.gather(j, config))),
                Ok(Work::Side(s)) => self.deferred.push_back(s),
                Err(TryRecvError::Empty | TryRecvError::Disconnected) => break,
            }
        }
        if let Some(s) = self.deferred.pop_front() {
            self.side.fetch_sub(1, Ordering::AcqRel);
            return Some(Next::Side(s));
        }
        match self.rx.recv().ok()? {
            Work::Job(j) => Some(Next::Batch(self.gather(j, config))),
            Work::Side(s) => {
                self.side.fetch_sub(1, Ordering::AcqRel);
                Some(Next::Side(s))
            }
        }
    }

    /// [`gather`] over requests, side work met on the way set aside for later.
    fn gather(&mut self, first: J, config: BatchConfig) -> Vec<J> {
        let mut jobs = vec![first];
        let until = Instant::now() + config.max_wait;
        while jobs.len() < config.max_batch.max(1) {
            let next = match self.rx.try_recv() {
                Ok(w) => w,
                Err(TryRecvError::Disconnected) => break,
                Err(TryRecvError::Empty) => {
                    let now = Instant::now();
                    if now >= until || self.alone(jobs.len()) {
                        break;
                    }
                    match self.rx.recv_timeout(until - now) {
                        Ok(w) => w,
                        Err(RecvTimeoutError::Timeout | RecvTimeoutError::Disconnected) => break,
                    }
                }
            };
            match next {
                Work::Job(j) => jobs.push(j),
                Work::Side(s) => self.deferred.push_back(s),
            }
        }
        jobs
    }
}

/// `work` run on a model thread, a panic in it answered INTERNAL (`what` names the thread) so
/// the thread lives on.
pub fn guarded<T>(
    what: &str,
    work: impl FnOnce() -> Result<T, ServeError>,
) -> Result<T, ServeError> {
    std::panic::catch_unwind(std::panic::AssertUnwindSafe(work)).unwrap_or_else(|panic| {
        Err(ServeError::Internal(format!(
            "{what} panic: {}",
            panic_message(panic.as_ref())
        )))
    })
}

/// Waits (on a blocking thread) for side work's answer, bounded so a stopped thread cannot
/// hang an update.
pub fn wait_side<T>(
    rx: std::sync::mpsc::Receiver<Result<T, ServeError>>,
    what: &str,
) -> Result<T, ServeError> {
    rx.recv_timeout(Duration::from_secs(120)).map_err(|_| {
        ServeError::Unavailable(format!("no answer from the {what} thread within 120 s"))
    })?
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn requests_go_before_side_work_and_side_slots_are_bounded() {
        let (out, mut inbox) = queue::<u32, &str>(4);
        out.submit_side("a").unwrap();
        out.submit(1).unwrap();
        out.submit_side("b").unwrap();
        // Both side slots are taken: a third is refused with the reason.
        let e = out.submit_side("c").unwrap_err();
        assert!(e.to_string().contains("yields to queries"), "{e}");
        out.submit(2).unwrap();
        let config = BatchConfig {
            max_batch: 8,
            max_wait: Duration::ZERO,
            capacity: 4,
        };
        // The requests come first, in one batch, though side work was queued before them.
        match inbox.next(config) {
            Some(Next::Batch(b)) => assert_eq!(b, vec![1, 2]),
            _ => panic!("a batch first"),
        }
        for want in ["a", "b"] {
            match inbox.next(config) {
                Some(Next::Side(s)) => assert_eq!(s, want),
                _ => panic!("side work next"),
            }
        }
        // The slots are free again.
        out.submit_side("d").unwrap();
        drop(out);
        assert!(matches!(inbox.next(config), Some(Next::Side("d"))));
        assert!(inbox.next(config).is_none());
    }

    #[test]
    fn a_batch_waits_for_company_only_while_others_are_in_flight() {
        let in_flight = prometheus_client::metrics::gauge::Gauge::<i64>::default();
        let (out, inbox) = queue::<u32, ()>(4);
        let mut inbox = inbox.with_company(in_flight.clone());
        let config = BatchConfig {
            max_batch: 8,
            max_wait: Duration::from_secs(5),
            capacity: 4,
        };
        // Alone in flight: the batch starts at once, not after the 5 s window.
        in_flight.set(1);
        out.submit(1).unwrap();
        let t = Instant::now();
        assert!(matches!(inbox.next(config), Some(Next::Batch(b)) if b == vec![1]));
        assert!(t.elapsed() < Duration::from_secs(2), "{:?}", t.elapsed());
        // Two in flight: the first waits for the second, which comes 50 ms later.
        in_flight.set(2);
        out.submit(2).unwrap();
        let late = std::thread::spawn(move || {
            std::thread::sleep(Duration::from_millis(50));
            out.submit(3).unwrap();
            out
        });
        assert!(matches!(inbox.next(config), Some(Next::Batch(b)) if b == vec![2, 3]));
        drop(late.join().unwrap());
    }
}
