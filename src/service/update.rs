//! `Admin/AddImages` and `Admin/RemoveImages`: a map grown (or shrunk) while it is served. The
//! call's images are checked whole first (all or nothing), then one blocking task loads the
//! map from disk, computes the images' features and keypoints with the serving threads'
//! networks (through their queues, after any queued request; RESOURCE_EXHAUSTED when those are
//! full; the map's own weights loaded instead only where the map on disk names other weights
//! than the served one), runs `Map::add_images`, and writes the new version into the maps directory (its
//! manifest's rename is the commit); the reload that follows swaps it in like any other
//! changed map, so requests in flight finish on the version they started with.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use candle_core::{Device, Tensor};

use super::batcher::Batcher;
use super::error::ServeError;
use super::grpc::{Limits, camera_of, model_input};
use super::maps::{self, LoadOptions, Outcome};
use super::proto;
use super::refiner::Refiner;
use super::reload::Reloader;
use crate::image::DecodeLimits;
use crate::map::{Map, NewImage, UpdateReport};
use crate::pose::Pose;

/// One checked image of an AddImages call, not yet through the networks.
struct Checked {
    id: String,
    pose: Pose,
    image: Vec<u8>,
    camera: Option<proto::CameraIntrinsics>,
    depth_png: Vec<u8>,
}

/// Reads the whole stream within the call limits, and checks what can be checked without the
/// map: one map id, frame ids, poses.
pub async fn collect(
    mut stream: tonic::Streaming<proto::AddImageRequest>,
    limits: &Limits,
) -> Result<(String, Vec<proto::AddImageRequest>), ServeError> {
    let mut items = Vec::new();
    let mut bytes = 0usize;
    while let Some(m) = stream
        .message()
        .await
        .map_err(|s| ServeError::InvalidArgument(format!("the image stream: {}", s.message())))?
    {
        bytes += m.image.len() + m.depth_png.len();
        if items.len() >= limits.max_update_images {
            return Err(ServeError::TooLarge(format!(
                "more than {} images in one AddImages call (--update-max-images)",
                limits.max_update_images
            )));
        }
        if bytes > limits.max_update_bytes {
            return Err(ServeError::TooLarge(format!(
                "more than {} bytes in one AddImages call (--update-max-bytes)",
                limits.max_update_bytes
            )));
        }
        items.push(m);
    }
    let Some(first) = items.first() else {
        return Err(ServeError::InvalidArgument(
            "the call carries no image".into(),
        ));
    };
    let map_id = first.map_id.clone();
    if let Some(other) = items.iter().find(|m| m.map_id != map_id) {
        return Err(ServeError::InvalidArgument(format!(
            "{}: one call updates one map ({:?}, not {:?})",
            other.frame_id, map_id, other.map_id
        )));
    }
    Ok((map_id, items))
}

fn check(m: proto::AddImageRequest) -> Result<Checked, ServeError> {
    let bad = |why: String| ServeError::InvalidArgument(format!("{}: {why}", m.frame_id));
    if m.frame_id.is_empty() || m.frame_id.contains('\n') {
        return Err(ServeError::InvalidArgument(
            "every image needs a frame id of one non-empty line".into(),
        ));
    }
    let Some(p) = &m.pose else {
        return Err(bad("no pose".into()));
    };
    let (Some(t), Some(q)) = (&p.position, &p.orientation) else {
        return Err(bad("a pose needs a position and an orientation".into()));
    };
    let values = [t.x, t.y, t.z, q.w, q.x, q.y, q.z];
    if values.iter().any(|v| !v.is_finite()) {
        return Err(bad("the pose is not finite".into()));
    }
    // A quaternion far from unit length is not a rotation the client meant: refuse it rather
    // than normalise it silently.
    let norm = (q.w * q.w + q.x * q.x + q.y * q.y + q.z * q.z).sqrt();
    if (norm - 1.0).abs() > 1e-3 {
        return Err(bad(format!(
            "the orientation is not a rotation (quaternion norm {norm})"
        )));
    }
    let pose = Pose::new([t.x, t.y, t.z], [q.w, q.x, q.y, q.z]).map_err(|e| bad(e.to_string()))?;
    if m.image.is_empty() {
        return Err(bad("no image".into()));
    }
    Ok(Checked {
        id: m.frame_id,
        pose,
        image: m.image,
        camera: m.camera,
        depth_png: m.depth_png,
    })
}

