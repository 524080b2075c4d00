//! Training a pose model on the full training graph: Adam(W), the paper's loss, a progress bar.

use std::path::{Path, PathBuf};
use std::time::Instant;

use candle_core::{DType, Device, Tensor};
use candle_nn::{AdamW, Optimizer, ParamsAdamW, VarBuilder, VarMap};
use indicatif::{ProgressBar, ProgressStyle};

use crate::backbone::BackboneKind;
use crate::dataset::features::{FeatureCache, extract};
use crate::dataset::seven_scenes::SplitFiles;
use crate::graph::{Exclusion, training_graph};
use crate::index::ExactIndex;
use crate::map::{Manifest, Map, Parameters, TrainConfig, TrainingSummary};
use crate::metrics::Report;
use crate::model::layers::Adjacency;
use crate::model::{
    Dropout, GraphPose, GraphPoseConfig, LayerKind, NodePose, NodePoseConfig, Readout, pose_loss,
    seed_parameters,
};
use crate::pose::Pose;
use crate::weights::sha256_file;
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng, rngs::StdRng};

/// The training graph in tensors.
#[derive(Debug, Clone)]
pub struct TrainGraph {
    /// Node features, (N, D) f32.
    pub features: Tensor,
    /// Who each node hears from.
    pub adjacency: Adjacency,
    /// Target positions (N, 3).
    pub positions: Tensor,
    /// Target unit quaternions (N, 4).
    pub orientations: Tensor,
}

impl TrainGraph {
    /// Packs features (N x D row-major), neighbourhoods and poses into tensors.
    pub fn new(
        features: &[f32],
        dim: usize,
        neighbors: &[u32],
        k: usize,
        poses: &[Pose],
    ) -> candle_core::Result<Self> {
        let n = poses.len();
        let dev = Device::Cpu;
        let (positions, orientations) = pose_targets(poses)?;
        Ok(Self {
            features: Tensor::from_slice(features, (n, dim), &dev)?,
            adjacency: Adjacency::for_training(neighbors, k, n)?,
            positions,
            orientations,
        })
    }
}

/// Training targets: positions (N, 3) and unit quaternions (N, 4).
fn pose_targets(poses: &[Pose]) -> candle_core::Result<(Tensor, Tensor)> {
    let n = poses.len();
    let positions: Vec<f32> = poses
        .iter()
        .flat_map(|p| p.position.map(|v| v as f32))
        .collect();
    let orientations: Vec<f32> = poses
        .iter()
        .flat_map(|p| p.rotation.map(|v| v as f32))
        .collect();
    Ok((
        Tensor::from_vec(positions, (n, 3), &Device::Cpu)?,
        Tensor::from_vec(orientations, (n, 4), &Device::Cpu)?,
    ))
}

/// A trained model with its parameters.
pub struct Trained<M = NodePose> {
    /// The parameters (names as in the checkpoint).
    pub varmap: VarMap,
    /// The model.
    pub model: M,
    /// Loss of the last epoch.
    pub final_loss: f32,
    /// Loss after every epoch.
    pub losses: Vec<f32>,
    /// Wall-clock training time.
    pub seconds: f64,
}

impl<M> Trained<M> {
    /// The trained parameters by checkpoint name, as a map stores them.
    pub fn parameters(&self) -> candle_core::Result<Parameters> {
        let data = self
            .varmap
            .data()
            .lock()
            .map_err(|_| candle_core::Error::Msg("poisoned varmap".into()))?;
        Ok(data
            .iter()
            .map(|(k, v)| (k.clone(), v.as_tensor().detach()))
            .collect())
    }
}

/// The parameters of every member of an ensemble.
pub fn parameters<M>(members: &[Trained<M>]) -> candle_core::Result<Vec<Parameters>> {
    members.iter().map(Trained::parameters).collect()
}

/// What every training loop shares: the parameters, the optimiser, dropout, the progress bar
/// and the loss log.
struct Run {
    start: Instant,
    varmap: VarMap,
    opt: AdamW,
    dropout: Dropout,
    bar: ProgressBar,
    losses: Vec<f32>,
}

