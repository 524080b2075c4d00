//! The `posegnn.v1.Relocalizer` service: request validation, decoding, the hand-off to the
//! model threads, and the answer with its confidence and timings. Nothing here blocks the async
//! runtime: decoding runs on the blocking pool, the model on its own threads.

use std::collections::BTreeMap;
use std::pin::Pin;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, RwLock};
use std::time::{Duration, Instant};

use tokio::sync::{Semaphore, mpsc, oneshot};
use tokio_stream::Stream;
use tokio_stream::wrappers::ReceiverStream;
use tonic::{Request, Response, Status, Streaming};
use tracing::Instrument;

use super::batcher::{Batcher, Job, Reply};
use super::error::ServeError;
use super::maps::LoadedMap;
use super::metrics::Metrics;
use super::proto;
use super::queue::Answer;
use super::refiner::{RefineJob, Refiner};
use crate::image::DecodeLimits;
use crate::pose::Pose;

/// Per-request limits.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Limits {
    /// Largest accepted image, width * height.
    pub max_pixels: u64,
    /// Largest accepted `k`.
    pub max_k: usize,
    /// Largest accepted request message, bytes.
    pub max_message_bytes: usize,
    /// Requests admitted at once (decoding, queued or on the model); beyond it
    /// RESOURCE_EXHAUSTED.
    pub max_in_flight: usize,
    /// Images one `AddImages` call may carry.
    pub max_update_images: usize,
    /// Bytes (images and depth) one `AddImages` call may carry.
    pub max_update_bytes: usize,
}

impl Default for Limits {
    fn default() -> Self {
        Self {
            max_pixels: DecodeLimits::default().max_pixels,
            max_k: 256,
            max_message_bytes: 16 << 20,
            max_in_flight: 64,
            max_update_images: 256,
            max_update_bytes: 512 << 20,
        }
    }
}

/// What exists once the maps are loaded: one consistent set, replaced whole by a reload.
pub struct Ready {
    /// Maps by id.
    pub maps: BTreeMap<String, Arc<LoadedMap>>,
    /// Maps that failed to load, with the reason.
    pub failed: BTreeMap<String, String>,
    /// One queue per backbone instance, by [`LoadedMap::backbone`].
    pub batchers: BTreeMap<String, Arc<Batcher>>,
    /// One keypoint stage per XFeat instance, by [`LoadedMap::local`].
    pub refiners: BTreeMap<String, Arc<Refiner>>,
}

struct Inner {
    /// Every request takes a snapshot (an `Arc` clone under a short read lock) and works on
    /// it to the end, so a reload's swap never changes a map under a request in flight.
    ready: RwLock<Option<Arc<Ready>>>,
    shutting_down: AtomicBool,
    admission: Arc<Semaphore>,
    metrics: Arc<Metrics>,
    limits: Limits,
}

/// One admitted request on the in-flight gauge, for as long as it lives.
struct InFlight(prometheus_client::metrics::gauge::Gauge);

impl InFlight {
    fn new(metrics: &Metrics) -> Self {
        let g = metrics.in_flight().clone();
        g.inc();
        Self(g)
    }
}

impl Drop for InFlight {
    fn drop(&mut self) {
        self.0.dec();
    }
}

/// The gRPC service; cheap to clone.
#[derive(Clone)]
pub struct Relocalizer {
    inner: Arc<Inner>,
}

impl Relocalizer {
    /// A service that answers UNAVAILABLE until [`Relocalizer::set_ready`].
    pub fn new(limits: Limits, metrics: Arc<Metrics>) -> Self {
        Self {
            inner: Arc::new(Inner {
                ready: RwLock::new(None),
                shutting_down: AtomicBool::new(false),
                admission: Arc::new(Semaphore::new(limits.max_in_flight.max(1))),
                metrics,
                limits,
            }),
        }
    }

