//! The geometric part of a map: for every training image, its keypoints that have a 3-D point,
//! their descriptors (f32, f16 or int8) and the points in world coordinates, with the camera
//! the images were taken with. A query's keypoints are matched against these descriptors to
//! get 2-D/3-D correspondences.
//!
//! Points come from depth (the depth camera's measurement carried into the colour camera, then
//! to world by the training pose) or, for datasets without depth, by triangulation: every
//! training image is matched with its 16 nearest training images at least 20 cm away, and each
//! keypoint is triangulated from its mutual matches there that agree with the known poses, and
//! checked (two views at least, 2 degrees of triangulation angle, in front of every camera,
//! within 4 px of every observation). Keypoints without a point are not stored.

use std::collections::HashMap;
use std::sync::Arc;

use candle_core::{DType, Device, Tensor};
use half::f16;
use half::slice::HalfFloatSliceExt;
use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

use crate::dataset::depth::{Calibration, DepthImage, DepthModel};
use crate::geometry::triangulate::{self, PointChecks, View};
use crate::geometry::{Camera, Rigid};
use crate::local::{Int8Rows, LocalFeatures, XFeat, mutual_nearest};
use crate::pose::Pose;

use super::storage::{MappedFile, Rows, Stored};

/// How descriptors are stored.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DescriptorPrecision {
    /// 4 bytes per value.
    F32,
    /// 2 bytes per value (IEEE half).
    F16,
    /// 1 byte per value: round(127 x), the components of a unit vector being in [-1, 1].
    I8,
}

impl std::str::FromStr for DescriptorPrecision {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "f32" => Ok(Self::F32),
            "f16" => Ok(Self::F16),
            "i8" | "int8" => Ok(Self::I8),
            other => Err(format!(
                "descriptor precision '{other}': expected f32, f16 or i8"
            )),
        }
    }
}

/// Stored descriptors, row-major, [`XFeat::DIM`] values each.
#[derive(Debug, Clone, PartialEq)]
enum Descriptors {
    F32(Rows<f32>),
    F16(Rows<f16>),
    I8(Rows<i8>),
}

impl Descriptors {
    fn new(values: &[f32], precision: DescriptorPrecision) -> Self {
        match precision {
            DescriptorPrecision::F32 => Self::F32(values.to_vec().into()),
            DescriptorPrecision::F16 => Self::F16(
                values
                    .iter()
                    .map(|&v| f16::from_f32(v))
                    .collect::<Vec<_>>()
                    .into(),
            ),
            DescriptorPrecision::I8 => Self::I8(
                values
                    .iter()
                    .map(|&v| crate::local::matching::int8::quantize(v))
                    .collect::<Vec<_>>()
                    .into(),
            ),
        }
    }

    fn precision(&self) -> DescriptorPrecision {
        match self {
            Self::F32(_) => DescriptorPrecision::F32,
            Self::F16(_) => DescriptorPrecision::F16,
            Self::I8(_) => DescriptorPrecision::I8,
        }
    }

    /// Values stored (rows x [`XFeat::DIM`]).
    fn len(&self) -> usize {
        match self {
            Self::F32(v) => v.len(),
            Self::F16(v) => v.len(),
            Self::I8(v) => v.len(),
        }
    }

    fn bytes(&self) -> usize {
        match self {
            Self::F32(v) => 4 * v.len(),
            Self::F16(v) => 2 * v.len(),
            Self::I8(v) => v.len(),
        }
    }

    /// Values `range` as f32 into `out` (replaced); int8 rows are normalised again, so the
    /// cosine similarities stay cosines.
    fn read(&self, range: std::ops::Range<usize>, out: &mut Vec<f32>) {
        out.clear();
        match self {
            Self::F32(v) => out.extend_from_slice(&v[range]),
            Self::F16(v) => {
                out.resize(range.len(), 0.0);
                v[range].convert_to_f32_slice(out);
            }
            Self::I8(v) => {
                out.extend(v[range].iter().map(|&x| x as f32));
                for row in out.chunks_exact_mut(XFeat::DIM) {
                    crate::local::keypoints::normalize(row);
                }
            }
        }
    }

    /// Values `range` as int8 rows for the integer matching: the stored bytes themselves, or
    /// f32 / f16 rows quantized as an int8 map stores them.
    fn int8(&self, range: std::ops::Range<usize>) -> Int8Rows {
        match self {
            Self::I8(v) => Int8Rows::from_i8(v[range].to_vec()),
            _ => {
                let mut f = Vec::new();
                self.read(range, &mut f);
                Int8Rows::quantize(&f)
            }
        }
    }

