//! The geometric stage's study on the 7-Scenes development split: what to store in the map
//! (keypoints per image, descriptor precision, the depth model) and how to refine a query
//! (candidates by global features and by the coarse pose, minimum similarity, RANSAC
//! threshold, query keypoints, the REFINED threshold), every choice made on the validation
//! block (training frames 480-599, map from 0-479); then the chosen settings once on the test
//! split with a map of all 600 training frames.
//!
//! ```text
//! cargo run --release --example refine_study -- --dataset ../shared/data/7scenes/redkitchen \
//!     --out docs/refine-study
//! ```

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result};
use clap::Parser;
use posegnn::backbone::BackboneKind;
use posegnn::dataset::depth::{Calibration, DepthModel, read_depth_png};
use posegnn::dataset::features::extract_local;
use posegnn::dataset::seven_scenes::SplitFiles;
use posegnn::eval::{EvalQueries, evaluate};
use posegnn::local::{DetectOptions, Extractor, LocalFeatures};
use posegnn::map::points::{DescriptorPrecision, MapPoints, PointSource, TriangulationOptions};
use posegnn::map::verdict::{FEATURES, Inputs, Verdict};
use posegnn::map::{GeometrySpec, Map, RefineSettings, TrainConfig};
use posegnn::metrics::{Metrics, RefinedReport, quantile};
use posegnn::pose::Pose;
use posegnn::train::{Family, MapOptions, build_map};
use serde::Serialize;

#[derive(Parser)]
struct Args {
    /// The scene (7-Scenes layout) with split-train.txt / split-test.txt and calibration.json.
    #[arg(long, default_value = "../shared/data/7scenes/redkitchen")]
    dataset: PathBuf,
    /// Directory with efficientnet_lite0.safetensors and xfeat.safetensors.
    #[arg(long, default_value = "../shared/weights")]
    weights_dir: PathBuf,
    /// Where results.json and tables.md go.
    #[arg(long, default_value = "docs/refine-study")]
    out: PathBuf,
    /// Only these parts (comma-separated: store, candidates, threshold, retrieval,
    /// triangulation (with `--geometry triangulate`), views, final); all by default.
    #[arg(long, value_delimiter = ',')]
    only: Vec<String>,
    /// The chosen settings, as `key=value,...` over the defaults, for the threshold and final
    /// parts (otherwise the candidates part's best by 5 cm / 5 deg).
    #[arg(long)]
    settings: Option<String>,
    /// The chosen settings as JSON (a run's `chosen.json`), under `--settings`.
    #[arg(long)]
    settings_json: Option<PathBuf>,
    /// Keypoints per training image of the map the candidates, threshold and final parts use.
    #[arg(long, default_value_t = 4096)]
    keypoints: usize,
    /// Descriptor storage of that map: f32, f16 or i8.
    #[arg(long, default_value = "i8")]
    descriptors: String,
    /// The candidates (and views) part's settings instead of its grid: `key=value,...` per setting,
    /// settings separated by `;`.
    #[arg(long)]
    grid: Option<String>,
    /// A harder validation: leave out of the validation map every training frame whose
    /// camera is within this many metres of a validation frame's (0.3 m brings the
    /// validation queries' median distance to the nearest map camera, 0.24 m with all
    /// frames, to 0.33 m; the test split's is 0.35 m).
    #[arg(long, default_value_t = 0.0)]
    hard_validation: f64,
    /// The threshold part (the REFINED rule and the covariance) on this many validation
    /// blocks: the training split cut into contiguous blocks, each localized against a map of
    /// the others (less those within `--hard-validation` of it), the model chosen by leaving
    /// one block out. One block (the default) is the last fifth, as the other parts use.
    #[arg(long, default_value_t = 1)]
    folds: usize,
    /// The maps' points: `depth` (calibrated, or the store part's models) or `triangulate`
    /// (from the training poses, as `posegnn-train --geometry triangulate` builds them).
    #[arg(long, default_value = "depth")]
    geometry: String,
    /// Triangulation settings over the defaults (`--geometry triangulate`), `key=value,...`:
    /// neighbors, min_similarity, epipolar_px, min_baseline_m, min_angle_deg,
    /// max_reprojection_px.
    #[arg(long, default_value = "")]
    triangulation: String,
    /// The triangulation part's settings instead of its grid: `key=value,...` per setting,
    /// settings separated by `;`.
    #[arg(long)]
    triangulation_grid: Option<String>,
}

/// One evaluated configuration.
#[derive(Debug, Clone, Serialize)]
struct Row {
    part: String,
    setting: String,
    on: String,
    answer: Metrics,
    refined_only: Metrics,
    share_refined: f64,
    refined_p95_translation_m: f64,
    median_inliers: f64,
    median_matches: f64,
    bytes_per_image: f64,
    /// Mean matching + pose time per query, milliseconds.
    ms_per_query: f64,
}

fn row(part: &str, setting: &str, on: &str, r: &RefinedReport, bytes: f64, ms: f64) -> Row {
    Row {
        part: part.into(),
        setting: setting.into(),
        on: on.into(),
        answer: r.answer,
        refined_only: r.refined_only,
        share_refined: r.share_refined,
        refined_p95_translation_m: r.refined_p95_translation_m,
        median_inliers: r.median_inliers,
        median_matches: r.median_matches,
        bytes_per_image: bytes,
        ms_per_query: ms,
    }
}

fn print_row(r: &Row) {
    let m = &r.answer;
    println!(
        "| {} | {} | {:.1} | {:.2} | {:.1} | {:.1} | {:.1} | {:.0} | {:.0} | {:.0} | {:.1} |",
        r.part,
        r.setting,
        100.0 * m.median_translation_m,
        m.median_rotation_deg,
        100.0 * m.within_2cm_2deg,
        100.0 * m.within_5cm_5deg,
        100.0 * m.within_10cm_10deg,
        100.0 * r.share_refined,
        r.median_inliers,
        r.bytes_per_image / 1024.0,
        r.ms_per_query
    );
}

/// A block of frames: a map built from `train`, queries from `queries`.
struct Block {
    map: Map,
    train: Vec<posegnn::dataset::Frame>,
    queries: Vec<posegnn::dataset::Frame>,
    query_features: Vec<f32>,
    train_local: Vec<LocalFeatures>,
    query_local: Vec<LocalFeatures>,
    /// Points triangulated instead of read from depth (`--geometry triangulate`).
    triangulate: bool,
    /// How they are triangulated (`--triangulation`; the triangulation part varies it).
    triangulation: TriangulationOptions,
}

fn truncated(f: &[LocalFeatures], n: usize) -> Vec<LocalFeatures> {
    f.iter()
        .map(|x| {
            let k = x.len().min(n);
            LocalFeatures {
                keypoints: x.keypoints[..k].to_vec(),
                scores: x.scores[..k].to_vec(),
                descriptors: x.descriptors[..k * 64].to_vec(),
                image_size: x.image_size,
            }
        })
        .collect()
}

fn points(
    b: &Block,
    n: usize,
    precision: DescriptorPrecision,
    model: DepthModel,
    calib: &Calibration,
) -> Result<MapPoints> {
    let local = truncated(&b.train_local, n);
    let poses: Vec<Pose> = b.train.iter().map(|f| f.pose).collect();
    if b.triangulate {
        let (p, stats) = MapPoints::triangulated(
            &local,
            &poses,
            calib.color,
            calib.color_to_pose_frame(),
            &b.triangulation,
            precision,
        )
        .map_err(|e| anyhow::anyhow!("{e}"))?;
        tracing::info!(?stats, "triangulated");
        return Ok(p);
    }
    let mut depth = |i: usize| {
        b.train[i]
            .depth
            .as_ref()
            .map(|p| read_depth_png(p, &[0, 65535]))
            .transpose()
    };
    MapPoints::from_depth(&local, &poses, &mut depth, calib, model, precision)
        .map_err(|e| anyhow::anyhow!("{e}"))
}

fn attach(
    map: &mut Map,
    p: MapPoints,
    n: usize,
    precision: DescriptorPrecision,
    source: PointSource,
    xfeat_sha: &str,
) -> Result<f64> {
    let stats = p.stats();
    let spec = GeometrySpec {
        source,
        keypoints_per_image: n,
        descriptors: precision,
        xfeat_sha256: xfeat_sha.to_string(),
        camera: p.camera,
        camera_to_pose: p.camera_to_pose.to_matrix(),
        refine: RefineSettings::default(),
        stats,
    };
    map.set_points(p, spec)?;
    Ok(stats.bytes_per_image)
}

/// Evaluates `b.map` (with its current points) on the block's queries under `s`.
fn run(b: &Block, s: RefineSettings) -> Result<(RefinedReport, f64, Vec<posegnn::map::Answer>)> {
    let local = truncated(&b.query_local, s.query_keypoints);
    let truth: Vec<Pose> = b.queries.iter().map(|f| f.pose).collect();
    let q = EvalQueries {
        local: Some(&local),
        settings: Some(s),
        ..EvalQueries::coarse(&b.query_features, None)
    };
    let ev = evaluate(&b.map, &q, &truth)?;
    let ms = ev
        .answers
        .iter()
        .map(|a| (a.timings.matching + a.timings.pose).as_secs_f64() * 1e3)
        .sum::<f64>()
        / ev.answers.len().max(1) as f64;
    let report = ev.report.refined.context("no refined report")?;
    Ok((report, ms, ev.answers))
}

/// One answer of the study with everything the REFINED rule may use, and its true errors.
#[derive(Debug, Clone, Serialize)]
struct Case {
    kind: &'static str,
    /// The validation block it came from (`--folds`; 0 for the test split).
    fold: usize,
    inliers: usize,
    first_inliers: usize,
    matches: usize,
    ratio: f64,
    rms: f64,
    passes: usize,
    change_m: f64,
    change_deg: f64,
    /// The normal equations' position standard deviation (`Evidence::position_sigma_m`).
    sigma_m: f64,
    /// The pose's distance to the map's nearest view (`Evidence::view_distance_m`).
    view_m: f64,
    t: f64,
    r: f64,
    /// The coarse (graph network) pose's errors, m and deg: what the query is served when
    /// its geometric pose is not.
    coarse_t: f64,
    coarse_r: f64,
    /// How far the geometric pose lies from the coarse one, m and deg.
    gap_m: f64,
    gap_deg: f64,
    /// The evidence as the verdict model reads it (`Evidence::verdict_inputs`).
    #[serde(skip)]
    inputs: Inputs,
    /// The uncalibrated covariance (scale 1, no floor) and the error, to fit the model.
    #[serde(skip)]
    cov: Option<posegnn::map::Covariance>,
    /// The error in the estimate's own axes (m, rad).
    local: [f64; 6],
    /// How well the map's own ground truth agrees with itself where this answer lies: the
    /// median position error of the other blocks' validation answers whose true camera is
    /// within [`CONSISTENCY_RADIUS_M`] of this answer's camera, looking within 45 degrees of it
    /// (`local_consistency`; none where no such answer is).
    #[serde(skip_serializing_if = "Option::is_none")]
    consistency_m: Option<f64>,
    // The poses stay out of the JSON: the ground truth is the dataset's.
    #[serde(skip)]
    estimate: Pose,
    #[serde(skip)]
    truth: Pose,
}