/// The serving threads' networks of the map being updated: the backbone queue and, for a map
/// with geometry, the keypoint stage, with the weights' SHA-256 they were loaded for.
pub struct Served {
    batcher: Arc<Batcher>,
    refiner: Option<Arc<Refiner>>,
    weights_sha256: String,
    xfeat_sha256: Option<String>,
}

/// Networks an update computes with.
enum Networks {
    /// The serving threads' (through their queues, after the requests).
    Served(Served),
    /// Its own, loaded for this update.
    Own(
        Box<dyn crate::backbone::Backbone>,
        Option<Box<crate::local::Extractor>>,
    ),
}

impl Networks {
    /// The served ones when they were loaded with the weights `map` names (the map on disk may
    /// have been replaced since it was loaded), else the map's own loaded from `load`.
    fn for_map(map: &Map, served: Option<Served>, load: &LoadOptions) -> Result<Self, ServeError> {
        let m = &map.manifest;
        if let Some(s) = served {
            let xfeat = m.geometry.as_ref().map(|g| g.xfeat_sha256.clone());
            let keypoints_ok = xfeat.is_none() || (s.refiner.is_some() && s.xfeat_sha256 == xfeat);
            if s.weights_sha256 == m.weights_sha256 && keypoints_ok {
                return Ok(Self::Served(s));
            }
        }
        let (net, extractor) = load_networks(map, load)?;
        Ok(Self::Own(net, extractor.map(Box::new)))
    }
}

/// The images through the map's networks: features, keypoints, depth, each error naming its
/// frame.
fn prepare(
    map: &Map,
    items: Vec<Checked>,
    networks: &Networks,
    limits: DecodeLimits,
) -> Result<Vec<NewImage>, ServeError> {
    let m = &map.manifest;
    let internal = |e: &dyn std::fmt::Display| ServeError::Internal(e.to_string());
    let pre = m.backbone.preprocess();
    let keypoints_per_image = m.geometry.as_ref().map(|g| g.keypoints_per_image);
    let map_camera = m.geometry.as_ref().map(|g| g.camera);
    let mut out = Vec::with_capacity(items.len());
    for item in items {
        let bad = |why: String| ServeError::InvalidArgument(format!("{}: {why}", item.id));
        let (input, size, rgb) = model_input(
            proto::localize_request::Image::Encoded(item.image),
            limits,
            pre,
            map_camera.is_some(),
        )
        .map_err(|e| bad(e.to_string()))?;
        let features = match networks {
            Networks::Served(s) => s.batcher.features(input)?,
            Networks::Own(net, _) => {
                let x = Tensor::from_vec(
                    input,
                    (1, 3, pre.height as usize, pre.width as usize),
                    &Device::Cpu,
                )
                .map_err(|e| internal(&e))?;
                net.forward(&x)
                    .map_err(|e| internal(&e))?
                    .pooled
                    .flatten_all()
                    .and_then(|p| p.to_vec1::<f32>())
                    .map_err(|e| internal(&e))?
            }
        };
        let (mut local, mut depth) = (None, None);
        if let (Some(map_camera), Some(top_k), Some(rgb)) = (map_camera, keypoints_per_image, rgb) {
            let expected = map_camera.scaled(size.0, size.1);
            if let Some(c) = &item.camera {
                let given = camera_of(c, size).map_err(|e| bad(e.to_string()))?;
                let close = |a: f64, b: f64| (a - b).abs() <= 1e-6 * a.abs().max(1.0);
                let same = close(given.fx, expected.fx)
                    && close(given.fy, expected.fy)
                    && close(given.cx, expected.cx)
                    && close(given.cy, expected.cy)
                    && close(given.k1, expected.k1)
                    && close(given.k2, expected.k2);
                if !same {
                    return Err(bad(format!(
                        "the camera {given:?} is not the map's {expected:?}; a map holds one camera"
                    )));
                }
            }
            if size != (map_camera.width, map_camera.height) {
                return Err(bad(format!(
                    "a {}x{} image for a map of {}x{} images",
                    size.0, size.1, map_camera.width, map_camera.height
                )));
            }
            local = Some(match networks {
                Networks::Served(Served {
                    refiner: Some(r), ..
                }) => r.keypoints(rgb, top_k).map_err(|e| match e {
                    ServeError::InvalidArgument(why) => bad(why),
                    other => other,
                })?,
                Networks::Own(_, Some(extractor)) => extractor
                    .extract(std::slice::from_ref(&rgb))
                    .map_err(|e| bad(e.to_string()))?
                    .pop()
                    .ok_or_else(|| internal(&"no keypoints"))?,
                _ => return Err(internal(&"a map with geometry and no keypoint network")),
            });
            if !item.depth_png.is_empty() {
                let d = crate::dataset::depth::decode_depth_png(
                    &item.depth_png,
                    &[65535],
                    Path::new("depth_png"),
                )
                .map_err(|e| bad(e.to_string()))?;
                if (d.width, d.height) != size {
                    return Err(bad(format!(
                        "a depth PNG of {}x{} for a {}x{} image",
                        d.width, d.height, size.0, size.1
                    )));
                }
                depth = Some(d);
            }
        }
        out.push(NewImage {
            id: item.id,
            pose: item.pose,
            features,
            local,
            depth,
        });
    }
    Ok(out)
}