    /// The rows whose entries `rows` lists, in that order.
    fn select(&self, rows: &[std::ops::Range<usize>]) -> Self {
        fn pick<T: Copy>(v: &[T], rows: &[std::ops::Range<usize>]) -> Vec<T> {
            let d = XFeat::DIM;
            rows.iter()
                .flat_map(|r| v[r.start * d..r.end * d].iter().copied())
                .collect()
        }
        match self {
            Self::F32(v) => Self::F32(pick(v, rows).into()),
            Self::F16(v) => Self::F16(pick(v, rows).into()),
            Self::I8(v) => Self::I8(pick(v, rows).into()),
        }
    }

    fn extend(&mut self, values: &[f32]) {
        match self {
            Self::F32(v) => v.to_mut().extend_from_slice(values),
            Self::F16(v) => v.to_mut().extend(values.iter().map(|&x| f16::from_f32(x))),
            Self::I8(v) => v.to_mut().extend(
                values
                    .iter()
                    .map(|&x| crate::local::matching::int8::quantize(x)),
            ),
        }
    }
}

/// One image's stored entries from colour-aligned depth: the keypoints with a depth, their
/// world points (through `world_to_cam`, the image camera's pose) and descriptors.
fn entries_from_depth(
    camera: Camera,
    world_to_cam: Rigid,
    f: &LocalFeatures,
    aligned: &DepthImage,
) -> (Vec<[f32; 2]>, Vec<[f32; 3]>, Vec<f32>) {
    let to_world = world_to_cam.inverse();
    let (mut kps, mut pts, mut desc) = (Vec::new(), Vec::new(), Vec::new());
    for (k, kp) in f.keypoints.iter().enumerate() {
        let Some(z) = aligned.at(kp[0].round() as i64, kp[1].round() as i64) else {
            continue;
        };
        let n = camera.normalized([kp[0] as f64, kp[1] as f64]);
        let xw = to_world.apply(&(Vector3::new(n[0], n[1], 1.0) * z as f64));
        kps.push(*kp);
        pts.push([xw.x as f32, xw.y as f32, xw.z as f32]);
        desc.extend_from_slice(f.descriptor(k));
    }
    (kps, pts, desc)
}

/// Where a map's points came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case", tag = "kind")]
pub enum PointSource {
    /// Depth images, through `model`.
    Depth {
        /// How colour keypoints got their depth.
        model: DepthModel,
    },
    /// Triangulated from the training poses.
    Triangulated,
}

/// The geometric map.
#[derive(Debug, Clone, PartialEq)]
pub struct MapPoints {
    /// Image i's entries are `offsets[i]..offsets[i + 1]`.
    offsets: Vec<u32>,
    /// Keypoints, pixels of the image as taken.
    keypoints: Rows<[f32; 2]>,
    /// World points.
    points: Rows<[f32; 3]>,
    descriptors: Descriptors,
    /// The camera of the map's images (the one keypoints were detected in).
    pub camera: Camera,
    /// Image-camera coordinates to the coordinates of the frame the poses describe
    /// (identity unless a calibration says otherwise): the pose of an image is its camera's
    /// camera-to-world followed by this.
    pub camera_to_pose: Rigid,
}

/// One training image's entries, descriptors as f32.
#[derive(Debug, Clone)]
pub struct ImagePoints<'a> {
    /// Keypoints, pixels.
    pub keypoints: &'a [[f32; 2]],
    /// World points.
    pub points: &'a [[f32; 3]],
    /// Unit descriptors, row-major.
    pub descriptors: &'a [f32],
}

/// Sizes and counts, for `posegnn-map info`, the manifest and the memory table.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PointStats {
    /// Training images.
    pub images: usize,
    /// Stored keypoints (with a point) over all images.
    pub points: usize,
    /// Mean points per image.
    pub points_per_image: f64,
    /// Bytes of keypoints, points and descriptors per image.
    pub bytes_per_image: f64,
    /// How descriptors are stored.
    pub descriptors: DescriptorPrecision,
}

/// Why a geometric map could not be built or read.
#[derive(Debug, thiserror::Error)]
pub enum PointsError {
    /// Inputs of different lengths, or a depth image of another size than its colour image.
    #[error("{0}")]
    Mismatch(String),
    /// A tensor is missing or malformed.
    #[error("geometric map: {0}")]
    Tensors(#[from] candle_core::Error),
}

impl MapPoints {
    /// An empty geometric map for `images` training images (every image without points).
    pub fn empty(
        images: usize,
        camera: Camera,
        camera_to_pose: Rigid,
        precision: DescriptorPrecision,
    ) -> Self {
        Self {
            offsets: vec![0; images + 1],
            keypoints: Vec::new().into(),
            points: Vec::new().into(),
            descriptors: Descriptors::new(&[], precision),
            camera,
            camera_to_pose,
        }
    }

