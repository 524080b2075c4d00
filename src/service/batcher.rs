//! The model side of the service: one thread per backbone, fed by a bounded queue that forms
//! batches (as in text-embeddings-inference). The async gRPC layer only ever enqueues a job and
//! awaits its answer; every forward pass, search and graph product happens here. A refined
//! query's answer comes from its keypoint thread (`refiner`), which this thread sends the
//! query's global features.

use std::panic::AssertUnwindSafe;
use std::sync::Arc;
use std::sync::mpsc::TrySendError;
use std::time::{Duration, Instant};

use candle_core::{Device, Tensor};
use tokio::sync::oneshot;

use super::error::ServeError;
use super::maps::LoadedMap;
use super::metrics::Metrics;
use super::queue::{
    self, Answer, BatchConfig, Global, GlobalSender, Inbox, Next as Taken, Outbox, panic_message,
};
use crate::backbone::Backbone;

/// One preprocessed image waiting for its pose.
pub struct Job {
    /// The backbone input, planar CHW f32.
    pub input: Vec<f32>,
    /// The query's camera, when the request gave one.
    pub camera: Option<crate::geometry::Camera>,
    /// False when the request asked for the coarse pose only.
    pub refine_requested: bool,
    /// The map to localize in (its backbone is this queue's).
    pub map: Arc<LoadedMap>,
    /// Neighbour count override.
    pub k: Option<usize>,
    /// Past this instant the job is answered DEADLINE_EXCEEDED instead of computed.
    pub deadline: Option<Instant>,
    /// When the job entered the queue.
    pub enqueued: Instant,
    /// Where the outcome goes; a dropped receiver means nobody waits for it any more.
    pub reply: Reply,
}

/// Where a job's outcome goes.
pub enum Reply {
    /// The coarse answer, to the client.
    Answer(oneshot::Sender<Result<Answer, ServeError>>),
    /// The global features, to the keypoint thread that refines the query and answers it.
    Refine(GlobalSender),
}

impl Reply {
    /// Whether nobody waits for the outcome: the client went away, or the keypoint thread
    /// gave the query up (its deadline passed, or its client went away).
    fn is_closed(&self) -> bool {
        match self {
            Reply::Answer(tx) => tx.is_closed(),
            Reply::Refine(tx) => tx.is_closed(),
        }
    }

    /// Sends why the job was not computed.
    fn fail(self, e: ServeError) {
        match self {
            Reply::Answer(tx) => {
                let _ = tx.send(Err(e));
            }
            Reply::Refine(tx) => {
                let _ = tx.send(Err(e));
            }
        }
    }
}

/// A map update's image through the served backbone, at a lower priority than requests.
pub struct FeatureJob {
    /// The backbone input, planar CHW f32.
    pub input: Vec<f32>,
    /// The pooled features, or why not.
    pub reply: std::sync::mpsc::SyncSender<Result<Vec<f32>, ServeError>>,
}

/// The sending side of one backbone's queue.
pub struct Batcher {
    tx: Outbox<Job, FeatureJob>,
    metrics: Arc<Metrics>,
    capacity: usize,
}

impl Batcher {
    /// Starts the backbone's thread. It ends when the last `Batcher` handle is dropped and the
    /// queue has drained.
    pub fn spawn(
        name: &str,
        backbone: Box<dyn Backbone>,
        config: BatchConfig,
        metrics: Arc<Metrics>,
    ) -> std::io::Result<Self> {
        let (tx, rx) = queue::queue(config.capacity);
        let rx = rx.with_company(metrics.in_flight().clone());
        let worker_metrics = metrics.clone();
        std::thread::Builder::new()
            .name(format!("model-{name}"))
            .spawn(move || run(rx, backbone.as_ref(), config, &worker_metrics))?;
        Ok(Self {
            tx,
            metrics,
            capacity: config.capacity,
        })
    }

