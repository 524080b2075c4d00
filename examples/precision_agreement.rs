//! How far `POSEGNN_KERNELS=bf16` moves the networks' outputs from the f32 ones, on the
//! validation block (the training split's last fifth, as refine_study's one-block parts use):
//! the global descriptors and the retrieval they drive, and XFeat's keypoints and descriptors.
//! The kernels are chosen once per process, so each precision dumps its outputs in its own run
//! and a third run compares them:
//!
//! ```text
//! POSEGNN_KERNELS=fast target/release/examples/precision_agreement dump /tmp/f32.safetensors
//! POSEGNN_KERNELS=bf16 target/release/examples/precision_agreement dump /tmp/bf16.safetensors
//! target/release/examples/precision_agreement compare /tmp/f32.safetensors /tmp/bf16.safetensors
//! ```
//!
//! `dump` takes `--dataset` (default ../shared/data/7scenes/redkitchen) and `--weights-dir`
//! (default ../shared/weights) after the output path.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use candle_core::{Device, Tensor};
use posegnn::backbone::{self, BackboneKind};
use posegnn::dataset::seven_scenes::SplitFiles;
use posegnn::image::{DecodeLimits, decode};
use posegnn::local::{DetectOptions, Extractor, XFeat};

/// Keypoints per validation frame, as the map stores and the query keeps (docs/refine-study.md).
const KEYPOINTS: usize = 1536;

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    match args.first().map(String::as_str) {
        Some("dump") => {
            let out = args
                .get(1)
                .context("dump OUT [--dataset D] [--weights-dir W]")?;
            let flag = |name: &str, default: &str| {
                args.iter()
                    .position(|a| a == name)
                    .and_then(|i| args.get(i + 1))
                    .map_or_else(|| PathBuf::from(default), PathBuf::from)
            };
            dump(
                Path::new(out),
                &flag("--dataset", "../shared/data/7scenes/redkitchen"),
                &flag("--weights-dir", "../shared/weights"),
            )
        }
        Some("compare") => {
            let (Some(a), Some(b)) = (args.get(1), args.get(2)) else {
                bail!("compare F32.safetensors BF16.safetensors");
            };
            compare(Path::new(a), Path::new(b))
        }
        _ => bail!("usage: precision_agreement dump OUT | compare A B"),
    }
}

fn dump(out: &Path, dataset: &Path, weights: &Path) -> Result<()> {
    posegnn::cli::check_kernels()?;
    let split = posegnn::dataset::load(dataset, &SplitFiles::default())?;
    let train = &split.train;
    let n = train.len();
    let val = &train[4 * n / 5..];
    let net = backbone::load(
        BackboneKind::EfficientNetLite0,
        &weights.join("efficientnet_lite0.safetensors"),
    )?;
    let global = posegnn::dataset::features::extract(net.as_ref(), train, None, 8, true)?;
    let dim = global.len() / n;
    let options = DetectOptions {
        top_k: KEYPOINTS,
        ..DetectOptions::default()
    };
    let xfeat = Extractor::load(&weights.join("xfeat.safetensors"), options)?;
    let mut tensors = HashMap::from([(
        "global".to_string(),
        Tensor::from_vec(global, (n, dim), &Device::Cpu)?,
    )]);
    for (i, frame) in val.iter().enumerate() {
        let bytes =
            std::fs::read(&frame.image).with_context(|| frame.image.display().to_string())?;
        let image = decode(&bytes, DecodeLimits::default())?;
        let f = xfeat.extract(std::slice::from_ref(&image))?.remove(0);
        let k = f.len();
        let xy: Vec<f32> = f.keypoints.iter().flatten().copied().collect();
        tensors.insert(
            format!("kp{i}"),
            Tensor::from_vec(xy, (k, 2), &Device::Cpu)?,
        );
        tensors.insert(
            format!("desc{i}"),
            Tensor::from_vec(f.descriptors, (k, XFeat::DIM), &Device::Cpu)?,
        );
        tensors.insert(
            format!("score{i}"),
            Tensor::from_vec(f.scores, k, &Device::Cpu)?,
        );
    }
    candle_core::safetensors::save(&tensors, out)?;
    println!(
        "{}: {n} global descriptors, keypoints of {} validation frames ({})",
        out.display(),
        val.len(),
        posegnn::kernels::dispatch::describe()
    );
    Ok(())
}

fn rows(t: &HashMap<String, Tensor>, name: &str) -> Result<Vec<Vec<f32>>> {
    Ok(t.get(name)
        .with_context(|| format!("no {name}"))?
        .to_vec2()?)
}

fn dot(a: &[f32], b: &[f32]) -> f32 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

