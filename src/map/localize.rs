//! The one query path, from a query's features to its answer, used alike by the server,
//! `posegnn-eval` and the demo: the coarse pose (search, then the GNN), then, where the map has
//! geometry and the query its keypoints, the verified pose: candidate training images, mutual
//! matches against their stored descriptors, 2-D/3-D correspondences pooled over them, P3P in
//! LO-RANSAC and refinement. An answer is REFINED only with the evidence for it; otherwise it
//! is the coarse pose with the reason.

use std::time::{Duration, Instant};

use nalgebra::Vector3;

use super::manifest::RefineSettings;
use super::{Localization, Map, MapError};
use crate::geometry::ransac::{self, RansacOptions};
use crate::geometry::refine::RefineOptions;
use crate::geometry::{Camera, Correspondence};
use crate::local::{LocalFeatures, XFeat, mutual_nearest};
use crate::pose::Pose;

/// What a query asks for beyond its features.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct QueryOptions {
    /// Neighbours of the query in the graph (default: the map's K).
    pub k: Option<usize>,
    /// Whether to refine the coarse pose with the map's geometry (when both allow).
    pub refine: bool,
    /// Overrides of the map's refinement settings (candidates, thresholds).
    pub settings: Option<RefineSettings>,
}

impl QueryOptions {
    /// The map's defaults, refinement on.
    pub fn refined() -> Self {
        Self {
            refine: true,
            ..Self::default()
        }
    }
}

/// One image to localize, as features.
#[derive(Debug, Clone, Copy)]
pub struct Query<'a> {
    /// Its pooled backbone features (the map's feature dimension).
    pub features: &'a [f32],
    /// Its feature-map cells, for a graph-pose map.
    pub cells: Option<&'a [f32]>,
    /// Its keypoints and descriptors (pixels of the image as given), for refinement.
    pub local: Option<&'a LocalFeatures>,
    /// Its camera; absent, the map's camera scaled to the image's size.
    pub camera: Option<Camera>,
    /// What to do.
    pub options: QueryOptions,
}

/// Why an answer is the coarse pose.
#[derive(Debug, Clone, PartialEq)]
pub enum Coarse {
    /// Refinement was not asked for.
    NotRequested,
    /// The map has no geometry (a format-2 map, or one built without).
    NoGeometry,
    /// The query came without keypoints.
    NoKeypoints,
    /// Too few 2-D/3-D correspondences to try a pose.
    TooFewMatches {
        /// Found.
        matches: usize,
        /// Needed.
        need: usize,
    },
    /// A pose was found but with too little support.
    TooFewInliers {
        /// Its inliers.
        inliers: usize,
        /// Needed.
        need: usize,
    },
    /// No pose explains the correspondences.
    NoPose(String),
}

/// Which answer a query got.
#[derive(Debug, Clone, PartialEq)]
pub enum Status {
    /// The verified pose.
    Refined,
    /// The coarse pose, and why.
    Coarse(Coarse),
}

impl Status {
    /// True for a verified pose.
    pub fn is_refined(&self) -> bool {
        matches!(self, Status::Refined)
    }

    /// A short name: `refined`, or the reason the answer is coarse.
    pub fn name(&self) -> &'static str {
        match self {
            Status::Refined => "refined",
            Status::Coarse(c) => match c {
                Coarse::NotRequested => "not-requested",
                Coarse::NoGeometry => "no-geometry",
                Coarse::NoKeypoints => "no-keypoints",
                Coarse::TooFewMatches { .. } => "too-few-matches",
                Coarse::TooFewInliers { .. } => "too-few-inliers",
                Coarse::NoPose(_) => "no-pose",
            },
        }
    }
}

/// The evidence of a refinement attempt.
#[derive(Debug, Clone, PartialEq)]
pub struct Evidence {
    /// 2-D/3-D correspondences pooled over the candidates.
    pub matches: usize,
    /// Of those, inliers of the pose found (0 when none was).
    pub inliers: usize,
    /// inliers / matches.
    pub inlier_ratio: f64,
    /// RMS reprojection error of the inliers, pixels.
    pub rms_px: f64,
    /// The training images matched (indices), in the order tried.
    pub images: Vec<usize>,
    /// RANSAC hypotheses drawn.
    pub iterations: usize,
    /// The pose found, refined or not (None when RANSAC found none).
    pub pose: Option<Pose>,
}

/// Time per stage of [`Map::localize`].
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Timings {
    /// Nearest-neighbour search.
    pub search: Duration,
    /// The graph model.
    pub graph: Duration,
    /// Mutual matching against the candidates.
    pub matching: Duration,
    /// RANSAC and refinement.
    pub pose: Duration,
}

/// The answer for one query.
#[derive(Debug, Clone, PartialEq)]
pub struct Answer {
    /// The pose (camera-to-world in the map's convention): the verified one if
    /// [`Status::Refined`], else the coarse one.
    pub pose: Pose,
    /// Which one it is.
    pub status: Status,
    /// The coarse answer: the GNN's pose, the query's neighbours and the ensemble spread.
    pub coarse: Localization,
    /// What refinement found, when it was tried.
    pub evidence: Option<Evidence>,
    /// Time per stage.
    pub timings: Timings,
}

/// Correspondences below this number are not worth a RANSAC.
const MIN_MATCHES: usize = 12;

