//! Exact search against HNSW (`instant-distance`) on synthetic clustered vectors of a backbone's
//! dimension: build time, query latency, recall@K, memory of the vectors.
//!
//! ```text
//! cargo run --release --example index_scale -- --n 1000,10000 --dim 1280 --k 20
//! ```

use std::time::Instant;

use clap::Parser;
use posegnn::index::{ExactIndex, HnswIndex, HnswParams};
use rand::{Rng, SeedableRng, rngs::StdRng};

/// Measure exact and HNSW search at several sizes.
#[derive(Parser)]
struct Args {
    /// Index sizes, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "1000,10000")]
    n: Vec<usize>,
    /// Vector dimension (1280: EfficientNet-Lite0, 2048: ResNet50).
    #[arg(long, default_value_t = 1280)]
    dim: usize,
    /// Neighbours per query.
    #[arg(long, default_value_t = 20)]
    k: usize,
    /// Queries per size.
    #[arg(long, default_value_t = 200)]
    queries: usize,
    /// HNSW ef_construction.
    #[arg(long, default_value_t = 100)]
    ef_construction: usize,
    /// HNSW ef_search.
    #[arg(long, default_value_t = 100)]
    ef_search: usize,
}

/// Clustered data like a scene's features: places (clusters) with views spread around them.
fn clustered(n: usize, dim: usize, rng: &mut StdRng) -> Vec<f32> {
    let clusters = (n / 50).max(1);
    let centres: Vec<f32> = (0..clusters * dim)
        .map(|_| rng.random_range(0.0..4.0))
        .collect();
    let mut out = Vec::with_capacity(n * dim);
    for _ in 0..n {
        let c = rng.random_range(0..clusters);
        for d in 0..dim {
            out.push(centres[c * dim + d] + rng.random_range(-1.0f32..1.0));
        }
    }
    out
}

fn main() -> anyhow::Result<()> {
    let a = Args::parse();
    println!(
        "| N | vectors MiB | exact query ms | HNSW build s | HNSW query ms | recall@{} |",
        a.k
    );
    println!("| --- | --- | --- | --- | --- | --- |");
    for &n in &a.n {
        let mut rng = StdRng::seed_from_u64(n as u64);
        let data = clustered(n, a.dim, &mut rng);
        let queries: Vec<Vec<f32>> = (0..a.queries)
            .map(|_| {
                let i = rng.random_range(0..n);
                data[i * a.dim..(i + 1) * a.dim]
                    .iter()
                    .map(|v| v + rng.random_range(-0.3f32..0.3))
                    .collect()
            })
            .collect();
        let mib = (n * a.dim * 4) as f64 / (1 << 20) as f64;
        let exact = ExactIndex::new(data, a.dim)?;
        let t = Instant::now();
        let truth: Vec<Vec<usize>> = queries
            .iter()
            .map(|q| {
                exact
                    .search(q, a.k, |_| false)
                    .map(|r| r.iter().map(|n| n.index).collect())
            })
            .collect::<Result<_, _>>()?;
        let exact_ms = t.elapsed().as_secs_f64() * 1e3 / a.queries as f64;
        let t = Instant::now();
        let hnsw = HnswIndex::build(
            &exact,
            HnswParams {
                ef_construction: a.ef_construction,
                ef_search: a.ef_search.max(a.k),
                seed: 0,
            },
        );
        let build_s = t.elapsed().as_secs_f64();
        let t = Instant::now();
        let found: Vec<Vec<usize>> = queries
            .iter()
            .map(|q| {
                hnsw.search(q, a.k)
                    .map(|r| r.iter().map(|n| n.index).collect())
            })
            .collect::<Result<_, _>>()?;
        let hnsw_ms = t.elapsed().as_secs_f64() * 1e3 / a.queries as f64;
        let hits: usize = truth
            .iter()
            .zip(&found)
            .map(|(t, f)| f.iter().filter(|i| t.contains(i)).count())
            .sum();
        let recall = hits as f64 / (a.k * a.queries) as f64;
        println!("| {n} | {mib:.0} | {exact_ms:.3} | {build_s:.1} | {hnsw_ms:.3} | {recall:.3} |");
    }
    Ok(())
}