    /// Serves `ready` from now on, in place of what was served before (requests in flight
    /// keep the set they started with).
    pub fn set_ready(&self, ready: Ready) {
        let ready = Some(Arc::new(ready));
        // A panic elsewhere while holding the lock cannot leave the Option half-written.
        let old = std::mem::replace(
            &mut *self.inner.ready.write().unwrap_or_else(|e| e.into_inner()),
            ready,
        );
        // The old set (and any backbone thread only it used) is released outside the lock.
        drop(old);
    }

    /// New requests are refused with UNAVAILABLE from now on; admitted ones finish.
    pub fn begin_shutdown(&self) {
        self.inner.shutting_down.store(true, Ordering::SeqCst);
    }

    /// Resolves once no admitted request is in flight (after [`Relocalizer::begin_shutdown`]
    /// nothing new is admitted, so this is the end of the drain).
    pub async fn idle(&self) {
        let all = u32::try_from(self.inner.limits.max_in_flight.max(1)).unwrap_or(u32::MAX);
        // Holding every permit means every admitted request has let go of its own.
        let _all = self.inner.admission.acquire_many(all).await;
    }

    /// The limits it was started with.
    pub fn limits(&self) -> &Limits {
        &self.inner.limits
    }

    /// The set of maps being served now.
    pub fn ready(&self) -> Result<Arc<Ready>, ServeError> {
        if self.inner.shutting_down.load(Ordering::SeqCst) {
            return Err(ServeError::Unavailable(
                "the server is shutting down".into(),
            ));
        }
        self.inner
            .ready
            .read()
            .unwrap_or_else(|e| e.into_inner())
            .clone()
            .ok_or_else(|| ServeError::Unavailable("the server is still loading its maps".into()))
    }

    fn find_map(&self, id: &str) -> Result<Arc<LoadedMap>, ServeError> {
        find_map(&*self.ready()?, id)
    }

    /// Localizes one request; `deadline` comes from the call's grpc-timeout.
    async fn localize(
        &self,
        req: proto::LocalizeRequest,
        deadline: Option<Instant>,
    ) -> Result<proto::LocalizeResponse, ServeError> {
        let received = Instant::now();
        let ready = self.ready()?;
        let map = find_map(&ready, &req.map_id)?;
        let k = match req.k as usize {
            0 => None,
            k if k > self.inner.limits.max_k => {
                return Err(ServeError::InvalidArgument(format!(
                    "k = {k} exceeds the server's limit of {}",
                    self.inner.limits.max_k
                )));
            }
            k if k > map.map.len() => {
                return Err(ServeError::InvalidArgument(format!(
                    "k = {k} exceeds the map's {} training images",
                    map.map.len()
                )));
            }
            k => Some(k),
        };
        let Some(image) = req.image else {
            return Err(ServeError::InvalidArgument(
                "the request carries no image (set encoded or raw)".into(),
            ));
        };
        let _permit = self
            .inner
            .admission
            .clone()
            .try_acquire_owned()
            .map_err(|_| ServeError::Overloaded(self.inner.limits.max_in_flight))?;
        let _in_flight = InFlight::new(&self.inner.metrics);

        let limits = DecodeLimits {
            max_pixels: self.inner.limits.max_pixels,
        };
        let batcher = ready
            .batchers
            .get(&map.backbone)
            .ok_or_else(|| ServeError::Internal("map without a backbone queue".into()))?;
        let pre = map.map.manifest.preprocess;
        // The geometric stage, when the map has one and the request wants it; it needs the
        // image as sent.
        let refiner =
            match (&map.local, req.skip_refinement) {
                (Some(key), false) => Some(ready.refiners.get(key).cloned().ok_or_else(|| {
                    ServeError::Internal("map without its keypoint stage".into())
                })?),
                _ => None,
            };
        let keep = refiner.is_some();
        let camera_request = req.camera;
        let (input, image, camera) = tokio::task::spawn_blocking(move || {
            let (input, size, rgb) = model_input(image, limits, pre, keep)?;
            let camera = match camera_request {
                Some(c) => Some(camera_of(&c, size)?),
                None => None,
            };
            Ok::<_, ServeError>((input, rgb, camera))
        })
        .await
        .map_err(|e| ServeError::Internal(format!("decode task: {e}")))??;
        let decode = received.elapsed();
        self.inner.metrics.stage("decode", decode);

        let (tx, rx) = oneshot::channel();
        // A refined query enters the keypoint queue first (so a full one refuses it before
        // its backbone pass), and both passes run at once; its keypoint thread answers.
        let reply = match image.zip(refiner) {
            Some((image, refiner)) => {
                let (global, from_backbone) = oneshot::channel();
                refiner
                    .submit(RefineJob {
                        image,
                        global: from_backbone,
                        map: map.clone(),
                        k,
                        camera,
                        deadline,
                        enqueued: Instant::now(),
                        reply: tx,
                    })
                    .map_err(|refused| {
                        self.inner.metrics.stage("refine_refused", Duration::ZERO);
                        refused.0
                    })?;
                Reply::Refine(global)
            }
            None => Reply::Answer(tx),
        };
        batcher.submit(Job {
            input,
            camera,
            refine_requested: !req.skip_refinement,
            map: map.clone(),
            k,
            deadline,
            enqueued: Instant::now(),
            reply,
        })?;
        let answer = match deadline {
            Some(d) => tokio::time::timeout_at(d.into(), rx)
                .await
                .map_err(|_| ServeError::DeadlineExceeded)?,
            None => rx.await,
        }
        .map_err(|_| ServeError::Internal("the model thread dropped the request".into()))??;
        let total = received.elapsed();
        self.inner.metrics.stage("queue", answer.queue);
        self.inner.metrics.stage("total", total);
        Ok(response(
            &map,
            answer,
            decode,
            total,
            req.return_neighbors,
            req.request_id,
            req.capture_timestamp_ns,
        ))
    }