fn unit(v: &[f32]) -> Vec<f32> {
    let n = dot(v, v).sqrt().max(1e-12);
    v.iter().map(|x| x / n).collect()
}

/// The training frame (outside the validation block) most similar to each validation frame.
fn top1(queries: &[Vec<f32>], map: &[Vec<f32>]) -> Vec<usize> {
    queries
        .iter()
        .map(|q| {
            (0..map.len())
                .max_by(|&i, &j| dot(q, &map[i]).total_cmp(&dot(q, &map[j])))
                .unwrap_or(0)
        })
        .collect()
}

/// (p-th percentile, median) of `v`.
fn quantiles(mut v: Vec<f32>, p: f32) -> (f32, f32) {
    v.sort_by(f32::total_cmp);
    let at = |q: f32| v[((v.len() - 1) as f32 * q).round() as usize];
    (at(p), at(0.5))
}

fn compare(a: &Path, b: &Path) -> Result<()> {
    let (ta, tb) = (
        candle_core::safetensors::load(a, &Device::Cpu)?,
        candle_core::safetensors::load(b, &Device::Cpu)?,
    );
    let ga: Vec<Vec<f32>> = rows(&ta, "global")?.iter().map(|v| unit(v)).collect();
    let gb: Vec<Vec<f32>> = rows(&tb, "global")?.iter().map(|v| unit(v)).collect();
    if ga.len() != gb.len() || ga.is_empty() {
        bail!("the two dumps hold different frames");
    }
    let n = ga.len();
    let cos: Vec<f32> = ga.iter().zip(&gb).map(|(x, y)| dot(x, y)).collect();
    let (c01, cmed) = quantiles(cos, 0.01);
    println!(
        "global descriptors, {n} frames: cosine f32 / bf16 median {cmed:.6}, 1st percentile {c01:.6}"
    );
    let split = 4 * n / 5;
    let (map_a, map_b) = (&ga[..split], &gb[..split]);
    let base = top1(&ga[split..], map_a);
    for (what, got) in [
        ("bf16 queries, f32 map", top1(&gb[split..], map_a)),
        ("bf16 queries, bf16 map", top1(&gb[split..], map_b)),
    ] {
        let same = base.iter().zip(&got).filter(|(x, y)| x == y).count();
        println!(
            "retrieval top-1, {what}: the f32 image for {same} of {} validation frames",
            base.len()
        );
    }
    let (mut within_half, mut within_one, mut total) = (0usize, 0usize, 0usize);
    let (mut desc_cos, mut score_rel) = (Vec::new(), Vec::new());
    let frames = (0..)
        .take_while(|i| ta.contains_key(&format!("kp{i}")))
        .count();
    for i in 0..frames {
        let (ka, kb) = (rows(&ta, &format!("kp{i}"))?, rows(&tb, &format!("kp{i}"))?);
        let (da, db) = (
            rows(&ta, &format!("desc{i}"))?,
            rows(&tb, &format!("desc{i}"))?,
        );
        let sa: Vec<f32> = ta[&format!("score{i}")].to_vec1()?;
        let sb: Vec<f32> = tb[&format!("score{i}")].to_vec1()?;
        total += ka.len();
        for (j, p) in ka.iter().enumerate() {
            // The nearest bf16 keypoint; both sets hold the top KEYPOINTS, so a keypoint near
            // the cut-off may be in one only.
            let Some((best, d2)) = kb
                .iter()
                .enumerate()
                .map(|(m, q)| (m, (p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2)))
                .min_by(|x, y| x.1.total_cmp(&y.1))
            else {
                continue;
            };
            if d2 <= 0.25 {
                within_half += 1;
                desc_cos.push(dot(&da[j], &db[best]));
                score_rel.push((sa[j] - sb[best]).abs() / sa[j].max(1e-6));
            }
            if d2 <= 1.0 {
                within_one += 1;
            }
        }
    }
    let pct = |k: usize| 100.0 * k as f64 / total.max(1) as f64;
    println!(
        "keypoints, {frames} validation frames, {total} f32 keypoints: a bf16 one within 0.5 px for {:.1} %, within 1 px for {:.1} %",
        pct(within_half),
        pct(within_one)
    );
    if !desc_cos.is_empty() {
        let (d01, dmed) = quantiles(desc_cos, 0.01);
        let (_, smed) = quantiles(score_rel.clone(), 0.5);
        let (s99, _) = quantiles(score_rel, 0.99);
        println!(
            "  their descriptors: cosine median {dmed:.5}, 1st percentile {d01:.5}; scores: relative change median {smed:.5}, 99th percentile {s99:.5}"
        );
    }
    Ok(())
}
