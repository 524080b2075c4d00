//! `posegnn-train`: from a folder of posed images to a trained map.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Parser;
use posegnn::backbone::BackboneKind;
use posegnn::dataset::seven_scenes::SplitFiles;
use posegnn::map::TrainConfig;
use posegnn::model::{HIDDEN, LayerKind};
use posegnn::train::{Family, MapOptions, build_map};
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
}

fn main() -> Result<()> {
    posegnn::cli::init_logging();
    let a = Args::parse();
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
