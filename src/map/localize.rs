//! The one query path, from a query's features to its answer, used alike by the server,
//! `posegnn-eval` and the demo: the coarse pose (search, then the GNN), then, where the map has
//! geometry and the query its keypoints, the verified pose in passes: first the candidate
//! training images by global features, mutual matches against their stored descriptors, P3P in
//! LO-RANSAC and refinement; then, from that pose, the map images nearest it (`views`), their
//! points matched by projection (`projection`) and the pose solved again, while its support
//! grows. Every answer carries its covariance (`geometry::covariance`, inflated by the map's
//! model fitted on validation). An answer is REFINED only with the evidence for it; otherwise
//! it is the coarse pose with the reason.

use std::collections::HashMap;
use std::time::{Duration, Instant};

use nalgebra::{Matrix6, Vector3};

use super::calibrate::Covariance;
use super::manifest::RefineSettings;
use super::points::MapPoints;
use super::projection::{KeypointGrid, ProjectionMatches, ProjectionOptions};
use super::{Localization, Map, MapError};
use crate::geometry::ransac::{self, Estimate, RansacOptions};
use crate::geometry::refine::RefineOptions;
use crate::geometry::{Camera, Correspondence, covariance};
use crate::kernels::units;
use crate::local::{Int8Rows, LocalFeatures, XFeat, mutual_nearest, mutual_nearest_i8};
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
    /// The first pass, against the images found by global features, had too little support
    /// to trust the later passes that looked where its pose said.
    WeakFirstPass {
        /// The first pass's inliers.
        inliers: usize,
        /// Needed.
        need: usize,
    },
    /// The inliers hold the pose's position too loosely (the normal equations' position
    /// standard deviation).
    Uncertain {
        /// Its standard deviation, metres.
        sigma_m: f64,
        /// Allowed, metres.
        max_m: f64,
    },
    /// No pose explains the correspondences.
    NoPose(String),
    /// The map's verdict model (`RefineSettings::verdict`) scores the evidence below its
    /// threshold.
    Unlikely {
        /// The score (log-odds of being within 10 cm / 5 deg).
        score: f64,
        /// Needed.
        threshold: f64,
    },
    /// The passes by projection moved the pose further from the mutual matches' pose than
    /// the map allows (their matches may follow a wrong pose).
    PassesDisagree {
        /// Moved, metres.
        m: f64,
        /// Moved, degrees.
        deg: f64,
        /// Allowed, metres.
        max_m: f64,
        /// Allowed, degrees.
        max_deg: f64,
    },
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
                Coarse::WeakFirstPass { .. } => "weak-first-pass",
                Coarse::Uncertain { .. } => "uncertain",
                Coarse::Unlikely { .. } => "unlikely",
                Coarse::NoPose(_) => "no-pose",
                Coarse::PassesDisagree { .. } => "passes-disagree",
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
    /// Passes that improved the pose (1: the first alone).
    pub passes: usize,
    /// Inliers of the first pass's pose.
    pub first_inliers: usize,
    /// How far the passes by projection moved the pose from the last one found by mutual
    /// matches (which depends on no earlier pose): metres and degrees.
    pub pass_change: (f64, f64),
    /// The covariance of `pose` (calibrated by the map's model), when it has one.
    pub covariance: Option<Covariance>,
    /// The normal equations' standard deviation of the position (sqrt of the trace of their
    /// position block, map axes, before the map's model), metres; NaN without a covariance.
    pub position_sigma_m: f64,
    /// How far `pose` lies from the map's nearest view ([`super::points::pose_distance`]:
    /// metres + degrees / 100); NaN without a pose. Answers drift with it (docs/refine-study.md).
    pub view_distance_m: f64,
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
    /// [`Status::Refined`]; else the unverified geometric one where the map's
    /// `serve_unverified_min_inliers` allows it, else the coarse one.
    pub pose: Pose,
    /// Which one it is.
    pub status: Status,
    /// The coarse answer: the GNN's pose, the query's neighbours and the ensemble spread.
    pub coarse: Localization,
    /// What refinement found, when it was tried.
    pub evidence: Option<Evidence>,
    /// The covariance of `pose`: the refined pose's, or the coarse stage's (from the map's
    /// validation errors, wide).
    pub covariance: Covariance,
    /// Time per stage.
    pub timings: Timings,
}