/// The map's own networks, loaded from the weights it names (when the served ones cannot be
/// borrowed).
#[allow(clippy::type_complexity)]
fn load_networks(
    map: &Map,
    load: &LoadOptions,
) -> Result<
    (
        Box<dyn crate::backbone::Backbone>,
        Option<crate::local::Extractor>,
    ),
    ServeError,
> {
    let m = &map.manifest;
    let internal = |e: &dyn std::fmt::Display| ServeError::Internal(e.to_string());
    let weights = maps::weights_for(load, m.backbone.into(), &m.weights_sha256)
        .map_err(|e| internal(&e))?
        .ok_or_else(|| {
            ServeError::FailedPrecondition(format!(
                "no {} weights with SHA-256 {} for this map",
                m.backbone.name(),
                m.weights_sha256
            ))
        })?;
    let net = crate::backbone::load(m.backbone, &weights).map_err(|e| internal(&e))?;
    let extractor = match &m.geometry {
        None => None,
        Some(g) => {
            let file = maps::weights_for(load, crate::weights::Network::XFeat, &g.xfeat_sha256)
                .map_err(|e| internal(&e))?
                .ok_or_else(|| {
                    ServeError::FailedPrecondition(format!(
                        "no XFeat weights with SHA-256 {} for this map",
                        g.xfeat_sha256
                    ))
                })?;
            let options = crate::local::DetectOptions {
                top_k: g.keypoints_per_image,
                ..Default::default()
            };
            Some(crate::local::Extractor::load(&file, options).map_err(|e| internal(&e))?)
        }
    };
    Ok((net, extractor))
}

/// A dataset frame as one message of an `AddImages` call: its image file, pose, and (with
/// `depth`, where it has one) its depth PNG, as they are on disk. The clients' side; an error
/// names the file.
pub fn add_image_request(
    map_id: &str,
    frame: &crate::dataset::Frame,
    depth: bool,
) -> std::io::Result<proto::AddImageRequest> {
    let read = |path: &Path| {
        std::fs::read(path)
            .map_err(|e| std::io::Error::new(e.kind(), format!("{}: {e}", path.display())))
    };
    Ok(proto::AddImageRequest {
        map_id: map_id.to_string(),
        frame_id: frame.id.clone(),
        image: read(&frame.image)?,
        pose: Some(super::grpc::pose(&frame.pose)),
        camera: None,
        depth_png: match (&frame.depth, depth) {
            (Some(d), true) => read(d)?,
            _ => Vec::new(),
        },
    })
}

fn map_dir(maps_dir: &Path, id: &str) -> Result<PathBuf, ServeError> {
    maps::map_dirs(maps_dir)
        .map_err(|e| ServeError::Internal(e.to_string()))?
        .into_iter()
        .find(|(m, _)| m == id)
        .map(|(_, dir)| dir)
        .ok_or_else(|| ServeError::NotFound(format!("no map {id:?} in the maps directory")))
}

impl Reloader {
    /// Adds the call's images to its map, writes the new version and serves it.
    pub async fn add_images(
        &self,
        map_id: String,
        items: Vec<proto::AddImageRequest>,
        by: String,
    ) -> Result<proto::UpdateMapResponse, ServeError> {
        let checked = items
            .into_iter()
            .map(check)
            .collect::<Result<Vec<_>, _>>()?;
        let limits = DecodeLimits {
            max_pixels: self.service.limits().max_pixels,
        };
        let load = self.load.clone();
        let served = self.served_networks(&map_id);
        self.update(map_id, move |map| {
            let networks = Networks::for_map(map, served, &load)?;
            let images = prepare(map, checked, &networks, limits)?;
            Ok(map.add_images(images, &by)?)
        })
        .await
    }