const CONSISTENCY_RADIUS_M: f64 = 0.5;

/// The REFINED covariance model must cover at least this share of every validation block's
/// held-out answers, of each third of them by distance to the map's nearest view, and of the
/// far third when fitted on the nearer two (the issue's band is 90-98 %).
const MIN_BLOCK_COVERAGE: f64 = 0.90;

/// The optical axis of a camera-to-world pose, in the world.
fn viewing_direction(p: &Pose) -> nalgebra::Vector3<f64> {
    let [w, x, y, z] = p.rotation;
    nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(w, x, y, z))
        * nalgebra::Vector3::z()
}

/// Sets each case's `consistency_m` from the validation answers `reference` of the other
/// blocks (a block's own answers never count, so a validation answer is not described by
/// itself or its neighbours in time).
fn local_consistency(cases: &mut [Case], reference: &[Case]) {
    let min_cos = 45f64.to_radians().cos();
    let refs: Vec<(usize, nalgebra::Vector3<f64>, nalgebra::Vector3<f64>, f64)> = reference
        .iter()
        .map(|r| {
            let p = r.truth.position;
            (
                r.fold,
                nalgebra::Vector3::new(p[0], p[1], p[2]),
                viewing_direction(&r.truth),
                r.t,
            )
        })
        .collect();
    for c in cases {
        let p = c.estimate.position;
        let (at, dir) = (
            nalgebra::Vector3::new(p[0], p[1], p[2]),
            viewing_direction(&c.estimate),
        );
        let mut near: Vec<f64> = refs
            .iter()
            .filter(|(fold, q, d, _)| {
                *fold != c.fold && (q - at).norm() < CONSISTENCY_RADIUS_M && d.dot(&dir) > min_cos
            })
            .map(|r| r.3)
            .collect();
        near.sort_by(f64::total_cmp);
        c.consistency_m = (!near.is_empty()).then(|| near[near.len() / 2]);
    }
}

fn case(kind: &'static str, a: &posegnn::map::Answer, truth: &Pose) -> Option<Case> {
    let ev = a.evidence.as_ref()?;
    let p = ev.pose?;
    Some(Case {
        kind,
        fold: 0,
        inliers: ev.inliers,
        first_inliers: ev.first_inliers,
        matches: ev.matches,
        ratio: ev.inlier_ratio,
        rms: ev.rms_px,
        passes: ev.passes,
        change_m: ev.pass_change.0,
        change_deg: ev.pass_change.1,
        sigma_m: ev.position_sigma_m,
        view_m: ev.view_distance_m,
        t: p.translation_error(truth),
        r: p.rotation_error_deg(truth),
        coarse_t: a.coarse.pose.translation_error(truth),
        coarse_r: a.coarse.pose.rotation_error_deg(truth),
        gap_m: p.translation_error(&a.coarse.pose),
        gap_deg: p.rotation_error_deg(&a.coarse.pose),
        inputs: ev.verdict_inputs(),
        cov: ev.covariance,
        local: {
            let e = posegnn::map::calibrate::local_error(&p, truth);
            std::array::from_fn(|i| e[i])
        },
        consistency_m: None,
        estimate: p,
        truth: *truth,
    })
}

/// Position and rotation errors, m and deg.
type Errors = (f64, f64);

/// Every query's case under `s` (REFINED rule off, raw covariance), and the coarse pose's
/// errors of the queries that found no geometric pose.
fn cases(b: &Block, s: &RefineSettings, kind: &'static str) -> Result<(Vec<Case>, Vec<Errors>)> {
    let raw = RefineSettings {
        min_inliers: 0,
        covariance_scale: 1.0,
        covariance_floor: [[0.0; 6]; 6],
        ..*s
    };
    let (_, _, answers) = run(b, raw)?;
    let mut out = (Vec::new(), Vec::new());
    for (a, q) in answers.iter().zip(&b.queries) {
        match case(kind, a, &q.pose) {
            Some(c) => out.0.push(c),
            None => out.1.push((
                a.coarse.pose.translation_error(&q.pose),
                a.coarse.pose.rotation_error_deg(&q.pose),
            )),
        }
    }
    Ok(out)
}

/// The whole geometric stage for each query seeded with `per_query` training images far from
/// it (0.75 m or 45 degrees at least, a seeded draw) instead of its retrieved one: harder
/// cases than the block's own, some right and many wrong, and what every pass makes of them.
fn hard_cases(b: &Block, s: &RefineSettings, per_query: usize) -> Result<Vec<Case>> {
    use posegnn::map::{Query, QueryOptions};
    use rand::{Rng, SeedableRng};
    let raw = RefineSettings {
        min_inliers: 0,
        covariance_scale: 1.0,
        covariance_floor: [[0.0; 6]; 6],
        ..*s
    };
    let local = truncated(&b.query_local, s.query_keypoints);
    let dim = b.map.index().dim();
    let mut rng = rand::rngs::StdRng::seed_from_u64(7);
    let mut out = Vec::new();
    for (qi, (q, f)) in b.queries.iter().zip(&local).enumerate() {
        let far: Vec<usize> = b
            .train
            .iter()
            .enumerate()
            .filter(|(_, t)| {
                t.pose.translation_error(&q.pose) > 0.75
                    || t.pose.rotation_error_deg(&q.pose) > 45.0
            })
            .map(|(i, _)| i)
            .collect();
        if far.is_empty() {
            continue;
        }
        for _ in 0..per_query {
            let c = far[rng.random_range(0..far.len())];
            let query = Query {
                features: &b.query_features[qi * dim..(qi + 1) * dim],
                cells: None,
                local: Some(f),
                camera: None,
                options: QueryOptions {
                    k: None,
                    refine: true,
                    settings: Some(raw),
                },
            };
            let a = b.map.localize_seeded(&query, Some(&[c]))?;
            if let Some(c) = case("hard", &a, &q.pose) {
                out.push(c);
            }
        }
    }
    Ok(out)
}

/// The answers' shared bias in their own axes (per-axis median of the local errors of those
/// with 100 inliers or more): reported, not corrected (it did not carry over from the
/// validation block to the test frames).
fn report_bias(cases: &[Case]) {
    let samples: Vec<(Pose, Pose)> = cases
        .iter()
        .filter(|c| c.inliers >= 100)
        .map(|c| (c.estimate, c.truth))
        .collect();
    let b = posegnn::map::calibrate::median_bias(&samples);
    println!(
        "bias of {} answers in their own axes: {:.1} {:.1} {:.1} cm, {:.2} {:.2} {:.2} deg",
        samples.len(),
        100.0 * b[0],
        100.0 * b[1],
        100.0 * b[2],
        b[3].to_degrees(),
        b[4].to_degrees(),
        b[5].to_degrees()
    );
}

/// The `key=value` pairs of a comma-separated list (empty items skipped).
fn key_values(text: &str) -> impl Iterator<Item = Result<(&str, &str)>> {
    text.split(',').filter(|x| !x.is_empty()).map(|kv| {
        kv.split_once('=')
            .with_context(|| format!("{kv}: key=value"))
    })
}

fn parse_settings(text: &str, mut s: RefineSettings) -> Result<RefineSettings> {
    for kv in key_values(text) {
        let (k, v) = kv?;
        match k {
            "candidates" => s.candidates = v.parse()?,
            "pose_candidates" => s.pose_candidates = v.parse()?,
            "threshold_px" => s.threshold_px = v.parse()?,
            "loss_scale_ratio" => s.loss_scale_ratio = v.parse()?,
            "min_inliers" => s.min_inliers = v.parse()?,
            "min_first_inliers" => s.min_first_inliers = v.parse()?,
            "max_position_sigma_m" => s.max_position_sigma_m = v.parse()?,
            "min_similarity" => s.min_similarity = v.parse()?,
            "query_keypoints" => s.query_keypoints = v.parse()?,
            "passes" => s.passes = v.parse()?,
            "int8_matching" => s.int8_matching = v.parse()?,
            "serve_unverified_min_inliers" => {
                s.serve_unverified_min_inliers = (v != "none").then(|| v.parse()).transpose()?
            }
            "pose_views" => s.pose_views = v.parse()?,
            "mutual_passes" => s.mutual_passes = v.parse()?,
            "mutual_views" => s.mutual_views = v.parse()?,
            "max_view_angle_deg" => s.max_view_angle_deg = v.parse()?,
            "min_view_spacing_m" => s.min_view_spacing_m = v.parse()?,
            "projection_px" => s.projection_px = v.parse()?,
            "projection_min_similarity" => s.projection_min_similarity = v.parse()?,
            "covariance_scale" => s.covariance_scale = v.parse()?,
            "covariance_view_power" => s.covariance_view_power = v.parse()?,
            "covariance_floor" => {
                let f: Vec<f64> = v.split(':').map(|x| x.parse()).collect::<Result<_, _>>()?;
                anyhow::ensure!(f.len() == 36, "covariance_floor: 36 values a:b:...");
                s.covariance_floor = std::array::from_fn(|i| std::array::from_fn(|j| f[6 * i + j]));
            }
            "max_pass_change_m" => s.max_pass_change_m = v.parse()?,
            other => anyhow::bail!("unknown setting {other}"),
        }
    }
    Ok(s)
}

fn parse_triangulation(text: &str, mut t: TriangulationOptions) -> Result<TriangulationOptions> {
    for kv in key_values(text) {
        let (k, v) = kv?;
        match k {
            "neighbors" => t.neighbors = v.parse()?,
            "min_similarity" => t.min_similarity = v.parse()?,
            "epipolar_px" => t.epipolar_px = v.parse()?,
            "min_baseline_m" => t.min_baseline_m = v.parse()?,
            "min_angle_deg" => t.checks.min_angle_deg = v.parse()?,
            "max_reprojection_px" => t.checks.max_reprojection_px = v.parse()?,
            other => anyhow::bail!("unknown triangulation setting {other}"),
        }
    }
    Ok(t)
}

/// The triangulation part's grid: the defaults, then one setting changed at a time.
const TRIANGULATION_GRID: &str = "default;neighbors=3;neighbors=8;neighbors=12;\
    min_baseline_m=0.05;min_baseline_m=0.2;epipolar_px=2;epipolar_px=8;min_similarity=0.7;\
    min_similarity=0.9;min_angle_deg=1;min_angle_deg=4;max_reprojection_px=2;\
    max_reprojection_px=8";