    /// Training images.
    pub fn images(&self) -> usize {
        self.offsets.len() - 1
    }

    /// Stored entries over all images.
    pub fn len(&self) -> usize {
        self.points.len()
    }

    /// True when no image has a point.
    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }

    /// Image `i`'s entries, its descriptors read into `scratch`.
    pub fn image<'a>(&'a self, i: usize, scratch: &'a mut Vec<f32>) -> ImagePoints<'a> {
        let (a, b) = (self.offsets[i] as usize, self.offsets[i + 1] as usize);
        self.descriptors
            .read(a * XFeat::DIM..b * XFeat::DIM, scratch);
        ImagePoints {
            keypoints: &self.keypoints[a..b],
            points: &self.points[a..b],
            descriptors: scratch,
        }
    }

    /// Image `i`'s descriptors as int8 rows (see [`crate::local::mutual_nearest_i8`]) and its
    /// world points, in the same order.
    pub fn image_int8(&self, i: usize) -> (Int8Rows, &[[f32; 3]]) {
        let (a, b) = (self.offsets[i] as usize, self.offsets[i + 1] as usize);
        (
            self.descriptors.int8(a * XFeat::DIM..b * XFeat::DIM),
            &self.points[a..b],
        )
    }

    /// Sizes and counts.
    pub fn stats(&self) -> PointStats {
        let images = self.images().max(1) as f64;
        let bytes = self.keypoints.len() * 8
            + self.points.len() * 12
            + self.descriptors.bytes()
            + self.offsets.len() * 4;
        PointStats {
            images: self.images(),
            points: self.len(),
            points_per_image: self.len() as f64 / images,
            bytes_per_image: bytes as f64 / images,
            descriptors: self.descriptors.precision(),
        }
    }

    /// The world-to-camera pose of a training image's camera from its (pose-frame) pose.
    pub fn image_camera(&self, pose: &Pose) -> Rigid {
        // x_pose = camera_to_pose(x_cam) and x_pose = W_pose(x_world): x_cam = inv(camera_to_pose)(W_pose(x_world)).
        self.camera_to_pose
            .inverse()
            .compose(&Rigid::from_pose(pose))
    }

    /// The pose (in the map's convention) of a camera whose world-to-camera motion is `camera`.
    pub fn pose_of(&self, camera: &Rigid) -> Result<Pose, crate::pose::PoseError> {
        self.camera_to_pose.compose(camera).to_pose()
    }

    /// Appends one image's entries (`keypoints`, `points`, descriptors row-major).
    fn push_image(&mut self, keypoints: &[[f32; 2]], points: &[[f32; 3]], descriptors: &[f32]) {
        self.keypoints.to_mut().extend_from_slice(keypoints);
        self.points.to_mut().extend_from_slice(points);
        self.descriptors.extend(descriptors);
        let last = *self.offsets.last().unwrap_or(&0);
        // The empty map starts with images + 1 zero offsets; building replaces them in order.
        self.offsets.push(last + keypoints.len() as u32);
    }

    /// Appends an image's entries from its depth, aligned with the map's camera (registered
    /// with the colour image, or carried into it by [`crate::dataset::depth::depth_in_color`]);
    /// returns the entries added.
    pub fn push_from_depth(
        &mut self,
        features: &LocalFeatures,
        pose: &Pose,
        depth: &DepthImage,
    ) -> Result<usize, PointsError> {
        if (depth.width, depth.height) != (self.camera.width, self.camera.height)
            || features.image_size != (self.camera.width, self.camera.height)
        {
            return Err(PointsError::Mismatch(format!(
                "depth of {}x{} and keypoints of a {}x{} image for a map whose camera is {}x{}",
                depth.width,
                depth.height,
                features.image_size.0,
                features.image_size.1,
                self.camera.width,
                self.camera.height
            )));
        }
        let (kps, pts, desc) =
            entries_from_depth(self.camera, self.image_camera(pose), features, depth);
        self.push_image(&kps, &pts, &desc);
        Ok(kps.len())
    }

