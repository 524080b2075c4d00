//! Mutational fuzzing on the stable toolchain (cargo-fuzz needs nightly, which is not here): each
//! target takes seed inputs generated in code, applies random byte-level mutations (bit flips,
//! interesting values, insertions, deletions, truncations, splices), and runs the parser on
//! the result inside `catch_unwind`. An error is fine; a panic is a finding: the input is
//! written to `target/fuzz-findings/` and the test fails. The default run is short; set
//! `POSEGNN_FUZZ_EXECS` (per target) for long runs, e.g. 1000000.
//!
//! Targets: image decode + preprocessing, a LocalizeRequest's protobuf bytes through the
//! service's pre-model path, the 7-Scenes pose and split readers, the Cambridge list reader,
//! and map loading (manifest and tensor file) followed by a query.

use std::collections::BTreeMap;
use std::panic::{AssertUnwindSafe, catch_unwind};
use std::path::{Path, PathBuf};
use std::time::Instant;

use image::ImageEncoder;
use posegnn::backbone::BackboneKind;
use posegnn::dataset::Frame;
use posegnn::dataset::seven_scenes::SplitFiles;
use posegnn::dataset::synthetic::{Intrinsics, Scene, trajectory};
use posegnn::image::DecodeLimits;
use posegnn::map::Map;
use posegnn::map::TrainConfig;
use posegnn::pose::Pose;
use posegnn::service::proto;
use posegnn::train::{Extracted, MapOptions, build_map_from_features};
use prost::Message;
use rand::{Rng, SeedableRng, rngs::StdRng};

mod common;

fn execs(default: usize) -> usize {
    std::env::var("POSEGNN_FUZZ_EXECS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

/// One random edit of `input`, with `others` as the splice source.
fn mutate(rng: &mut StdRng, input: &[u8], others: &[Vec<u8>]) -> Vec<u8> {
    let mut v = input.to_vec();
    for _ in 0..rng.random_range(1..=4) {
        let len = v.len();
        match rng.random_range(0..8) {
            0 if len > 0 => {
                let i = rng.random_range(0..len);
                v[i] ^= 1 << rng.random_range(0..8);
            }
            1 if len > 0 => {
                let i = rng.random_range(0..len);
                v[i] = [0x00, 0xff, 0x7f, 0x80, 0x01, 0xfe][rng.random_range(0..6)];
            }
            2 if len > 0 => {
                // A 32-bit little- or big-endian field set to an extreme.
                let i = rng.random_range(0..len);
                let x: u32 =
                    [0, 1, u32::MAX, 0x7fff_ffff, 0x8000_0000, 0xffff][rng.random_range(0..6)];
                for (j, b) in x.to_le_bytes().iter().enumerate() {
                    if let Some(slot) = v.get_mut(i + j) {
                        *slot = *b;
                    }
                }
            }
            3 => {
                let i = rng.random_range(0..=len);
                let n = rng.random_range(1..16);
                let bytes: Vec<u8> = (0..n).map(|_| rng.random()).collect();
                v.splice(i..i, bytes);
            }
            4 if len > 1 => {
                let i = rng.random_range(0..len);
                let n = rng.random_range(1..=(len - i).min(64));
                v.drain(i..i + n);
            }
            5 if len > 0 => v.truncate(rng.random_range(0..len)),
            6 if len > 0 => {
                // Duplicate a chunk (repeated markers, chunks, fields).
                let i = rng.random_range(0..len);
                let n = rng.random_range(1..=(len - i).min(64));
                let chunk = v[i..i + n].to_vec();
                let at = rng.random_range(0..=len);
                v.splice(at..at, chunk);
            }
            _ if !others.is_empty() => {
                let o = &others[rng.random_range(0..others.len())];
                if !o.is_empty() && len > 0 {
                    let a = rng.random_range(0..len);
                    let b = rng.random_range(0..o.len());
                    v.truncate(a);
                    v.extend_from_slice(&o[b..]);
                }
            }
            _ => {}
        }
    }
    v
}

/// Runs `target` on `n` mutants of `seeds` (and the seeds themselves); returns the outcome
/// counts. Panics at the end, naming the saved inputs, if any run panicked.
fn fuzz(
    name: &str,
    seeds: &[Vec<u8>],
    n: usize,
    target: impl Fn(&[u8]) -> &'static str,
) -> BTreeMap<&'static str, usize> {
    let mut rng = StdRng::seed_from_u64(0x5EED ^ name.len() as u64);
    let mut outcomes = BTreeMap::new();
    let mut findings = Vec::new();
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join("../fuzz-findings");
    let start = Instant::now();
    for i in 0..n + seeds.len() {
        let input = if i < seeds.len() {
            seeds[i].clone()
        } else {
            let seed = &seeds[rng.random_range(0..seeds.len())];
            mutate(&mut rng, seed, seeds)
        };
        match catch_unwind(AssertUnwindSafe(|| target(&input))) {
            Ok(outcome) => *outcomes.entry(outcome).or_default() += 1,
            Err(_) => {
                let _ = std::fs::create_dir_all(&dir);
                let path = dir.join(format!("{name}-{i}.bin"));
                let _ = std::fs::write(&path, &input);
                findings.push(path);
            }
        }
    }
    eprintln!(
        "fuzz {name}: {} executions in {:.1} s, outcomes {outcomes:?}",
        n + seeds.len(),
        start.elapsed().as_secs_f64()
    );
    assert!(findings.is_empty(), "{name}: panics on {findings:?}");
    outcomes
}

/// Small renders of the synthetic room, encoded several ways.
fn image_seeds() -> Vec<Vec<u8>> {
    let scene = Scene::new(5);
    let pose = trajectory(5, 0, 4).unwrap()[1];
    let k = Intrinsics {
        fx: 40.0,
        fy: 40.0,
        cx: 24.0,
        cy: 18.0,
    };
    let img = scene.render(&pose, &k, 48, 36);
    let mut png = Vec::new();
    image::codecs::png::PngEncoder::new(&mut png)
        .write_image(img.as_raw(), 48, 36, image::ExtendedColorType::Rgb8)
        .unwrap();
    let mut jpeg = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut jpeg, 80)
        .write_image(img.as_raw(), 48, 36, image::ExtendedColorType::Rgb8)
        .unwrap();
    let grey = image::DynamicImage::ImageRgb8(img).to_luma8();
    let mut png_grey = Vec::new();
    image::codecs::png::PngEncoder::new(&mut png_grey)
        .write_image(grey.as_raw(), 48, 36, image::ExtendedColorType::L8)
        .unwrap();
    vec![png, jpeg, png_grey]
}

