//! The geometric stage of the service: one thread per XFeat instance, fed by a bounded queue
//! like the backbones'. A job arrives from a backbone thread with its image and global
//! features; the thread runs XFeat over a batch of images of one size, then each job's
//! `Map::localize` (coarse pose, matching, P3P in LO-RANSAC, refinement) and answers. The
//! backbone thread meanwhile runs the next batch, so the two stages overlap under load.

use std::panic::AssertUnwindSafe;
use std::sync::Arc;
use std::sync::mpsc::TrySendError;
use std::time::{Duration, Instant};

use image::RgbImage;
use tokio::sync::oneshot;

use super::error::ServeError;
use super::maps::LoadedMap;
use super::metrics::Metrics;
use super::queue::{self, Answer, BatchConfig, Inbox, Next, Outbox, panic_message};
use crate::geometry::Camera;
use crate::local::{DetectOptions, Extractor, LocalFeatures};
use crate::map::{Query, QueryOptions};

/// One query waiting for its keypoints and verified pose.
pub struct RefineJob {
    /// The image as sent (decoded).
    pub image: RgbImage,
    /// Its pooled backbone features.
    pub features: Vec<f32>,
    /// Its feature-map cells, for a graph-pose map.
    pub cells: Option<Vec<f32>>,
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
    /// The backbone stage's share of the answer: its queue, its pass and its batch.
    pub backbone: (Duration, Duration, usize),
    /// Where the answer goes.
    pub reply: oneshot::Sender<Result<Answer, ServeError>>,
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
            let outcome = std::panic::catch_unwind(AssertUnwindSafe(|| {
                refine(&mut extractor, &group, k0.1, metrics)
            }));
            match outcome {
                Ok(Ok(answers)) => {
                    for (job, answer) in group.into_iter().zip(answers) {
                        let _ = job.reply.send(answer);
                    }
                }
                Ok(Err(e)) => {
                    tracing::error!("keypoint pass failed: {e}");
                    for job in group {
                        let _ = job.reply.send(Err(e.clone()));
                    }
                }
                Err(panic) => {
                    let what = panic_message(panic.as_ref());
                    tracing::error!("keypoint thread caught a panic: {what}");
                    for job in group {
                        let _ = job
                            .reply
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

/// One XFeat pass over the group's images, then each job's whole query.
fn refine(
    extractor: &mut Extractor,
    jobs: &[RefineJob],
    top_k: usize,
    metrics: &Metrics,
) -> Result<Vec<Result<Answer, ServeError>>, ServeError> {
    let start = Instant::now();
    extractor.options.top_k = top_k;
    let images: Vec<RgbImage> = jobs.iter().map(|j| j.image.clone()).collect();
    let (local, split) = extractor
        .extract_timed(&images)
        .map_err(|e| ServeError::Internal(format!("keypoints: {e}")))?;
    metrics.stage("keypoints", start.elapsed());
    metrics.stage("xfeat", split.network);
    metrics.stage("detection", split.detection);
    Ok(jobs
        .iter()
        .zip(&local)
        .map(|(job, f)| {
            let answer = job.map.map.localize(&Query {
                features: &job.features,
                cells: job.cells.as_deref(),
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
            let (queue, extract, batch_size) = job.backbone;
            Ok(Answer {
                answer,
                queue,
                extract,
                batch_size,
                keypoints: split,
                refine_queue,
            })
        })
        .collect())
}