    /// Appends an image's entries without depth: its keypoints matched (mutual nearest
    /// neighbours above `min_similarity`) with the stored keypoints of the map images `near`,
    /// each taking the stored world point where that point lies in front of the new camera and
    /// projects within `max_px` of the keypoint (the known pose is the check). Returns the
    /// entries added.
    pub fn push_from_map(
        &mut self,
        features: &LocalFeatures,
        pose: &Pose,
        near: &[usize],
        min_similarity: f32,
        max_px: f64,
    ) -> Result<usize, PointsError> {
        let camera = self
            .camera
            .scaled(features.image_size.0, features.image_size.1);
        let world_to_cam = self.image_camera(pose);
        let mut best: HashMap<u32, ([f32; 3], f32)> = HashMap::new();
        let mut scratch = Vec::new();
        for &j in near.iter().filter(|&&j| j < self.images()) {
            let img = self.image(j, &mut scratch);
            let matches = mutual_nearest(
                &features.descriptors,
                img.descriptors,
                XFeat::DIM,
                Some(min_similarity),
            )
            .map_err(|e| PointsError::Mismatch(e.to_string()))?;
            for m in matches {
                let p = img.points[m.b as usize];
                let xc = world_to_cam.apply(&Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64));
                let Some(px) = camera.project(&xc).filter(|_| xc.z > 0.0) else {
                    continue;
                };
                let kp = features.keypoints[m.a as usize];
                if (px[0] - kp[0] as f64).hypot(px[1] - kp[1] as f64) > max_px {
                    continue;
                }
                // One point per keypoint: the most similar stored descriptor's.
                let e = best.entry(m.a).or_insert((p, f32::MIN));
                if m.similarity > e.1 {
                    *e = (p, m.similarity);
                }
            }
        }
        let mut chosen: Vec<(u32, [f32; 3])> = best.into_iter().map(|(k, (p, _))| (k, p)).collect();
        chosen.sort_by_key(|c| c.0);
        let kps: Vec<[f32; 2]> = chosen
            .iter()
            .map(|c| features.keypoints[c.0 as usize])
            .collect();
        let pts: Vec<[f32; 3]> = chosen.iter().map(|c| c.1).collect();
        let desc: Vec<f32> = chosen
            .iter()
            .flat_map(|c| features.descriptor(c.0 as usize).to_vec())
            .collect();
        self.push_image(&kps, &pts, &desc);
        Ok(kps.len())
    }

    /// The same map without the images where `keep` is false (indices shift down).
    pub fn retain_images(&self, keep: &[bool]) -> Result<Self, PointsError> {
        if keep.len() != self.images() {
            return Err(PointsError::Mismatch(format!(
                "{} flags for {} images",
                keep.len(),
                self.images()
            )));
        }
        let rows: Vec<std::ops::Range<usize>> = (0..self.images())
            .filter(|&i| keep[i])
            .map(|i| self.offsets[i] as usize..self.offsets[i + 1] as usize)
            .collect();
        let mut offsets = vec![0u32];
        for r in &rows {
            offsets.push(offsets.last().copied().unwrap_or(0) + r.len() as u32);
        }
        Ok(Self {
            offsets,
            keypoints: rows
                .iter()
                .flat_map(|r| self.keypoints[r.clone()].iter().copied())
                .collect::<Vec<_>>()
                .into(),
            points: rows
                .iter()
                .flat_map(|r| self.points[r.clone()].iter().copied())
                .collect::<Vec<_>>()
                .into(),
            descriptors: self.descriptors.select(&rows),
            camera: self.camera,
            camera_to_pose: self.camera_to_pose,
        })
    }

    /// Points from depth: each training image's keypoints with a depth (colour-aligned
    /// through `calib` for [`DepthModel::Calibrated`], the keypoint's own depth pixel for
    /// [`DepthModel::Registered`]), carried to world by the image's pose.
    pub fn from_depth(
        features: &[LocalFeatures],
        poses: &[Pose],
        depth: &mut dyn FnMut(usize) -> Result<Option<DepthImage>, crate::dataset::DatasetError>,
        calib: &Calibration,
        model: DepthModel,
        precision: DescriptorPrecision,
    ) -> Result<Self, Box<dyn std::error::Error + Send + Sync>> {
        if features.len() != poses.len() {
            return Err(Box::new(PointsError::Mismatch(format!(
                "{} images' features for {} poses",
                features.len(),
                poses.len()
            ))));
        }
        let (camera, camera_to_pose) = match model {
            DepthModel::Calibrated => (calib.color, calib.color_to_pose_frame()),
            DepthModel::Registered => (calib.depth, Rigid::identity()),
        };
        let mut out = Self::empty(0, camera, camera_to_pose, precision);
        out.offsets = vec![0];
        for (i, (f, pose)) in features.iter().zip(poses).enumerate() {
            let Some(raw) = depth(i)? else {
                out.push_image(&[], &[], &[]);
                continue;
            };
            let aligned = match model {
                DepthModel::Calibrated => crate::dataset::depth::depth_in_color(&raw, calib),
                DepthModel::Registered => raw,
            };
            if (aligned.width, aligned.height) != (camera.width, camera.height) {
                return Err(Box::new(PointsError::Mismatch(format!(
                    "image {i}: depth of {}x{} for a {}x{} camera",
                    aligned.width, aligned.height, camera.width, camera.height
                ))));
            }
            let (kps, pts, desc) = entries_from_depth(camera, out.image_camera(pose), f, &aligned);
            out.push_image(&kps, &pts, &desc);
        }
        Ok(out)
    }

    /// Points triangulated from the training poses (see the module docs). `pairs(i)` names
    /// the images image i is matched with.
    pub fn triangulated(
        features: &[LocalFeatures],
        poses: &[Pose],
        camera: Camera,
        camera_to_pose: Rigid,
        options: &TriangulationOptions,
        precision: DescriptorPrecision,
    ) -> Result<(Self, TriangulationStats), PointsError> {
        let n = features.len();
        if n != poses.len() {
            return Err(PointsError::Mismatch(format!(
                "{n} images' features for {} poses",
                poses.len()
            )));
        }
        let mut out = Self::empty(0, camera, camera_to_pose, precision);
        out.offsets = vec![0];
        let cams: Vec<Rigid> = poses.iter().map(|p| out.image_camera(p)).collect();
        let bearings: Vec<Vec<Vector3<f64>>> = features
            .iter()
            .map(|f| {
                f.keypoints
                    .iter()
                    .map(|k| camera.bearing([k[0] as f64, k[1] as f64]))
                    .collect()
            })
            .collect();
        let focal = [camera.fx, camera.fy];
        // Each image's keypoints with their verified matches in its paired views. No chaining
        // across images: over a video of hundreds of frames, transitive tracks merge wrong
        // matches into components that swallow most keypoints; a star around each keypoint
        // cannot.
        let mut seen: Vec<HashMap<usize, Vec<(usize, usize)>>> = vec![HashMap::new(); n];
        let mut stats = TriangulationStats::default();
        let views: Vec<Vec<usize>> = (0..n)
            .map(|i| triangulation_views(poses, i, options.neighbors, options.min_baseline_m))
            .collect();
        for i in 0..n {
            for &j in &views[i] {
                if j <= i && views[j].contains(&i) {
                    continue; // this pair was matched from j's side
                }
                let m = mutual_nearest(
                    &features[i].descriptors,
                    &features[j].descriptors,
                    XFeat::DIM,
                    Some(options.min_similarity),
                )
                .map_err(|e| PointsError::Mismatch(e.to_string()))?;
                stats.pairs += 1;
                for mt in m {
                    let (a, b) = (mt.a as usize, mt.b as usize);
                    // Agreement with the known poses: the two rays must (nearly) meet.
                    if epipolar_px(&cams[i], &bearings[i][a], &cams[j], &bearings[j][b], focal)
                        > options.epipolar_px
                    {
                        stats.rejected_epipolar += 1;
                        continue;
                    }
                    stats.matches += 1;
                    seen[i].entry(a).or_default().push((j, b));
                    seen[j].entry(b).or_default().push((i, a));
                }
            }
        }
        let mut point_of: HashMap<(usize, usize), [f32; 3]> = HashMap::new();
        for (i, keypoints) in seen.iter().enumerate() {
            for (&a, others) in keypoints {
                // A view that matched this keypoint twice cannot say which is right.
                let mut count: HashMap<usize, usize> = HashMap::new();
                for o in others {
                    *count.entry(o.0).or_default() += 1;
                }
                let obs: Vec<(usize, usize)> = std::iter::once((i, a))
                    .chain(others.iter().copied().filter(|o| count[&o.0] == 1))
                    .collect();
                stats.tracks += 1;
                if obs.len() < 2 {
                    stats.rejected_ambiguous += 1;
                    continue;
                }
                let views: Vec<View> = obs
                    .iter()
                    .map(|&(v, k)| View {
                        pose: cams[v],
                        bearing: bearings[v][k],
                        focal,
                    })
                    .collect();
                match triangulate::triangulate(&views, &options.checks) {
                    Ok(p) => {
                        stats.points += 1;
                        point_of.insert((i, a), [p.x as f32, p.y as f32, p.z as f32]);
                    }
                    Err(_) => stats.rejected_checks += 1,
                }
            }
        }
        for (i, f) in features.iter().enumerate() {
            let (mut kps, mut pts, mut desc) = (Vec::new(), Vec::new(), Vec::new());
            for (k, kp) in f.keypoints.iter().enumerate() {
                if let Some(p) = point_of.get(&(i, k)) {
                    kps.push(*kp);
                    pts.push(*p);
                    desc.extend_from_slice(f.descriptor(k));
                }
            }
            out.push_image(&kps, &pts, &desc);
        }
        Ok((out, stats))
    }

    /// The tensors under `geo.`, the big arrays borrowed rather than copied.
    pub fn stored(&self) -> candle_core::Result<Vec<(String, Stored<'_>)>> {
        use safetensors::Dtype;
        let n = self.len();
        let d = XFeat::DIM;
        let (dtype, bytes) = match &self.descriptors {
            Descriptors::F32(v) => (Dtype::F32, v.le_bytes()),
            Descriptors::F16(v) => (Dtype::F16, v.le_bytes()),
            // Two's complement bytes (safetensors' U8).
            Descriptors::I8(v) => (Dtype::U8, v.le_bytes()),
        };
        Ok(vec![
            (
                "geo.offsets".into(),
                Stored::Tensor(Tensor::from_slice(
                    &self.offsets,
                    self.offsets.len(),
                    &Device::Cpu,
                )?),
            ),
            (
                "geo.keypoints".into(),
                Stored::Bytes {
                    dtype: Dtype::F32,
                    shape: vec![n, 2],
                    bytes: self.keypoints.le_bytes(),
                },
            ),
            (
                "geo.points".into(),
                Stored::Bytes {
                    dtype: Dtype::F32,
                    shape: vec![n, 3],
                    bytes: self.points.le_bytes(),
                },
            ),
            (
                "geo.descriptors".into(),
                Stored::Bytes {
                    dtype,
                    shape: vec![n, d],
                    bytes,
                },
            ),
        ])
    }

    /// This map's images repeated once per rigid motion in `moves`, their world points moved by
    /// it (e.g. one floor of identical rooms): a large geometric map from a real one, for
    /// measuring at size.
    pub fn tiled(&self, moves: &[Rigid]) -> Self {
        let n = self.len();
        let mut offsets = Vec::with_capacity(self.images() * moves.len() + 1);
        offsets.push(0u32);
        let mut keypoints = Vec::with_capacity(n * moves.len());
        let mut points = Vec::with_capacity(n * moves.len());
        for (c, m) in moves.iter().enumerate() {
            let base = (c * n) as u32;
            offsets.extend(self.offsets[1..].iter().map(|o| base + o));
            keypoints.extend_from_slice(&self.keypoints);
            points.extend(self.points.iter().map(|p| {
                let q = m.apply(&Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64));
                [q.x as f32, q.y as f32, q.z as f32]
            }));
        }
        fn repeat<T: super::storage::Plain>(v: &[T], times: usize) -> Rows<T> {
            let mut out = Vec::with_capacity(v.len() * times);
            for _ in 0..times {
                out.extend_from_slice(v);
            }
            out.into()
        }
        let descriptors = match &self.descriptors {
            Descriptors::F32(v) => Descriptors::F32(repeat(v, moves.len())),
            Descriptors::F16(v) => Descriptors::F16(repeat(v, moves.len())),
            Descriptors::I8(v) => Descriptors::I8(repeat(v, moves.len())),
        };
        Self {
            offsets,
            keypoints: keypoints.into(),
            points: points.into(),
            descriptors,
            camera: self.camera,
            camera_to_pose: self.camera_to_pose,
        }
    }

    /// Reads the `geo.` tensors written by [`MapPoints::to_tensors`]: the small ones from
    /// `tensors`, the big ones (keypoints, points, descriptors) from `mapped`, borrowed from the
    /// mapped `file` where they are listed there, else from `tensors`. `verified` (the file's
    /// checksum matched the one its writer recorded) skips the finiteness check of mapped
    /// values, which would read every page of them.
    pub fn from_parts(
        tensors: &mut HashMap<String, Tensor>,
        mapped: &mut HashMap<String, MappedTensor>,
        file: &Arc<MappedFile>,
        verified: bool,
        spec: PointsSpec,
    ) -> Result<Self, PointsError> {
        let PointsSpec {
            images,
            camera,
            camera_to_pose,
            precision,
        } = spec;
        let bad = |m: String| PointsError::Mismatch(m);
        let offsets = tensors
            .remove("geo.offsets")
            .ok_or_else(|| candle_core::Error::Msg("missing tensor geo.offsets".into()))?
            .to_vec1::<u32>()?;
        let keypoints: Rows<[f32; 2]> =
            big(tensors, mapped, file, "geo.keypoints", DType::F32, |t| {
                Ok(t.flatten_all()?
                    .to_vec1::<f32>()?
                    .chunks_exact(2)
                    .map(|c| [c[0], c[1]])
                    .collect())
            })?;
        let points: Rows<[f32; 3]> = big(tensors, mapped, file, "geo.points", DType::F32, |t| {
            Ok(t.flatten_all()?
                .to_vec1::<f32>()?
                .chunks_exact(3)
                .map(|c| [c[0], c[1], c[2]])
                .collect())
        })?;
        let name = "geo.descriptors";
        let dtype = match (tensors.get(name), mapped.get(name)) {
            (Some(t), _) => t.dtype(),
            (None, Some(m)) => m.dtype,
            (None, None) => {
                return Err(candle_core::Error::Msg(format!("missing tensor {name}")).into());
            }
        };
        let descriptors = match (precision, dtype) {
            (DescriptorPrecision::F32, DType::F32) => {
                Descriptors::F32(big(tensors, mapped, file, name, DType::F32, |t| {
                    t.flatten_all()?.to_vec1()
                })?)
            }
            (DescriptorPrecision::F16, DType::F16) => {
                Descriptors::F16(big(tensors, mapped, file, name, DType::F16, |t| {
                    t.flatten_all()?.to_vec1()
                })?)
            }
            // Two's complement bytes (safetensors' U8).
            (DescriptorPrecision::I8, DType::U8) => {
                Descriptors::I8(big(tensors, mapped, file, name, DType::U8, |t| {
                    Ok(t.flatten_all()?
                        .to_vec1::<u8>()?
                        .into_iter()
                        .map(|x| x as i8)
                        .collect())
                })?)
            }
            (p, d) => {
                return Err(bad(format!(
                    "descriptors stored as {d:?}, the manifest says {p:?}"
                )));
            }
        };
        let n = points.len();
        if offsets.len() != images + 1
            || offsets.first() != Some(&0)
            || offsets.windows(2).any(|w| w[0] > w[1])
            || *offsets.last().unwrap_or(&0) as usize != n
        {
            return Err(bad(format!(
                "offsets of {} entries for {images} images and {n} points",
                offsets.len()
            )));
        }
        let descriptor_values = descriptors.len();
        if keypoints.len() != n || descriptor_values != n * XFeat::DIM {
            return Err(bad(format!(
                "{} keypoints and {descriptor_values} descriptor values for {n} points",
                keypoints.len(),
            )));
        }
        let check = !(verified && points.is_mapped() && keypoints.is_mapped());
        if check
            && points
                .iter()
                .flatten()
                .chain(keypoints.iter().flatten())
                .any(|v| !v.is_finite())
        {
            return Err(bad("non-finite keypoint or point".into()));
        }
        Ok(Self {
            offsets,
            keypoints,
            points,
            descriptors,
            camera,
            camera_to_pose,
        })
    }

    /// True when the big arrays are borrowed from a mapped file.
    pub fn is_mapped(&self) -> bool {
        self.points.is_mapped()
    }
}

