//! Times XFeat detect-and-compute on a real frame and the mutual match of two frames' keypoints,
//! and prints one JSON line: what `benches/peers/compare_xfeat.py` runs in turn with the
//! original PyTorch code and onnxruntime, to put ours beside theirs in one sitting.
//!
//! `cargo run --release --example xfeat_time -- WEIGHTS IMAGE_A IMAGE_B [REPS]`
//!
//! Three warm-up passes, then REPS (default 20) timed passes of each step; medians and the
//! fastest pass are reported. The network and the detection (NMS, scores, top-k, sampling) are
//! also timed apart, from the same passes.

use std::time::Instant;

use anyhow::{Context, Result, bail};
use posegnn::image::{DecodeLimits, decode};
use posegnn::kernels::dispatch;
use posegnn::local::{DetectOptions, Extractor, mutual_nearest};

fn stats(mut ms: Vec<f64>) -> (f64, f64) {
    ms.sort_by(f64::total_cmp);
    (ms[ms.len() / 2], ms[0])
}

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let (weights, a, b, reps) = match args.as_slice() {
        [w, a, b] => (w, a, b, "20"),
        [w, a, b, r] => (w, a, b, r.as_str()),
        _ => bail!("usage: xfeat_time WEIGHTS IMAGE_A IMAGE_B [REPS]"),
    };
    let reps: usize = reps.parse().context("REPS")?;
    if reps == 0 {
        bail!("REPS must be positive");
    }
    // As the binaries that serve and build maps run (`cli::check_kernels`).
    posegnn::kernels::base::retain_freed_memory();
    let extractor = Extractor::load(weights.as_ref(), DetectOptions::default())?;
    let read = |p: &str| -> Result<image::RgbImage> {
        Ok(decode(
            &std::fs::read(p).with_context(|| p.to_string())?,
            DecodeLimits::default(),
        )?)
    };
    let (ia, ib) = (read(a)?, read(b)?);
    for _ in 0..3 {
        extractor.extract(std::slice::from_ref(&ia))?;
    }
    let (mut total, mut net, mut detect) = (Vec::new(), Vec::new(), Vec::new());
    for _ in 0..reps {
        let t = Instant::now();
        let f = extractor.extract(std::slice::from_ref(&ia))?;
        total.push(t.elapsed().as_secs_f64() * 1e3);
        std::hint::black_box(f);
    }
    // The network alone, then detection alone on its output, from the same input.
    let x = {
        let raw = ia.as_raw();
        let (w, h) = (ia.width() as usize, ia.height() as usize);
        let data: Vec<f32> = (0..3)
            .flat_map(|c| raw.iter().skip(c).step_by(3).map(|&v| v as f32 / 255.0))
            .collect();
        candle_core::Tensor::from_vec(data, (1, 3, h, w), &candle_core::Device::Cpu)?
    };
    let size = (ia.width() as usize, ia.height() as usize);
    for _ in 0..reps {
        let t = Instant::now();
        let out = extractor.net().forward(&x)?;
        net.push(t.elapsed().as_secs_f64() * 1e3);
        let t = Instant::now();
        let f = posegnn::local::detect(&out, 0, size, DetectOptions::default(), (1.0, 1.0))?;
        detect.push(t.elapsed().as_secs_f64() * 1e3);
        std::hint::black_box(f);
    }
    let fa = extractor.extract(std::slice::from_ref(&ia))?.remove(0);
    let fb = extractor.extract(std::slice::from_ref(&ib))?.remove(0);
    let mut matching = Vec::new();
    let mut matches = 0;
    for _ in 0..reps.max(3) {
        let t = Instant::now();
        let m = mutual_nearest(&fa.descriptors, &fb.descriptors, 64, None)?;
        matching.push(t.elapsed().as_secs_f64() * 1e3);
        matches = m.len();
    }
    let (total, total_min) = stats(total);
    let (net, _) = stats(net);
    let (detect, _) = stats(detect);
    let (matching, matching_min) = stats(matching);
    println!(
        "{{\"impl\": \"posegnn\", \"reps\": {reps}, \"detect_and_compute_ms\": {total:.3}, \"fastest_detect_and_compute_ms\": {total_min:.3}, \"network_ms\": {net:.3}, \"detection_ms\": {detect:.3}, \"match_ms\": {matching:.3}, \"fastest_match_ms\": {matching_min:.3}, \"keypoints\": [{}, {}], \"matches\": {matches}, \"threads\": {}, \"kernels\": \"{}\"}}",
        fa.len(),
        fb.len(),
        rayon::current_num_threads(),
        dispatch::describe()
    );
    Ok(())
}
