//! Exact search against HNSW (`instant-distance`) on synthetic clustered vectors of a backbone's
//! dimension: build time, query latency, recall@K against exact f32 search, memory; and the same
//! for rows stored as f16.
//!
//! ```text
//! cargo run --release --example index_scale -- --n 1000,10000 --dim 1280 --k 20
//! cargo run --release --example index_scale -- --n 1000000 --queries 20 --no-hnsw
//! ```

use std::sync::Arc;
use std::time::Instant;

use clap::Parser;
use posegnn::index::{ExactIndex, HnswIndex, HnswParams, Neighbor, Precision};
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
    /// Exact search only (f32 and f16): for sizes whose HNSW build would take hours.
    #[arg(long)]
    no_hnsw: bool,
    /// Also measure rows stored as f16.
    #[arg(long, default_value_t = true, action = clap::ArgAction::Set)]
    f16: bool,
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

/// Peak resident memory of this process so far, MiB (Linux), for the report.
fn peak_rss_mib() -> f64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("VmHWM:"))
                .and_then(|l| l.split_whitespace().nth(1)?.parse::<f64>().ok())
        })
        .map_or(f64::NAN, |kib| kib / 1024.0)
}

/// Mean milliseconds per query and the found indices.
fn timed(
    queries: &[Vec<f32>],
    search: impl Fn(&[f32]) -> Result<Vec<Neighbor>, posegnn::index::IndexError>,
) -> anyhow::Result<(f64, Vec<Vec<usize>>)> {
    let t = Instant::now();
    let found = queries
        .iter()
        .map(|q| search(q).map(|r| r.iter().map(|n| n.index).collect()))
        .collect::<Result<Vec<Vec<usize>>, _>>()?;
    Ok((
        t.elapsed().as_secs_f64() * 1e3 / queries.len() as f64,
        found,
    ))
}

fn recall(truth: &[Vec<usize>], found: &[Vec<usize>], k: usize) -> f64 {
    let hits: usize = truth
        .iter()
        .zip(found)
        .map(|(t, f)| f.iter().filter(|i| t.contains(i)).count())
        .sum();
    hits as f64 / (k * truth.len()) as f64
}

fn main() -> anyhow::Result<()> {
    let a = Args::parse();
    println!(
        "| N | rows | MiB | exact query ms | recall@{k} exact | HNSW build s | HNSW query ms | recall@{k} HNSW | peak RSS MiB |",
        k = a.k
    );
    println!("| --- | --- | --- | --- | --- | --- | --- | --- | --- |");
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
        let mut exact = Arc::new(ExactIndex::new(data, a.dim)?);
        let mut truth = Vec::new();
        let precisions: &[Precision] = if a.f16 {
            &[Precision::F32, Precision::F16]
        } else {
            &[Precision::F32]
        };
        for &precision in precisions {
            if let Some(rows) = Arc::get_mut(&mut exact) {
                rows.set_precision(precision);
            }
            let mib = exact.bytes() as f64 / (1 << 20) as f64;
            let (exact_ms, found) = timed(&queries, |q| exact.search(q, a.k, |_| false))?;
            if precision == Precision::F32 {
                truth = found.clone();
            }
            let exact_recall = recall(&truth, &found, a.k);
            let hnsw_cols = if a.no_hnsw {
                "– | – | –".to_string()
            } else {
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
                let (hnsw_ms, found) = timed(&queries, |q| hnsw.search(q, a.k))?;
                format!(
                    "{build_s:.1} | {hnsw_ms:.3} | {:.3}",
                    recall(&truth, &found, a.k)
                )
            };
            println!(
                "| {n} | {precision:?} | {mib:.0} | {exact_ms:.3} | {exact_recall:.3} | {hnsw_cols} | {:.0} |",
                peak_rss_mib()
            );
        }
    }
    Ok(())
}