    /// Runs [`Relocalizer::localize`] in a span and counts the outcome.
    async fn localize_counted(
        &self,
        req: proto::LocalizeRequest,
        deadline: Option<Instant>,
    ) -> Result<proto::LocalizeResponse, Status> {
        let map_label = if req.map_id.is_empty() {
            self.find_map("").map(|m| m.id.clone()).unwrap_or_default()
        } else {
            req.map_id.clone()
        };
        let span = tracing::info_span!("localize", request_id = %req.request_id, map = %map_label);
        let result = self.localize(req, deadline).instrument(span.clone()).await;
        let code = match &result {
            Ok(_) => tonic::Code::Ok,
            Err(e) => e.code(),
        };
        span.in_scope(|| match &result {
            Ok(r) => tracing::debug!(
                total_us = r.timing.as_ref().map(|t| t.total_us),
                "localized"
            ),
            Err(e) if e.code() == tonic::Code::Internal => tracing::error!("{e}"),
            Err(e) => tracing::info!(code = ?e.code(), "{e}"),
        });
        self.inner.metrics.request(&map_label, code);
        result.map_err(Status::from)
    }
}

/// The map a request names in `ready`; an empty id means the only map, if there is one.
/// The header a gateway routes on (deploy/: one GRPCRoute per map group): the map a call is
/// for. The tools send it; the server checks it against the body.
pub const MAP_HEADER: &str = "x-posegnn-map";

/// The map a call is for: the body's `map_id`, or the routing header's when the body leaves
/// it empty; a header that names another map than the body is refused (INVALID_ARGUMENT),
/// since the gateway routed the call by the header.
pub fn routed_map_id(
    metadata: &tonic::metadata::MetadataMap,
    body: &str,
) -> Result<String, ServeError> {
    let Some(value) = metadata.get(MAP_HEADER) else {
        return Ok(body.to_string());
    };
    let header = value
        .to_str()
        .map_err(|_| ServeError::InvalidArgument(format!("the {MAP_HEADER} header is not text")))?;
    if body.is_empty() || body == header {
        Ok(header.to_string())
    } else {
        Err(ServeError::InvalidArgument(format!(
            "the {MAP_HEADER} header names map {header:?} but the request names {body:?}"
        )))
    }
}