impl Run {
    /// Builds the model under a fresh seeded parameter set and the optimiser over it.
    fn begin<M>(
        config: &TrainConfig,
        label: Option<&str>,
        build: impl FnOnce(VarBuilder) -> candle_core::Result<M>,
    ) -> candle_core::Result<(Self, M)> {
        let start = Instant::now();
        let varmap = VarMap::new();
        let model = build(VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu))?;
        seed_parameters(&varmap, config.seed)?;
        let opt = AdamW::new(
            varmap.all_vars(),
            ParamsAdamW {
                lr: config.lr,
                weight_decay: config.weight_decay,
                ..Default::default()
            },
        )?;
        let run = Self {
            start,
            varmap,
            opt,
            dropout: Dropout::new(config.dropout, config.seed.wrapping_add(1)),
            bar: epoch_bar(config.epochs, label),
            losses: Vec::with_capacity(config.epochs),
        };
        Ok((run, model))
    }

    /// Records an epoch's loss; a non-finite one ends training with an error.
    fn epoch(&mut self, value: f32) -> candle_core::Result<()> {
        if !value.is_finite() {
            candle_core::bail!("training diverged (loss {value}); lower the learning rate");
        }
        self.losses.push(value);
        self.bar.set_message(format!("loss {value:.4}"));
        self.bar.inc(1);
        Ok(())
    }

    fn finish<M>(self, model: M) -> Trained<M> {
        self.bar.finish_and_clear();
        Trained {
            varmap: self.varmap,
            model,
            final_loss: self.losses.last().copied().unwrap_or(f32::NAN),
            losses: self.losses,
            seconds: self.start.elapsed().as_secs_f64(),
        }
    }
}

/// Trains a node-pose model (or, with `LayerKind::Mlp`, the graph-free baseline) on the graph.
pub fn train(
    config: &TrainConfig,
    graph: &TrainGraph,
    label: Option<&str>,
) -> candle_core::Result<Trained> {
    let model_config = NodePoseConfig {
        kind: config.kind,
        aggregation: config.aggregation,
        input_dim: graph.features.dim(1)?,
        hidden: config.hidden.clone(),
    };
    let (mut run, model) = Run::begin(config, label, |vb| NodePose::new(model_config, vb))?;
    let mut edge_rng = StdRng::seed_from_u64(config.seed.wrapping_add(2));
    for _ in 0..config.epochs {
        let adjacency = drop_edges(&graph.adjacency, config.edge_dropout, &mut edge_rng)?;
        let pred = model.forward_graph(&graph.features, &adjacency, Some(&mut run.dropout))?;
        let loss = pose_loss(&pred, &graph.positions, &graph.orientations, config.alpha)?;
        run.opt.backward_step(&loss)?;
        run.epoch(loss.to_scalar::<f32>()?)?;
    }
    Ok(run.finish(model))
}

/// The adjacency with each edge dropped with probability `p` and the rest scaled by
/// 1 / (1 - p), so a node's expected message sum is unchanged.
fn drop_edges(adjacency: &Adjacency, p: f32, rng: &mut StdRng) -> candle_core::Result<Adjacency> {
    if p <= 0.0 {
        return Ok(adjacency.clone());
    }
    let Adjacency::Dense { matrix, k } = adjacency else {
        candle_core::bail!(
            "edge dropout needs the dense training adjacency (graphs up to 8192 nodes)"
        );
    };
    let keep = 1.0 / (1.0 - p);
    let mask: Vec<f32> = (0..matrix.elem_count())
        .map(|_| if rng.random::<f32>() < p { 0.0 } else { keep })
        .collect();
    Ok(Adjacency::Dense {
        matrix: (matrix * Tensor::from_vec(mask, matrix.shape(), matrix.device())?)?,
        k: *k,
    })
}

/// Graph-pose training data: every image's cells (standardised when configured) and the kNN
/// adjacency among them.
#[derive(Debug, Clone)]
pub struct CellGraphs {
    /// Cells, (M, n, D).
    pub cells: Tensor,
    /// Adjacency per image, (M, n, n).
    pub adjacency: Tensor,
    /// Target positions (M, 3).
    pub positions: Tensor,
    /// Target unit quaternions (M, 4).
    pub orientations: Tensor,
    /// Neighbours per cell.
    pub k: usize,
}

impl CellGraphs {
    /// Packs `model_cells` (M x n x D, already standardised) with adjacencies built from the
    /// raw cells `raw_cells` (the graph is the backbone's geometry, not the model's input).
    pub fn new(
        raw_cells: &[f32],
        model_cells: &[f32],
        n: usize,
        dim: usize,
        k: usize,
        poses: &[Pose],
    ) -> candle_core::Result<Self> {
        let m = poses.len();
        if raw_cells.len() != m * n * dim || model_cells.len() != raw_cells.len() {
            candle_core::bail!(
                "{} cell values for {m} images of {n} cells of {dim}",
                raw_cells.len()
            );
        }
        let adjacency: Vec<f32> = raw_cells
            .chunks_exact(n * dim)
            .flat_map(|img| crate::model::graph_pose::cell_adjacency(img, dim, k))
            .collect();
        let dev = Device::Cpu;
        let (positions, orientations) = pose_targets(poses)?;
        Ok(Self {
            cells: Tensor::from_slice(model_cells, (m, n, dim), &dev)?,
            adjacency: Tensor::from_vec(adjacency, (m, n, n), &dev)?,
            positions,
            orientations,
            k: k.min(n.saturating_sub(1)),
        })
    }
}

