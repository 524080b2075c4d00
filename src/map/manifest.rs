//! What a map directory's `manifest.json` records: the format version, the backbone and its
//! weights, the training hyper-parameters and summary, the validation report, and the
//! geometric map's camera, point source and refinement settings. The rest of the crate writes
//! (`train`) and reads (`map`, `service`, `eval`) these; this file depends on nothing above
//! the model, the geometry and the metrics.

use serde::{Deserialize, Serialize};

use crate::backbone::BackboneKind;
use crate::image::Preprocess;
use crate::metrics::Report;
use crate::model::{Aggregation, LayerKind, Readout};

/// Version of the on-disk layout this build writes: 3 adds the geometric map.
pub const FORMAT_VERSION: u32 = 3;
/// The oldest version this build still reads: format 2 maps load and are answered coarse only.
pub const OLDEST_FORMAT_VERSION: u32 = 2;
/// Manifest file name inside a map directory.
pub const MANIFEST_FILE: &str = "manifest.json";
/// Tensor file name inside a map directory.
pub const TENSORS_FILE: &str = "map.safetensors";

/// Training hyper-parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainConfig {
    /// Layer kind.
    pub kind: LayerKind,
    /// Neighbour pooling of WL layers.
    pub aggregation: Aggregation,
    /// Hidden sizes.
    pub hidden: Vec<usize>,
    /// Weight of the quaternion term of the loss (10 indoors, 200 outdoors in the paper).
    pub alpha: f64,
    /// Full-graph epochs (one optimiser step each).
    pub epochs: usize,
    /// Adam learning rate.
    pub lr: f64,
    /// Decoupled weight decay (AdamW); 0 is plain Adam.
    pub weight_decay: f64,
    /// Dropout probability after each graph layer.
    pub dropout: f32,
    /// Seed of parameter initialisation and dropout.
    pub seed: u64,
    /// Standardise each feature dimension (training mean and deviation) before the model.
    pub standardize: bool,
    /// Networks trained with seeds `seed`, `seed + 1`, ...; the map averages their poses.
    pub ensemble: usize,
    /// Probability of dropping each training edge, drawn anew every epoch (node-pose); the
    /// kept edges are scaled by 1 / (1 - p).
    #[serde(default)]
    pub edge_dropout: f32,
    /// Graphs per optimiser step (graph-pose; node-pose trains on the whole graph at once).
    #[serde(default = "default_graph_batch")]
    pub graph_batch: usize,
}

fn default_graph_batch() -> usize {
    32
}

impl Default for TrainConfig {
    /// `posegnn-train`'s defaults: the settings chosen on validation (README).
    fn default() -> Self {
        Self {
            kind: LayerKind::Wl,
            aggregation: Aggregation::Mean,
            hidden: crate::model::HIDDEN.to_vec(),
            alpha: 10.0,
            epochs: 500,
            lr: 1e-3,
            weight_decay: 0.0,
            dropout: 0.0,
            seed: 0,
            standardize: true,
            ensemble: 1,
            edge_dropout: 0.0,
            graph_batch: default_graph_batch(),
        }
    }
}

impl TrainConfig {
    /// The model's view of raw backbone features: standardised when configured.
    pub fn model_input(&self, training_features: &[f32], features: &[f32], dim: usize) -> Vec<f32> {
        if self.standardize {
            crate::model::Standardize::fit(training_features, dim).apply(features)
        } else {
            features.to_vec()
        }
    }
}

/// The graph-pose part of a manifest: each image is a graph of its feature map's cells.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct GraphPoseSpec {
    /// Cells per image (49 for a 7x7 feature map).
    pub cells: usize,
    /// Neighbours of each cell among the image's other cells.
    pub k: usize,
    /// Graph-level readout.
    pub readout: Readout,
}