pub(super) fn find_map(ready: &Ready, id: &str) -> Result<Arc<LoadedMap>, ServeError> {
    if id.is_empty() {
        // "The only map" only when no other map was meant to be there: with one failed,
        // an empty id could silently answer from the wrong map.
        if ready.maps.len() == 1
            && ready.failed.is_empty()
            && let Some(m) = ready.maps.values().next()
        {
            return Ok(m.clone());
        }
        let ids: Vec<&str> = ready.maps.keys().map(String::as_str).collect();
        return Err(ServeError::NotFound(format!(
            "map_id is empty but {} maps are loaded ({}); name one",
            ids.len(),
            ids.join(", ")
        )));
    }
    if let Some(reason) = ready.failed.get(id) {
        return Err(ServeError::NotFound(format!(
            "map {id:?} is not loaded: it failed to load: {reason}"
        )));
    }
    ready
        .maps
        .get(id)
        .cloned()
        .ok_or_else(|| ServeError::NotFound(format!("no map {id:?} is loaded")))
}

/// The backbone's input (normalised, resized), the image's size, and the decoded image when kept
/// for the keypoint stage.
pub type ModelInput = (Vec<f32>, (u32, u32), Option<image::RgbImage>);

/// A request's image as the backbone's input: decoded within `limits`, resized and normalised
/// by `pre`; its size; and (with `keep`) the decoded image for the keypoints. Everything a
/// request's bytes can reach before the model runs.
pub fn model_input(
    image: proto::localize_request::Image,
    limits: DecodeLimits,
    pre: crate::image::Preprocess,
    keep: bool,
) -> Result<ModelInput, ServeError> {
    let rgb = match image {
        proto::localize_request::Image::Encoded(bytes) => crate::image::decode(&bytes, limits)?,
        proto::localize_request::Image::Raw(raw) => {
            crate::image::from_raw_rgb8(raw.rgb8, raw.width, raw.height, limits)?
        }
    };
    let mut input = Vec::new();
    pre.to_chw(&rgb, &mut input)?;
    let size = rgb.dimensions();
    Ok((input, size, keep.then_some(rgb)))
}

/// The request's camera for its image of `(width, height)`, refused where no camera could be
/// it.
pub fn camera_of(
    c: &proto::CameraIntrinsics,
    (width, height): (u32, u32),
) -> Result<crate::geometry::Camera, ServeError> {
    let camera = crate::geometry::Camera {
        width,
        height,
        fx: c.fx,
        fy: c.fy,
        cx: c.cx,
        cy: c.cy,
        k1: c.k1,
        k2: c.k2,
    };
    camera
        .validate()
        .map_err(|e| ServeError::InvalidArgument(format!("camera: {e}")))?;
    Ok(camera)
}

fn vector(v: [f64; 3]) -> proto::Vector3 {
    proto::Vector3 {
        x: v[0],
        y: v[1],
        z: v[2],
    }
}

/// A pose as the protocol carries it.
pub fn pose(p: &Pose) -> proto::Pose {
    let [w, x, y, z] = p.rotation;
    proto::Pose {
        position: Some(vector(p.position)),
        orientation: Some(proto::Quaternion { w, x, y, z }),
    }
}

fn micros(d: Duration) -> u64 {
    d.as_micros().min(u128::from(u64::MAX)) as u64
}