/// One grid setting's cases over the blocks, as they come.
#[derive(Debug, Clone, Default)]
struct Pooled {
    cases: Vec<Case>,
    /// The coarse errors of the queries without a pose.
    bare: Vec<Errors>,
    per_image: Vec<f64>,
    right_per_block: Vec<f64>,
}

impl Pooled {
    /// One block's cases under the setting; returns how many are right (within 10 cm / 5 deg).
    fn add(
        &mut self,
        cases: Vec<Case>,
        bare: Vec<Errors>,
        per_image: f64,
        queries: usize,
    ) -> usize {
        let right = cases.iter().filter(|c| !c.worse()).count();
        self.per_image.push(per_image);
        self.right_per_block
            .push(100.0 * right as f64 / queries.max(1) as f64);
        self.cases.extend(cases);
        self.bare.extend(bare);
        right
    }
}

/// A grid's settings, `;`-separated.
fn settings_list(text: &str) -> Vec<String> {
    text.split(';')
        .map(|x| x.trim().to_string())
        .filter(|x| !x.is_empty())
        .collect()
}

/// Each of the `--folds` validation blocks in turn, with its map's points: `first` (the one
/// built at the start) stands for the last of five blocks, or for the only one, and the others
/// are built here.
fn each_block(
    args: &Args,
    first: &Block,
    xfeat: &Extractor,
    store: (usize, DescriptorPrecision, DepthModel),
    calib: &Calibration,
    xfeat_sha: &str,
    mut visit: impl FnMut(usize, &Block) -> Result<()>,
) -> Result<()> {
    for i in 0..args.folds {
        if (i, args.folds) == (4, 5) || args.folds == 1 {
            visit(i, first)?;
        } else {
            let f = block_with_points(args, (i, args.folds), xfeat, store, calib, xfeat_sha)?;
            visit(i, &f)?;
        }
    }
    Ok(())
}

/// Validation block `fold` with the map's points as `store` (keypoints, precision, depth model)
/// makes them: what every part that runs over several blocks builds for the blocks but the one
/// built first.
fn block_with_points(
    args: &Args,
    fold: (usize, usize),
    xfeat: &Extractor,
    (n, precision, model): (usize, DescriptorPrecision, DepthModel),
    calib: &Calibration,
    xfeat_sha: &str,
) -> Result<Block> {
    let mut f = block(args, Some(fold), xfeat)?;
    let p = points(&f, n, precision, model, calib)?;
    let source = f.source(model);
    attach(&mut f.map, p, n, precision, source, xfeat_sha)?;
    Ok(f)
}

/// One grid setting's answers pooled over the blocks, every pose the stage finds
/// (the REFINED rule off).
#[derive(Debug, Clone, Default, Serialize)]
struct GridRow {
    setting: String,
    points_per_image: f64,
    queries: usize,
    /// Queries whose pose is within 10 cm / 5 deg (the issue's precision threshold), %.
    right: f64,
    /// Poses worse than 10 cm / 5 deg, % of the poses.
    worse: f64,
    /// Every query's pose, else its coarse pose: median cm, deg, % within 5 cm / 5 deg and
    /// 10 cm / 10 deg.
    served_cm: f64,
    served_deg: f64,
    served_5cm_5deg: f64,
    served_10cm_10deg: f64,
    median_inliers: f64,
    /// Per block, the share right (%).
    right_per_block: Vec<f64>,
}

/// The triangulation and views parts' table: each setting's cases pooled over the blocks,
/// printed and returned.
fn grid_table(title: &str, grid: &[String], pooled: Vec<Pooled>) -> Vec<GridRow> {
    println!(
        "\n| {title} | points / image | right (10 cm / 5 deg) % | poses worse % | served median | 5cm/5deg % | 10cm/10deg % | median inliers | right per block % |"
    );
    println!("| --- | --- | --- | --- | --- | --- | --- | --- | --- |");
    let mut rows = Vec::new();
    for (setting, p) in grid.iter().zip(pooled) {
        let Pooled {
            cases: c,
            bare,
            per_image,
            right_per_block: per_block,
        } = p;
        let queries = c.len() + bare.len();
        let served: Vec<Errors> = c.iter().map(|c| (c.t, c.r)).chain(bare).collect();
        let (cm, deg, w5, w10, _) = summary(&served);
        let mut inl: Vec<f64> = c.iter().map(|c| c.inliers as f64).collect();
        let right = c.iter().filter(|c| !c.worse()).count();
        let row = GridRow {
            setting: setting.clone(),
            points_per_image: per_image.iter().sum::<f64>() / per_image.len().max(1) as f64,
            queries,
            right: 100.0 * right as f64 / queries.max(1) as f64,
            worse: 100.0 * (c.len() - right) as f64 / c.len().max(1) as f64,
            served_cm: cm,
            served_deg: deg,
            served_5cm_5deg: w5,
            served_10cm_10deg: w10,
            median_inliers: quantile(&mut inl, 0.5),
            right_per_block: per_block,
        };
        println!(
            "| {} | {:.0} | {:.1} | {:.1} | {:.1} cm / {:.2} deg | {:.1} | {:.1} | {:.0} | {} |",
            row.setting,
            row.points_per_image,
            row.right,
            row.worse,
            row.served_cm,
            row.served_deg,
            row.served_5cm_5deg,
            row.served_10cm_10deg,
            row.median_inliers,
            row.right_per_block
                .iter()
                .map(|x| format!("{x:.1}"))
                .collect::<Vec<_>>()
                .join(" / ")
        );
        rows.push(row);
    }
    rows
}

/// The views part's grid: the query's passes as chosen (2026-12-22, on one block), then
/// one setting changed at a time.
const VIEWS_GRID: &str = "chosen;mutual_views=1;mutual_views=3;pose_views=2;pose_views=5;\
    passes=2;passes=4;projection_px=6;threshold_px=4;threshold_px=8;max_view_angle_deg=45;\
    max_view_angle_deg=90;query_keypoints=2048";

/// Validation block `fold` of `folds` (contiguous in the training split; `(folds - 1,
/// 5)` is the last fifth the other parts use) against a map of the rest, or the test split
/// against all training frames (`None`).
fn block(args: &Args, fold: Option<(usize, usize)>, xfeat: &Extractor) -> Result<Block> {
    let validation = fold.is_some();
    let full = posegnn::dataset::load(&args.dataset, &SplitFiles::default())?;
    let (split, fraction) = if let Some((i, folds)) = fold {
        let n = full.train.len();
        let (lo, hi) = (i * n / folds, (i + 1) * n / folds);
        let val = &full.train[lo..hi];
        // The harder validation's map: the training frames far from every validation camera.
        let far = |f: &&posegnn::dataset::Frame| {
            val.iter()
                .all(|v| v.pose.translation_error(&f.pose) > args.hard_validation)
        };
        let kept: Vec<&posegnn::dataset::Frame> = full.train[..lo]
            .iter()
            .chain(&full.train[hi..])
            .filter(far)
            .collect();
        let list: String = kept
            .iter()
            .copied()
            .chain(val)
            .map(|f| format!("{}\n", f.id))
            .collect();
        let file = args.out.join(format!("split-train-fold{i}of{folds}.txt"));
        std::fs::write(&file, list)?;
        tracing::info!(
            fold = i,
            kept = kept.len(),
            of = n - val.len(),
            "validation map"
        );
        let fraction = val.len() as f64 / (kept.len() + val.len()) as f64;
        (
            SplitFiles {
                train: Some(file),
                test: None,
            },
            fraction,
        )
    } else {
        (SplitFiles::default(), 0.0)
    };
    let opts = MapOptions {
        family: Family::NodePose,
        dataset: args.dataset.clone(),
        split: split.clone(),
        backbone: BackboneKind::EfficientNetLite0,
        weights: args.weights_dir.join("efficientnet_lite0.safetensors"),
        k: 20,
        exclude_adjacent: 10,
        train: TrainConfig::default(),
        validation_fraction: fraction,
        cache_dir: Some(PathBuf::from("models/cache")),
        batch_size: 8,
        progress: true,
        geometry: None,
    };
    let built = build_map(&opts)?;
    let split = posegnn::dataset::load(&args.dataset, &split)?;
    let n_train = built.map.len();
    let (train, queries) = if validation {
        let mut t = split.train;
        let v = t.split_off(n_train);
        (t, v)
    } else {
        (split.train, split.test)
    };
    let net = posegnn::backbone::load(BackboneKind::EfficientNetLite0, &opts.weights)?;
    let sha = posegnn::weights::sha256_file(&opts.weights)?;
    let cache = posegnn::dataset::features::FeatureCache::new(
        Path::new("models/cache"),
        &args.dataset,
        "efficientnet-lite0",
        &sha,
    );
    let query_features =
        posegnn::dataset::features::extract(net.as_ref(), &queries, Some(&cache), 8, true)?;
    let train_local = extract_local(xfeat, &train, 8, true)?;
    let query_local = extract_local(xfeat, &queries, 8, true)?;
    Ok(Block {
        map: built.map,
        train,
        queries,
        query_features,
        train_local,
        query_local,
        triangulate: args.geometry == "triangulate",
        triangulation: parse_triangulation(&args.triangulation, TriangulationOptions::default())?,
    })
}

impl Block {
    /// What the map's points are made from, for its spec.
    fn source(&self, model: DepthModel) -> PointSource {
        if self.triangulate {
            PointSource::Triangulated
        } else {
            PointSource::Depth { model }
        }
    }
}

impl Case {
    /// Worse than 10 cm / 5 deg: the issue's precision threshold.
    fn worse(&self) -> bool {
        self.t > 0.10 || self.r > 5.0
    }
}

/// What a rule passes of the validation answers and of the hard cases, and how many of each
/// are worse than 10 cm / 5 deg.
struct Tally<'a> {
    pass: Vec<&'a Case>,
    hard_pass: Vec<&'a Case>,
    vbad: usize,
    hbad: usize,
}

impl<'a> Tally<'a> {
    fn new(rule: &Rule, val: &[&'a Case], hard: &[&'a Case]) -> Self {
        let pass: Vec<&Case> = val.iter().copied().filter(|c| rule.passes(c)).collect();
        let hard_pass: Vec<&Case> = hard.iter().copied().filter(|c| rule.passes(c)).collect();
        let vbad = pass.iter().filter(|c| c.worse()).count();
        let hbad = hard_pass.iter().filter(|c| c.worse()).count();
        Self {
            pass,
            hard_pass,
            vbad,
            hbad,
        }
    }

    /// The share worse, validation and hard cases pooled.
    fn pooled(&self) -> f64 {
        (self.vbad + self.hbad) as f64 / (self.pass.len() + self.hard_pass.len()).max(1) as f64
    }
}

