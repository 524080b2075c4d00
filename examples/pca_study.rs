//! What reducing the global features to d dimensions by PCA (learned on the map's own training
//! features) does to retrieval, the step a 10^5-image map's search index costs memory and build
//! time for. Per d: the share of each query's 20 nearest training images (full 1280-d features)
//! that the reduced search also returns, how often the nearest one is the same, and the pose
//! error of the nearest training image's pose (what every later stage starts from), on the
//! validation block (the last fifth of the training frames, searched against the rest) and on
//! the test split. The product does not reduce its features: this says whether it should.
//!
//! ```text
//! cargo run --release --example pca_study -- --map models/redkitchen \
//!     --dataset ../shared/data/7scenes/redkitchen \
//!     --weights ../shared/weights/efficientnet_lite0.safetensors --dims 64,128,256,512
//! ```

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Parser;
use nalgebra::{DMatrix, SymmetricEigen};
use posegnn::dataset::seven_scenes::SplitFiles;
use posegnn::index::ExactIndex;
use posegnn::map::{Map, Residency};
use posegnn::pose::Pose;

/// Measure PCA-reduced retrieval against full features.
#[derive(Parser)]
struct Args {
    /// A map (its training features and poses).
    #[arg(long)]
    map: PathBuf,
    /// The dataset the map was trained on (its test split are the queries).
    #[arg(long)]
    dataset: PathBuf,
    /// The map's backbone weights (the test frames' features are extracted with them).
    #[arg(long)]
    weights: PathBuf,
    /// Reduced dimensions to try.
    #[arg(long, value_delimiter = ',', default_value = "64,128,256,512")]
    dims: Vec<usize>,
    /// Neighbours compared.
    #[arg(long, default_value_t = 20)]
    k: usize,
}

struct Set {
    name: &'static str,
    train: Vec<usize>,
    queries: Vec<(Vec<f32>, Pose)>,
}

fn main() -> Result<()> {
    let a = Args::parse();
    let map = Map::load_with(&a.map, None, Residency::Memory)?;
    let dim = map.index().dim();
    let all = map.index().data().into_owned();
    let n = map.len();
    let net = posegnn::backbone::load(map.manifest.backbone, &a.weights)
        .with_context(|| format!("loading {}", a.weights.display()))?;
    let split = posegnn::dataset::load(
        &a.dataset,
        &SplitFiles {
            train: None,
            test: None,
        },
    )?;
    let features = posegnn::dataset::features::extract(net.as_ref(), &split.test, None, 8, true)?;
    let test: Vec<(Vec<f32>, Pose)> = features
        .chunks_exact(dim)
        .zip(&split.test)
        .map(|(f, frame)| (f.to_vec(), frame.pose))
        .collect();
    let cut = n - n / 5;
    let val: Vec<(Vec<f32>, Pose)> = (cut..n)
        .map(|i| (all[i * dim..(i + 1) * dim].to_vec(), map.poses()[i]))
        .collect();
    let sets = [
        Set {
            name: "validation",
            train: (0..cut).collect(),
            queries: val,
        },
        Set {
            name: "test",
            train: (0..n).collect(),
            queries: test,
        },
    ];
    for set in &sets {
        // PCA on the searched images only: a validation query's own features stay out of it.
        let rows: Vec<&[f32]> = set
            .train
            .iter()
            .map(|&i| &all[i * dim..(i + 1) * dim])
            .collect();
        let mean: Vec<f64> = (0..dim)
            .map(|d| rows.iter().map(|r| r[d] as f64).sum::<f64>() / rows.len() as f64)
            .collect();
        let centred = DMatrix::from_fn(rows.len(), dim, |i, d| rows[i][d] as f64 - mean[d]);
        let cov = centred.transpose() * &centred / rows.len() as f64;
        let eig = SymmetricEigen::new(cov);
        let mut order: Vec<usize> = (0..dim).collect();
        order.sort_by(|&x, &y| eig.eigenvalues[y].total_cmp(&eig.eigenvalues[x]));
        let total: f64 = eig.eigenvalues.iter().sum();
        let project = |v: &[f32], d: usize| -> Vec<f32> {
            order[..d]
                .iter()
                .map(|&c| {
                    let axis = eig.eigenvectors.column(c);
                    (0..dim)
                        .map(|j| (v[j] as f64 - mean[j]) * axis[j])
                        .sum::<f64>() as f32
                })
                .collect()
        };
        let full_rows: Vec<f32> = rows.iter().flat_map(|r| r.iter().copied()).collect();
        let full = ExactIndex::new(full_rows, dim)?;
        let truth = nearest(&full, set.queries.iter().map(|(q, _)| q.clone()), a.k)?;
        let nn_error = |found: &[Vec<usize>]| -> (f64, f64) {
            let mut e: Vec<f64> = found
                .iter()
                .zip(&set.queries)
                .map(|(f, (_, truth))| {
                    let p = &map.poses()[set.train[f[0]]];
                    (0..3)
                        .map(|x| (p.position[x] - truth.position[x]).powi(2))
                        .sum::<f64>()
                        .sqrt()
                })
                .collect();
            e.sort_by(f64::total_cmp);
            let within = e.iter().filter(|&&x| x < 0.5).count() as f64 / e.len() as f64;
            (e[e.len() / 2], within)
        };
        let (m, w) = nn_error(&truth);
        println!(
            "{}: {} queries, {} images searched; full {dim}-d: top-1 pose {m:.3} m median, {:.1} % within 0.5 m",
            set.name,
            set.queries.len(),
            rows.len(),
            100.0 * w
        );
        for &d in &a.dims {
            let reduced: Vec<f32> = rows.iter().flat_map(|r| project(r, d)).collect();
            let index = ExactIndex::new(reduced, d)?;
            let found = nearest(&index, set.queries.iter().map(|(q, _)| project(q, d)), a.k)?;
            let recall = found
                .iter()
                .zip(&truth)
                .map(|(f, t)| f.iter().filter(|i| t.contains(i)).count())
                .sum::<usize>() as f64
                / (a.k * found.len()) as f64;
            let same = found
                .iter()
                .zip(&truth)
                .filter(|(f, t)| f[0] == t[0])
                .count() as f64
                / found.len() as f64;
            let kept: f64 = order[..d].iter().map(|&c| eig.eigenvalues[c]).sum::<f64>() / total;
            let (m, w) = nn_error(&found);
            println!(
                "  {d:>4}-d ({:.1} % of the variance): recall@{} {:.3}, same top-1 {:.1} %, top-1 pose {m:.3} m median, {:.1} % within 0.5 m",
                100.0 * kept,
                a.k,
                recall,
                100.0 * same,
                100.0 * w
            );
        }
    }
    Ok(())
}

/// Each query's `k` nearest rows of `index`, closest first.
fn nearest(
    index: &ExactIndex,
    queries: impl Iterator<Item = Vec<f32>>,
    k: usize,
) -> Result<Vec<Vec<usize>>> {
    queries
        .map(|q| {
            Ok(index
                .search(&q, k, |_| false)?
                .iter()
                .map(|n| n.index)
                .collect())
        })
        .collect()
}
