//! `posegnn-eval`: a map against a dataset's test split, with both baselines.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Parser;
use posegnn::backbone;
use posegnn::dataset::features::{FeatureCache, extract, extract_cells};
use posegnn::dataset::seven_scenes::SplitFiles;
use posegnn::eval::{evaluate, plot, table};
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
    /// Draw trajectories and error curves into this PNG.
    #[arg(long)]
    plot: Option<PathBuf>,
    #[command(flatten)]
    cache: posegnn::cli::CacheArgs,
    /// Hide progress bars.
    #[arg(long)]
    quiet: bool,
}

fn main() -> Result<()> {
    posegnn::cli::init_logging();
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
    let ev = evaluate(&map, &features, cells.as_deref(), &truth)?;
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
    if let Some(path) = &a.plot {
        let series = [
            (name, ev.model.as_slice()),
            ("nearest neighbour", ev.nearest_neighbor.as_slice()),
            ("mlp", ev.mlp.as_slice()),
        ];
        plot(path, &truth, &series)?;
        println!("plot: {}", path.display());
    }
    Ok(())
}