/// What a stored geometric map's arrays are checked against.
#[derive(Debug, Clone, Copy)]
pub struct PointsSpec {
    /// Training images.
    pub images: usize,
    /// The images' camera.
    pub camera: Camera,
    /// Image-camera to pose-frame coordinates.
    pub camera_to_pose: Rigid,
    /// How the descriptors are stored.
    pub precision: DescriptorPrecision,
}

/// One tensor of a mapped file, not read: its bytes' place, element type and shape.
#[derive(Debug, Clone)]
pub struct MappedTensor {
    /// Bytes of the file.
    pub range: std::ops::Range<usize>,
    /// Element type.
    pub dtype: DType,
    /// Shape.
    pub shape: Vec<usize>,
}

/// The tensors a mapped map borrows rather than reads.
pub const MAPPED_TENSORS: [&str; 3] = ["geo.keypoints", "geo.points", "geo.descriptors"];

/// A big array: borrowed from the mapped file when `mapped` lists it (of element type
/// `dtype`), else read from `tensors` by `read`.
fn big<T: super::storage::Plain>(
    tensors: &mut HashMap<String, Tensor>,
    mapped: &mut HashMap<String, MappedTensor>,
    file: &Arc<MappedFile>,
    name: &str,
    dtype: DType,
    read: impl FnOnce(&Tensor) -> candle_core::Result<Vec<T>>,
) -> Result<Rows<T>, PointsError> {
    if let Some(m) = mapped.remove(name) {
        if m.dtype != dtype {
            return Err(PointsError::Mismatch(format!(
                "{name} stored as {:?}, expected {dtype:?}",
                m.dtype
            )));
        }
        return Rows::mapped(file, m.range.clone()).ok_or_else(|| {
            PointsError::Mismatch(format!(
                "{name}: bytes {:?} of shape {:?} are not whole values",
                m.range, m.shape
            ))
        });
    }
    let t = tensors
        .remove(name)
        .ok_or_else(|| candle_core::Error::Msg(format!("missing tensor {name}")))?;
    if t.dtype() != dtype {
        return Err(PointsError::Mismatch(format!(
            "{name} stored as {:?}, expected {dtype:?}",
            t.dtype()
        )));
    }
    Ok(read(&t)?.into())
}