fn response(
    map: &LoadedMap,
    answer: Answer,
    decode: Duration,
    total: Duration,
    return_neighbors: bool,
    request_id: String,
    capture_timestamp_ns: i64,
) -> proto::LocalizeResponse {
    let loc = &answer.answer.coarse;
    let training = map.map.poses();
    let positions: Vec<[f64; 3]> = loc
        .neighbors
        .iter()
        .map(|n| training[n.index].position)
        .collect();
    let k = positions.len().max(1) as f64;
    let centroid: [f64; 3] =
        std::array::from_fn(|a| positions.iter().map(|p| p[a]).sum::<f64>() / k);
    let neighbor_spread_m = (positions
        .iter()
        .map(|p| (0..3).map(|a| (p[a] - centroid[a]).powi(2)).sum::<f64>())
        .sum::<f64>()
        / k)
        .sqrt();
    let nearest = loc.neighbors.first().map_or(f32::INFINITY, |n| n.distance);
    let threshold = map.map.manifest.training.low_confidence_distance;
    let status = if nearest <= threshold {
        proto::confidence::Status::Ok
    } else {
        proto::confidence::Status::LowConfidence
    };
    let ids = map.map.frame_ids();
    proto::LocalizeResponse {
        pose: Some(pose(&answer.answer.pose)),
        confidence: Some(proto::Confidence {
            status: status as i32,
            nearest_distance: nearest,
            low_confidence_distance: threshold,
            neighbor_spread_m,
            ensemble_spread_m: loc.spread_m,
        }),
        neighbors: if return_neighbors {
            loc.neighbors
                .iter()
                .map(|n| proto::Neighbor {
                    frame_id: ids.get(n.index).cloned().unwrap_or_default(),
                    distance: n.distance,
                })
                .collect()
        } else {
            Vec::new()
        },
        timing: Some(proto::Timing {
            decode_us: micros(decode),
            queue_us: micros(answer.queue),
            extract_us: micros(answer.extract),
            search_us: micros(answer.answer.timings.search),
            graph_us: micros(answer.answer.timings.graph),
            total_us: micros(total),
            keypoints_us: micros(answer.keypoints.network + answer.keypoints.detection),
            xfeat_us: micros(answer.keypoints.network),
            detection_us: micros(answer.keypoints.detection),
            matching_us: micros(answer.answer.timings.matching),
            pose_us: micros(answer.answer.timings.pose),
            refine_queue_us: micros(answer.refine_queue),
            refine_wait_us: micros(answer.refine_wait),
        }),
        coarse_pose: Some(pose(&loc.pose)),
        refinement: Some(refinement(map, &answer.answer)),
        pose_covariance: answer.answer.covariance.iter().flatten().copied().collect(),
        map_id: map.id.clone(),
        map_version: map.map.version().to_string(),
        request_id,
        capture_timestamp_ns,
        batch_size: answer.batch_size as u32,
    }
}