fn limits() -> DecodeLimits {
    DecodeLimits {
        max_pixels: 1 << 20,
    }
}

#[test]
fn fuzz_image_decode_and_preprocess() {
    let pre = BackboneKind::EfficientNetLite0.preprocess();
    fuzz(
        "image",
        &image_seeds(),
        execs(3000),
        |bytes| match posegnn::image::decode(bytes, limits()) {
            Ok(img) => {
                let mut out = Vec::new();
                match pre.to_chw(&img, &mut out) {
                    Ok(()) => "decoded",
                    Err(_) => "preprocess error",
                }
            }
            Err(_) => "decode error",
        },
    );
}

#[test]
fn fuzz_localize_request_bytes() {
    let images = image_seeds();
    let seeds: Vec<Vec<u8>> = vec![
        proto::LocalizeRequest {
            map_id: "kitchen".into(),
            image: Some(proto::localize_request::Image::Encoded(images[0].clone())),
            k: 5,
            request_id: "r1".into(),
            capture_timestamp_ns: 123,
            return_neighbors: true,
            camera: Some(proto::CameraIntrinsics {
                fx: 525.0,
                fy: 525.0,
                cx: 320.0,
                cy: 240.0,
                k1: 0.0,
                k2: 0.0,
            }),
            skip_refinement: false,
        }
        .encode_to_vec(),
        proto::LocalizeRequest {
            image: Some(proto::localize_request::Image::Raw(proto::RawImage {
                width: 4,
                height: 3,
                rgb8: (0..36).collect(),
            })),
            ..Default::default()
        }
        .encode_to_vec(),
        proto::LocalizeRequest {
            image: Some(proto::localize_request::Image::Encoded(images[1].clone())),
            ..Default::default()
        }
        .encode_to_vec(),
    ];
    let pre = BackboneKind::EfficientNetLite0.preprocess();
    fuzz("request", &seeds, execs(3000), |bytes| {
        let Ok(req) = proto::LocalizeRequest::decode(bytes) else {
            return "not a LocalizeRequest";
        };
        let Some(image) = req.image else {
            return "no image";
        };
        match posegnn::service::grpc::model_input(image, limits(), pre, false) {
            Ok((_, size, _)) => match req.camera {
                Some(c) => match posegnn::service::grpc::camera_of(&c, size) {
                    Ok(_) => "model input and camera",
                    Err(_) => "camera refused",
                },
                None => "model input",
            },
            Err(_) => "refused",
        }
    });
}

/// A two-frame 7-Scenes scene and a Cambridge list in `dir`, for the reader targets.
fn dataset_seeds(dir: &Path) -> (Vec<u8>, Vec<u8>, Vec<u8>) {
    let seq = dir.join("seq-01");
    std::fs::create_dir_all(&seq).unwrap();
    let pose = b"0.99 0.01 -0.02 0.5\n-0.01 0.99 0.03 -1.25\n0.02 -0.03 0.99 2\n0 0 0 1\n".to_vec();
    for i in 0..2 {
        std::fs::write(
            seq.join(format!("frame-{i:06}.color.png")),
            &image_seeds()[0],
        )
        .unwrap();
        std::fs::write(seq.join(format!("frame-{i:06}.pose.txt")), &pose).unwrap();
    }
    let split = b"sequence1\n".to_vec();
    let cambridge = b"Visual Landmark Dataset V1\nImageFile, Camera Position [X Y Z W P Q R]\n\n\
seq-01/frame-000000.color.png 1.0 2.0 3.0 0.7 0.1 -0.7 0.1\n\
seq-01/frame-000001.color.png 1.5 2.5 3.5 0.5 0.5 0.5 0.5\n"
        .to_vec();
    (pose, split, cambridge)
}