/// How points are triangulated.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TriangulationOptions {
    /// Each image is matched with this many nearest training images (by pose).
    pub neighbors: usize,
    /// Mutual matches below this cosine similarity are not used.
    pub min_similarity: f32,
    /// A match whose rays pass further apart than this (pixels, measured in the first view) is
    /// not used.
    pub epipolar_px: f64,
    /// The checks a point must pass.
    pub checks: PointChecks,
    /// Views whose cameras are closer than this (metres) are not paired: consecutive frames of
    /// a video are the nearest by pose but see every point at well under the 2 degrees a point
    /// needs.
    pub min_baseline_m: f64,
}

impl Default for TriangulationOptions {
    /// Chosen on the five validation blocks of redkitchen (docs/refine-study.md, 2026-12-24):
    /// 16 views at least 0.2 m away put 76.7 % of the queries' poses within 10 cm / 5 deg,
    /// where 5 views from 0.1 m put 66.2 % (the other settings at their old values were each
    /// level or worse when changed alone).
    fn default() -> Self {
        Self {
            neighbors: 16,
            min_similarity: 0.8,
            epipolar_px: 4.0,
            checks: PointChecks::default(),
            min_baseline_m: 0.2,
        }
    }
}

/// What triangulation did, for the build log and the tests.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct TriangulationStats {
    /// Image pairs matched.
    pub pairs: usize,
    /// Matches kept after the pose check.
    pub matches: usize,
    /// Matches whose rays do not meet.
    pub rejected_epipolar: usize,
    /// Keypoints with at least one verified match (each a track of its own views).
    pub tracks: usize,
    /// Of those, left without a second view once views that matched them twice are dropped.
    pub rejected_ambiguous: usize,
    /// Tracks failing a point check.
    pub rejected_checks: usize,
    /// Points kept.
    pub points: usize,
}