impl Map {
    /// Localizes one query: the coarse pose, then the verified one where possible.
    pub fn localize(&self, query: &Query<'_>) -> Result<Answer, MapError> {
        let t = Instant::now();
        let neighbors = self.search(query.features, query.options.k)?;
        let search = t.elapsed();
        let t = Instant::now();
        let coarse = self
            .localize_query(query.features, query.cells, neighbors)?
            .pop()
            .ok_or_else(|| {
                MapError::Model(candle_core::Error::Msg("no pose for the query".into()))
            })?;
        let graph = t.elapsed();
        let mut timings = Timings {
            search,
            graph,
            ..Timings::default()
        };
        let coarse_answer = |status| Answer {
            pose: coarse.pose,
            status,
            coarse: coarse.clone(),
            evidence: None,
            timings,
        };
        if !query.options.refine {
            return Ok(coarse_answer(Status::Coarse(Coarse::NotRequested)));
        }
        let (Some(points), Some(spec)) = (self.points(), self.manifest.geometry.as_ref()) else {
            return Ok(coarse_answer(Status::Coarse(Coarse::NoGeometry)));
        };
        let Some(local) = query.local.filter(|l| !l.is_empty()) else {
            return Ok(coarse_answer(Status::Coarse(Coarse::NoKeypoints)));
        };
        let settings = query.options.settings.unwrap_or(spec.refine);
        let camera = query
            .camera
            .unwrap_or_else(|| points.camera.scaled(local.image_size.0, local.image_size.1));
        // Candidates: nearest by global features, then nearest the coarse pose.
        let t = Instant::now();
        let mut images: Vec<usize> = if settings.candidates <= coarse.neighbors.len() {
            coarse
                .neighbors
                .iter()
                .take(settings.candidates)
                .map(|n| n.index)
                .collect()
        } else {
            self.search(query.features, Some(settings.candidates.min(self.len())))?
                .remove(0)
                .into_iter()
                .map(|n| n.index)
                .collect()
        };
        if settings.pose_candidates > 0 {
            let mut by_pose: Vec<(f64, usize)> = self
                .poses()
                .iter()
                .enumerate()
                .map(|(i, p)| (super::points::pose_distance(&coarse.pose, p), i))
                .collect();
            by_pose.sort_by(|a, b| a.0.total_cmp(&b.0));
            for (_, i) in by_pose.into_iter().take(settings.pose_candidates) {
                if !images.contains(&i) {
                    images.push(i);
                }
            }
        }
        let bearings: Vec<Vector3<f64>> = local
            .keypoints
            .iter()
            .map(|k| camera.bearing([k[0] as f64, k[1] as f64]))
            .collect();
        let mut corr = Vec::new();
        let mut scratch = Vec::new();
        let min_similarity = (settings.min_similarity > -1.0).then_some(settings.min_similarity);
        for &c in &images {
            let img = points.image(c, &mut scratch);
            if img.points.is_empty() {
                continue;
            }
            let matches = mutual_nearest(
                &local.descriptors,
                img.descriptors,
                XFeat::DIM,
                min_similarity,
            )
            .map_err(|e| MapError::Model(candle_core::Error::Msg(e.to_string())))?;
            corr.extend(matches.iter().map(|m| {
                let p = img.points[m.b as usize];
                Correspondence {
                    bearing: bearings[m.a as usize],
                    point: Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64),
                }
            }));
        }
        timings.matching = t.elapsed();
        let mut evidence = Evidence {
            matches: corr.len(),
            inliers: 0,
            inlier_ratio: 0.0,
            rms_px: 0.0,
            images,
            iterations: 0,
            pose: None,
        };
        let with = |status, evidence, pose, timings| Answer {
            pose,
            status,
            coarse: coarse.clone(),
            evidence: Some(evidence),
            timings,
        };
        if corr.len() < MIN_MATCHES {
            let status = Status::Coarse(Coarse::TooFewMatches {
                matches: corr.len(),
                need: MIN_MATCHES,
            });
            return Ok(with(status, evidence, coarse.pose, timings));
        }
        let t = Instant::now();
        let opts = RansacOptions {
            threshold_px: settings.threshold_px,
            refine: RefineOptions {
                loss_scale_px: settings.threshold_px / 2.0,
                ..RansacOptions::default().refine
            },
            ..RansacOptions::default()
        };
        let estimate = ransac::estimate_pose(&corr, [camera.fx, camera.fy], &opts);
        timings.pose = t.elapsed();
        let estimate = match estimate {
            Ok(e) => e,
            Err(e) => {
                let status = Status::Coarse(Coarse::NoPose(e.to_string()));
                return Ok(with(status, evidence, coarse.pose, timings));
            }
        };
        let pose = points.pose_of(&estimate.pose)?;
        evidence.inliers = estimate.num_inliers;
        evidence.inlier_ratio = estimate.num_inliers as f64 / corr.len() as f64;
        evidence.rms_px = estimate.rms_px;
        evidence.iterations = estimate.iterations;
        evidence.pose = Some(pose);
        if estimate.num_inliers < settings.min_inliers {
            let status = Status::Coarse(Coarse::TooFewInliers {
                inliers: estimate.num_inliers,
                need: settings.min_inliers,
            });
            return Ok(with(status, evidence, coarse.pose, timings));
        }
        Ok(with(Status::Refined, evidence, pose, timings))
    }
}