impl Evidence {
    /// What `RefineSettings::verdict` reads of this evidence.
    pub fn verdict_inputs(&self) -> super::verdict::Inputs {
        super::verdict::Inputs {
            inliers: self.inliers,
            first_inliers: self.first_inliers,
            sigma_m: self.position_sigma_m,
            change_m: self.pass_change.0,
            change_deg: self.pass_change.1,
            ratio: self.inlier_ratio,
            rms_px: self.rms_px,
        }
    }
}

impl Answer {
    /// Whether `pose` is the geometric stage's unverified pose (the map serves those in place
    /// of the coarse pose, `RefineSettings::serve_unverified_min_inliers`).
    pub fn unverified_served(&self) -> bool {
        !self.status.is_refined()
            && self
                .evidence
                .as_ref()
                .and_then(|e| e.pose)
                .is_some_and(|p| p == self.pose)
    }
}

/// Correspondences below this number are not worth a RANSAC.
const MIN_MATCHES: usize = 12;

/// The coarse pose's covariance when the map has no validation report: 1 m and 30 degrees on
/// every axis (what a coarse answer is worth on the scenes measured here, rounded up).
const COARSE_SIGMA_M: f64 = 1.0;
const COARSE_SIGMA_DEG: f64 = 30.0;

/// mean |e| / sigma of a 3-D isotropic Gaussian: sqrt(8 / pi).
const MEAN_NORM_3D: f64 = 1.595_769_1;

fn diagonal(sigma_m: f64, sigma_rad: f64) -> Covariance {
    let mut c = [[0.0; 6]; 6];
    for (i, row) in c.iter_mut().enumerate() {
        row[i] = if i < 3 {
            sigma_m * sigma_m
        } else {
            sigma_rad * sigma_rad
        };
    }
    c
}

fn to_array(m: &Matrix6<f64>) -> Covariance {
    std::array::from_fn(|i| std::array::from_fn(|j| m[(i, j)]))
}

/// What one pass of the geometric stage produced.
struct Pass {
    corr: Vec<Correspondence>,
    estimate: Estimate,
    images: Vec<usize>,
}

impl Map {
    /// The covariance served with a coarse answer: isotropic, from the mean errors of the
    /// map's validation report (the sigma whose 3-D Gaussian has that mean error), else wide.
    pub fn coarse_covariance(&self) -> Covariance {
        let sigma = self.manifest.validation.as_ref().and_then(|r| {
            let m = &r.model;
            (m.mean_translation_m.is_finite() && m.mean_rotation_deg.is_finite()).then(|| {
                (
                    (m.mean_translation_m / MEAN_NORM_3D).max(0.05),
                    (m.mean_rotation_deg / MEAN_NORM_3D).max(2.0),
                )
            })
        });
        let (m, deg) = sigma.unwrap_or((COARSE_SIGMA_M, COARSE_SIGMA_DEG));
        diagonal(m, deg.to_radians())
    }

    /// Localizes one query: the coarse pose, then the verified one where possible.
    pub fn localize(&self, query: &Query<'_>) -> Result<Answer, MapError> {
        self.localize_seeded(query, None)
    }

    /// [`Map::localize`] with the first pass's training images given instead of found by
    /// global features (a study's hard cases; `None`: as `localize`).
    pub fn localize_seeded(
        &self,
        query: &Query<'_>,
        first_images: Option<&[usize]>,
    ) -> Result<Answer, MapError> {
        // On a thread of the pool, so that matching's and RANSAC's parallel loops start inside
        // it instead of waking it from outside each time (eval's test split: matching
        // 6.0-6.7 -> 4.1-5.1 ms per query, alternated 3 times).
        units::on_pool(|| self.localize_here(query, first_images))
    }

