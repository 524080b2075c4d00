//! Writes a map of N training images with synthetic clustered features (no images are read), to
//! measure what a large map costs the server in memory. The model is trained for one epoch: the
//! poses it answers are meaningless, its size is the real one.
//!
//! ```text
//! cargo run --release --example synthetic_map -- --n 10000 --weights W.safetensors --out DIR
//! ```

use std::path::PathBuf;

use anyhow::Result;
use clap::Parser;
use posegnn::backbone::BackboneKind;
use posegnn::dataset::Frame;
use posegnn::dataset::seven_scenes::SplitFiles;
use posegnn::map::TrainConfig;
use posegnn::pose::Pose;
use posegnn::train::{Extracted, MapOptions, build_map_from_features};
use posegnn::weights;
use rand::{Rng, SeedableRng, rngs::StdRng};

/// Write a synthetic map of a given size.
#[derive(Parser)]
struct Args {
    /// Training images.
    #[arg(long)]
    n: usize,
    /// EfficientNet-Lite0 weights the map is bound to (the server matches them by SHA-256).
    #[arg(long)]
    weights: PathBuf,
    /// Output map directory.
    #[arg(long)]
    out: PathBuf,
    /// Neighbours per node.
    #[arg(long, default_value_t = 10)]
    k: usize,
}

fn main() -> Result<()> {
    let a = Args::parse();
    let kind = BackboneKind::EfficientNetLite0;
    let dim = 1280;
    let mut rng = StdRng::seed_from_u64(a.n as u64);
    let places = (a.n / 50).max(1);
    let centres: Vec<f32> = (0..places * dim)
        .map(|_| rng.random_range(0.0..4.0))
        .collect();
    let mut features = Vec::with_capacity(a.n * dim);
    let mut frames = Vec::with_capacity(a.n);
    for i in 0..a.n {
        let c = rng.random_range(0..places);
        features.extend((0..dim).map(|d| centres[c * dim + d] + rng.random_range(-1.0f32..1.0)));
        let t = i as f64 * 0.01;
        frames.push(Frame {
            id: format!("seq-{:02}/frame-{:06}", i / 1000 + 1, i % 1000),
            image: PathBuf::new(),
            depth: None,
            pose: Pose::new([t.cos(), t.sin(), 0.001 * t], [1.0, 0.0, 0.0, 0.0])?,
            sequence: format!("seq-{:02}", i / 1000 + 1),
            index: i % 1000,
        });
    }
    let opts = MapOptions {
        family: posegnn::train::Family::NodePose,
        dataset: PathBuf::from("synthetic"),
        split: SplitFiles::default(),
        backbone: kind,
        weights: a.weights.clone(),
        k: a.k,
        exclude_adjacent: 0,
        train: TrainConfig {
            epochs: 1,
            ..TrainConfig::default()
        },
        validation_fraction: 0.0,
        cache_dir: None,
        batch_size: 8,
        progress: false,
        geometry: None,
    };
    let built = build_map_from_features(
        &opts,
        Extracted {
            cells: None,
            train_frames: &frames,
            train_features: &features,
            val_frames: &[],
            val_features: &[],
            dim,
            weights_sha256: weights::sha256_file(&a.weights)?,
            preprocess: kind.preprocess(),
        },
    )?;
    built.map.save(&a.out)?;
    println!("wrote a map of {} images to {}", a.n, a.out.display());
    Ok(())
}