#[test]
fn fuzz_dataset_readers() {
    let dir = common::scratch("fuzz-dataset");
    let (pose, split, cambridge) = dataset_seeds(&dir);
    let pose_path = dir.join("seq-01/frame-000001.pose.txt");
    fuzz("pose", std::slice::from_ref(&pose), execs(2000), |bytes| {
        std::fs::write(&pose_path, bytes).unwrap();
        match posegnn::dataset::seven_scenes::read_pose(&pose_path) {
            Ok(p) if p.position.iter().all(|v| v.is_finite()) => "pose",
            Ok(_) => "non-finite pose",
            Err(_) => "refused",
        }
    });
    std::fs::write(&pose_path, &pose).unwrap();
    let stems = b"seq-01/frame-000000\nseq-01/frame-000001\r\n".to_vec();
    let seeds = vec![split.clone(), stems];
    fuzz("split", &seeds, execs(2000), |bytes| {
        std::fs::write(dir.join("TrainSplit.txt"), bytes).unwrap();
        std::fs::write(dir.join("TestSplit.txt"), bytes).unwrap();
        match posegnn::dataset::seven_scenes::load(&dir, &SplitFiles::default()) {
            Ok(_) => "split",
            Err(_) => "refused",
        }
    });
    for f in ["TrainSplit.txt", "TestSplit.txt"] {
        let _ = std::fs::remove_file(dir.join(f));
    }
    let list = dir.join("dataset_train.txt");
    fuzz("cambridge", &[cambridge], execs(2000), |bytes| {
        std::fs::write(&list, bytes).unwrap();
        match posegnn::dataset::cambridge::read_list(&dir, &list) {
            Ok(_) => "list",
            Err(_) => "refused",
        }
    });
}

/// A tiny map (12 images of 8 features, layers of 8) saved to `dir`.
fn tiny_map(dir: &Path) {
    let mut rng = StdRng::seed_from_u64(3);
    let n = 12;
    let frames: Vec<Frame> = (0..n)
        .map(|i| Frame {
            id: format!("seq-01/frame-{i:06}"),
            image: PathBuf::new(),
            depth: None,
            pose: Pose::new([i as f64 * 0.1, 0.0, 1.0], [1.0, 0.0, 0.0, 0.0]).unwrap(),
            sequence: "seq-01".into(),
            index: i,
        })
        .collect();
    let features: Vec<f32> = (0..n * 8).map(|_| rng.random_range(-1.0..1.0)).collect();
    let opts = MapOptions {
        family: posegnn::train::Family::NodePose,
        dataset: "fuzz".into(),
        split: SplitFiles::default(),
        backbone: BackboneKind::EfficientNetLite0,
        weights: PathBuf::new(),
        k: 3,
        exclude_adjacent: 0,
        train: TrainConfig {
            hidden: vec![8, 8, 8],
            epochs: 2,
            ..TrainConfig::default()
        },
        validation_fraction: 0.0,
        cache_dir: None,
        batch_size: 1,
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
            dim: 8,
            weights_sha256: "ab".repeat(32),
            preprocess: BackboneKind::EfficientNetLite0.preprocess(),
        },
    )
    .unwrap();
    built.map.save(dir).unwrap();
}

/// Loads the map in `dir` and, if it loads, localizes a query: a map that loads must not
/// panic when used.
fn load_and_query(dir: &Path) -> &'static str {
    match Map::load(dir, None) {
        Ok(map) => {
            let dim = map.index().dim();
            let q: Vec<f32> = (0..dim).map(|i| (i as f32 * 0.37).sin()).collect();
            match common::localize_all(&map, &q, None, None) {
                Ok(_) => "loaded and localized",
                Err(_) => "loaded, query refused",
            }
        }
        Err(_) => "refused",
    }
}

#[test]
fn fuzz_map_loading() {
    let dir = common::scratch("fuzz-map").join("map");
    tiny_map(&dir);
    let manifest_path = dir.join("manifest.json");
    let tensors_path = dir.join("map.safetensors");
    let manifest = std::fs::read(&manifest_path).unwrap();
    let tensors = std::fs::read(&tensors_path).unwrap();
    assert_eq!(load_and_query(&dir), "loaded and localized");

    // The manifest, with the tensor file intact.
    fuzz(
        "manifest",
        std::slice::from_ref(&manifest),
        execs(1500),
        |bytes| {
            std::fs::write(&manifest_path, bytes).unwrap();
            load_and_query(&dir)
        },
    );
    // The tensor file, under a manifest without the checksum (else every mutant stops there).
    let mut json: serde_json::Value = serde_json::from_slice(&manifest).unwrap();
    json.as_object_mut().unwrap().remove("tensors_sha256");
    std::fs::write(&manifest_path, serde_json::to_vec(&json).unwrap()).unwrap();
    fuzz("tensors", &[tensors], execs(1500), |bytes| {
        std::fs::write(&tensors_path, bytes).unwrap();
        load_and_query(&dir)
    });
}