/// The `k` views nearest view `i` by [`pose_distance`] among those whose cameras are at least
/// `min_baseline` metres from its own.
pub fn triangulation_views(poses: &[Pose], i: usize, k: usize, min_baseline: f64) -> Vec<usize> {
    let mut d: Vec<(f64, usize)> = poses
        .iter()
        .enumerate()
        .filter(|&(j, p)| j != i && poses[i].translation_error(p) >= min_baseline)
        .map(|(j, p)| (pose_distance(&poses[i], p), j))
        .collect();
    d.sort_by(|a, b| a.0.total_cmp(&b.0));
    d.into_iter().take(k).map(|(_, j)| j).collect()
}

/// The `k` training images nearest image `i` by pose: camera-centre distance in metres plus
/// the rotation between them in degrees / 100 (1 m counts as much as 100 degrees: images that
/// look the same way from nearby), image `i` itself excluded.
pub fn nearest_views(poses: &[Pose], i: usize, k: usize) -> Vec<usize> {
    let mut d: Vec<(f64, usize)> = poses
        .iter()
        .enumerate()
        .filter(|&(j, _)| j != i)
        .map(|(j, p)| (pose_distance(&poses[i], p), j))
        .collect();
    d.sort_by(|a, b| a.0.total_cmp(&b.0));
    d.into_iter().take(k).map(|(_, j)| j).collect()
}