/// Facts about the training data and the run, kept for reports and the server's confidence.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainingSummary {
    /// The dataset directory as given.
    pub dataset: String,
    /// Training images.
    pub n_images: usize,
    /// Smallest training position, per axis.
    pub position_min: [f64; 3],
    /// Largest training position, per axis.
    pub position_max: [f64; 3],
    /// Training time of the GNN ensemble (all members), seconds.
    pub seconds: f64,
    /// Final training loss of the GNN, mean over the ensemble's members.
    pub final_loss: f32,
    /// Final training loss of the MLP baseline, mean over its members.
    pub mlp_final_loss: f32,
    /// Median distance from a training image to its nearest other training image in feature
    /// space: the scale a query's nearest-neighbour distance is judged against.
    pub median_nn_feature_distance: f32,
    /// 95th percentile of the training images' distances to their nearest training neighbour
    /// outside their own +-T frames: a query further than this from every training image is
    /// answered with LOW_CONFIDENCE.
    pub low_confidence_distance: f32,
}

/// The map's `manifest.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    /// [`FORMAT_VERSION`] at writing.
    pub format_version: u32,
    /// posegnn version that wrote it.
    pub library_version: String,
    /// Model family: `node-pose`, or `graph-pose` (then [`Manifest::graph_pose`] says how).
    pub model: String,
    /// Backbone the features come from.
    pub backbone: BackboneKind,
    /// SHA-256 of the backbone weights file.
    pub weights_sha256: String,
    /// Image preprocessing (fixed by the backbone; recorded so serving can check it).
    pub preprocess: Preprocess,
    /// Neighbours per node.
    pub k: usize,
    /// Temporal exclusion used for training neighbourhoods (+-frames; 0 = none).
    pub exclude_adjacent: usize,
    /// Backbone feature dimension.
    pub input_dim: usize,
    /// Training hyper-parameters (layer kind and sizes included).
    pub train: TrainConfig,
    /// Training data and run summary.
    pub training: TrainingSummary,
    /// The GNN and both baselines on the frames held out of training, if any were.
    pub validation: Option<Report>,
    /// For a graph-pose map: the cell graph's shape.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub graph_pose: Option<GraphPoseSpec>,
    /// SHA-256 of `map.safetensors`, written by [`Map::save`] and checked by [`Map::load`]
    /// (absent in maps written before it existed, which load unchecked).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tensors_sha256: Option<String>,
    /// The geometric map (format 3 and later; absent, the map answers coarse only).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub geometry: Option<GeometrySpec>,
    /// The tensor file's name in the map directory when not `map.safetensors`: an updated map
    /// writes its tensors under a new name and then replaces the manifest, so the manifest's
    /// rename is the one step that commits a new version.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tensors_file: Option<String>,
    /// Tensor files of earlier committed versions still kept in the directory, newest first
    /// (`Map::save_keeping`): a replica that read an earlier manifest can still load them.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub previous_tensors_files: Vec<String>,
    /// The parameters of the HNSW search graph stored with the map (`search.hnsw` in its
    /// tensors), when one is: a server searching with HNSW and the same parameters loads it
    /// instead of building it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub hnsw: Option<crate::index::HnswParams>,
    /// The images added to or removed from the map since it was trained, oldest first.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub history: Vec<HistoryEntry>,
}

/// One change of a map's images, as `manifest.json` records it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct HistoryEntry {
    /// `add` or `remove`.
    pub action: String,
    /// Seconds since the Unix epoch.
    pub unix_seconds: u64,
    /// Who asked: the admin token's name, or `cli`.
    pub by: String,
    /// The frame ids added or removed.
    pub frames: Vec<String>,
    /// Training images after the change.
    pub images_after: usize,
    /// The content version the change was applied to.
    pub from_version: String,
}

