//! The geometric stage of the service: one thread per XFeat instance, fed by a bounded queue
//! like the backbones'. A refined request enters this queue and its backbone's when it is
//! decoded, so a query's XFeat pass runs beside its backbone pass even when it is alone (at
//! concurrency 1 the two passes share the pool's threads instead of taking them in turn; see
//! BENCHMARKS.md). The thread runs XFeat over a batch of images of one size, waits for each
//! job's global features from its backbone thread (`queue::Global`), then runs its
//! `Map::localize` (coarse pose, matching, P3P in LO-RANSAC, refinement) and answers.

use std::panic::AssertUnwindSafe;
use std::sync::Arc;
use std::sync::mpsc::TrySendError;
use std::time::Instant;

use image::RgbImage;
use tokio::sync::oneshot;

use super::error::ServeError;
use super::maps::LoadedMap;
use super::metrics::Metrics;
use super::queue::{self, Answer, BatchConfig, Global, Inbox, Next, Outbox, panic_message};
use crate::geometry::Camera;
use crate::local::{DetectOptions, Extractor, LocalFeatures};
use crate::map::{Query, QueryOptions};

/// One query waiting for its keypoints and verified pose.
pub struct RefineJob {
    /// The image as sent (decoded).
    pub image: RgbImage,
    /// The backbone thread's share (features, cells, its timings), or why not; a closed
    /// channel means the backbone stage dropped the query.
    pub global: oneshot::Receiver<Result<Global, ServeError>>,
    /// The map (with geometry).
    pub map: Arc<LoadedMap>,
    /// Neighbour count override.
    pub k: Option<usize>,
    /// The query's camera, when the request gave one.
    pub camera: Option<Camera>,
    /// Past this instant the job is answered DEADLINE_EXCEEDED instead of computed.
    pub deadline: Option<Instant>,
    /// When it entered this queue.
    pub enqueued: Instant,
    /// Where the answer goes.
    pub reply: oneshot::Sender<Result<Answer, ServeError>>,
}

/// What a job's pass consumes besides its image: all but its reply, which answers a panic too.
struct Pending {
    global: oneshot::Receiver<Result<Global, ServeError>>,
    map: Arc<LoadedMap>,
    k: Option<usize>,
    camera: Option<Camera>,
    enqueued: Instant,
}

impl RefineJob {
    fn split(
        self,
    ) -> (
        oneshot::Sender<Result<Answer, ServeError>>,
        RgbImage,
        Pending,
    ) {
        let pending = Pending {
            global: self.global,
            map: self.map,
            k: self.k,
            camera: self.camera,
            enqueued: self.enqueued,
        };
        (self.reply, self.image, pending)
    }
}

/// A map update's image through the served XFeat, at a lower priority than requests.
pub struct KeypointJob {
    /// The image.
    pub image: RgbImage,
    /// Keypoints to keep (the map's per image).
    pub top_k: usize,
    /// Its keypoints, or why not.
    pub reply: std::sync::mpsc::SyncSender<Result<LocalFeatures, ServeError>>,
}

/// The sending side of one XFeat instance's queue.
pub struct Refiner {
    tx: Outbox<RefineJob, KeypointJob>,
    capacity: usize,
}

impl Refiner {
    /// Starts the thread. It ends when the last handle is dropped and the queue has drained.
    pub fn spawn(
        name: &str,
        extractor: Extractor,
        config: BatchConfig,
        metrics: Arc<Metrics>,
    ) -> std::io::Result<Self> {
        let (tx, rx) = queue::queue(config.capacity);
        let rx = rx.with_company(metrics.in_flight().clone());
        std::thread::Builder::new()
            .name(format!("keypoints-{name}"))
            .spawn(move || run(rx, extractor, config, &metrics))?;
        Ok(Self {
            tx,
            capacity: config.capacity,
        })
    }

    /// Enqueues a job, or gives it back at once when the queue is full (the caller answers it).
    pub fn submit(&self, job: RefineJob) -> Result<(), Box<(ServeError, RefineJob)>> {
        self.tx.submit(job).map_err(|e| {
            Box::new(match e {
                TrySendError::Full(j) => (ServeError::Overloaded(self.capacity), j),
                TrySendError::Disconnected(j) => (
                    ServeError::Unavailable("the keypoint thread has stopped".into()),
                    j,
                ),
            })
        })
    }

    /// One image's keypoints (a map update's), computed by this XFeat thread when no request
    /// is queued; blocks the calling (blocking-pool) thread until then. Refused with
    /// RESOURCE_EXHAUSTED when the side slots are taken.
    pub fn keypoints(&self, image: RgbImage, top_k: usize) -> Result<LocalFeatures, ServeError> {
        let (reply, rx) = std::sync::mpsc::sync_channel(1);
        self.tx.submit_side(KeypointJob {
            image,
            top_k,
            reply,
        })?;
        queue::wait_side(rx, "keypoint")
    }
}