    fn localize_here(
        &self,
        query: &Query<'_>,
        first_images: Option<&[usize]>,
    ) -> Result<Answer, MapError> {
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
        let coarse_covariance = self.coarse_covariance();
        let coarse_answer = |status| Answer {
            pose: coarse.pose,
            status,
            coarse: coarse.clone(),
            evidence: None,
            covariance: coarse_covariance,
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
        // First pass: candidates by global features, then nearest the coarse pose.
        let t = Instant::now();
        let images: Vec<usize> = match first_images {
            Some(given) => given.to_vec(),
            None => self.first_candidates(query, &coarse, &settings)?,
        };
        let bearings: Vec<Vector3<f64>> = local
            .keypoints
            .iter()
            .map(|k| camera.bearing([k[0] as f64, k[1] as f64]))
            .collect();
        let mut scratch = Vec::new();
        // Quantized once: every mutual pass matches these bytes against the map's int8 rows.
        let query_descriptors = QueryDescriptors::new(local, &settings);
        // Each image's mutual matches, kept for the query: a later mutual pass often takes the
        // first pass's image again (the pose came from it), and its matches are the same.
        let mut matched = HashMap::new();
        let corr = mutual_correspondences(
            points,
            &query_descriptors,
            &bearings,
            &images,
            &settings,
            &mut matched,
        )?;
        timings.matching = t.elapsed();
        let mut evidence = Evidence {
            matches: corr.len(),
            inliers: 0,
            inlier_ratio: 0.0,
            rms_px: 0.0,
            images: images.clone(),
            iterations: 0,
            pose: None,
            passes: 0,
            first_inliers: 0,
            pass_change: (0.0, 0.0),
            covariance: None,
            position_sigma_m: f64::NAN,
            view_distance_m: f64::NAN,
        };
        let with = |status, evidence, pose, covariance, timings| Answer {
            pose,
            status,
            coarse: coarse.clone(),
            evidence: Some(evidence),
            covariance,
            timings,
        };
        // Not verified: the coarse pose and its covariance, with what was found; or, where
        // the map's validation chose it, the unverified pose with its own wide covariance.
        let fallback = |status, evidence: Evidence, timings| match (
            evidence.pose,
            settings.serve_unverified_min_inliers,
        ) {
            (Some(pose), Some(min)) if evidence.inliers >= min => {
                let model = super::calibrate::CovarianceModel {
                    scale: 0.0,
                    floor: settings.unverified_covariance,
                    view_power: 0.0,
                };
                let cov = to_array(&model.apply(&pose, &Matrix6::zeros(), f64::NAN));
                with(status, evidence, pose, cov, timings)
            }
            _ => with(status, evidence, coarse.pose, coarse_covariance, timings),
        };
        if corr.len() < MIN_MATCHES {
            let status = Status::Coarse(Coarse::TooFewMatches {
                matches: corr.len(),
                need: MIN_MATCHES,
            });
            return Ok(fallback(status, evidence, timings));
        }
        let t = Instant::now();
        let opts = RansacOptions {
            threshold_px: settings.threshold_px,
            refine: RefineOptions {
                // A map file's zero, negative or NaN share would make the Cauchy cost NaN
                // (no step ever accepted); a tiny positive scale keeps the refinement defined.
                loss_scale_px: (settings.threshold_px * settings.loss_scale_ratio).max(1e-3),
                ..RansacOptions::default().refine
            },
            ..RansacOptions::default()
        };
        let focal = [camera.fx, camera.fy];
        let estimate = ransac::estimate_pose(&corr, focal, &opts);
        timings.pose = t.elapsed();
        let estimate = match estimate {
            Ok(e) => e,
            Err(e) => {
                let status = Status::Coarse(Coarse::NoPose(e.to_string()));
                return Ok(fallback(status, evidence, timings));
            }
        };
        let first_pose = points.pose_of(&estimate.pose)?;
        evidence.first_inliers = estimate.num_inliers;
        let mut best = Pass {
            corr,
            estimate,
            images,
        };
        evidence.passes = 1;
        // Later passes against the map images nearest the pose so far. The pose of the last pass whose matches did not depend on a pose (mutual nearest
        // neighbours): passes by projection only look where that pose says, so how far they
        // move it is evidence of their own bias.
        let mut unbiased = first_pose;
        if settings.passes > 1 {
            let grid = (settings.projection_px > 0.0)
                .then(|| KeypointGrid::new(&local.keypoints, local.image_size, 8.0));
            let axis = points.camera_to_pose.r * Vector3::z();
            for pass in 1..settings.passes {
                let mutual = pass <= settings.mutual_passes || grid.is_none();
                let t = Instant::now();
                let pose = points.pose_of(&best.estimate.pose)?;
                let k = if mutual {
                    settings.mutual_views
                } else {
                    settings.pose_views
                };
                let mut images: Vec<usize> = self
                    .views()
                    .nearest_spaced(
                        self.poses(),
                        &pose,
                        axis,
                        k,
                        settings.max_view_angle_deg,
                        settings.min_view_spacing_m,
                    )
                    .into_iter()
                    .map(|v| v.index)
                    .collect();
                let corr = match (&grid, mutual) {
                    (Some(grid), false) => {
                        for &i in &best.images {
                            if !images.contains(&i) {
                                images.push(i);
                            }
                        }
                        let mut found = ProjectionMatches::new(local.len());
                        let opts = ProjectionOptions {
                            radius_px: settings.projection_px,
                            min_similarity: settings.projection_min_similarity,
                        };
                        for &i in &images {
                            let img = points.image(i, &mut scratch);
                            found.add_image(local, grid, &camera, &best.estimate.pose, &img, opts);
                        }
                        found.correspondences(&bearings)
                    }
                    _ => mutual_correspondences(
                        points,
                        &query_descriptors,
                        &bearings,
                        &images,
                        &settings,
                        &mut matched,
                    )?,
                };
                timings.matching += t.elapsed();
                if corr.len() < MIN_MATCHES {
                    if mutual {
                        continue;
                    }
                    break;
                }
                let t = Instant::now();
                // A mutual pass solves afresh: its pose must not lean on the one that chose
                // its images.
                let prior = (!mutual).then_some(best.estimate.pose);
                let next = ransac::estimate_pose(&corr, focal, &RansacOptions { prior, ..opts });
                timings.pose += t.elapsed();
                match next {
                    Ok(e) if e.num_inliers > best.estimate.num_inliers => {
                        if mutual {
                            unbiased = points.pose_of(&e.pose)?;
                        }
                        best = Pass {
                            corr,
                            estimate: e,
                            images,
                        };
                        evidence.passes += 1;
                    }
                    // A mutual pass that finds less keeps the pose so far; the projection
                    // passes still run from it.
                    _ if mutual => {}
                    _ => break,
                }
            }
        }
        let Pass {
            corr,
            estimate,
            images,
        } = best;
        let pose = points.pose_of(&estimate.pose)?;
        evidence.matches = corr.len();
        evidence.images = images;
        evidence.inliers = estimate.num_inliers;
        evidence.inlier_ratio = estimate.num_inliers as f64 / corr.len().max(1) as f64;
        evidence.rms_px = estimate.rms_px;
        evidence.iterations = estimate.iterations;
        evidence.pose = Some(pose);
        evidence.view_distance_m = self
            .views()
            .nearest(self.poses(), &pose, Vector3::z(), 1, 180.0)
            .first()
            .map_or(f64::NAN, |v| v.distance);
        evidence.pass_change = (
            pose.translation_error(&unbiased),
            pose.rotation_error_deg(&unbiased),
        );
        let inliers: Vec<Correspondence> = corr
            .iter()
            .zip(&estimate.inliers)
            .filter(|(_, m)| **m)
            .map(|(c, _)| *c)
            .collect();
        let normal = covariance::perturbation_covariance(&estimate.pose, &inliers, focal)
            .map(|(c, _)| covariance::to_world(&estimate.pose, &points.camera_to_pose, &c));
        evidence.position_sigma_m = normal.map_or(f64::NAN, |w| {
            (w[(0, 0)] + w[(1, 1)] + w[(2, 2)]).max(0.0).sqrt()
        });
        let cov = normal.map(|world| {
            let model = super::calibrate::CovarianceModel {
                scale: settings.covariance_scale,
                floor: settings.covariance_floor,
                view_power: settings.covariance_view_power,
            };
            to_array(&model.apply(&pose, &world, evidence.view_distance_m))
        });
        evidence.covariance = cov;
        if estimate.num_inliers < settings.min_inliers {
            let status = Status::Coarse(Coarse::TooFewInliers {
                inliers: estimate.num_inliers,
                need: settings.min_inliers,
            });
            return Ok(fallback(status, evidence, timings));
        }
        if evidence.first_inliers < settings.min_first_inliers {
            let status = Status::Coarse(Coarse::WeakFirstPass {
                inliers: evidence.first_inliers,
                need: settings.min_first_inliers,
            });
            return Ok(fallback(status, evidence, timings));
        }
        let (m, deg) = evidence.pass_change;
        if m > settings.max_pass_change_m || deg > settings.max_pass_change_deg {
            let status = Status::Coarse(Coarse::PassesDisagree {
                m,
                deg,
                max_m: settings.max_pass_change_m,
                max_deg: settings.max_pass_change_deg,
            });
            return Ok(fallback(status, evidence, timings));
        }
        let Some(cov) = cov else {
            let status = Status::Coarse(Coarse::NoPose("a singular covariance".into()));
            return Ok(fallback(status, evidence, timings));
        };
        if evidence.position_sigma_m.is_nan()
            || evidence.position_sigma_m > settings.max_position_sigma_m
        {
            let status = Status::Coarse(Coarse::Uncertain {
                sigma_m: evidence.position_sigma_m,
                max_m: settings.max_position_sigma_m,
            });
            return Ok(fallback(status, evidence, timings));
        }
        if let Some(verdict) = &settings.verdict {
            let (pass, score) = verdict.judge(&evidence.verdict_inputs());
            if !pass {
                let status = Status::Coarse(Coarse::Unlikely {
                    score,
                    threshold: verdict.threshold,
                });
                return Ok(fallback(status, evidence, timings));
            }
        }
        Ok(with(Status::Refined, evidence, pose, cov, timings))
    }

    /// The first pass's map images: nearest by global features, then nearest the coarse pose.
    fn first_candidates(
        &self,
        query: &Query<'_>,
        coarse: &Localization,
        settings: &RefineSettings,
    ) -> Result<Vec<usize>, MapError> {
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
            let axis = self
                .points()
                .map_or(Vector3::z(), |p| p.camera_to_pose.r * Vector3::z());
            for v in self.views().nearest(
                self.poses(),
                &coarse.pose,
                axis,
                settings.pose_candidates,
                180.0,
            ) {
                if !images.contains(&v.index) {
                    images.push(v.index);
                }
            }
        }
        Ok(images)
    }
}