    /// Enqueues a job, or refuses it at once when the queue is full.
    pub fn submit(&self, job: Job) -> Result<(), ServeError> {
        self.metrics.queue_depth().inc();
        match self.tx.submit(job) {
            Ok(()) => Ok(()),
            Err(e) => {
                self.metrics.queue_depth().dec();
                Err(match e {
                    TrySendError::Full(_) => ServeError::Overloaded(self.capacity),
                    TrySendError::Disconnected(_) => {
                        ServeError::Unavailable("the model thread has stopped".into())
                    }
                })
            }
        }
    }

    /// The pooled features of one preprocessed image (a map update's), computed by this
    /// backbone's thread when no request is queued; blocks the calling (blocking-pool)
    /// thread until then. Refused with RESOURCE_EXHAUSTED when the side slots are taken.
    pub fn features(&self, input: Vec<f32>) -> Result<Vec<f32>, ServeError> {
        let (reply, rx) = std::sync::mpsc::sync_channel(1);
        self.tx.submit_side(FeatureJob { input, reply })?;
        queue::wait_side(rx, "backbone")
    }
}

fn run(
    mut rx: Inbox<Job, FeatureJob>,
    backbone: &dyn Backbone,
    config: BatchConfig,
    metrics: &Metrics,
) {
    while let Some(next) = rx.next(config) {
        let jobs = match next {
            Taken::Batch(jobs) => jobs,
            Taken::Side(side) => {
                let outcome = queue::guarded("model", || side_features(backbone, &side.input));
                let _ = side.reply.send(outcome);
                continue;
            }
        };
        metrics.queue_depth().dec_by(jobs.len() as i64);
        let now = Instant::now();
        let live: Vec<Job> = jobs
            .into_iter()
            .filter_map(|j| {
                if j.reply.is_closed() {
                    return None; // the client went away: not worth a forward pass
                }
                if j.deadline.is_some_and(|d| d <= now) {
                    j.reply.fail(ServeError::DeadlineExceeded);
                    return None;
                }
                Some(j)
            })
            .collect();
        if live.is_empty() {
            continue;
        }
        // A panic in one batch must not take the thread (and every later request) with it.
        let outcome =
            std::panic::catch_unwind(AssertUnwindSafe(|| forward(backbone, &live, metrics)));
        match outcome {
            Ok(Ok(answers)) => {
                for (job, outcome) in live.into_iter().zip(answers) {
                    match (job.reply, outcome) {
                        (Reply::Answer(tx), Next::Done(a)) => {
                            let _ = tx.send(*a);
                        }
                        (Reply::Refine(tx), Next::Refine(global)) => {
                            let _ = tx.send(Ok(global));
                        }
                        (reply, _) => reply.fail(ServeError::Internal(
                            "a backbone outcome for the wrong stage".into(),
                        )),
                    }
                }
            }
            Ok(Err(e)) => {
                tracing::error!("backbone pass failed: {e}");
                for job in live {
                    job.reply.fail(e.clone());
                }
            }
            Err(panic) => {
                let what = panic_message(panic.as_ref());
                tracing::error!("model thread caught a panic: {what}");
                for job in live {
                    job.reply
                        .fail(ServeError::Internal(format!("model panic: {what}")));
                }
            }
        }
    }
}

/// One image's pooled features, batch of one.
fn side_features(backbone: &dyn Backbone, input: &[f32]) -> Result<Vec<f32>, ServeError> {
    let pre = backbone.preprocess();
    let (h, w) = (pre.height as usize, pre.width as usize);
    let internal = |e: &dyn std::fmt::Display| ServeError::Internal(e.to_string());
    if input.len() != 3 * h * w {
        return Err(ServeError::Internal(format!(
            "input of {} values for a {h}x{w} backbone",
            input.len()
        )));
    }
    let x = Tensor::from_slice(input, (1, 3, h, w), &Device::Cpu).map_err(|e| internal(&e))?;
    backbone
        .forward(&x)
        .map_err(|e| internal(&e))
        .and_then(|f| {
            (f.pooled.flatten_all().and_then(|p| p.to_vec1::<f32>())).map_err(|e| internal(&e))
        })
}