/// A REFINED rule: the bounds an answer's evidence must meet (the study's grid), and the
/// verdict model's score when there is one.
#[derive(Clone, Copy, Debug)]
struct Rule {
    inliers: usize,
    first: usize,
    sigma_m: f64,
    change_m: f64,
    change_deg: f64,
    verdict: Option<Verdict>,
}

impl Rule {
    fn passes(&self, c: &Case) -> bool {
        c.inliers >= self.inliers
            && c.first_inliers >= self.first
            && c.sigma_m <= self.sigma_m
            && c.change_m <= self.change_m
            && c.change_deg <= self.change_deg
            && self.verdict.is_none_or(|v| v.judge(&c.inputs).0)
    }

    /// No bound: the verdict alone.
    fn only(verdict: Verdict) -> Self {
        Rule {
            inliers: 0,
            first: 0,
            sigma_m: f64::MAX,
            change_m: f64::MAX,
            change_deg: f64::MAX,
            verdict: Some(verdict),
        }
    }
}

/// The shares of worse answers a verdict's threshold may let through on the answers it is
/// fitted to (validation alone, and pooled with the hard cases). Only those up to the issue's
/// 2 % are eligible; the others are shown for the trade.
const VERDICT_BOUNDS: [f64; 5] = [0.01, 0.02, 0.03, 0.04, 0.05];

/// A verdict fitted on `val` and `hard` (labelled within 10 cm / 5 deg), its threshold the
/// lowest score at which at most `bound` of the validation answers passing, and of those
/// pooled with the hard cases passing, are worse. None when none is.
fn fit_verdict(val: &[&Case], hard: &[&Case], bound: f64) -> Option<Verdict> {
    let usable: Vec<(&Case, [f64; FEATURES])> = val
        .iter()
        .chain(hard)
        .filter_map(|c| c.inputs.features().map(|x| (*c, x)))
        .collect();
    let x: Vec<[f64; FEATURES]> = usable.iter().map(|u| u.1).collect();
    let good: Vec<bool> = usable.iter().map(|u| !u.0.worse()).collect();
    let mut v = Verdict::fit(&x, &good)?;
    // Each case's score and whether it is worse, once; then every threshold counts them.
    let scored = |cases: &[&Case]| -> Vec<(f64, bool)> {
        cases
            .iter()
            .map(|c| {
                let s = c
                    .inputs
                    .features()
                    .map_or(f64::NEG_INFINITY, |x| v.score(&x));
                (s, c.worse())
            })
            .collect()
    };
    let (val_scores, hard_scores) = (scored(val), scored(hard));
    let above = |scores: &[(f64, bool)], t: f64| {
        let pass = scores.iter().filter(|s| s.0 >= t);
        (pass.clone().count(), pass.filter(|s| s.1).count())
    };
    let mut thresholds: Vec<f64> = val_scores
        .iter()
        .map(|s| s.0)
        .filter(|s| s.is_finite())
        .collect();
    thresholds.sort_by(f64::total_cmp);
    for t in thresholds {
        let (pass, vbad) = above(&val_scores, t);
        let (hard_pass, hbad) = above(&hard_scores, t);
        let pooled = (vbad + hbad) as f64 / (pass + hard_pass).max(1) as f64;
        if pass > 0 && vbad as f64 / pass as f64 <= bound && pooled <= bound {
            v.threshold = t;
            return Some(v);
        }
    }
    None
}

/// The verdict against the grid's rule, each chosen on all blocks but one and applied to that
/// one, in turn (`held_out`: the grid rule's pooled REFINED share and share worse there).
/// Kept: among the bounds of at most 2 % (the grid rule's eligibility), the one whose
/// held-out answers are most often REFINED with at most 2 % of them worse than
/// 10 cm / 5 deg, when it passes more held-out answers than the grid rule does or the grid
/// rule's exceed 2 %; then fitted on every block with that bound. None: the grid rule.
fn pick_verdict(
    val: &[Case],
    hard: &[Case],
    folds: usize,
    held_out: (f64, f64),
) -> Option<(Verdict, f64)> {
    fn part(cases: &[Case], i: usize, held: bool) -> Vec<&Case> {
        cases.iter().filter(|c| (c.fold == i) == held).collect()
    }
    println!(
        "\nA verdict model (logistic regression over the evidence) against the grid rule, blocks held out in turn:\n"
    );
    println!(
        "| threshold: worse at most, on the blocks it is fitted to | held-out REFINED % | held-out worse than 10 cm / 5 deg % |"
    );
    println!("| --- | --- | --- |");
    println!(
        "| the grid rule (above) | {:.1} | {:.1} |",
        100.0 * held_out.0,
        100.0 * held_out.1
    );
    let mut best: Option<(f64, f64)> = None;
    for bound in VERDICT_BOUNDS {
        let (mut refined, mut worse, mut n) = (0usize, 0usize, 0usize);
        for i in 0..folds.max(1) {
            let held = part(val, i, true);
            n += held.len();
            let Some(v) = fit_verdict(&part(val, i, false), &part(hard, i, false), bound) else {
                continue;
            };
            let rule = Rule::only(v);
            let pass: Vec<&&Case> = held.iter().filter(|c| rule.passes(c)).collect();
            refined += pass.len();
            worse += pass.iter().filter(|c| c.worse()).count();
        }
        let share = refined as f64 / n.max(1) as f64;
        let w = worse as f64 / refined.max(1) as f64;
        println!(
            "| {:.0} % | {:.1} | {:.1} |",
            100.0 * bound,
            100.0 * share,
            100.0 * w
        );
        if bound <= 0.02 && w <= 0.02 && best.is_none_or(|b| share > b.1) {
            best = Some((bound, share));
        }
    }
    let (bound, share) = best?;
    if share <= held_out.0 && held_out.1 <= 0.02 {
        println!("verdict not kept: the grid rule passes as many held-out answers within 2 %");
        return None;
    }
    let all_val: Vec<&Case> = val.iter().collect();
    let all_hard: Vec<&Case> = hard.iter().collect();
    let v = fit_verdict(&all_val, &all_hard, bound)?;
    println!("verdict kept: bound {:.0} %, {v:?}", 100.0 * bound);
    Some((v, bound))
}

/// The grid: min inliers x min first-pass inliers x max position sigma x max move by
/// projection (`f64::MAX`: no bound).
fn rule_grid() -> Vec<Rule> {
    let none = f64::MAX;
    let mut out = Vec::new();
    for (change_m, change_deg) in [(none, none), (0.02, 0.5), (0.01, 0.3)] {
        for sigma_m in [none, 0.01, 0.007, 0.005, 0.004, 0.003] {
            for first in [0usize, 50, 100] {
                for inliers in [0usize, 100, 150, 200, 300, 400] {
                    out.push(Rule {
                        inliers,
                        first,
                        sigma_m,
                        change_m,
                        change_deg,
                        verdict: None,
                    });
                }
            }
        }
    }
    out
}

/// The rule kept: among those whose share worse than 10 cm / 5 deg is at most 2 % (the
/// issue's bound) both on the validation answers alone and pooled with the hard cases, the one
/// that passes the most validation answers, then the most hard cases, then the smallest inlier
/// threshold. None when no rule is eligible.
fn pick_rule(val: &[&Case], hard: &[&Case]) -> Option<Rule> {
    // (validation passing, hard cases passing, smaller inlier threshold first)
    type Key = (usize, usize, std::cmp::Reverse<usize>);
    let mut best: Option<(Rule, Key)> = None;
    for rule in rule_grid() {
        let t = Tally::new(&rule, val, hard);
        let val_worse = t.vbad as f64 / t.pass.len().max(1) as f64;
        let key = (
            t.pass.len(),
            t.hard_pass.len(),
            std::cmp::Reverse(rule.inliers),
        );
        if t.pooled() <= 0.02 && val_worse <= 0.02 && best.is_none_or(|(_, k)| key > k) {
            best = Some((rule, key));
        }
    }
    best.map(|(r, _)| r)
}

/// What a validation query is served (errors: m, deg) under `rule` when the answers it does
/// not pass are served their unverified geometric pose if it has at least `min` inliers
/// (`None`: never, the coarse pose as before), else the coarse pose.
fn served(c: &Case, rule: &Rule, min: Option<usize>) -> (f64, f64) {
    if rule.passes(c) || min.is_some_and(|m| c.inliers >= m) {
        (c.t, c.r)
    } else {
        (c.coarse_t, c.coarse_r)
    }
}

/// Median position and rotation errors (cm, deg), the shares within 5 cm / 5 deg and
/// 10 cm / 10 deg (%) and the mean position error (cm) of served answers.
fn summary(errors: &[(f64, f64)]) -> (f64, f64, f64, f64, f64) {
    let mut t: Vec<f64> = errors.iter().map(|e| e.0).collect();
    let mut r: Vec<f64> = errors.iter().map(|e| e.1).collect();
    let n = errors.len().max(1) as f64;
    let within = |m: f64, deg: f64| errors.iter().filter(|e| e.0 <= m && e.1 <= deg).count();
    (
        100.0 * quantile(&mut t, 0.5),
        quantile(&mut r, 0.5),
        100.0 * within(0.05, 5.0) as f64 / n,
        100.0 * within(0.10, 10.0) as f64 / n,
        100.0 * t.iter().sum::<f64>() / n,
    )
}

/// The fallbacks compared: the coarse pose, or the unverified pose from this many inliers.
const FALLBACKS: [Option<usize>; 9] = [
    None,
    Some(12),
    Some(20),
    Some(30),
    Some(50),
    Some(60),
    Some(80),
    Some(100),
    Some(150),
];

