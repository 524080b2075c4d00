//! A large map from a real one, for measuring the service at size (issue 31's scale test): the
//! real map's images repeated `--copies` times, as identical rooms `--spacing` metres apart on a
//! grid. Each copy's poses and world points are moved with it, its global features shifted by
//! one random vector per copy (`--feature-shift` times the map's median nearest-neighbour
//! feature distance), so retrieval, the choice of candidate views and matching all run against
//! the whole map. Copy 0 is the real map unchanged: queries of the real scene keep their true
//! poses, and every other copy is a distractor of the same appearance.
//!
//! ```text
//! cargo run --release --example scale_map -- --map models/maps/redkitchen \
//!     --copies 167 --out /tmp/scale/maps/redkitchen-100k --hnsw
//! ```
//!
//! It prints one JSON line: sizes, and the seconds of each step.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result, bail};
use clap::Parser;
use nalgebra::{Rotation3, Vector3};
use posegnn::geometry::Rigid;
use posegnn::index::HnswParams;
use posegnn::map::{Map, Residency};
use posegnn::pose::Pose;
use rand::{Rng, SeedableRng, rngs::StdRng};

/// Write a map of `--copies` x the images of `--map`.
#[derive(Parser)]
struct Args {
    /// A map with geometry (e.g. posegnn-train's redkitchen map).
    #[arg(long)]
    map: PathBuf,
    /// Copies of its images (167 x 600 = 100,200).
    #[arg(long)]
    copies: usize,
    /// Output map directory (replaced).
    #[arg(long)]
    out: PathBuf,
    /// Metres between neighbouring copies.
    #[arg(long, default_value_t = 20.0)]
    spacing: f64,
    /// Length of each copy's feature shift, in median nearest-neighbour feature distances.
    #[arg(long, default_value_t = 1.0)]
    feature_shift: f32,
    /// Build the HNSW search graph and store it in the map (the server's defaults:
    /// ef_construction 100, ef_search max(100, max_k 256)).
    #[arg(long)]
    hnsw: bool,
    /// HNSW ef_construction.
    #[arg(long, default_value_t = 100)]
    ef_construction: usize,
    /// HNSW ef_search (the server uses max(--hnsw-ef-search, --max-k)).
    #[arg(long, default_value_t = 256)]
    ef_search: usize,
}

fn main() -> Result<()> {
    let a = Args::parse();
    if a.copies == 0 {
        bail!("--copies must be at least 1");
    }
    let t = Instant::now();
    let map = Map::load_with(&a.map, None, Residency::Memory)
        .with_context(|| format!("loading {}", a.map.display()))?;
    let points = map
        .points()
        .context("the map has no geometry: build it with posegnn-train --geometry")?;
    let n = map.len();
    let dim = map.index().dim();
    let features = map.index().data();
    let shift = a.feature_shift * map.manifest.training.median_nn_feature_distance;
    let mut rng = StdRng::seed_from_u64(31);
    let side = (a.copies as f64).sqrt().ceil() as usize;
    let moves: Vec<Rigid> = (0..a.copies)
        .map(|c| Rigid {
            r: Rotation3::identity(),
            t: Vector3::new(
                (c % side) as f64 * a.spacing,
                (c / side) as f64 * a.spacing,
                0.0,
            ),
        })
        .collect();
    let mut all_features = Vec::with_capacity(n * dim * a.copies);
    let mut poses = Vec::with_capacity(n * a.copies);
    let mut ids = Vec::with_capacity(n * a.copies);
    let mut neighbors = Vec::with_capacity(map.training_neighbors().len() * a.copies);
    for (c, m) in moves.iter().enumerate() {
        // A shift of one fixed vector keeps a copy's distances among its own images, so the
        // real map's neighbour graph is every copy's.
        let mut direction: Vec<f32> = (0..dim).map(|_| rng.random_range(-1.0f32..1.0)).collect();
        let norm = direction
            .iter()
            .map(|v| v * v)
            .sum::<f32>()
            .sqrt()
            .max(1e-12);
        let scale = if c == 0 { 0.0 } else { shift / norm };
        direction.iter_mut().for_each(|v| *v *= scale);
        for row in features.chunks_exact(dim) {
            all_features.extend(row.iter().zip(&direction).map(|(x, d)| x + d));
        }
        for p in map.poses() {
            let moved = m.t + Vector3::from(p.position);
            poses.push(Pose::new([moved.x, moved.y, moved.z], p.rotation)?);
        }
        ids.extend(map.frame_ids().iter().map(|id| format!("copy-{c:03}/{id}")));
        neighbors.extend(map.training_neighbors().iter().map(|&j| j + (c * n) as u32));
    }
    let tiled = points.tiled(&moves);
    let read_s = t.elapsed().as_secs_f64();
    let t = Instant::now();
    let mut big = map.with_training_set(all_features, poses, ids, neighbors, Some(tiled))?;
    drop(map);
    let assemble_s = t.elapsed().as_secs_f64();
    let t = Instant::now();
    if a.hnsw {
        big.use_hnsw(HnswParams {
            ef_construction: a.ef_construction,
            ef_search: a.ef_search,
            seed: 0,
        });
    }
    let hnsw_s = t.elapsed().as_secs_f64();
    let t = Instant::now();
    if a.out.exists() {
        std::fs::remove_dir_all(&a.out).with_context(|| format!("removing {}", a.out.display()))?;
    }
    big.save(&a.out)?;
    let save_s = t.elapsed().as_secs_f64();
    let stats = big.points().map(|p| p.stats());
    let file_bytes: u64 = std::fs::read_dir(&a.out)?
        .filter_map(|e| e.ok()?.metadata().ok())
        .map(|m| m.len())
        .sum();
    println!(
        "{}",
        serde_json::json!({
            "images": big.len(),
            "copies": a.copies,
            "points": stats.map(|s| s.points),
            "geometry_bytes_per_image": stats.map(|s| s.bytes_per_image),
            "feature_bytes": big.index().bytes(),
            "map_bytes_on_disk": file_bytes,
            "seconds": {
                "read_and_tile": read_s,
                "assemble": assemble_s,
                "hnsw_build": a.hnsw.then_some(hnsw_s),
                "save": save_s,
            },
        })
    );
    Ok(())
}
