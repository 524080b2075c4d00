//! `posegnn-match`: XFeat keypoints of two images, their mutual matches, counts and timings,
//! and a picture of the matches.
//!
//! `posegnn-match IMAGE_A IMAGE_B [--out matches.png] [--top-k 4096] [--min-similarity S]`

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result};
use clap::Parser;
use posegnn::image::{DecodeLimits, decode};
use posegnn::local::{DetectOptions, Extractor, draw, mutual_nearest};
use posegnn::weights::{self, FetchOptions, Network};

#[derive(Parser)]
#[command(
    version,
    about = "Match two images with XFeat keypoints and draw the mutual matches"
)]
struct Cli {
    /// The first image (JPEG or PNG).
    image_a: PathBuf,
    /// The second image.
    image_b: PathBuf,
    /// Where to write the two images side by side with their matches (PNG).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Keypoints kept per image, best first.
    #[arg(long, default_value_t = 4096)]
    top_k: usize,
    /// Keep only matches of at least this cosine similarity (-1 to 1; default: all mutual
    /// matches).
    #[arg(long)]
    min_similarity: Option<f32>,
    /// XFeat weights (default: xfeat.safetensors in the weights directory, fetched if absent).
    #[arg(long)]
    weights: Option<PathBuf>,
}

fn main() -> Result<()> {
    posegnn::cli::init_logging();
    posegnn::cli::check_kernels()?;
    let cli = Cli::parse();
    let weights = match cli.weights {
        Some(path) => path,
        None => weights::fetch(
            Network::XFeat,
            &weights::default_dir(),
            &FetchOptions::default(),
        )?,
    };
    let options = DetectOptions {
        top_k: cli.top_k,
        ..DetectOptions::default()
    };
    let extractor = Extractor::load(&weights, options)?;
    let read = |p: &PathBuf| -> Result<image::RgbImage> {
        let bytes = std::fs::read(p).with_context(|| format!("reading {}", p.display()))?;
        decode(&bytes, DecodeLimits::default()).with_context(|| format!("decoding {}", p.display()))
    };
    let (a, b) = (read(&cli.image_a)?, read(&cli.image_b)?);
    // The first pass pays for first-touch allocations; the timings are of a second one.
    extractor.extract(std::slice::from_ref(&a))?;
    let t = Instant::now();
    let fa = extractor.extract(std::slice::from_ref(&a))?.remove(0);
    let ta = t.elapsed();
    let t = Instant::now();
    let fb = extractor.extract(std::slice::from_ref(&b))?.remove(0);
    let tb = t.elapsed();
    let t = Instant::now();
    let matches = mutual_nearest(&fa.descriptors, &fb.descriptors, 64, cli.min_similarity)?;
    let tm = t.elapsed();
    let mean_sim =
        matches.iter().map(|m| m.similarity as f64).sum::<f64>() / matches.len().max(1) as f64;
    println!(
        "{}: {}x{}, {} keypoints in {:.1} ms",
        cli.image_a.display(),
        a.width(),
        a.height(),
        fa.len(),
        ta.as_secs_f64() * 1e3
    );
    println!(
        "{}: {}x{}, {} keypoints in {:.1} ms",
        cli.image_b.display(),
        b.width(),
        b.height(),
        fb.len(),
        tb.as_secs_f64() * 1e3
    );
    println!(
        "{} mutual matches (mean cosine similarity {mean_sim:.3}) in {:.1} ms",
        matches.len(),
        tm.as_secs_f64() * 1e3
    );
    if let Some(out) = &cli.out {
        let pairs: Vec<(u32, u32)> = matches.iter().map(|m| (m.a, m.b)).collect();
        let picture = draw::side_by_side(&a, &b, &fa.keypoints, &fb.keypoints, &pairs);
        picture
            .save(out)
            .with_context(|| format!("writing {}", out.display()))?;
        println!("wrote {}", out.display());
    }
    Ok(())
}