/// The geometric map: where its points came from, its camera, how it is stored and how
/// queries are refined against it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GeometrySpec {
    /// Depth (and through which model) or triangulation.
    pub source: super::points::PointSource,
    /// XFeat keypoints detected per training image (before those without a point were
    /// dropped).
    pub keypoints_per_image: usize,
    /// How descriptors are stored.
    pub descriptors: super::points::DescriptorPrecision,
    /// SHA-256 of the XFeat weights the keypoints came from; a query's must match.
    pub xfeat_sha256: String,
    /// The camera of the map's images: a query without its own camera is taken to have this
    /// one, scaled to its image size.
    pub camera: crate::geometry::Camera,
    /// Row-major 4x4 transform from the image camera's coordinates to those of the frame the
    /// poses describe (identity unless a calibration says otherwise, e.g. 7-Scenes' depth
    /// camera): answers come back in the map's own pose convention.
    pub camera_to_pose: [[f64; 4]; 4],
    /// How queries are refined against the map.
    pub refine: RefineSettings,
    /// Sizes and counts.
    pub stats: super::points::PointStats,
}

/// How a query is refined, recorded with the map (chosen on validation, docs/refine-study.md).
/// Fields missing from an older manifest take today's defaults.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct RefineSettings {
    /// Candidate training images by global-feature distance (the query's nearest first).
    pub candidates: usize,
    /// Also the training images nearest the coarse pose (position and viewing direction).
    pub pose_candidates: usize,
    /// Mutual matches below this cosine similarity are not used (-1: all).
    pub min_similarity: f32,
    /// RANSAC inlier threshold, pixels of the query image.
    pub threshold_px: f64,
    /// The refinement's Cauchy loss scale as a share of `threshold_px` (LO-RANSAC's polish
    /// and the final Levenberg-Marquardt): residuals well above it pull the pose less.
    pub loss_scale_ratio: f64,
    /// An answer is REFINED when its pose has at least this many inliers ...
    pub min_inliers: usize,
    /// ... its first pass (against the images found by global features) at least this many:
    /// later passes look where the first pose says, so a first pose from a wrong image can
    /// gather hundreds of inliers around itself ...
    pub min_first_inliers: usize,
    /// ... and its inliers pin its position down: the normal equations' standard deviation
    /// of the position (sqrt of the trace of their position block, uncalibrated) is at most
    /// this, metres. Many inliers in a small patch of the image, or all far away, leave a
    /// pose loosely held however many there are.
    pub max_position_sigma_m: f64,
    /// XFeat keypoints per query.
    pub query_keypoints: usize,
    /// Passes of the geometric stage: the first against the candidates above, each later one
    /// against the map images nearest the previous pass's pose, while the support grows.
    pub passes: usize,
    /// Of the later passes, the first this many match by mutual nearest neighbours against
    /// the `mutual_views` map images nearest the pose so far and solve afresh (no prior); the
    /// rest match the `pose_views` nearest by projection.
    pub mutual_passes: usize,
    /// Map images nearest the estimated pose matched in each mutual pass.
    pub mutual_views: usize,
    /// Map images nearest the estimated pose matched in each pass by projection.
    pub pose_views: usize,
    /// Those images' viewing directions are within this angle of the estimate's, degrees.
    pub max_view_angle_deg: f64,
    /// The later passes' map images lie at least this far apart (metres; 0: the nearest,
    /// however crowded): the nearest few frames of one stretch of trajectory see the query
    /// from one side only.
    pub min_view_spacing_m: f64,
    /// Later passes match by projection within this radius, pixels (0: mutual nearest
    /// neighbours against the pose-nearest images instead).
    pub projection_px: f64,
    /// A match by projection needs at least this cosine similarity.
    pub projection_min_similarity: f32,
    /// The REFINED answer's covariance: the normal equations' times this ...
    pub covariance_scale: f64,
    /// ... plus this covariance in the answer's own axes (its pose frame: position x, y, z,
    /// then rotation about them; m^2, rad^2), rotated into the map's frame: the errors of the
    /// map itself (depth, calibration, its poses), correlated across every inlier, which the
    /// normal equations of independent pixel errors do not see. Fitted on validation.
    pub covariance_floor: [[f64; 6]; 6],
    /// ... grown as the answer's distance to the map's nearest view to this power, at 0.5 m
    /// the floor itself (`map::calibrate::view_factor`; 0: a constant floor). Fitted on
    /// validation.
    pub covariance_view_power: f64,
    /// REFINED only if the passes by projection moved the pose at most this far from the
    /// last pose of mutual matches, metres ...
    pub max_pass_change_m: f64,
    /// ... and degrees.
    pub max_pass_change_deg: f64,
    /// Mutual matching on int8 descriptors (the query's quantized as the map stores them)
    /// with integer dot products, the same on every CPU; false: f32 cosines of the map's rows
    /// read back as f32 (the path before int8 matching, kept for comparison).
    pub int8_matching: bool,
    /// An answer not REFINED whose pose has at least this many inliers is served that
    /// unverified pose (its status still says why it is not REFINED) instead of the coarse
    /// one; `None`: always the coarse pose. Chosen on validation: the fallback whose served
    /// answers are most often within 10 cm / 10 deg.
    pub serve_unverified_min_inliers: Option<usize>,
    /// The covariance served with an unverified pose, in its own axes (as
    /// `covariance_floor`), from the validation errors of the unverified poses served:
    /// wider than a REFINED answer's, as their errors are.
    pub unverified_covariance: [[f64; 6]; 6],
    /// When set, REFINED also needs this model's score of the evidence (inliers, first-pass
    /// inliers, position sigma, move by projection, inlier ratio, RMS) at its threshold
    /// (`map::verdict`; status `UNLIKELY` otherwise); the bounds above still apply.
    pub verdict: Option<super::verdict::Verdict>,
}