    /// The serving threads' networks of a served map, to borrow.
    fn served_networks(&self, map_id: &str) -> Option<Served> {
        let ready = self.service.ready().ok()?;
        let m = super::grpc::find_map(&ready, map_id).ok()?;
        Some(Served {
            batcher: ready.batchers.get(&m.backbone)?.clone(),
            refiner: m
                .local
                .as_ref()
                .and_then(|k| ready.refiners.get(k))
                .cloned(),
            weights_sha256: m.map.manifest.weights_sha256.clone(),
            xfeat_sha256: m
                .map
                .manifest
                .geometry
                .as_ref()
                .map(|g| g.xfeat_sha256.clone()),
        })
    }

    /// Removes frames from a map, writes the new version and serves it.
    pub async fn remove_images(
        &self,
        req: proto::RemoveImagesRequest,
        by: String,
    ) -> Result<proto::UpdateMapResponse, ServeError> {
        let ids = req.frame_ids;
        self.update(req.map_id, move |map| Ok(map.remove_images(&ids, &by)?))
            .await
    }

    /// One update at a time: the map read from disk (the served copy may hold its features
    /// as f16), changed by `change`, written, then reloaded.
    async fn update(
        &self,
        map_id: String,
        change: impl FnOnce(&Map) -> Result<(Map, UpdateReport), ServeError> + Send + 'static,
    ) -> Result<proto::UpdateMapResponse, ServeError> {
        if self.fleet.read_only {
            return Err(ServeError::FailedPrecondition(format!(
                "this replica ({}) is read-only (--read-only); send map updates to the group's writer",
                self.fleet.instance
            )));
        }
        let _one = self.updates.lock().await;
        let ready = self.service.ready()?;
        let served = super::grpc::find_map(&ready, &map_id)?;
        let map_id = served.id.clone();
        let dir = map_dir(&self.maps, &map_id)?;
        let started = Instant::now();
        let fleet = self.fleet.clone();
        let search = (self.load.hnsw_threshold, self.load.hnsw);
        let (report, previous) = tokio::task::spawn_blocking(move || {
            // One writer across the fleet: the lease is held from reading the map to the
            // commit, so no other writer's version is lost under ours.
            crate::map::lease::with_lease(
                &dir,
                &fleet.instance,
                fleet.writer_lease,
                || {
                    let map = Map::load(&dir, None)?;
                    let previous = map.version().to_string();
                    let (mut changed, report) = change(&map)?;
                    // The writer builds the new version's search graph once and stores it:
                    // every replica then loads it instead of building it.
                    if changed.len() > search.0 {
                        changed.use_hnsw(search.1);
                    }
                    Ok::<_, ServeError>((changed, report, previous))
                },
                |(changed, report, previous)| {
                    changed.save_keeping(&dir, fleet.keep_versions)?;
                    Ok((report, previous))
                },
            )
        })
        .await
        .map_err(|e| ServeError::Internal(format!("update task: {e}")))??;
        let outcomes = self.reload().await?;
        let served_now = self.service.ready()?;
        let version = served_now
            .maps
            .get(&map_id)
            .map(|m| m.map.version().to_string())
            .unwrap_or_default();
        if let Some((_, Outcome::Failed { reason, .. })) =
            outcomes.iter().find(|(id, _)| *id == map_id)
        {
            return Err(ServeError::Internal(format!(
                "the new version was written but did not load: {reason}"
            )));
        }
        tracing::info!(
            map = %map_id,
            added = report.added,
            removed = report.removed,
            images = report.images,
            from = %previous,
            to = %version,
            seconds = started.elapsed().as_secs_f64(),
            "map updated"
        );
        Ok(proto::UpdateMapResponse {
            map_id,
            previous_version: previous,
            map_version: version,
            added: report.added as u32,
            removed: report.removed as u32,
            images: report.images as u32,
            neighborhoods_changed: report.neighborhoods_changed as u32,
            points_added: report.points_added as u32,
            seconds: started.elapsed().as_secs_f64(),
        })
    }
}
