//! Times one backbone's forward pass and prints one JSON line: what `benches/peers/compare.py` runs,
//! in turn with onnxruntime and PyTorch, to put ours beside theirs in one sitting.
//!
//! `cargo run --release --example backbone_time -- BACKBONE WEIGHTS BATCH [REPS]`
//!
//! Random normal input (the arithmetic does not depend on the values), three warm-up passes,
//! then REPS (default 20) timed passes; the median is reported, and the fastest pass.
//! `POSEGNN_KERNELS=stock` times candle's own matmul path instead of ours.

use std::time::Instant;

use anyhow::{Context, Result, bail};
use candle_core::{Device, Tensor};
use posegnn::backbone::{self, BackboneKind};

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let (kind, weights, batch, reps) = match args.as_slice() {
        [k, w, b] => (k, w, b, "20"),
        [k, w, b, r] => (k, w, b, r.as_str()),
        _ => bail!("usage: backbone_time BACKBONE WEIGHTS BATCH [REPS]"),
    };
    let kind: BackboneKind = kind.parse()?;
    let batch: usize = batch.parse().context("BATCH")?;
    let reps: usize = reps.parse().context("REPS")?;
    if reps == 0 || batch == 0 {
        bail!("BATCH and REPS must be positive");
    }
    // As the binaries that serve and build maps run (`cli::check_kernels`).
    posegnn::kernels::base::retain_freed_memory();
    let net = backbone::load(kind, weights.as_ref())?;
    let x = Tensor::randn(0f32, 1., (batch, 3, 224, 224), &Device::Cpu)?;
    for _ in 0..3 {
        net.forward(&x)?;
    }
    let mut ms: Vec<f64> = (0..reps)
        .map(|_| {
            let t = Instant::now();
            net.forward(&x).map(|_| t.elapsed().as_secs_f64() * 1e3)
        })
        .collect::<Result<_, _>>()?;
    ms.sort_by(f64::total_cmp);
    let median = ms[ms.len() / 2];
    println!(
        "{{\"model\": \"{kind}\", \"batch\": {batch}, \"reps\": {reps}, \"ms_per_batch\": {median:.3}, \"ms_per_image\": {:.3}, \"fastest_ms_per_batch\": {:.3}, \"kernels\": \"{}\"}}",
        median / batch as f64,
        ms[0],
        std::env::var("POSEGNN_KERNELS").unwrap_or_else(|_| "fast".into())
    );
    Ok(())
}