/// The fallback kept for the answers the REFINED rule does not pass: the one whose served
/// answers are most often within 10 cm / 10 deg on validation, then within 5 cm / 5 deg (the
/// issue's served measures), then with the smallest mean position error (an unverified pose
/// metres off is worse than a coarse one decimetres off, though both miss 10 cm); the first
/// of the list on a tie. Prints the table, and with several blocks how the choice carries to
/// a block left out of it.
fn pick_fallback(
    val: &[Case],
    bare: &[(usize, f64, f64)],
    rule: &Rule,
    folds: usize,
) -> Option<usize> {
    let errors = |min: Option<usize>, keep: &dyn Fn(usize) -> bool| -> Vec<(f64, f64)> {
        val.iter()
            .filter(|c| keep(c.fold))
            .map(|c| served(c, rule, min))
            .chain(bare.iter().filter(|b| keep(b.0)).map(|b| (b.1, b.2)))
            .collect()
    };
    let best = |keep: &dyn Fn(usize) -> bool| {
        let mut best: Option<(Option<usize>, (f64, f64, f64))> = None;
        for min in FALLBACKS {
            let (_, _, p5, p10, mean) = summary(&errors(min, keep));
            if best.is_none_or(|(_, k)| (p10, p5, -mean) > k) {
                best = Some((min, (p10, p5, -mean)));
            }
        }
        best.and_then(|b| b.0)
    };
    println!("\nServed answers on validation by fallback for answers not REFINED:\n");
    println!(
        "| fallback | median cm | median deg | 5 cm / 5 deg % | 10 cm / 10 deg % | mean cm | per block 10 cm / 10 deg % |"
    );
    println!("| --- | --- | --- | --- | --- | --- | --- |");
    for min in FALLBACKS {
        let (t, r, p5, p10, mean) = summary(&errors(min, &|_| true));
        let blocks: Vec<String> = (0..folds)
            .map(|i| format!("{:.1}", summary(&errors(min, &|f| f == i)).3))
            .collect();
        let label = min.map_or("coarse pose".to_string(), |m| {
            format!("unverified pose from {m} inliers")
        });
        println!(
            "| {label} | {t:.1} | {r:.2} | {p5:.1} | {p10:.1} | {mean:.1} | {} |",
            blocks.join(" / ")
        );
    }
    let picked = best(&|_| true);
    println!("fallback picked: {picked:?}");
    if folds > 1 {
        let (mut p5, mut p10, mut n) = (0.0, 0.0, 0.0);
        for i in 0..folds {
            let min = best(&|f| f != i);
            let held = errors(min, &|f| f == i);
            let (_, _, a, b, _) = summary(&held);
            println!(
                "block {i} held out: fallback {min:?}: {a:.1} % within 5 cm / 5 deg, {b:.1} % within 10 cm / 10 deg"
            );
            p5 += a * held.len() as f64;
            p10 += b * held.len() as f64;
            n += held.len() as f64;
        }
        println!(
            "held out, pooled: {:.1} % within 5 cm / 5 deg, {:.1} % within 10 cm / 10 deg",
            p5 / n.max(1.0),
            p10 / n.max(1.0)
        );
    }
    picked
}

/// The covariance served with an unverified pose: the second moment of those answers' errors
/// in their own axes (`Shape` and size chosen as the REFINED model's are: nearest 95 % inside
/// the 95 % ellipsoid on blocks left out of the fit), no normal equations (their inliers do
/// not bound these errors).
fn fit_unverified_covariance(
    val: &[Case],
    rule: &Rule,
    min: usize,
    folds: usize,
) -> posegnn::map::Covariance {
    use posegnn::map::calibrate::{CovarianceModel, Sample, Shape, coverage, second_moment};
    let tagged: Vec<(usize, Sample)> = val
        .iter()
        .filter(|c| !rule.passes(c) && c.inliers >= min)
        .map(|c| {
            (
                c.fold,
                Sample {
                    estimate: c.estimate,
                    truth: c.truth,
                    normal: [[0.0; 6]; 6],
                    view_m: c.view_m,
                },
            )
        })
        .collect();
    let all: Vec<Sample> = tagged.iter().map(|t| t.1).collect();
    let mut best: Option<(f64, Shape, f64, f64)> = None;
    for shape in [Shape::Full, Shape::Diagonal, Shape::Isotropic] {
        // Up to 64: a block whose unverified poses are a tail of metre errors is not
        // covered by a fit to blocks without one unless the sizes reach that far.
        for k in [
            0.05, 0.1, 0.2, 0.3, 0.5, 0.75, 1.0, 1.5, 2.0, 3.0, 4.0, 6.0, 8.0, 12.0, 16.0, 24.0,
            32.0, 48.0, 64.0,
        ] {
            let (mut inside, mut n) = (0.0, 0usize);
            for i in 0..folds.max(2) {
                // One block: its halves by frame order, each checked on a fit to the other.
                let held = |j: usize, f: usize| {
                    if folds > 1 {
                        f == i
                    } else {
                        (j < tagged.len() / 2) == (i == 0)
                    }
                };
                let part = |h: bool| -> Vec<Sample> {
                    tagged
                        .iter()
                        .enumerate()
                        .filter(|(j, t)| held(*j, t.0) == h)
                        .map(|(_, t)| t.1)
                        .collect()
                };
                let (fit, check) = (part(false), part(true));
                if fit.is_empty() || check.is_empty() {
                    continue;
                }
                let model = CovarianceModel {
                    scale: 0.0,
                    floor: second_moment(&fit, shape, k, 0.0),
                    view_power: 0.0,
                };
                inside += coverage(&check, &model).0 * check.len() as f64;
                n += check.len();
            }
            let pooled = inside / n.max(1) as f64;
            if best.is_none_or(|b| (pooled - 0.95).abs() < b.0) {
                best = Some(((pooled - 0.95).abs(), shape, k, pooled));
            }
        }
    }
    let Some((_, shape, k, pooled)) = best else {
        return [[0.0; 6]; 6];
    };
    let floor = second_moment(&all, shape, k, 0.0);
    println!(
        "unverified covariance ({shape:?}, k {k}) on {} answers: held-out pooled coverage {:.1} %, sigma {:.1} / {:.1} / {:.1} cm, {:.2} / {:.2} / {:.2} deg",
        all.len(),
        100.0 * pooled,
        100.0 * floor[0][0].sqrt(),
        100.0 * floor[1][1].sqrt(),
        100.0 * floor[2][2].sqrt(),
        floor[3][3].sqrt().to_degrees(),
        floor[4][4].sqrt().to_degrees(),
        floor[5][5].sqrt().to_degrees()
    );
    floor
}

/// The retrieval descriptors compared against the backbone's (issue 29: "sharing work between
/// them, XFeat's pyramid is an image encoder too"): each pooled from what a refined query's
/// XFeat pass already computes, so a map searched by one of them would need no backbone pass
/// on the refined path.
const POOLINGS: [&str; 5] = [
    "XFeat dense, mean",
    "XFeat dense, signed sqrt of the mean",
    "XFeat dense, 2 x 2 regions",
    "XFeat dense, 3 x 3 regions",
    "XFeat keypoints, mean",
];

fn unit(mut v: Vec<f32>) -> Vec<f32> {
    let n = v.iter().map(|x| x * x).sum::<f32>().sqrt().max(1e-12);
    v.iter_mut().for_each(|x| *x /= n);
    v
}

/// Each region's mean of the unit cell descriptors of a (64, h, w) map (row-major), over a
/// g x g grid of regions, each region's mean made unit length, all of them concatenated.
fn regions(map: &[f32], (dim, h, w): (usize, usize, usize), g: usize) -> Vec<f32> {
    let mut out = vec![0f32; g * g * dim];
    let mut cell = vec![0f32; dim];
    for p in 0..h * w {
        for (c, v) in cell.iter_mut().enumerate() {
            *v = map[c * h * w + p];
        }
        let n = cell.iter().map(|v| v * v).sum::<f32>().sqrt().max(1e-12);
        let r = (p / w * g / h) * g + p % w * g / w;
        for (o, v) in out[r * dim..(r + 1) * dim].iter_mut().zip(&cell) {
            *o += v / n;
        }
    }
    out.chunks_exact(dim)
        .flat_map(|r| unit(r.to_vec()))
        .collect()
}

/// Every frame's descriptors, in [`POOLINGS`]' order, each unit length.
fn xfeat_globals(
    xfeat: &Extractor,
    frames: &[posegnn::dataset::Frame],
    local: &[LocalFeatures],
) -> Result<Vec<Vec<Vec<f32>>>> {
    use candle_core::{Device, IndexOp, Tensor};
    let bar = posegnn::progress::bar(frames.len() as u64, "XFeat global descriptors");
    let out = frames
        .iter()
        .zip(local)
        .map(|(f, l)| {
            let img = image::open(&f.image)?.to_rgb8();
            let (w, h) = (img.width() as usize, img.height() as usize);
            anyhow::ensure!(
                w % 32 == 0 && h % 32 == 0,
                "{}: {w}x{h} is not a multiple of 32",
                f.id
            );
            // The gray plane in the extractor's arithmetic (`Extractor::extract`).
            let gray: Vec<f32> = img
                .as_raw()
                .chunks_exact(3)
                .map(|p| (p[0] as f32 / 255.0 + p[1] as f32 / 255.0 + p[2] as f32 / 255.0) / 3.0)
                .collect();
            let x = Tensor::from_vec(gray, (1, 1, h, w), &Device::Cpu)?;
            let feats = xfeat.net().forward(&x)?.feats.i(0)?;
            let dims = feats.dims3()?;
            let map = feats.flatten_all()?.to_vec1::<f32>()?;
            let mean = regions(&map, dims, 1);
            let sqrt = unit(mean.iter().map(|v| v.signum() * v.abs().sqrt()).collect());
            let kp = unit(
                l.descriptors
                    .chunks_exact(64)
                    .fold(vec![0f32; 64], |mut acc, d| {
                        acc.iter_mut().zip(d).for_each(|(a, v)| *a += v);
                        acc
                    }),
            );
            bar.inc(1);
            Ok(vec![
                mean,
                sqrt,
                regions(&map, dims, 2),
                regions(&map, dims, 3),
                kp,
            ])
        })
        .collect();
    bar.finish_and_clear();
    out
}

/// One retrieval's result on a block: its top-1 images' pose distances and the answers when
/// the first pass is seeded with them.
#[derive(Debug, Clone, Serialize)]
struct RetrievalRow {
    fold: usize,
    descriptor: String,
    dim: usize,
    /// Median distance of the top-1 image's camera from the query's (m, deg).
    top1_m: f64,
    top1_deg: f64,
    /// Share of queries whose top-1 camera is within 0.5 m and 30 deg of theirs (%).
    top1_near: f64,
    /// Share of queries for which it is the backbone's top-1 too (%).
    same_as_backbone: f64,
    served_cm: f64,
    served_deg: f64,
    served_5cm_5deg: f64,
    served_10cm_10deg: f64,
    refined: f64,
    /// REFINED answers worse than 10 cm / 5 deg (% of the REFINED).
    refined_worse: f64,
    median_inliers: f64,
}