/// Trains a graph-pose model: `config.epochs` passes over the images in shuffled mini-batches
/// of `config.graph_batch` graphs, one Adam step each.
pub fn train_graph_pose(
    config: &TrainConfig,
    graphs: &CellGraphs,
    readout: Readout,
    label: Option<&str>,
) -> candle_core::Result<Trained<GraphPose>> {
    let (m, _, dim) = graphs.cells.dims3()?;
    let model_config = GraphPoseConfig {
        kind: config.kind,
        aggregation: config.aggregation,
        input_dim: dim,
        hidden: config.hidden.clone(),
        k: graphs.k,
        readout,
    };
    let (mut run, model) = Run::begin(config, label, |vb| GraphPose::new(model_config, vb))?;
    let mut rng = StdRng::seed_from_u64(config.seed.wrapping_add(3));
    let mut order: Vec<u32> = (0..m as u32).collect();
    for _ in 0..config.epochs {
        order.shuffle(&mut rng);
        let mut sum = 0.0;
        for chunk in order.chunks(config.graph_batch.max(1)) {
            let idx = Tensor::from_slice(chunk, chunk.len(), &Device::Cpu)?;
            let pred = model.forward(
                &graphs.cells.index_select(&idx, 0)?,
                &graphs.adjacency.index_select(&idx, 0)?,
                Some(&mut run.dropout),
            )?;
            let loss = pose_loss(
                &pred,
                &graphs.positions.index_select(&idx, 0)?,
                &graphs.orientations.index_select(&idx, 0)?,
                config.alpha,
            )?;
            run.opt.backward_step(&loss)?;
            sum += loss.to_scalar::<f32>()? * chunk.len() as f32;
        }
        run.epoch(sum / m.max(1) as f32)?;
    }
    Ok(run.finish(model))
}

fn epoch_bar(epochs: usize, label: Option<&str>) -> ProgressBar {
    match label {
        Some(l) => {
            let bar = ProgressBar::new(epochs as u64);
            bar.set_style(
                ProgressStyle::with_template(
                    "{prefix} [{bar:30}] epoch {pos}/{len} {msg} eta {eta}",
                )
                .unwrap_or_else(|_| ProgressStyle::default_bar())
                .progress_chars("=> "),
            );
            bar.set_prefix(l.to_string());
            bar
        }
        None => ProgressBar::hidden(),
    }
}

/// Trains `config.ensemble` models, member i with seed `config.seed + i`, one after another
/// (each already uses every core).
pub fn train_ensemble(
    config: &TrainConfig,
    graph: &TrainGraph,
    label: Option<&str>,
) -> candle_core::Result<Vec<Trained>> {
    ensemble(config, label, |member, label| train(member, graph, label))
}

/// Runs `train_one` for each ensemble member with its own seed and progress label.
fn ensemble<M>(
    config: &TrainConfig,
    label: Option<&str>,
    train_one: impl Fn(&TrainConfig, Option<&str>) -> candle_core::Result<Trained<M>>,
) -> candle_core::Result<Vec<Trained<M>>> {
    if config.ensemble == 0 {
        candle_core::bail!("an ensemble needs at least one model");
    }
    (0..config.ensemble)
        .map(|i| {
            let member = TrainConfig {
                seed: config.seed.wrapping_add(i as u64),
                ..config.clone()
            };
            let label = label.map(|l| match config.ensemble {
                1 => l.to_string(),
                n => format!("{l} {}/{n}", i + 1),
            });
            train_one(&member, label.as_deref())
        })
        .collect()
}

/// Which model a map holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Family {
    /// Node-pose: every training image a node of one kNN graph; a query joins it.
    NodePose,
    /// Graph-pose: every image its own graph of feature-map cells.
    GraphPose {
        /// Neighbours of each cell among its image's other cells.
        k: usize,
        /// Graph-level readout.
        readout: Readout,
    },
}

impl Family {
    /// The manifest's name for it.
    pub fn name(self) -> &'static str {
        match self {
            Family::NodePose => "node-pose",
            Family::GraphPose { .. } => "graph-pose",
        }
    }
}

/// Everything `posegnn-train` needs to build a map.
#[derive(Debug, Clone)]
pub struct MapOptions {
    /// Node-pose or graph-pose.
    pub family: Family,
    /// The dataset directory.
    pub dataset: PathBuf,
    /// Explicit split files.
    pub split: SplitFiles,
    /// Backbone.
    pub backbone: BackboneKind,
    /// Backbone weights file.
    pub weights: PathBuf,
    /// Neighbours per node.
    pub k: usize,
    /// Temporal exclusion for training neighbourhoods (+-frames).
    pub exclude_adjacent: usize,
    /// Model and optimiser settings.
    pub train: TrainConfig,
    /// Fraction of the training frames (the last ones, in order) held out as validation.
    pub validation_fraction: f64,
    /// Feature cache directory (`None`: no cache).
    pub cache_dir: Option<PathBuf>,
    /// Frames per backbone batch.
    pub batch_size: usize,
    /// Show progress bars.
    pub progress: bool,
    /// The geometric map to build beside the GNN (`None`: a map answered coarse only).
    pub geometry: Option<GeometryOptions>,
}

