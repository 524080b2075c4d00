//! `posegnn-eval`: a map against a dataset's test split: the served answer (refined where the
//! map has geometry), the GNN's coarse pose and both baselines.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Parser;
use posegnn::backbone;
use posegnn::dataset::features::{FeatureCache, extract, extract_cells, extract_local};
use posegnn::dataset::seven_scenes::SplitFiles;
use posegnn::eval::{EvalQueries, evaluate, plot_with_uncertainty, query_rows, table};
use posegnn::local::{DetectOptions, Extractor};
use posegnn::map::Map;
use posegnn::pose::Pose;
use posegnn::weights;

/// Evaluate a map on a test split and report median errors against the baselines.
#[derive(Parser)]
#[command(version)]
struct Args {
    /// The map directory.
    #[arg(long)]
    map: PathBuf,
    /// Scene directory.
    #[arg(long)]
    dataset: PathBuf,
    /// Test split: one frame stem per line (overrides TestSplit.txt).
    #[arg(long)]
    split_test: Option<PathBuf>,
    /// Backbone weights (default: <weights dir>/<backbone>.safetensors).
    #[arg(long, env = "POSEGNN_WEIGHTS")]
    weights: Option<PathBuf>,
    /// Write the report as JSON here.
    #[arg(long)]
    json: Option<PathBuf>,
    /// Write every query's answer and errors here, as a JSON array (frame, status, served,
    /// coarse and geometric errors, inliers, view distance, Mahalanobis distance).
    #[arg(long)]
    per_query: Option<PathBuf>,
    /// Draw trajectories and error curves into this PNG.
    #[arg(long)]
    plot: Option<PathBuf>,
    #[command(flatten)]
    cache: posegnn::cli::CacheArgs,
    /// Hide progress bars.
    #[arg(long)]
    quiet: bool,
    /// Report the coarse answers only, even for a map with geometry.
    #[arg(long)]
    no_refine: bool,
    /// XFeat weights (default: <weights dir>/xfeat.safetensors); their SHA-256 must be the
    /// map's.
    #[arg(long)]
    xfeat_weights: Option<PathBuf>,
    #[command(flatten)]
    refine: posegnn::cli::RefineArgs,
}

fn main() -> Result<()> {
    posegnn::cli::init_logging();
    posegnn::cli::check_kernels()?;
    let a = Args::parse();
    let manifest = Map::read_manifest(&a.map)?;
    let weights_path = a
        .weights
        .unwrap_or_else(|| weights::default_path(manifest.backbone));
    let sha = weights::sha256_file(&weights_path)?;
    let map = Map::load(&a.map, Some(&sha))?;
    let net = backbone::load(manifest.backbone, &weights_path)?;
    let split = posegnn::dataset::load(
        &a.dataset,
        &SplitFiles {
            train: None,
            test: a.split_test,
        },
    );
    // Only the test side is needed; a dataset without a training split is fine here.
    let test = match split {
        Ok(s) => s.test,
        Err(e) => return Err(e).context("reading the test split"),
    };
    let cache = a
        .cache
        .dir()
        .map(|dir| FeatureCache::new(&dir, &a.dataset, manifest.backbone.name(), &sha));
    let features = extract(net.as_ref(), &test, cache.as_ref(), 8, !a.quiet)?;
    let cells = match map.cells_per_image() {
        Some(_) => Some(extract_cells(net.as_ref(), &test, cache.as_ref(), 8, !a.quiet)?.0),
        None => None,
    };
    let truth: Vec<Pose> = test.iter().map(|f| f.pose).collect();
    let geometry = map.manifest.geometry.clone().filter(|_| !a.no_refine);
    let settings = geometry.as_ref().map(|g| a.refine.apply(g.refine));
    let local = match (&geometry, settings) {
        (Some(g), Some(s)) => {
            let path = a
                .xfeat_weights
                .clone()
                .unwrap_or_else(|| weights::default_path(weights::Network::XFeat));
            let sha = weights::sha256_file(&path)?;
            anyhow::ensure!(
                sha == g.xfeat_sha256,
                "{}: XFeat weights {sha}, the map was built with {}",
                path.display(),
                g.xfeat_sha256
            );
            let detect = DetectOptions {
                top_k: s.query_keypoints,
                ..DetectOptions::default()
            };
            let x = Extractor::load(&path, detect)?;
            Some(extract_local(&x, &test, 8, !a.quiet)?)
        }
        _ => None,
    };
    let queries = EvalQueries {
        local: local.as_deref(),
        settings,
        ..EvalQueries::coarse(&features, cells.as_deref())
    };
    let ev = evaluate(&map, &queries, &truth)?;
    let name = manifest.train.kind.name();
    println!(
        "{} test images, map {} ({} {name}, K={}):",
        truth.len(),
        a.map.display(),
        manifest.model,
        manifest.k
    );
    print!("{}", table(&ev.report, name));
    if let Some(path) = &a.json {
        std::fs::write(path, serde_json::to_string_pretty(&ev.report)?)
            .with_context(|| format!("writing {}", path.display()))?;
        println!("report: {}", path.display());
    }
    if let Some(path) = &a.per_query {
        let frames: Vec<&str> = test.iter().map(|f| f.id.as_str()).collect();
        let rows = query_rows(&frames, &ev.answers, &truth);
        std::fs::write(path, serde_json::to_string_pretty(&rows)?)
            .with_context(|| format!("writing {}", path.display()))?;
        println!("per query: {}", path.display());
    }
    if let Some(path) = &a.plot {
        let served: Vec<Pose> = ev.answers.iter().map(|x| x.pose).collect();
        let mut series = vec![
            (name, ev.model.as_slice()),
            ("nearest neighbour", ev.nearest_neighbor.as_slice()),
            ("mlp", ev.mlp.as_slice()),
        ];
        let mut ellipses = Vec::new();
        if ev.report.refined.is_some() {
            series.insert(0, ("refined (served)", served.as_slice()));
            ellipses = ev
                .answers
                .iter()
                .map(|x| (x.pose, x.covariance, x.status.is_refined()))
                .collect();
        }
        plot_with_uncertainty(path, &truth, &series, &ellipses)?;
        println!("plot: {}", path.display());
    }
    Ok(())
}