/// The refinement block of an answer.
fn refinement(map: &LoadedMap, a: &crate::map::Answer) -> proto::Refinement {
    use crate::map::{Coarse, Status as S};
    use proto::refinement::Status as P;
    let (status, message) = match &a.status {
        S::Refined => (P::Refined, String::new()),
        S::Coarse(c) => match c {
            Coarse::NotRequested => (P::NotRequested, "refinement skipped by the request".into()),
            Coarse::NoGeometry => (
                P::NoGeometry,
                "the map has no geometry: coarse pose only".into(),
            ),
            Coarse::NoKeypoints => (P::NoKeypoints, "the image gave no keypoints".into()),
            Coarse::TooFewMatches { matches, need } => (
                P::TooFewMatches,
                format!("{matches} matches with the candidate map images, {need} needed"),
            ),
            Coarse::TooFewInliers { inliers, need } => (
                P::TooFewInliers,
                format!("the pose found has {inliers} inliers, {need} needed"),
            ),
            Coarse::WeakFirstPass { inliers, need } => (
                P::WeakFirstPass,
                format!(
                    "the first pass (against the images found by global features) has {inliers} inliers, {need} needed"
                ),
            ),
            Coarse::Uncertain { sigma_m, max_m } => (
                P::Uncertain,
                format!(
                    "the inliers hold the position to {:.1} mm (normal equations), at most {:.1} mm allowed",
                    1e3 * sigma_m,
                    1e3 * max_m
                ),
            ),
            Coarse::Unlikely { score, threshold } => (
                P::Unlikely,
                format!(
                    "the map's verdict model scores the evidence {score:.2}, at least {threshold:.2} needed"
                ),
            ),
            Coarse::NoPose(why) => (P::NoPose, why.clone()),
            Coarse::PassesDisagree {
                m,
                deg,
                max_m,
                max_deg,
            } => (
                P::PassesDisagree,
                format!(
                    "matching by projection moved the pose {:.1} cm / {deg:.2} deg from the mutual matches' pose (at most {:.1} cm / {max_deg:.2} deg)",
                    100.0 * m,
                    100.0 * max_m
                ),
            ),
        },
    };
    let ids = map.map.frame_ids();
    let ev = a.evidence.as_ref();
    proto::Refinement {
        status: status as i32,
        message,
        matches: ev.map_or(0, |e| e.matches as u32),
        inliers: ev.map_or(0, |e| e.inliers as u32),
        inlier_ratio: ev.map_or(0.0, |e| e.inlier_ratio),
        reprojection_rms_px: ev.map_or(0.0, |e| e.rms_px),
        images_matched: ev
            .map(|e| {
                e.images
                    .iter()
                    .filter_map(|&i| ids.get(i).cloned())
                    .collect()
            })
            .unwrap_or_default(),
        min_inliers: map
            .map
            .manifest
            .geometry
            .as_ref()
            .map_or(0, |g| g.refine.min_inliers as u32),
        unverified_pose: match (&a.status, ev.and_then(|e| e.pose)) {
            (
                S::Coarse(
                    Coarse::TooFewInliers { .. }
                    | Coarse::PassesDisagree { .. }
                    | Coarse::WeakFirstPass { .. }
                    | Coarse::Uncertain { .. }
                    | Coarse::Unlikely { .. },
                ),
                Some(p),
            ) => Some(pose(&p)),
            _ => None,
        },
        passes: ev.map_or(0, |e| e.passes as u32),
        first_pass_inliers: ev.map_or(0, |e| e.first_inliers as u32),
        position_sigma_m: ev
            .map(|e| e.position_sigma_m)
            .filter(|s| s.is_finite())
            .unwrap_or(0.0),
        unverified_served: a.unverified_served(),
        view_distance_m: ev.map(|e| e.view_distance_m).filter(|d| d.is_finite()),
    }
}

fn metrics_of(m: &crate::metrics::Metrics) -> proto::Metrics {
    proto::Metrics {
        n: m.n as u32,
        median_translation_m: m.median_translation_m,
        median_rotation_deg: m.median_rotation_deg,
        mean_translation_m: m.mean_translation_m,
        mean_rotation_deg: m.mean_rotation_deg,
        within_5cm_5deg: m.within_5cm_5deg,
        within_10cm_10deg: m.within_10cm_10deg,
        within_2cm_2deg: m.within_2cm_2deg,
    }
}