/// The backbone's retrieval against XFeat's pooled descriptors on one validation block:
/// which map image seeds the first pass, and what the answers become.
fn retrieval_part(
    b: &Block,
    s: &RefineSettings,
    xfeat: &Extractor,
    fold: usize,
) -> Result<Vec<RetrievalRow>> {
    use posegnn::map::{Query, QueryOptions};
    let train_g = xfeat_globals(xfeat, &b.train, &b.train_local)?;
    let query_g = xfeat_globals(xfeat, &b.queries, &b.query_local)?;
    let dim = b.map.index().dim();
    let local = truncated(&b.query_local, s.query_keypoints);
    let backbone: Vec<usize> = b
        .map
        .search(&b.query_features, Some(1))?
        .iter()
        .map(|n| n[0].index)
        .collect();
    let mut rows = Vec::new();
    for v in 0..=POOLINGS.len() {
        let top1: Vec<usize> = if v == 0 {
            backbone.clone()
        } else {
            query_g
                .iter()
                .map(|q| {
                    let dot = |t: &Vec<Vec<f32>>| -> f32 {
                        t[v - 1].iter().zip(&q[v - 1]).map(|(a, b)| a * b).sum()
                    };
                    let mut best = (f32::NEG_INFINITY, 0);
                    for (i, t) in train_g.iter().enumerate() {
                        let d = dot(t);
                        if d > best.0 {
                            best = (d, i);
                        }
                    }
                    best.1
                })
                .collect()
        };
        let (mut dm, mut dd, mut near, mut served, mut inliers) =
            (Vec::new(), Vec::new(), 0, Vec::new(), Vec::new());
        let (mut refined, mut worse) = (0usize, 0usize);
        for (qi, (q, f)) in b.queries.iter().zip(&local).enumerate() {
            let t = &b.train[top1[qi]].pose;
            let (m, deg) = (t.translation_error(&q.pose), t.rotation_error_deg(&q.pose));
            near += usize::from(m <= 0.5 && deg <= 30.0);
            dm.push(m);
            dd.push(deg);
            let query = Query {
                features: &b.query_features[qi * dim..(qi + 1) * dim],
                cells: None,
                local: Some(f),
                camera: None,
                options: QueryOptions {
                    k: None,
                    refine: true,
                    settings: Some(*s),
                },
            };
            let a = b.map.localize_seeded(&query, Some(&[top1[qi]]))?;
            let e = (
                a.pose.translation_error(&q.pose),
                a.pose.rotation_error_deg(&q.pose),
            );
            if a.status.is_refined() {
                refined += 1;
                worse += usize::from(e.0 > 0.10 || e.1 > 5.0);
            }
            served.push(e);
            inliers.push(a.evidence.as_ref().map_or(0.0, |ev| ev.inliers as f64));
        }
        let n = b.queries.len().max(1) as f64;
        let (cm, deg, w5, w10, _) = summary(&served);
        let row = RetrievalRow {
            fold,
            descriptor: if v == 0 {
                "backbone (EfficientNet-Lite0, the map's search)".into()
            } else {
                POOLINGS[v - 1].into()
            },
            dim: if v == 0 { dim } else { query_g[0][v - 1].len() },
            top1_m: quantile(&mut dm, 0.5),
            top1_deg: quantile(&mut dd, 0.5),
            top1_near: 100.0 * near as f64 / n,
            same_as_backbone: 100.0
                * top1.iter().zip(&backbone).filter(|(a, b)| a == b).count() as f64
                / n,
            served_cm: cm,
            served_deg: deg,
            served_5cm_5deg: w5,
            served_10cm_10deg: w10,
            refined: 100.0 * refined as f64 / n,
            refined_worse: 100.0 * worse as f64 / refined.max(1) as f64,
            median_inliers: quantile(&mut inliers, 0.5),
        };
        println!(
            "| {} | {} | {} | {:.2} m / {:.1} deg | {:.1} | {:.1} | {:.1} cm / {:.2} deg | {:.1} | {:.1} | {:.1} | {:.1} | {:.0} |",
            fold,
            row.descriptor,
            row.dim,
            row.top1_m,
            row.top1_deg,
            row.top1_near,
            row.same_as_backbone,
            row.served_cm,
            row.served_deg,
            row.served_5cm_5deg,
            row.served_10cm_10deg,
            row.refined,
            row.refined_worse,
            row.median_inliers
        );
        rows.push(row);
    }
    Ok(rows)
}