/// Distance between two poses for choosing views: metres + degrees / 100.
pub fn pose_distance(a: &Pose, b: &Pose) -> f64 {
    a.translation_error(b) + a.rotation_error_deg(b) / 100.0
}

/// How far apart (pixels in view a) two rays pass: the distance between their closest points,
/// seen at the first one's depth.
fn epipolar_px(
    ca: &Rigid,
    ba: &Vector3<f64>,
    cb: &Rigid,
    bb: &Vector3<f64>,
    focal: [f64; 2],
) -> f64 {
    let (oa, ob) = (ca.center(), cb.center());
    let (da, db) = (ca.r.transpose() * ba, cb.r.transpose() * bb);
    let n = da.cross(&db);
    let nn = n.norm();
    if nn < 1e-12 {
        return f64::INFINITY; // parallel rays: no depth, no use
    }
    let w = ob - oa;
    // Closest points oa + s da and ob + t db.
    let s = w.cross(&db).dot(&n) / (nn * nn);
    let t = w.cross(&da).dot(&n) / (nn * nn);
    if s <= 0.0 || t <= 0.0 {
        return f64::INFINITY; // they meet behind a camera
    }
    let gap = ((oa + da * s) - (ob + db * t)).norm();
    gap / s * focal[0].max(focal[1])
}