/// What becomes of a job after the backbone pass.
enum Next {
    /// Answered here (coarse). Boxed: an answer is ~10x the size of the global share.
    Done(Box<Result<Answer, ServeError>>),
    /// The global share, for the keypoint thread that refines the query.
    Refine(Global),
}

/// One backbone pass over the batch, then each job's search and graph step, or its global
/// share for the geometric stage.
fn forward(
    backbone: &dyn Backbone,
    jobs: &[Job],
    metrics: &Metrics,
) -> Result<Vec<Next>, ServeError> {
    let start = Instant::now();
    let pre = backbone.preprocess();
    let (h, w) = (pre.height as usize, pre.width as usize);
    let mut data = Vec::with_capacity(jobs.len() * 3 * h * w);
    for j in jobs {
        if j.input.len() != 3 * h * w {
            return Err(ServeError::Internal(format!(
                "input of {} values for a {h}x{w} backbone",
                j.input.len()
            )));
        }
        data.extend_from_slice(&j.input);
    }
    let internal = |e: &dyn std::fmt::Display| ServeError::Internal(e.to_string());
    let batch =
        Tensor::from_vec(data, (jobs.len(), 3, h, w), &Device::Cpu).map_err(|e| internal(&e))?;
    let out = backbone.forward(&batch).map_err(|e| internal(&e))?;
    let pooled = out.pooled.to_vec2::<f32>().map_err(|e| internal(&e))?;
    // Graph-pose maps read the feature map's cells too; node-pose maps never pay for them.
    let cells = jobs
        .iter()
        .enumerate()
        .map(|(i, job)| {
            job.map
                .map
                .cells_per_image()
                .map(|_| {
                    out.map
                        .get(i)
                        .and_then(|m| crate::model::graph_pose::cells(&m))
                        .and_then(|c| c.flatten_all())
                        .and_then(|c| c.to_vec1::<f32>())
                        .map_err(|e| internal(&e))
                })
                .transpose()
        })
        .collect::<Result<Vec<_>, _>>()?;
    let extract = start.elapsed();
    metrics.batch(jobs.len());
    metrics.stage("extract", extract);
    Ok(jobs
        .iter()
        .zip(pooled)
        .zip(cells)
        .map(|((job, feature), cells)| {
            let queue = start.saturating_duration_since(job.enqueued);
            if matches!(job.reply, Reply::Refine(_)) {
                return Next::Refine(Global {
                    features: feature,
                    cells,
                    queue,
                    extract,
                    batch_size: jobs.len(),
                });
            }
            Next::Done(Box::new(coarse(
                job,
                &feature,
                cells.as_deref(),
                queue,
                extract,
                jobs.len(),
                metrics,
            )))
        })
        .collect())
}

/// The coarse answer of a job that is not refined.
fn coarse(
    job: &Job,
    feature: &[f32],
    cells: Option<&[f32]>,
    queue: Duration,
    extract: Duration,
    batch_size: usize,
    metrics: &Metrics,
) -> Result<Answer, ServeError> {
    let answer = job.map.map.localize(&crate::map::Query {
        features: feature,
        cells,
        local: None,
        camera: job.camera,
        // Without local features this answers NO_GEOMETRY for a map without any, and
        // NOT_REQUESTED where the request skipped refinement.
        options: crate::map::QueryOptions {
            k: job.k,
            refine: job.refine_requested,
            settings: None,
        },
    })?;
    metrics.stage("search", answer.timings.search);
    metrics.stage("graph", answer.timings.graph);
    Ok(Answer {
        answer,
        queue,
        extract,
        batch_size,
        keypoints: crate::local::ExtractTimings::default(),
        refine_queue: Duration::ZERO,
        refine_wait: Duration::ZERO,
    })
}