fn run(
    mut rx: Inbox<RefineJob, KeypointJob>,
    mut extractor: Extractor,
    config: BatchConfig,
    metrics: &Metrics,
) {
    while let Some(next) = rx.next(config) {
        let jobs = match next {
            Next::Batch(jobs) => jobs,
            Next::Side(side) => {
                extractor.options.top_k = side.top_k;
                let outcome = queue::guarded("keypoint", || {
                    extractor
                        .extract(std::slice::from_ref(&side.image))
                        .map_err(|e| ServeError::InvalidArgument(e.to_string()))
                        .and_then(|mut f| {
                            f.pop()
                                .ok_or_else(|| ServeError::Internal("no keypoints".into()))
                        })
                });
                let _ = side.reply.send(outcome);
                continue;
            }
        };
        let now = Instant::now();
        let mut live: Vec<RefineJob> = Vec::with_capacity(jobs.len());
        for j in jobs {
            if j.reply.is_closed() {
                continue;
            }
            if j.deadline.is_some_and(|d| d <= now) {
                let _ = j.reply.send(Err(ServeError::DeadlineExceeded));
                continue;
            }
            live.push(j);
        }
        // One XFeat pass runs images of one size and one keypoint count: group by both.
        while !live.is_empty() {
            let key = |j: &RefineJob| (j.image.dimensions(), query_keypoints(j));
            let k0 = key(&live[0]);
            let (group, rest): (Vec<RefineJob>, Vec<RefineJob>) =
                live.into_iter().partition(|j| key(j) == k0);
            live = rest;
            let mut replies = Vec::with_capacity(group.len());
            let mut images = Vec::with_capacity(group.len());
            let mut pending = Vec::with_capacity(group.len());
            for job in group {
                let (reply, image, p) = job.split();
                replies.push(reply);
                images.push(image);
                pending.push(p);
            }
            let outcome = std::panic::catch_unwind(AssertUnwindSafe(|| {
                refine(&mut extractor, &images, pending, k0.1, metrics)
            }));
            match outcome {
                Ok(Ok(answers)) => {
                    for (reply, answer) in replies.into_iter().zip(answers) {
                        let _ = reply.send(answer);
                    }
                }
                Ok(Err(e)) => {
                    tracing::error!("keypoint pass failed: {e}");
                    for reply in replies {
                        let _ = reply.send(Err(e.clone()));
                    }
                }
                Err(panic) => {
                    let what = panic_message(panic.as_ref());
                    tracing::error!("keypoint thread caught a panic: {what}");
                    for reply in replies {
                        let _ = reply
                            .send(Err(ServeError::Internal(format!("keypoint panic: {what}"))));
                    }
                }
            }
        }
    }
}

/// The keypoints a job's map asks of a query.
fn query_keypoints(j: &RefineJob) -> usize {
    j.map
        .map
        .manifest
        .geometry
        .as_ref()
        .map_or(DetectOptions::default().top_k, |g| g.refine.query_keypoints)
}

/// One XFeat pass over the group's images, then each job's whole query once its backbone
/// thread has sent the job's global features.
fn refine(
    extractor: &mut Extractor,
    images: &[RgbImage],
    jobs: Vec<Pending>,
    top_k: usize,
    metrics: &Metrics,
) -> Result<Vec<Result<Answer, ServeError>>, ServeError> {
    let start = Instant::now();
    extractor.options.top_k = top_k;
    let (local, split) = extractor
        .extract_timed(images)
        .map_err(|e| ServeError::Internal(format!("keypoints: {e}")))?;
    metrics.stage("keypoints", start.elapsed());
    metrics.stage("xfeat", split.network);
    metrics.stage("detection", split.detection);
    Ok(jobs
        .into_iter()
        .zip(&local)
        .map(|(job, f)| {
            let waited = Instant::now();
            // The backbone thread never waits for this one, so the wait ends: with the
            // features, with why not, or closed when that thread dropped the job.
            let global = job.global.blocking_recv().map_err(|_| {
                ServeError::Internal("the model thread dropped the request".into())
            })??;
            let refine_wait = waited.elapsed();
            metrics.stage("refine_wait", refine_wait);
            let answer = job.map.map.localize(&Query {
                features: &global.features,
                cells: global.cells.as_deref(),
                local: Some(f),
                camera: job.camera,
                options: QueryOptions {
                    k: job.k,
                    refine: true,
                    settings: None,
                },
            })?;
            metrics.stage("search", answer.timings.search);
            metrics.stage("graph", answer.timings.graph);
            metrics.stage("matching", answer.timings.matching);
            metrics.stage("pose", answer.timings.pose);
            let refine_queue = start.saturating_duration_since(job.enqueued);
            metrics.stage("refine_queue", refine_queue);
            Ok(Answer {
                answer,
                queue: global.queue,
                extract: global.extract,
                batch_size: global.batch_size,
                keypoints: split,
                refine_queue,
                refine_wait,
            })
        })
        .collect())
}