/// The description ListMaps and GetMap return.
pub fn map_info(m: &LoadedMap) -> proto::MapInfo {
    let man = &m.map.manifest;
    let t = &man.training;
    let geo = man.geometry.as_ref();
    let camera_to_pose = geo.map_or(IDENTITY, |g| g.camera_to_pose);
    proto::MapInfo {
        map_id: m.id.clone(),
        map_version: m.map.version().to_string(),
        backbone: man.backbone.name().to_string(),
        weights_sha256: man.weights_sha256.clone(),
        k: man.k as u32,
        model_kind: man.train.kind.name().to_string(),
        ensemble: man.train.ensemble as u32,
        n_training_images: m.map.len() as u32,
        training_bounds: Some(proto::BoundingBox {
            min: Some(vector(t.position_min)),
            max: Some(vector(t.position_max)),
        }),
        final_loss: t.final_loss,
        training_seconds: t.seconds,
        validation: man.validation.as_ref().map(|v| metrics_of(&v.model)),
        validation_nearest_neighbor: man
            .validation
            .as_ref()
            .map(|v| metrics_of(&v.baselines.nearest_neighbor)),
        search: m.map.search_kind().to_string(),
        library_version: man.library_version.clone(),
        format_version: man.format_version,
        has_geometry: m.map.points().is_some(),
        keypoints_per_image: geo.map_or(0, |g| g.keypoints_per_image as u32),
        points_per_image: geo.map_or(0.0, |g| g.stats.points_per_image),
        geometry_bytes_per_image: geo.map_or(0.0, |g| g.stats.bytes_per_image),
        points_from: geo
            .map(|g| match g.source {
                crate::map::points::PointSource::Depth { model } => match model {
                    crate::dataset::depth::DepthModel::Calibrated => "depth (calibrated)",
                    crate::dataset::depth::DepthModel::Registered => "depth (registered)",
                },
                crate::map::points::PointSource::Triangulated => "triangulated",
            })
            .unwrap_or_default()
            .to_string(),
        descriptors: geo
            .map(|g| format!("{:?}", g.descriptors).to_lowercase())
            .unwrap_or_default(),
        min_inliers: geo.map_or(0, |g| g.refine.min_inliers as u32),
        validation_refined: man
            .validation
            .as_ref()
            .and_then(|v| v.refined.as_ref())
            .map(|r| metrics_of(&r.answer)),
        camera_to_pose: camera_to_pose.iter().flatten().copied().collect(),
        pose_frame: if camera_to_pose == IDENTITY {
            "image camera"
        } else {
            "another camera rigidly attached to the image camera (camera_to_pose)"
        }
        .to_string(),
    }
}

const IDENTITY: [[f64; 4]; 4] = [
    [1.0, 0.0, 0.0, 0.0],
    [0.0, 1.0, 0.0, 0.0],
    [0.0, 0.0, 1.0, 0.0],
    [0.0, 0.0, 0.0, 1.0],
];

/// The call's deadline from its `grpc-timeout` header (`<digits><H|M|S|m|u|n>`), moved a tenth
/// of the timeout (at most 25 ms) earlier: tonic's own timeout layer answers CANCELLED at the
/// exact deadline, and the client should get DEADLINE_EXCEEDED from us first (with 10 ms a
/// loaded 2-core host answered late enough for the client's timer to win: tests/server.rs).
pub fn deadline_of<T>(req: &Request<T>) -> Option<Instant> {
    let value = req.metadata().get("grpc-timeout")?.to_str().ok()?;
    let (digits, unit) = value.split_at(value.len().checked_sub(1)?);
    let n: u64 = digits.parse().ok()?;
    let d = match unit {
        "H" => Duration::from_secs(n.saturating_mul(3600)),
        "M" => Duration::from_secs(n.saturating_mul(60)),
        "S" => Duration::from_secs(n),
        "m" => Duration::from_millis(n),
        "u" => Duration::from_micros(n),
        "n" => Duration::from_nanos(n),
        _ => return None,
    };
    let margin = (d / 10).min(Duration::from_millis(25));
    Instant::now().checked_add(d - margin)
}

/// Frames a stream may have in the pipeline before the reader waits for answers.
const STREAM_PIPELINE: usize = 8;

type ResponseStream =
    Pin<Box<dyn Stream<Item = Result<proto::LocalizeResponse, Status>> + Send + 'static>>;