fn main() -> Result<()> {
    posegnn::cli::init_logging();
    let args = Args::parse();
    let part = |p: &str| args.only.is_empty() || args.only.iter().any(|o| o == p);
    std::fs::create_dir_all(&args.out)?;
    let xfeat_path = args.weights_dir.join("xfeat.safetensors");
    let xfeat_sha = posegnn::weights::sha256_file(&xfeat_path)?;
    let xfeat = Extractor::load(&xfeat_path, DetectOptions::default())?;
    let calib = posegnn::dataset::calibration(&args.dataset)?
        .context("the scene has no calibration.json")?;
    let mut rows: Vec<Row> = Vec::new();
    let mut threshold_rows = Vec::new();
    println!(
        "| part | setting | median cm | median deg | 2cm/2deg % | 5cm/5deg % | 10cm/10deg % | REFINED % | median inliers | KB/image | ms/query |"
    );
    println!("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |");
    let base = match &args.settings_json {
        Some(path) => serde_json::from_str(&std::fs::read_to_string(path)?)?,
        None => RefineSettings::default(),
    };
    let mut chosen = match &args.settings {
        Some(text) => parse_settings(text, base)?,
        None => base,
    };
    let store = (
        args.keypoints,
        args.descriptors
            .parse::<DescriptorPrecision>()
            .map_err(anyhow::Error::msg)?,
        DepthModel::Calibrated,
    );
    anyhow::ensure!(
        ["depth", "triangulate"].contains(&args.geometry.as_str()),
        "--geometry: depth or triangulate, not {}",
        args.geometry
    );
    anyhow::ensure!(
        args.geometry == "depth" || !part("store"),
        "the store part compares depth models: run it with --geometry depth"
    );
    if part("store")
        || part("candidates")
        || part("threshold")
        || part("retrieval")
        || part("triangulation")
        || part("views")
    {
        let t = Instant::now();
        let mut b = block(&args, Some((4, 5)), &xfeat)?;
        tracing::info!(
            seconds = t.elapsed().as_secs_f64(),
            "validation block ready"
        );
        // The reference's settings: the nearest image by global features, 8 px, every answer.
        let base = RefineSettings {
            candidates: 1,
            pose_candidates: 0,
            min_similarity: -1.0,
            threshold_px: 8.0,
            min_inliers: 0,
            query_keypoints: 4096,
            passes: 1,
            ..RefineSettings::default()
        };
        if part("store") {
            for model in [DepthModel::Calibrated, DepthModel::Registered] {
                let p = points(&b, 4096, DescriptorPrecision::F32, model, &calib)?;
                let bytes = attach(
                    &mut b.map,
                    p,
                    4096,
                    DescriptorPrecision::F32,
                    PointSource::Depth { model },
                    &xfeat_sha,
                )?;
                let (r, ms, _) = run(&b, base)?;
                let r = row(
                    "store",
                    &format!("depth {model:?}, 4096 keypoints, f32"),
                    "validation",
                    &r,
                    bytes,
                    ms,
                );
                print_row(&r);
                rows.push(r);
            }
            for n in [1024, 1536, 2048, 4096] {
                for precision in [
                    DescriptorPrecision::F32,
                    DescriptorPrecision::F16,
                    DescriptorPrecision::I8,
                ] {
                    if n == 4096 && precision == DescriptorPrecision::F32 {
                        continue; // the first row above
                    }
                    let p = points(&b, n, precision, DepthModel::Calibrated, &calib)?;
                    let bytes = attach(
                        &mut b.map,
                        p,
                        n,
                        precision,
                        PointSource::Depth {
                            model: DepthModel::Calibrated,
                        },
                        &xfeat_sha,
                    )?;
                    let (r, ms, _) = run(&b, base)?;
                    let r = row(
                        "store",
                        &format!("{n} keypoints, {precision:?}"),
                        "validation",
                        &r,
                        bytes,
                        ms,
                    );
                    print_row(&r);
                    rows.push(r);
                }
            }
        }
        let (n, precision, model) = store;
        let p = points(&b, n, precision, model, &calib)?;
        let source = b.source(model);
        let bytes = attach(&mut b.map, p, n, precision, source, &xfeat_sha)?;
        if part("retrieval") {
            println!(
                "\n| block | first pass seeded by | dim | top-1 camera, median | top-1 within 0.5 m / 30 deg % | backbone's top-1 % | served median | 5cm/5deg % | 10cm/10deg % | REFINED % | REFINED worse % | median inliers |"
            );
            println!("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |");
            let mut found = Vec::new();
            each_block(&args, &b, &xfeat, store, &calib, &xfeat_sha, |i, f| {
                let fold = if args.folds == 1 { 4 } else { i };
                found.extend(retrieval_part(f, &chosen, &xfeat, fold)?);
                Ok(())
            })?;
            std::fs::write(
                args.out.join("retrieval.json"),
                serde_json::to_string_pretty(&found)?,
            )?;
        }
        if part("triangulation") && args.geometry == "triangulate" {
            let grid = settings_list(
                args.triangulation_grid
                    .as_deref()
                    .unwrap_or(TRIANGULATION_GRID),
            );
            let base = b.triangulation;
            let mut pooled = vec![Pooled::default(); grid.len()];
            for i in 0..args.folds {
                let mut built;
                let f = if (i, args.folds) == (4, 5) || args.folds == 1 {
                    &mut b
                } else {
                    built = block(&args, Some((i, args.folds)), &xfeat)?;
                    &mut built
                };
                for (g, setting) in grid.iter().enumerate() {
                    let text = if setting == "default" { "" } else { setting };
                    f.triangulation = parse_triangulation(text, base)?;
                    let p = points(f, n, precision, model, &calib)?;
                    let per_image = p.stats().points_per_image;
                    let source = f.source(model);
                    attach(&mut f.map, p, n, precision, source, &xfeat_sha)?;
                    let (c, bare) = cases(f, &chosen, "validation")?;
                    let right = pooled[g].add(c, bare, per_image, f.queries.len());
                    tracing::info!(fold = i, setting, right, "triangulation");
                }
            }
            // Fold 4's map back to the settings the other parts use.
            b.triangulation = base;
            let p = points(&b, n, precision, model, &calib)?;
            let source = b.source(model);
            attach(&mut b.map, p, n, precision, source, &xfeat_sha)?;
            let rows = grid_table("triangulation", &grid, pooled);
            std::fs::write(
                args.out.join("triangulation.json"),
                serde_json::to_string_pretty(&rows)?,
            )?;
        }
        if part("views") {
            // How a query chooses and matches its map views, on every block: the map's points
            // stay, the query's settings change (`--grid` over the chosen settings).
            let grid = settings_list(args.grid.as_deref().unwrap_or(VIEWS_GRID));
            let mut pooled = vec![Pooled::default(); grid.len()];
            each_block(&args, &b, &xfeat, store, &calib, &xfeat_sha, |i, f| {
                let per_image = f.map.points().map_or(0.0, |p| p.stats().points_per_image);
                for (g, setting) in grid.iter().enumerate() {
                    let text = if setting == "chosen" { "" } else { setting };
                    let s = parse_settings(text, chosen)?;
                    let (c, bare) = cases(f, &s, "validation")?;
                    let right = pooled[g].add(c, bare, per_image, f.queries.len());
                    tracing::info!(fold = i, setting, right, "views");
                }
                Ok(())
            })?;
            let rows = grid_table("query settings", &grid, pooled);
            std::fs::write(
                args.out.join("views.json"),
                serde_json::to_string_pretty(&rows)?,
            )?;
        }
        if part("candidates") {
            let mut best: Option<(f64, RefineSettings)> = None;
            let grid: Vec<(&str, RefineSettings)> = vec![
                ("K_r 1", base),
                (
                    "K_r 2",
                    RefineSettings {
                        candidates: 2,
                        ..base
                    },
                ),
                (
                    "K_r 3",
                    RefineSettings {
                        candidates: 3,
                        ..base
                    },
                ),
                (
                    "K_r 5",
                    RefineSettings {
                        candidates: 5,
                        ..base
                    },
                ),
                (
                    "K_r 1 + 2 by pose",
                    RefineSettings {
                        pose_candidates: 2,
                        ..base
                    },
                ),
                (
                    "K_r 2 + 2 by pose",
                    RefineSettings {
                        candidates: 2,
                        pose_candidates: 2,
                        ..base
                    },
                ),
                (
                    "K_r 3 + 3 by pose",
                    RefineSettings {
                        candidates: 3,
                        pose_candidates: 3,
                        ..base
                    },
                ),
                (
                    "K_r 1, min similarity 0.8",
                    RefineSettings {
                        min_similarity: 0.8,
                        ..base
                    },
                ),
                (
                    "K_r 1, 4 px",
                    RefineSettings {
                        threshold_px: 4.0,
                        ..base
                    },
                ),
                (
                    "K_r 1, 12 px",
                    RefineSettings {
                        threshold_px: 12.0,
                        ..base
                    },
                ),
                (
                    "K_r 1, 2048 query keypoints",
                    RefineSettings {
                        query_keypoints: 2048,
                        ..base
                    },
                ),
                (
                    "K_r 3, 2048 query keypoints",
                    RefineSettings {
                        candidates: 3,
                        query_keypoints: 2048,
                        ..base
                    },
                ),
            ];
            let custom: Vec<(String, RefineSettings)> = match &args.grid {
                Some(g) => g
                    .split(';')
                    .map(|s| Ok((s.to_string(), parse_settings(s, base)?)))
                    .collect::<Result<_>>()?,
                None => grid.into_iter().map(|(l, s)| (l.to_string(), s)).collect(),
            };
            for (label, s) in custom {
                let (r, ms, _) = run(&b, s)?;
                let score = r.answer.within_5cm_5deg;
                if best.is_none_or(|(b, _)| score > b) {
                    best = Some((score, s));
                }
                let r = row("candidates", &label, "validation", &r, bytes, ms);
                print_row(&r);
                rows.push(r);
            }
            if let Some((_, s)) = best.filter(|_| args.settings.is_none()) {
                chosen = s;
            }
        }
        if part("threshold") {
            // Every pose the stage finds, whatever its support, on validation and on hard
            // cases (each query seeded with training images far from it); then the share and
            // the errors of those above each threshold.
            let given = |key: &str| args.settings.as_ref().is_some_and(|s| s.contains(key));
            let (val, hard, bare, n_queries) = if args.folds > 1 {
                let (mut val, mut hard, mut bare, mut n_queries) =
                    (Vec::new(), Vec::new(), Vec::new(), 0);
                each_block(&args, &b, &xfeat, store, &calib, &xfeat_sha, |i, f| {
                    n_queries += f.queries.len();
                    let tag = |c: Case| Case { fold: i, ..c };
                    let (c, no_pose) = cases(f, &chosen, "validation")?;
                    val.extend(c.into_iter().map(tag));
                    bare.extend(no_pose.into_iter().map(|(t, r)| (i, t, r)));
                    hard.extend(hard_cases(f, &chosen, 3)?.into_iter().map(tag));
                    tracing::info!(fold = i, cases = val.len(), hard = hard.len(), "fold done");
                    Ok(())
                })?;
                (val, hard, bare, n_queries)
            } else {
                let (val, no_pose) = cases(&b, &chosen, "validation")?;
                let hard = hard_cases(&b, &chosen, 3)?;
                let bare = no_pose.into_iter().map(|(t, r)| (0, t, r)).collect();
                (val, hard, bare, b.queries.len())
            };
            report_bias(&val);
            let (mut val, mut hard) = (val, hard);
            if args.folds > 1 {
                let reference = val.clone();
                local_consistency(&mut val, &reference);
                local_consistency(&mut hard, &reference);
            }
            std::fs::write(
                args.out.join("validation-cases.json"),
                serde_json::to_string(&val.iter().chain(&hard).collect::<Vec<_>>())?,
            )?;
            let all_val: Vec<&Case> = val.iter().collect();
            let all_hard: Vec<&Case> = hard.iter().collect();
            println!("\nREFINED rule on validation + hard cases (settings {chosen:?}):\n");
            println!(
                "| min inliers | min first-pass inliers | max position sigma | max change by projection | validation REFINED % | their median cm | p95 cm | worse than 10 cm / 5 deg | hard cases passing (of {}) | of which worse | pooled: worse % |",
                hard.len()
            );
            println!("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |");
            // Every rule of the grid; then the one `pick_rule` keeps.
            for rule in rule_grid() {
                let Rule {
                    inliers: t,
                    first,
                    sigma_m,
                    change_m: cm,
                    change_deg: deg,
                    ..
                } = rule;
                let tally = Tally::new(&rule, &all_val, &all_hard);
                let Tally {
                    pass,
                    hard_pass,
                    vbad,
                    hbad,
                } = &tally;
                let share = pass.len() as f64 / n_queries as f64;
                let pooled = tally.pooled();
                let mut tr: Vec<f64> = pass.iter().map(|c| c.t).collect();
                let (median, p95) = (quantile(&mut tr.clone(), 0.5), quantile(&mut tr, 0.95));
                let bound = |v: f64| {
                    if v < f64::MAX {
                        serde_json::json!(v)
                    } else {
                        serde_json::Value::Null
                    }
                };
                let line = serde_json::json!({
                    "min_inliers": t, "min_first_inliers": first,
                    "max_position_sigma_m": bound(sigma_m),
                    "max_change_m": bound(cm), "max_change_deg": bound(deg),
                    "share": share,
                    "median_m": median, "p95_m": p95,
                    "worse_than_10cm_5deg": vbad, "refined": pass.len(),
                    "hard_passing": hard_pass.len(), "hard_passing_worse_than_10cm_5deg": hbad, "hard_tries": hard.len(),
                    "pooled_worse": pooled,
                });
                let show = |v: f64, unit: f64, name: &str| {
                    if v < f64::MAX {
                        format!("{:.1} {name}", unit * v)
                    } else {
                        "none".into()
                    }
                };
                let change = if cm < f64::MAX {
                    format!("{:.1} cm / {deg} deg", 100.0 * cm)
                } else {
                    "none".into()
                };
                println!(
                    "| {t} | {first} | {} | {change} | {:.1} | {:.1} | {:.1} | {vbad} of {} | {} | {hbad} | {:.1} |",
                    show(sigma_m, 1e3, "mm"),
                    100.0 * share,
                    100.0 * median,
                    100.0 * p95,
                    pass.len(),
                    hard_pass.len(),
                    100.0 * pooled
                );
                threshold_rows.push(line);
            }
            let picked = pick_rule(&all_val, &all_hard);
            println!("picked: {picked:?}");
            let mut grid_held_out = None;
            if args.folds > 1 {
                // How the choice carries to a stretch it did not see: the rule chosen the same
                // way on all blocks but one, applied to that one, for each block.
                let (mut refined, mut worse) = (0usize, 0usize);
                for i in 0..args.folds {
                    fn part(cases: &[Case], i: usize, held: bool) -> Vec<&Case> {
                        cases.iter().filter(|c| (c.fold == i) == held).collect()
                    }
                    let Some(rule) = pick_rule(&part(&val, i, false), &part(&hard, i, false))
                    else {
                        println!("block {i} held out: no eligible rule on the others");
                        continue;
                    };
                    let held = part(&val, i, true);
                    let pass: Vec<&&Case> = held.iter().filter(|c| rule.passes(c)).collect();
                    let w = pass.iter().filter(|c| c.worse()).count();
                    println!(
                        "block {i} held out: {rule:?} passes {} of {}, {w} worse than 10 cm / 5 deg",
                        pass.len(),
                        held.len()
                    );
                    refined += pass.len();
                    worse += w;
                }
                println!(
                    "held out, pooled: {:.1} % REFINED, {:.1} % of them worse than 10 cm / 5 deg",
                    100.0 * refined as f64 / n_queries as f64,
                    100.0 * worse as f64 / refined.max(1) as f64
                );
                grid_held_out = Some((
                    refined as f64 / n_queries as f64,
                    worse as f64 / refined.max(1) as f64,
                ));
            }
            let rule_given =
                given("min_inliers") || given("min_first_inliers") || given("max_position_sigma_m");
            if let Some(r) = picked.filter(|_| !rule_given) {
                chosen.min_inliers = r.inliers;
                chosen.min_first_inliers = r.first;
                chosen.max_position_sigma_m = r.sigma_m;
                chosen.max_pass_change_m = r.change_m;
                chosen.max_pass_change_deg = r.change_deg;
            }
            if let (Some(held_out), false) = (grid_held_out, given("verdict")) {
                chosen.verdict = None;
                if let Some((v, _)) = pick_verdict(&val, &hard, args.folds, held_out) {
                    let open = Rule::only(v);
                    chosen.verdict = Some(v);
                    chosen.min_inliers = open.inliers;
                    chosen.min_first_inliers = open.first;
                    chosen.max_position_sigma_m = open.sigma_m;
                    chosen.max_pass_change_m = open.change_m;
                    chosen.max_pass_change_deg = open.change_deg;
                }
            }
            let rule = Rule {
                inliers: chosen.min_inliers,
                first: chosen.min_first_inliers,
                sigma_m: chosen.max_position_sigma_m,
                change_m: chosen.max_pass_change_m,
                change_deg: chosen.max_pass_change_deg,
                verdict: chosen.verdict,
            };
            if !given("serve_unverified_min_inliers") {
                chosen.serve_unverified_min_inliers = pick_fallback(&val, &bare, &rule, args.folds);
            }
            if let Some(min) = chosen.serve_unverified_min_inliers
                && !given("unverified_covariance")
            {
                chosen.unverified_covariance =
                    fit_unverified_covariance(&val, &rule, min, args.folds);
            }
            // The covariance model (map::calibrate::fit_covariance), fitted on the validation
            // answers the rule passes.
            let tagged: Vec<(usize, posegnn::map::calibrate::Sample)> = val
                .iter()
                .filter(|c| rule.passes(c))
                .filter_map(|c| {
                    Some((
                        c.fold,
                        posegnn::map::calibrate::Sample {
                            estimate: c.estimate,
                            truth: c.truth,
                            normal: c.cov?,
                            view_m: c.view_m,
                        },
                    ))
                })
                .collect();
            let samples: Vec<posegnn::map::calibrate::Sample> =
                tagged.iter().map(|(_, s)| *s).collect();
            // The model must hold on images it was not fitted on. With one block: each
            // candidate (floor shape, size k, scale of the normal equations) is fitted on one
            // half of the block (by frame order) and checked on the other, both ways; kept: the
            // one whose checked coverages are nearest 95 %. With several blocks: fitted on all
            // blocks but one and checked on that one, for each (the blocks lie on different
            // stretches of the trajectory, as the test frames do, so this measures how the
            // model carries to a new stretch); kept: the narrowest (least pooled held-out
            // coverage) of those that cover at least 90 % of every held-out block, of each
            // third of the answers by distance to the map's nearest view, and of the far third
            // when fitted on the nearer two thirds of the other blocks, or, if none does,
            // the one whose worst block or third is covered most. A model nearest 95 % pooled
            // (the rule before 2026-12-24's last section) covered one block's answers 81 %
            // and the test frames' 81 %: each stretch has its own correlated error, and a
            // robot's estimator needs the ellipsoid to hold on whichever it is on. Then
            // refitted on all.
            use posegnn::map::calibrate::{CovarianceModel, Shape, coverage, second_moment};
            let splits: Vec<(
                Vec<posegnn::map::calibrate::Sample>,
                Vec<posegnn::map::calibrate::Sample>,
            )> = if args.folds > 1 {
                (0..args.folds)
                    .map(|i| {
                        let part = |keep: bool| {
                            tagged
                                .iter()
                                .filter(|(f, _)| (*f == i) != keep)
                                .map(|(_, s)| *s)
                                .collect::<Vec<_>>()
                        };
                        (part(true), part(false))
                    })
                    .collect()
            } else {
                let (first, second) = samples.split_at(samples.len() / 2);
                vec![
                    (first.to_vec(), second.to_vec()),
                    (second.to_vec(), first.to_vec()),
                ]
            };
            // The thirds of the answers' distance to the map's nearest view: the errors grow
            // with it (the section "the error grows with the distance" of
            // docs/refine-study.md), so a model must also hold on the far third, not only on
            // each block on average.
            let mut distances: Vec<f64> = samples
                .iter()
                .map(|s| s.view_m)
                .filter(|d| d.is_finite())
                .collect();
            distances.sort_by(f64::total_cmp);
            let edges = match distances.len() {
                0 => [f64::INFINITY; 2],
                n => [distances[n / 3], distances[2 * n / 3]],
            };
            let third = |d: f64| usize::from(d >= edges[0]) + usize::from(d >= edges[1]);
            // The samples with a known distance whose third passes `keep`.
            let in_thirds = |s: &[posegnn::map::calibrate::Sample],
                             keep: &dyn Fn(usize) -> bool| {
                s.iter()
                    .filter(|s| s.view_m.is_finite() && keep(third(s.view_m)))
                    .copied()
                    .collect::<Vec<_>>()
            };
            println!(
                "distance thirds split at {:.3} and {:.3} (m + deg / 100)",
                edges[0], edges[1]
            );
            // (miss, shape, scale of the normal equations, k, view power)
            type Candidate = ((bool, f64), Shape, f64, f64, f64);
            let mut best: Option<Candidate> = None;
            let mut covariance_rows = Vec::new();
            // The floor constant (view power 0), or growing with the view distance; from the
            // highest power down, so that a tie keeps the simpler.
            for view_power in [2.0, 1.0, 0.0] {
                for shape in [Shape::Full, Shape::Diagonal, Shape::Isotropic] {
                    for scale in [0.0, 1.0, 10.0, 100.0] {
                        for k in [1.0, 1.5, 2.0, 3.0, 4.0, 6.0, 8.0, 12.0, 16.0] {
                            let mut cross = Vec::new();
                            let mut inside = 0.0;
                            let mut checked = 0usize;
                            let mut by_third = [(0.0, 0usize); 3];
                            // Beyond what it was fitted on: fitted on the nearer two thirds
                            // of the fitting blocks, checked on the far third of the held-out
                            // one. The test's last frames lie farther from the map's views than
                            // any validation third (docs/refine-study.md), so a model must carry
                            // outwards, not only hold where its samples were.
                            let (mut far_inside, mut far_n) = (0.0, 0usize);
                            for (fit, check) in &splits {
                                if fit.is_empty() || check.is_empty() {
                                    continue;
                                }
                                let m = CovarianceModel {
                                    scale,
                                    floor: second_moment(fit, shape, k, view_power),
                                    view_power,
                                };
                                let c = coverage(check, &m).0;
                                cross.push(c);
                                inside += c * check.len() as f64;
                                checked += check.len();
                                for (t, (held, n)) in by_third.iter_mut().enumerate() {
                                    let part = in_thirds(check, &|u| u == t);
                                    *held += coverage(&part, &m).0 * part.len() as f64;
                                    *n += part.len();
                                }
                                let (near, beyond) =
                                    (in_thirds(fit, &|u| u < 2), in_thirds(check, &|u| u == 2));
                                if !near.is_empty() && !beyond.is_empty() {
                                    let m = CovarianceModel {
                                        floor: second_moment(&near, shape, k, view_power),
                                        ..m
                                    };
                                    far_inside += coverage(&beyond, &m).0 * beyond.len() as f64;
                                    far_n += beyond.len();
                                }
                            }
                            let extrapolated: Vec<f64> = (far_n > 0)
                                .then(|| far_inside / far_n as f64)
                                .into_iter()
                                .collect();
                            let pooled = inside / checked.max(1) as f64;
                            let thirds: Vec<f64> = by_third
                                .iter()
                                .filter(|(_, n)| *n > 0)
                                .map(|(held, n)| held / *n as f64)
                                .collect();
                            // (fails the every-block-and-third bound, then what is minimised)
                            let worst = cross
                                .iter()
                                .chain(&thirds)
                                .chain(&extrapolated)
                                .copied()
                                .fold(f64::INFINITY, f64::min);
                            let miss = if args.folds > 1 {
                                if worst >= MIN_BLOCK_COVERAGE {
                                    (false, pooled)
                                } else {
                                    (true, -worst)
                                }
                            } else {
                                (false, cross.iter().map(|c| (c - 0.95).abs()).sum::<f64>())
                            };
                            covariance_rows.push(serde_json::json!({
                            "shape": format!("{shape:?}"), "scale": scale, "k": k, "view_power": view_power,
                            "held_out_coverage": cross, "pooled": pooled,
                            "held_out_by_distance_third": thirds,
                            "far_third_fitted_near": extrapolated,
                        }));
                            // Ties (a scale whose normal equations add nothing) go to the larger
                            // scale: it keeps each answer's own evidence in its covariance.
                            if k == 1.0 || best.is_none_or(|b| miss <= b.0) {
                                println!(
                                    "covariance {shape:?} scale {scale} k {k} view power {view_power}: held-out coverage {cross:.3?}, by distance third {thirds:.3?}, far third fitted on the near {extrapolated:.3?}, pooled {pooled:.3}"
                                );
                            }
                            if best.is_none_or(|b| miss <= b.0) {
                                best = Some((miss, shape, scale, k, view_power));
                            }
                        }
                    }
                }
            }
            std::fs::write(
                args.out.join("covariance-models.json"),
                serde_json::to_string_pretty(&covariance_rows)?,
            )?;
            if let (Some((_, shape, scale, k, view_power)), false) = (best, given("covariance_")) {
                let model = CovarianceModel {
                    scale,
                    floor: second_moment(&samples, shape, k, view_power),
                    view_power,
                };
                let (inside, z) = coverage(&samples, &model);
                chosen.covariance_scale = model.scale;
                chosen.covariance_floor = model.floor;
                chosen.covariance_view_power = model.view_power;
                let flat: Vec<String> = model
                    .floor
                    .iter()
                    .flatten()
                    .map(|v| format!("{v:.6e}"))
                    .collect();
                println!(
                    "\ncovariance model ({shape:?}, k {k}, view power {view_power}) on {} REFINED validation answers: scale {} floor {}: inside {:.1} %, z RMS {z:.2?}",
                    samples.len(),
                    model.scale,
                    flat.join(":"),
                    100.0 * inside
                );
            }
            let (_, _, answers) = run(&b, chosen)?;
            let truth: Vec<Pose> = b.queries.iter().map(|f| f.pose).collect();
            let report = posegnn::eval::refined_report(&answers, &truth);
            let r = row(
                "threshold",
                &format!("{chosen:?}"),
                "validation",
                &report,
                bytes,
                0.0,
            );
            print_row(&r);
            println!("covariance on validation: {:?}", report.covariance);
            rows.push(r);
        }
    }
    if part("final") {
        let mut b = block(&args, None, &xfeat)?;
        let (n, precision, model) = store;
        let p = points(&b, n, precision, model, &calib)?;
        let source = b.source(model);
        let bytes = attach(&mut b.map, p, n, precision, source, &xfeat_sha)?;
        let (r, ms, answers) = run(&b, chosen)?;
        // Every test answer's evidence, to report (never to choose) how the REFINED rule
        // chosen on validation behaves here.
        let test: Vec<Case> = answers
            .iter()
            .zip(&b.queries)
            .filter_map(|(a, q)| case("test", a, &q.pose))
            .collect();
        report_bias(&test);
        std::fs::write(
            args.out.join("test-cases.json"),
            serde_json::to_string(&test)?,
        )?;
        println!("covariance on test: {:?}", r.covariance);
        println!(
            "REFINED worse than 10 cm / 5 deg on test: {:.1} %",
            100.0 * r.refined_worse_10cm_5deg
        );
        let r = row("final", &format!("{chosen:?}"), "test", &r, bytes, ms);
        print_row(&r);
        rows.push(r);
    }
    // The chosen settings as `posegnn-train --refine-settings` reads them.
    std::fs::write(
        args.out.join("chosen.json"),
        serde_json::to_string_pretty(&chosen)?,
    )?;
    let json = serde_json::json!({ "rows": rows, "threshold": threshold_rows, "chosen": chosen });
    let path = args.out.join("results.json");
    std::fs::write(&path, serde_json::to_string_pretty(&json)?)?;
    println!("results: {}", path.display());
    Ok(())
}