/// The query's descriptors in the form the mutual passes match: int8 (quantized once) or f32.
enum QueryDescriptors<'a> {
    Int8(Int8Rows),
    F32(&'a [f32]),
}

impl<'a> QueryDescriptors<'a> {
    fn new(local: &'a LocalFeatures, settings: &RefineSettings) -> Self {
        if settings.int8_matching {
            Self::Int8(Int8Rows::quantize(&local.descriptors))
        } else {
            Self::F32(&local.descriptors)
        }
    }
}

/// Mutual nearest-neighbour matches of the query against each of `images`, pooled as 2-D/3-D
/// correspondences in the images' order; an image already in `matched` is not matched again.
fn mutual_correspondences(
    points: &MapPoints,
    query: &QueryDescriptors,
    bearings: &[Vector3<f64>],
    images: &[usize],
    settings: &RefineSettings,
    matched: &mut HashMap<usize, Vec<Correspondence>>,
) -> Result<Vec<Correspondence>, MapError> {
    let min_similarity = (settings.min_similarity > -1.0).then_some(settings.min_similarity);
    let mut corr = Vec::new();
    let mut scratch = Vec::new();
    for &c in images {
        if let Some(known) = matched.get(&c) {
            corr.extend_from_slice(known);
            continue;
        }
        let (matches, world) = match query {
            QueryDescriptors::Int8(q) => {
                let (descriptors, world) = points.image_int8(c);
                (mutual_nearest_i8(q, &descriptors, min_similarity), world)
            }
            QueryDescriptors::F32(q) => {
                let img = points.image(c, &mut scratch);
                let m = mutual_nearest(q, img.descriptors, XFeat::DIM, min_similarity)
                    .map_err(|e| MapError::Model(candle_core::Error::Msg(e.to_string())))?;
                (m, img.points)
            }
        };
        let found: Vec<Correspondence> = matches
            .iter()
            .map(|m| {
                let p = world[m.b as usize];
                Correspondence {
                    bearing: bearings[m.a as usize],
                    point: Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64),
                }
            })
            .collect();
        corr.extend_from_slice(&found);
        matched.insert(c, found);
    }
    Ok(corr)
}