#[tonic::async_trait]
impl proto::relocalizer_server::Relocalizer for Relocalizer {
    async fn localize(
        &self,
        request: Request<proto::LocalizeRequest>,
    ) -> Result<Response<proto::LocalizeResponse>, Status> {
        let deadline = deadline_of(&request);
        let (metadata, _, mut body) = request.into_parts();
        body.map_id = routed_map_id(&metadata, &body.map_id)?;
        self.localize_counted(body, deadline)
            .await
            .map(Response::new)
    }

    type LocalizeStreamStream = ResponseStream;

    async fn localize_stream(
        &self,
        request: Request<Streaming<proto::LocalizeRequest>>,
    ) -> Result<Response<Self::LocalizeStreamStream>, Status> {
        let deadline = deadline_of(&request);
        let (metadata, _, mut incoming) = request.into_parts();
        // Frames are localized concurrently (so they can share batches) but answered in order:
        // the reader queues each frame's task, the writer awaits them first to last.
        let (task_tx, mut task_rx) = mpsc::channel(STREAM_PIPELINE);
        let (out_tx, out_rx) = mpsc::channel(STREAM_PIPELINE);
        let service = self.clone();
        tokio::spawn(async move {
            loop {
                let next = match incoming.message().await {
                    Ok(Some(mut req)) => match routed_map_id(&metadata, &req.map_id) {
                        Ok(id) => {
                            req.map_id = id;
                            let s = service.clone();
                            Ok(tokio::spawn(async move {
                                s.localize_counted(req, deadline).await
                            }))
                        }
                        Err(e) => Err(Status::from(e)),
                    },
                    Ok(None) => break,
                    Err(status) => Err(status),
                };
                let failed = next.is_err();
                if task_tx.send(next).await.is_err() || failed {
                    break;
                }
            }
        });
        tokio::spawn(async move {
            while let Some(next) = task_rx.recv().await {
                let answer = match next {
                    Ok(task) => task
                        .await
                        .unwrap_or_else(|e| Err(Status::internal(format!("stream task: {e}")))),
                    Err(status) => Err(status),
                };
                let failed = answer.is_err();
                if out_tx.send(answer).await.is_err() || failed {
                    break;
                }
            }
        });
        Ok(Response::new(Box::pin(ReceiverStream::new(out_rx))))
    }

    async fn list_maps(
        &self,
        _request: Request<proto::ListMapsRequest>,
    ) -> Result<Response<proto::ListMapsResponse>, Status> {
        let ready = self.ready()?;
        Ok(Response::new(proto::ListMapsResponse {
            maps: ready.maps.values().map(|m| map_info(m)).collect(),
        }))
    }

    async fn get_map(
        &self,
        request: Request<proto::GetMapRequest>,
    ) -> Result<Response<proto::MapInfo>, Status> {
        let id = routed_map_id(request.metadata(), &request.get_ref().map_id)?;
        if id.is_empty() {
            return Err(ServeError::InvalidArgument("map_id is empty".into()).into());
        }
        let map = self.find_map(&id)?;
        Ok(Response::new(map_info(&map)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn grpc_timeout_headers_parse() {
        let with = |v: &str| {
            let mut r = Request::new(());
            r.metadata_mut().insert("grpc-timeout", v.parse().unwrap());
            deadline_of(&r).map(|d| d.saturating_duration_since(Instant::now()))
        };
        let near = |d: Option<Duration>, want: Duration| {
            d.is_some_and(|d| {
                d <= want
                    && want - d
                        <= (want / 10).min(Duration::from_millis(25)) + Duration::from_millis(50)
            })
        };
        assert!(near(with("250m"), Duration::from_millis(250)));
        assert!(near(with("2S"), Duration::from_secs(2)));
        assert!(near(with("1M"), Duration::from_secs(60)));
        assert!(near(with("1500u"), Duration::from_micros(1500)));
        assert!(with("10x").is_none());
        assert!(with("m").is_none());
        assert!(deadline_of(&Request::new(())).is_none());
    }
}