impl Default for RefineSettings {
    /// The settings chosen on the redkitchen validation blocks (docs/refine-study.md,
    /// docs/refine-study/chosen.json): the top-1 image by global features, then one pass of
    /// mutual matches against the two map images nearest that pose and one by projection
    /// (8 px) over the five nearest the next; RANSAC at 8 px (these three chosen on the five
    /// blocks on 2026-12-24: 91.7 % of the validation queries within 10 cm / 5 deg with the
    /// rule off, 88.3 % with 4 px, three views and 6 px); 2048 query keypoints against maps of
    /// 2048 per image (chosen on the blocks after that: 94.8 % against 91.8 % for 1536 and
    /// 1536); REFINED by the verdict model alone, no bounds (a logistic regression over the
    /// evidence whose threshold lets at most 2 % of the validation answers, and of those pooled
    /// with the hard cases, be worse than 10 cm / 5 deg; held out block by block it passed
    /// 89.7 % with 0.9 % worse); the covariance model (full, 8x the validation errors' second
    /// moment, plus the normal equations) whose 95 % ellipsoids, fitted on four blocks and
    /// checked on the fifth in turn, are the narrowest that hold at least 90 % of every
    /// block's errors (pooled 97.6 %; the model nearest 95 % pooled held one block's 81 %); an answer not
    /// REFINED whose pose has 150 inliers is served that pose (94.8 % of the served validation
    /// answers within 10 cm / 10 deg, against 89.0 % with the coarse pose) with its own
    /// covariance, fitted the same way.
    fn default() -> Self {
        Self {
            candidates: 1,
            pose_candidates: 0,
            min_similarity: -1.0,
            threshold_px: 8.0,
            loss_scale_ratio: 0.5,
            min_inliers: 0,
            min_first_inliers: 0,
            max_position_sigma_m: f64::MAX,
            query_keypoints: 2048,
            passes: 3,
            mutual_passes: 1,
            mutual_views: 2,
            pose_views: 5,
            max_view_angle_deg: 60.0,
            min_view_spacing_m: 0.0,
            projection_px: 8.0,
            projection_min_similarity: 0.7,
            covariance_scale: 1.0,
            covariance_floor: [
                [
                    0.017504160510376624,
                    -0.001032424386583611,
                    0.0016773085642092839,
                    0.00040415209340067615,
                    -0.008959196376532579,
                    0.001432458220543045,
                ],
                [
                    -0.001032424386583611,
                    0.0037069090780733303,
                    0.0017037301973577574,
                    0.0024570751474107637,
                    0.0002861248736439888,
                    0.0004207411515965183,
                ],
                [
                    0.0016773085642092839,
                    0.0017037301973577574,
                    0.002361434671413986,
                    0.0014211734063097861,
                    -0.0013406873760614078,
                    0.0007602959037802219,
                ],
                [
                    0.00040415209340067615,
                    0.0024570751474107637,
                    0.0014211734063097861,
                    0.0018991078303804917,
                    -0.0004675166807252664,
                    0.0003899185441187535,
                ],
                [
                    -0.008959196376532579,
                    0.0002861248736439888,
                    -0.0013406873760614078,
                    -0.0004675166807252664,
                    0.005326176169145353,
                    -0.0008787405258399525,
                ],
                [
                    0.001432458220543045,
                    0.0004207411515965183,
                    0.0007602959037802219,
                    0.0003899185441187535,
                    -0.0008787405258399525,
                    0.0007764636674923749,
                ],
            ],
            covariance_view_power: 0.0,
            max_pass_change_m: f64::MAX,
            max_pass_change_deg: f64::MAX,
            int8_matching: true,
            serve_unverified_min_inliers: Some(150),
            unverified_covariance: [
                [0.015334357575959068, 0.0, 0.0, 0.0, 0.0, 0.0],
                [0.0, 0.0029727984227761683, 0.0, 0.0, 0.0, 0.0],
                [0.0, 0.0, 0.0021347079454471273, 0.0, 0.0, 0.0],
                [0.0, 0.0, 0.0, 0.0012256494614956105, 0.0, 0.0],
                [0.0, 0.0, 0.0, 0.0, 0.003135519077691193, 0.0],
                [0.0, 0.0, 0.0, 0.0, 0.0, 0.0008754554466819248],
            ],
            verdict: Some(super::verdict::Verdict {
                weights: [
                    2.3530738790883596,
                    1.4044502536151642,
                    0.9988644752406334,
                    -1.8740715521330984,
                    -0.8907421045007372,
                    -0.42170269179669473,
                    1.2756064400743883,
                    -0.29935820358432713,
                ],
                mean: [
                    0.0,
                    6.2267884948424115,
                    4.254886156963357,
                    -5.650380144538653,
                    -5.366779357746029,
                    -2.2919509011894688,
                    0.9122244281271964,
                    4.077958837728532,
                ],
                scale: [
                    1.0,
                    1.0838371845911905,
                    1.3201505467650598,
                    0.9780007227484379,
                    2.327886908799651,
                    2.715394903656334,
                    0.08300257260984777,
                    0.5177673903244578,
                ],
                threshold: 1.1386681627921973,
            }),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::RefineSettings;

    #[test]
    fn the_default_refine_settings_are_the_study_s_chosen_ones() {
        // posegnn-train writes the defaults; the study writes chosen.json: one must not drift
        // from the other.
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/docs/refine-study/chosen.json");
        let text = std::fs::read_to_string(path).expect("docs/refine-study/chosen.json");
        let chosen: RefineSettings = serde_json::from_str(&text).expect("chosen.json parses");
        // Numbers to 1e-12 relative: a JSON parser need not round to the nearest double.
        fn close(a: &serde_json::Value, b: &serde_json::Value) -> bool {
            use serde_json::Value as V;
            match (a, b) {
                (V::Number(x), V::Number(y)) => {
                    let (x, y) = (x.as_f64().unwrap(), y.as_f64().unwrap());
                    (x - y).abs() <= 1e-12 * x.abs().max(y.abs())
                }
                (V::Array(x), V::Array(y)) => {
                    x.len() == y.len() && x.iter().zip(y).all(|(x, y)| close(x, y))
                }
                (V::Object(x), V::Object(y)) => {
                    x.len() == y.len()
                        && x.iter().all(|(k, v)| y.get(k).is_some_and(|w| close(v, w)))
                }
                _ => a == b,
            }
        }
        let (c, d) = (
            serde_json::to_value(chosen).unwrap(),
            serde_json::to_value(RefineSettings::default()).unwrap(),
        );
        assert!(close(&c, &d), "chosen.json {c}\ndefaults {d}");
    }
}