/// Where a geometric map's 3-D points come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PointsFrom {
    /// Depth where every training frame has a depth image (calibrated when the dataset has a
    /// `calibration.json`), triangulation otherwise.
    Auto,
    /// Depth images, through this model.
    Depth(crate::dataset::depth::DepthModel),
    /// Triangulated from the training poses.
    Triangulation,
}

/// How the geometric map is built.
#[derive(Debug, Clone)]
pub struct GeometryOptions {
    /// Where its points come from.
    pub points: PointsFrom,
    /// The XFeat weights.
    pub xfeat_weights: PathBuf,
    /// XFeat keypoints per training image.
    pub keypoints: usize,
    /// How descriptors are stored.
    pub descriptors: crate::map::points::DescriptorPrecision,
    /// How queries are refined (recorded in the map).
    pub refine: crate::map::RefineSettings,
    /// XFeat keypoints per query (validation and serving).
    pub query_keypoints: usize,
    /// Settings of triangulation, where points are triangulated.
    pub triangulation: crate::map::points::TriangulationOptions,
    /// The colour camera: where the dataset has a `calibration.json` it replaces that file's
    /// colour camera (the depth camera and the depth-to-colour transform stay; the size must be
    /// the file's), where it has none it is the images' camera.
    pub camera: Option<crate::geometry::Camera>,
}

impl GeometryOptions {
    /// The defaults chosen on validation (BENCHMARKS.md) with these XFeat weights.
    pub fn new(xfeat_weights: PathBuf) -> Self {
        Self {
            points: PointsFrom::Auto,
            xfeat_weights,
            keypoints: 2048,
            descriptors: crate::map::points::DescriptorPrecision::I8,
            refine: crate::map::RefineSettings::default(),
            query_keypoints: crate::map::RefineSettings::default().query_keypoints,
            triangulation: Default::default(),
            camera: None,
        }
    }
}

/// `calib` with its colour camera replaced by `color`, which must have the same image size.
fn with_color(
    calib: &crate::dataset::depth::Calibration,
    color: Option<crate::geometry::Camera>,
) -> Result<crate::dataset::depth::Calibration, BuildError> {
    let Some(color) = color else {
        return Ok(*calib);
    };
    if (color.width, color.height) != (calib.color.width, calib.color.height) {
        return Err(BuildError::Options(format!(
            "a colour camera of {}x{} for images of {}x{} (calibration.json)",
            color.width, color.height, calib.color.width, calib.color.height
        )));
    }
    Ok(crate::dataset::depth::Calibration { color, ..*calib })
}

/// A dataset's posed frames as images for [`Map::add_images`](crate::map::Map::add_images):
/// features of the map's own backbone (the weights' SHA-256 must be the map's), and for a map
/// with geometry the XFeat keypoints (`xfeat`, whose SHA-256 must be the map's) and the depth
/// carried into the map's camera as the map's points were (through the dataset's
/// `calibration.json` for the calibrated model).
pub fn images_to_add(
    map: &crate::map::Map,
    dataset: &Path,
    frames: &[crate::dataset::Frame],
    weights: &Path,
    xfeat: Option<&Path>,
    batch_size: usize,
    progress: bool,
) -> Result<Vec<crate::map::NewImage>, BuildError> {
    use crate::dataset::depth::DepthModel;
    use crate::map::points::PointSource;
    let sha = sha256_file(weights)?;
    if sha != map.manifest.weights_sha256 {
        return Err(BuildError::Options(format!(
            "{} has SHA-256 {sha}; the map was built with {}",
            weights.display(),
            map.manifest.weights_sha256
        )));
    }
    let net = crate::backbone::load(map.manifest.backbone, weights)?;
    let features =
        crate::dataset::features::extract(net.as_ref(), frames, None, batch_size, progress)
            .map_err(Box::new)?;
    let dim = map.index().dim();
    let geo_err = |e: &dyn std::fmt::Display| BuildError::Geometry(e.to_string());
    let (local, depth): (Vec<Option<_>>, Vec<Option<_>>) = match &map.manifest.geometry {
        None => (vec![None; frames.len()], vec![None; frames.len()]),
        Some(g) => {
            let Some(xfeat) = xfeat else {
                return Err(BuildError::Options(
                    "the map has geometry: give the XFeat weights".into(),
                ));
            };
            let xsha = sha256_file(xfeat)?;
            if xsha != g.xfeat_sha256 {
                return Err(BuildError::Options(format!(
                    "{} has SHA-256 {xsha}; the map's keypoints come from {}",
                    xfeat.display(),
                    g.xfeat_sha256
                )));
            }
            let extractor = crate::local::Extractor::load(
                xfeat,
                crate::local::DetectOptions {
                    top_k: g.keypoints_per_image,
                    ..Default::default()
                },
            )
            .map_err(|e| geo_err(&e))?;
            let local =
                crate::dataset::features::extract_local(&extractor, frames, batch_size, progress)
                    .map_err(Box::new)?;
            // A calibrated map carries depth through its own colour camera, which may have
            // replaced the file's at build.
            let calibration = match (g.source, crate::dataset::calibration(dataset)?) {
                (
                    PointSource::Depth {
                        model: DepthModel::Calibrated,
                    },
                    Some(c),
                ) => Some(with_color(&c, Some(g.camera))?),
                (_, c) => c,
            };
            let invalid = [0u16, 65535];
            let depth = frames
                .iter()
                .map(|f| -> Result<_, BuildError> {
                    let (PointSource::Depth { model }, Some(path)) = (g.source, &f.depth) else {
                        return Ok(None);
                    };
                    let raw = crate::dataset::depth::read_depth_png(path, &invalid)?;
                    Ok(Some(match (model, &calibration) {
                        (DepthModel::Calibrated, Some(c)) => {
                            crate::dataset::depth::depth_in_color(&raw, c)
                        }
                        (DepthModel::Calibrated, None) => {
                            return Err(BuildError::Options(format!(
                                "the map's depth is calibrated but {} has no calibration.json",
                                dataset.display()
                            )));
                        }
                        (DepthModel::Registered, _) => raw,
                    }))
                })
                .collect::<Result<Vec<_>, _>>()?;
            (local.into_iter().map(Some).collect(), depth)
        }
    };
    Ok(frames
        .iter()
        .zip(features.chunks_exact(dim))
        .zip(local.into_iter().zip(depth))
        .map(|((f, x), (local, depth))| crate::map::NewImage {
            id: f.id.clone(),
            pose: f.pose,
            features: x.to_vec(),
            local,
            depth,
        })
        .collect())
}

