//! `posegnn-train`: from a folder of posed images to a trained map.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Parser;
use posegnn::backbone::BackboneKind;
use posegnn::dataset::seven_scenes::SplitFiles;
use posegnn::map::TrainConfig;
use posegnn::model::{HIDDEN, LayerKind};
use posegnn::train::{Family, GeometryOptions, MapOptions, PointsFrom, build_map};
use posegnn::weights;

/// Train a node-pose or graph-pose map on a 7-Scenes or Cambridge Landmarks scene.
#[derive(Parser)]
#[command(version)]
struct Args {
    /// Scene directory (7-Scenes layout, or Cambridge with dataset_train.txt).
    #[arg(long, env = "POSEGNN_DATASET")]
    dataset: PathBuf,
    /// Training split: one frame stem per line (overrides TrainSplit.txt).
    #[arg(long)]
    split_train: Option<PathBuf>,
    /// Test split: one frame stem per line (overrides TestSplit.txt).
    #[arg(long)]
    split_test: Option<PathBuf>,
    /// Backbone: efficientnet-lite0, mobilenetv2 or resnet50.
    #[arg(long, default_value = "efficientnet-lite0", env = "POSEGNN_BACKBONE")]
    backbone: String,
    /// Backbone weights (default: <weights dir>/<backbone>.safetensors).
    #[arg(long, env = "POSEGNN_WEIGHTS")]
    weights: Option<PathBuf>,
    /// Output map directory.
    #[arg(long)]
    out: PathBuf,
    /// Model: node-pose (every image a node of one kNN graph) or graph-pose (every image a
    /// graph of its 7x7 feature-map cells).
    #[arg(long, default_value = "node-pose")]
    model: String,
    /// Neighbours per node of the training-image graph (node-pose's model; for graph-pose
    /// maps it still sets the neighbours searched for the confidence).
    #[arg(long, default_value_t = 20)]
    k: usize,
    /// Graph-pose: neighbours of each cell among its image's other cells.
    #[arg(long, default_value_t = 8)]
    cell_k: usize,
    /// Graph-pose: readout over the cells, mean or max.
    #[arg(long, default_value = "mean")]
    readout: String,
    /// Graph-pose: images per optimiser step.
    #[arg(long, default_value_t = 32)]
    graph_batch: usize,
    /// Weight of the orientation loss (10 indoors, 200 outdoors).
    #[arg(long, default_value_t = 10.0)]
    alpha: f64,
    /// Graph layer kind: wl or gcn.
    #[arg(long, default_value = "wl")]
    gnn: String,
    /// Neighbour pooling of WL layers: mean or sum (the paper's).
    #[arg(long, default_value = "mean")]
    aggregation: String,
    /// Epochs: full-graph steps for node-pose (default 500), passes over the images in
    /// mini-batches for graph-pose (default 40).
    #[arg(long)]
    epochs: Option<usize>,
    /// Adam learning rate.
    #[arg(long, default_value_t = 1e-3)]
    lr: f64,
    /// Decoupled weight decay.
    #[arg(long, default_value_t = 0.0)]
    weight_decay: f64,
    /// Dropout after each graph layer.
    #[arg(long, default_value_t = 0.0)]
    dropout: f32,
    /// Node-pose: drop each training edge with this probability, anew every epoch.
    #[arg(long, default_value_t = 0.0)]
    edge_dropout: f32,
    /// Leave the node's own sequence within +-T frames out of its training neighbours.
    #[arg(long, default_value_t = 10)]
    exclude_adjacent: usize,
    /// Hold out this fraction of the training frames (the last ones) and report on them.
    #[arg(long, default_value_t = 0.0)]
    validation_fraction: f64,
    /// Feed raw features to the model instead of standardised ones.
    #[arg(long)]
    no_standardize: bool,
    /// Random seed (initialisation, dropout); ensemble member i uses seed + i.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Networks to train and average (for the GNN and the mlp baseline alike); their spread is
    /// reported with every answer.
    #[arg(long, default_value_t = 1)]
    ensemble: usize,
    /// Frames per backbone batch.
    #[arg(long, default_value_t = 8)]
    batch_size: usize,
    #[command(flatten)]
    cache: posegnn::cli::CacheArgs,
    /// Hide progress bars.
    #[arg(long)]
    quiet: bool,
    /// The geometric map beside the GNN: `auto` (depth through the scene's calibration.json
    /// where every training frame has a depth image, else triangulation), `depth`
    /// (calibrated), `depth-registered` (as if depth were registered with colour, the depth
    /// camera's intrinsics for both), `triangulate`, or `none` (a map answered coarse only).
    #[arg(long, default_value = "auto")]
    geometry: String,
    /// XFeat weights for the geometric map (default: <weights dir>/xfeat.safetensors, fetched
    /// if absent).
    #[arg(long)]
    xfeat_weights: Option<PathBuf>,
    /// XFeat keypoints detected per training image (those with a 3-D point are stored: with
    /// int8 descriptors 125 KiB per image on redkitchen at 2048 from depth, 73 KiB triangulated;
    /// 2048 chosen on the validation blocks over 1536-4096, docs/refine-study.md).
    #[arg(long, default_value_t = 2048)]
    keypoints: usize,
    /// Descriptor storage: f32, f16 or i8.
    #[arg(long, default_value = "i8")]
    descriptors: String,
    /// The colour camera as fx,fy,cx,cy (pixels): for a scene without calibration.json the
    /// images' camera (its size twice the principal point), for one with it a replacement of
    /// that file's colour intrinsics (its image size, depth camera and transform stay).
    #[arg(long)]
    camera: Option<String>,
    /// Refinement settings recorded in the map, as JSON (the `chosen` object a study writes,
    /// e.g. docs/refine-study/chosen.json for 7-Scenes' calibration: its pose correction and
    /// covariance model were fitted on redkitchen's validation block); fields it lacks and the
    /// flags below override take the defaults.
    #[arg(long)]
    refine_settings: Option<PathBuf>,
    /// Refinement settings recorded in the map (defaults chosen on validation).
    #[command(flatten)]
    refine: posegnn::cli::RefineArgs,
}

/// The geometric map's options from the flags.
fn geometry(a: &Args) -> Result<Option<GeometryOptions>> {
    use posegnn::dataset::depth::DepthModel;
    let points = match a.geometry.as_str() {
        "none" => return Ok(None),
        "auto" => PointsFrom::Auto,
        "depth" => PointsFrom::Depth(DepthModel::Calibrated),
        "depth-registered" => PointsFrom::Depth(DepthModel::Registered),
        "triangulate" => PointsFrom::Triangulation,
        other => anyhow::bail!(
            "--geometry {other}: expected auto, depth, depth-registered, triangulate or none"
        ),
    };
    let xfeat = match &a.xfeat_weights {
        Some(p) => p.clone(),
        None => weights::fetch(
            weights::Network::XFeat,
            &weights::default_dir(),
            &weights::FetchOptions {
                progress: !a.quiet,
                ..Default::default()
            },
        )?,
    };
    let camera = a
        .camera
        .as_deref()
        .map(|s| -> Result<posegnn::geometry::Camera> {
            let v: Vec<f64> = s
                .split(',')
                .map(|x| x.trim().parse::<f64>())
                .collect::<Result<_, _>>()
                .with_context(|| format!("--camera {s}: expected fx,fy,cx,cy"))?;
            anyhow::ensure!(v.len() == 4, "--camera {s}: expected fx,fy,cx,cy");
            // Without a calibration the image size is what the principal point implies; a
            // query image of another size scales the camera.
            let (w, h) = match posegnn::dataset::calibration(&a.dataset)? {
                Some(c) => (c.color.width, c.color.height),
                None => ((2.0 * v[2]).round() as u32, (2.0 * v[3]).round() as u32),
            };
            let c = posegnn::geometry::Camera::pinhole(w.max(1), h.max(1), v[0], v[1], v[2], v[3]);
            c.validate()?;
            Ok(c)
        })
        .transpose()?;
    let mut g = GeometryOptions::new(xfeat);
    g.points = points;
    g.keypoints = a.keypoints;
    g.descriptors = a.descriptors.parse().map_err(anyhow::Error::msg)?;
    if let Some(path) = &a.refine_settings {
        let text =
            std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
        g.refine = serde_json::from_str(&text)
            .with_context(|| format!("{}: not a refinement settings object", path.display()))?;
    }
    g.refine = a.refine.apply(g.refine);
    g.query_keypoints = g.refine.query_keypoints;
    g.camera = camera;
    Ok(Some(g))
}

fn main() -> Result<()> {
    posegnn::cli::init_logging();
    posegnn::cli::check_kernels()?;
    let a = Args::parse();
    let geometry = geometry(&a)?;
    let backbone: BackboneKind = a.backbone.parse()?;
    let kind: LayerKind = a.gnn.parse().map_err(anyhow::Error::msg)?;
    let weights = a.weights.unwrap_or_else(|| weights::default_path(backbone));
    let family = match a.model.as_str() {
        "node-pose" | "node" => Family::NodePose,
        "graph-pose" | "graph" => Family::GraphPose {
            k: a.cell_k,
            readout: a.readout.parse().map_err(anyhow::Error::msg)?,
        },
        other => anyhow::bail!("unknown model '{other}': expected node-pose or graph-pose"),
    };
    let epochs = a.epochs.unwrap_or(match family {
        Family::NodePose => 500,
        Family::GraphPose { .. } => 40,
    });
    let opts = MapOptions {
        family,
        dataset: a.dataset,
        split: SplitFiles {
            train: a.split_train,
            test: a.split_test,
        },
        backbone,
        weights,
        k: a.k,
        exclude_adjacent: a.exclude_adjacent,
        train: TrainConfig {
            kind,
            aggregation: a.aggregation.parse().map_err(anyhow::Error::msg)?,
            hidden: HIDDEN.to_vec(),
            alpha: a.alpha,
            epochs,
            lr: a.lr,
            weight_decay: a.weight_decay,
            dropout: a.dropout,
            seed: a.seed,
            standardize: !a.no_standardize,
            ensemble: a.ensemble,
            edge_dropout: a.edge_dropout,
            graph_batch: a.graph_batch,
        },
        validation_fraction: a.validation_fraction,
        cache_dir: a.cache.dir(),
        batch_size: a.batch_size,
        progress: !a.quiet,
        geometry,
    };
    let built = build_map(&opts)?;
    built
        .map
        .save(&a.out)
        .with_context(|| format!("saving the map to {}", a.out.display()))?;
    let t = &built.map.manifest.training;
    println!(
        "map: {} ({} training images, {} {} K={}, {:.1} s, final loss {:.4}, mlp baseline loss {:.4})",
        a.out.display(),
        t.n_images,
        family.name(),
        kind,
        opts.k,
        t.seconds,
        t.final_loss,
        t.mlp_final_loss
    );
    if let Some(report) = &built.validation {
        println!("validation ({} images):", report.model.n);
        print!("{}", posegnn::eval::table(report, kind.name()));
        println!("{}", serde_json::to_string(report)?);
    }
    Ok(())
}