/// Why a map could not be built.
#[derive(Debug, thiserror::Error)]
pub enum BuildError {
    /// Reading the dataset failed.
    #[error(transparent)]
    Dataset(#[from] crate::dataset::DatasetError),
    /// Loading the backbone failed.
    #[error(transparent)]
    Backbone(#[from] crate::backbone::BackboneError),
    /// Hashing the weights failed.
    #[error(transparent)]
    Weights(#[from] crate::weights::WeightsError),
    /// Extracting features failed.
    #[error(transparent)]
    Features(#[from] Box<crate::dataset::features::FeatureError>),
    /// The graph could not be built (K too large for the data, for instance).
    #[error("building the training graph: {0}")]
    Graph(#[from] crate::index::IndexError),
    /// Training failed.
    #[error("training: {0}")]
    Train(#[from] candle_core::Error),
    /// Assembling the map failed.
    #[error(transparent)]
    Map(#[from] crate::map::MapError),
    /// Building the geometric map failed.
    #[error("geometric map: {0}")]
    Geometry(String),
    /// The options are inconsistent.
    #[error("{0}")]
    Options(String),
}

fn total_seconds<M>(t: &[Trained<M>]) -> f64 {
    t.iter().map(|m| m.seconds).sum()
}

fn mean_loss<M>(t: &[Trained<M>]) -> f32 {
    t.iter().map(|m| m.final_loss).sum::<f32>() / t.len() as f32
}

/// The trained GNN ensemble of either family.
enum Gnn {
    Node(Vec<Trained>),
    Graph(Vec<Trained<GraphPose>>, Option<crate::model::Standardize>),
}

/// A built map, with its validation metrics when part of the training split was held out.
pub struct Built {
    /// The map (not yet saved).
    pub map: Map,
    /// GNN metrics on the validation frames.
    pub validation: Option<Report>,
}

/// Reads the dataset, extracts (or loads cached) features, builds the training graph, trains the
/// GNN and the MLP baseline with the same budget, and assembles the map.
pub fn build_map(opts: &MapOptions) -> Result<Built, BuildError> {
    let split = crate::dataset::load(&opts.dataset, &opts.split)?;
    let mut train_frames = split.train;
    if !(0.0..1.0).contains(&opts.validation_fraction) {
        return Err(BuildError::Options(
            "the validation fraction must be in [0, 1)".into(),
        ));
    }
    let n_val = (train_frames.len() as f64 * opts.validation_fraction).round() as usize;
    let val_frames = train_frames.split_off(train_frames.len() - n_val);
    if train_frames.len() <= opts.k {
        return Err(BuildError::Options(format!(
            "K = {} needs more than {} training images",
            opts.k,
            train_frames.len()
        )));
    }
    let weights_sha256 = sha256_file(&opts.weights)?;
    let backbone = crate::backbone::load(opts.backbone, &opts.weights)?;
    let cache = opts
        .cache_dir
        .as_ref()
        .map(|dir| FeatureCache::new(dir, &opts.dataset, opts.backbone.name(), &weights_sha256));
    let mut all_frames = train_frames.clone();
    all_frames.extend(val_frames.iter().cloned());
    let all = extract(
        backbone.as_ref(),
        &all_frames,
        cache.as_ref(),
        opts.batch_size,
        opts.progress,
    )
    .map_err(Box::new)?;
    let dim = backbone.feature_dim();
    let (train_features, val_features) = all.split_at(train_frames.len() * dim);
    let cells = match opts.family {
        Family::NodePose => None,
        Family::GraphPose { .. } => Some(
            crate::dataset::features::extract_cells(
                backbone.as_ref(),
                &all_frames,
                cache.as_ref(),
                opts.batch_size,
                opts.progress,
            )
            .map_err(Box::new)?,
        ),
    };
    let split_cells = cells
        .as_ref()
        .map(|(c, n)| (c.split_at(train_frames.len() * n * dim), *n));
    let val_cells = split_cells.as_ref().map(|((_, val), _)| *val);
    let from = Extracted {
        train_frames: &train_frames,
        train_features,
        val_frames: &val_frames,
        val_features,
        cells: split_cells.map(|((train, val), per_image)| Cells {
            train,
            val,
            per_image,
        }),
        dim,
        weights_sha256,
        preprocess: backbone.preprocess(),
    };
    let mut built = build_map_from_features(opts, from)?;
    if let Some(g) = &opts.geometry {
        drop(backbone);
        let val =
            (!val_frames.is_empty()).then_some((val_frames.as_slice(), val_features, val_cells));
        add_geometry(&mut built, opts, g, &train_frames, val)?;
    }
    Ok(built)
}

/// Frames held out of training, with their pooled features (and cells for a graph-pose map).
pub type Validation<'a> = (&'a [crate::dataset::Frame], &'a [f32], Option<&'a [f32]>);

/// Builds the geometric map of `built` from its training frames (XFeat keypoints, then 3-D
/// points from depth or triangulation), attaches it, and with validation frames reports the
/// refined answers on them beside the GNN's.
pub fn add_geometry(
    built: &mut Built,
    opts: &MapOptions,
    g: &GeometryOptions,
    train_frames: &[crate::dataset::Frame],
    validation: Option<Validation<'_>>,
) -> Result<(), BuildError> {
    use crate::dataset::depth::{Calibration, DepthModel};
    use crate::map::points::{MapPoints, PointSource};
    let geo_err = |e: &dyn std::fmt::Display| BuildError::Geometry(e.to_string());
    let xfeat_sha256 = sha256_file(&g.xfeat_weights)?;
    let detect = |top_k| crate::local::DetectOptions {
        top_k,
        ..Default::default()
    };
    let mut extractor = crate::local::Extractor::load(&g.xfeat_weights, detect(g.keypoints))
        .map_err(|e| geo_err(&e))?;
    let start = Instant::now();
    let local = crate::dataset::features::extract_local(
        &extractor,
        train_frames,
        opts.batch_size,
        opts.progress,
    )
    .map_err(Box::new)?;
    let calibration = crate::dataset::calibration(&opts.dataset)?;
    let camera_of_images = || -> Result<crate::geometry::Camera, BuildError> {
        if let Some(c) = g.camera {
            return Ok(c);
        }
        if let Some(c) = &calibration {
            return Ok(c.color);
        }
        Err(BuildError::Options(format!(
            "{} has no calibration.json: give the images' camera",
            opts.dataset.display()
        )))
    };
    let all_depth = train_frames.iter().all(|f| f.depth.is_some());
    let source = match g.points {
        PointsFrom::Depth(m) => PointSource::Depth { model: m },
        PointsFrom::Triangulation => PointSource::Triangulated,
        PointsFrom::Auto if all_depth && calibration.is_some() => PointSource::Depth {
            model: DepthModel::Calibrated,
        },
        PointsFrom::Auto => PointSource::Triangulated,
    };
    let poses: Vec<Pose> = train_frames.iter().map(|f| f.pose).collect();
    let points = match source {
        PointSource::Depth { model } => {
            let calib = match &calibration {
                Some(c) => with_color(c, g.camera)?,
                None => Calibration::registered(camera_of_images()?),
            };
            let invalid = [0u16, 65535];
            let mut depth = |i: usize| {
                train_frames[i]
                    .depth
                    .as_ref()
                    .map(|p| crate::dataset::depth::read_depth_png(p, &invalid))
                    .transpose()
            };
            MapPoints::from_depth(&local, &poses, &mut depth, &calib, model, g.descriptors)
                .map_err(|e| geo_err(&e))?
        }
        PointSource::Triangulated => {
            let camera = camera_of_images()?;
            let to_pose = calibration
                .as_ref()
                .map_or(crate::geometry::Rigid::identity(), |c| {
                    c.color_to_pose_frame()
                });
            let (points, stats) = MapPoints::triangulated(
                &local,
                &poses,
                camera,
                to_pose,
                &g.triangulation,
                g.descriptors,
            )
            .map_err(|e| geo_err(&e))?;
            tracing::info!(?stats, "triangulated");
            points
        }
    };
    drop(local);
    let stats = points.stats();
    tracing::info!(
        points_per_image = stats.points_per_image,
        bytes_per_image = stats.bytes_per_image,
        seconds = start.elapsed().as_secs_f64(),
        "geometric map built"
    );
    let spec = crate::map::GeometrySpec {
        source,
        keypoints_per_image: g.keypoints,
        descriptors: g.descriptors,
        xfeat_sha256,
        camera: points.camera,
        camera_to_pose: points.camera_to_pose.to_matrix(),
        refine: crate::map::RefineSettings {
            query_keypoints: g.query_keypoints,
            ..g.refine
        },
        stats,
    };
    built.map.set_points(points, spec)?;
    if let Some((frames, features, cells)) = validation {
        extractor.options = detect(g.query_keypoints);
        let local = crate::dataset::features::extract_local(
            &extractor,
            frames,
            opts.batch_size,
            opts.progress,
        )
        .map_err(Box::new)?;
        let truth: Vec<Pose> = frames.iter().map(|f| f.pose).collect();
        let queries = crate::eval::EvalQueries {
            local: Some(&local),
            ..crate::eval::EvalQueries::coarse(features, cells)
        };
        let report = crate::eval::evaluate(&built.map, &queries, &truth)?.report;
        built.map.manifest.validation = Some(report.clone());
        built.validation = Some(report);
    }
    Ok(())
}

/// Feature-map cells of the training and validation frames, for a graph-pose map.
pub struct Cells<'a> {
    /// Training frames' cells, (M x per_image x D).
    pub train: &'a [f32],
    /// Validation frames' cells.
    pub val: &'a [f32],
    /// Cells per image.
    pub per_image: usize,
}

/// Features already extracted for a map: the training frames' (and validation frames') rows.
pub struct Extracted<'a> {
    /// The frames the map is built from.
    pub train_frames: &'a [crate::dataset::Frame],
    /// Their features, row-major.
    pub train_features: &'a [f32],
    /// Held-out frames to report on (may be empty).
    pub val_frames: &'a [crate::dataset::Frame],
    /// Their features.
    pub val_features: &'a [f32],
    /// Feature-map cells, needed by a graph-pose map.
    pub cells: Option<Cells<'a>>,
    /// Feature dimension.
    pub dim: usize,
    /// SHA-256 of the backbone weights the features came from.
    pub weights_sha256: String,
    /// The backbone's preprocessing, recorded in the manifest.
    pub preprocess: crate::image::Preprocess,
}

/// The part of [`build_map`] after feature extraction: training graph, both ensembles, manifest
/// and map. Separate so maps of any size can be built from given features (memory benchmarks).
pub fn build_map_from_features(opts: &MapOptions, x: Extracted<'_>) -> Result<Built, BuildError> {
    let Extracted {
        train_frames,
        train_features,
        val_frames,
        val_features,
        cells,
        dim,
        weights_sha256,
        preprocess,
    } = x;
    if train_frames.len() <= opts.k || train_features.len() != train_frames.len() * dim {
        return Err(BuildError::Options(format!(
            "K = {} needs more than {} training images, with {} features each",
            opts.k,
            train_frames.len(),
            dim
        )));
    }
    let index = ExactIndex::new(train_features.to_vec(), dim)?;
    let exclusion = Exclusion {
        adjacent: opts.exclude_adjacent,
    };
    let graph = training_graph(&index, train_frames, opts.k, exclusion)?;
    let nn1 = index.self_knn(1, |_, _| false)?;
    let mut nn_dist: Vec<f32> = nn1.iter().map(|r| r[0].distance).collect();
    nn_dist.sort_by(f32::total_cmp);
    // Each node's first graph neighbour already skips its own +-T frames: the distance a query
    // from another moment has to the map, which is what the confidence threshold judges.
    let p95 = crate::map::update::low_confidence_distance(&index, &graph.indices, opts.k);
    let poses: Vec<Pose> = train_frames.iter().map(|f| f.pose).collect();
    let model_features = opts.train.model_input(train_features, train_features, dim);
    let tg = TrainGraph::new(&model_features, dim, &graph.indices, opts.k, &poses)?;
    let label = |s: &str| opts.progress.then(|| s.to_string());
    let gnn_label = label(&format!(
        "training {} {}",
        opts.family.name(),
        opts.train.kind
    ));
    let (gnn, graph_pose) = match opts.family {
        Family::NodePose => (
            Gnn::Node(train_ensemble(&opts.train, &tg, gnn_label.as_deref())?),
            None,
        ),
        Family::GraphPose { k, readout } => {
            let Some(c) = &cells else {
                return Err(BuildError::Options(
                    "a graph-pose map needs the training frames' feature-map cells".into(),
                ));
            };
            let standardize = opts
                .train
                .standardize
                .then(|| crate::model::Standardize::fit(c.train, dim));
            let model_cells = match &standardize {
                Some(s) => s.apply(c.train),
                None => c.train.to_vec(),
            };
            let graphs = CellGraphs::new(c.train, &model_cells, c.per_image, dim, k, &poses)?;
            drop(model_cells);
            let nets = ensemble(&opts.train, gnn_label.as_deref(), |member, label| {
                train_graph_pose(member, &graphs, readout, label)
            })?;
            let spec = crate::map::GraphPoseSpec {
                cells: c.per_image,
                k: graphs.k,
                readout,
            };
            (Gnn::Graph(nets, standardize), Some(spec))
        }
    };
    let mlp_config = TrainConfig {
        kind: LayerKind::Mlp,
        ..opts.train.clone()
    };
    let mlp = train_ensemble(&mlp_config, &tg, label("training mlp baseline").as_deref())?;
    let (gnn_seconds, gnn_loss) = match &gnn {
        Gnn::Node(t) => (total_seconds(t), mean_loss(t)),
        Gnn::Graph(t, _) => (total_seconds(t), mean_loss(t)),
    };

    let axis = |f: fn(f64, f64) -> f64, init: f64| -> [f64; 3] {
        std::array::from_fn(|a| poses.iter().map(|p| p.position[a]).fold(init, f))
    };
    let manifest = Manifest {
        format_version: crate::map::FORMAT_VERSION,
        library_version: env!("CARGO_PKG_VERSION").to_string(),
        model: opts.family.name().into(),
        backbone: opts.backbone,
        weights_sha256,
        preprocess,
        k: opts.k,
        exclude_adjacent: opts.exclude_adjacent,
        input_dim: dim,
        train: opts.train.clone(),
        training: TrainingSummary {
            dataset: opts.dataset.display().to_string(),
            n_images: train_frames.len(),
            position_min: axis(f64::min, f64::INFINITY),
            position_max: axis(f64::max, f64::NEG_INFINITY),
            seconds: gnn_seconds,
            final_loss: gnn_loss,
            mlp_final_loss: mean_loss(&mlp),
            median_nn_feature_distance: nn_dist[nn_dist.len() / 2],
            low_confidence_distance: p95,
        },
        validation: None,
        graph_pose,
        tensors_sha256: None,
        geometry: None,
        tensors_file: None,
        previous_tensors_files: Vec::new(),
        hnsw: None,
        history: Vec::new(),
    };
    let ids = train_frames.iter().map(|f| f.id.clone()).collect();
    let mut map = match &gnn {
        Gnn::Node(nets) => Map::new(
            manifest,
            parameters(nets)?,
            parameters(&mlp)?,
            train_features.to_vec(),
            poses,
            ids,
            &graph,
        )?,
        Gnn::Graph(nets, standardize) => Map::new_graph_pose(
            manifest,
            parameters(nets)?,
            parameters(&mlp)?,
            train_features.to_vec(),
            poses,
            ids,
            &graph,
            standardize.clone(),
        )?,
    };
    let validation = if val_frames.is_empty() {
        None
    } else {
        let truth: Vec<Pose> = val_frames.iter().map(|f| f.pose).collect();
        let val_cells = cells.as_ref().map(|c| c.val);
        let queries = crate::eval::EvalQueries::coarse(val_features, val_cells);
        Some(crate::eval::evaluate(&map, &queries, &truth)?.report)
    };
    map.manifest.validation = validation;
    Ok(Built {
        validation: map.manifest.validation.clone(),
        map,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn edge_dropout_drops_edges_and_keeps_the_expected_sum() {
        let n = 200;
        let k = 10;
        let neighbors: Vec<u32> = (0..n)
            .flat_map(|i| (1..=k).map(move |j| ((i + j) % n) as u32))
            .collect();
        let a = Adjacency::dense(&neighbors, k, n).unwrap();
        let mut rng = StdRng::seed_from_u64(1);
        let Adjacency::Dense { matrix, .. } = drop_edges(&a, 0.3, &mut rng).unwrap() else {
            panic!("dense in, dense out");
        };
        let v = matrix.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let kept = v.iter().filter(|&&x| x > 0.0).count() as f64 / (n * k) as f64;
        assert!((kept - 0.7).abs() < 0.03, "kept {kept}");
        let total: f32 = v.iter().sum();
        assert!((total / (n * k) as f32 - 1.0).abs() < 0.05, "sum {total}");
        // Only existing edges survive.
        let Adjacency::Dense { matrix: orig, .. } = &a else {
            unreachable!()
        };
        let o = orig.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert!(v.iter().zip(&o).all(|(d, o)| *d == 0.0 || *o > 0.0));
        // p = 0 is the identity.
        let Adjacency::Dense { matrix: same, .. } = drop_edges(&a, 0.0, &mut rng).unwrap() else {
            panic!()
        };
        assert_eq!(same.flatten_all().unwrap().to_vec1::<f32>().unwrap(), o);
    }
}
