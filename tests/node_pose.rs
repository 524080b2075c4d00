//! The node-pose model and the map: the cached query path against the explicit test graph,
//! save / load, reproducibility, and an end-to-end train + eval through the binaries.

mod common;

use std::path::PathBuf;
use std::process::Command;

use posegnn::backbone::BackboneKind;
use posegnn::graph::{Exclusion, training_graph};
use posegnn::index::ExactIndex;
use posegnn::map::TrainConfig;
use posegnn::map::{FORMAT_VERSION, Manifest, Map, MapError, TrainingSummary};
use posegnn::model::{Aggregation, HIDDEN, LayerKind};
use posegnn::pose::Pose;
use posegnn::train::{TrainGraph, parameters, train, train_ensemble};
use rand::{Rng, SeedableRng, rngs::StdRng};

const DIM: usize = 24;
const K: usize = 5;

/// A synthetic scene: camera positions along a curve, features a smooth function of the pose
/// plus noise, so neighbours in feature space are neighbours in space.
fn synthetic(n: usize, seed: u64) -> (Vec<f32>, Vec<Pose>, Vec<posegnn::dataset::Frame>) {
    let mut rng = StdRng::seed_from_u64(seed);
    let mut features = Vec::with_capacity(n * DIM);
    let mut poses = Vec::with_capacity(n);
    let mut frames = Vec::with_capacity(n);
    for i in 0..n {
        let t = i as f64 / n as f64 * 6.0;
        let pose = Pose::new([t.cos(), 0.3 * t, t.sin()], [1.0, 0.1 * t, 0.2, -0.1 * t]).unwrap();
        for d in 0..DIM {
            let v = (t * (d as f64 + 1.0) * 0.3).sin() + rng.random_range(-0.05..0.05);
            features.push(v as f32);
        }
        frames.push(posegnn::dataset::Frame {
            id: format!("seq-01/frame-{i:06}"),
            image: PathBuf::new(),
            depth: None,
            pose,
            sequence: "seq-01".into(),
            index: i,
        });
        poses.push(pose);
    }
    (features, poses, frames)
}

fn config(kind: LayerKind, epochs: usize) -> TrainConfig {
    TrainConfig {
        kind,
        aggregation: Aggregation::Mean,
        hidden: HIDDEN.to_vec(),
        alpha: 10.0,
        epochs,
        lr: 1e-3,
        weight_decay: 1e-4,
        dropout: 0.1,
        seed: 3,
        standardize: true,
        ensemble: 1,
        ..TrainConfig::default()
    }
}

/// The training graph of a synthetic scene, in tensors.
fn train_graph(
    features: &[f32],
    poses: &[Pose],
    frames: &[posegnn::dataset::Frame],
    exclusion: Exclusion,
) -> (posegnn::graph::Neighborhoods, TrainGraph) {
    let index = ExactIndex::new(features.to_vec(), DIM).unwrap();
    let graph = training_graph(&index, frames, K, exclusion).unwrap();
    let tg = TrainGraph::new(features, DIM, &graph.indices, K, poses).unwrap();
    (graph, tg)
}

/// The GNN's poses for row-major query features.
fn poses_of(map: &Map, queries: &[f32]) -> Vec<Pose> {
    common::localize_all(map, queries, None, None)
        .unwrap()
        .into_iter()
        .map(|l| l.pose)
        .collect()
}

/// A map of a 3-network ensemble, so every path below also covers the averaging.
fn synthetic_map(kind: LayerKind) -> (Map, Vec<f32>) {
    let (features, poses, frames) = synthetic(60, 1);
    let (graph, tg) = train_graph(&features, &poses, &frames, Exclusion { adjacent: 2 });
    let cfg = |kind| TrainConfig {
        ensemble: 3,
        ..config(kind, 40)
    };
    let gnn = train_ensemble(&cfg(kind), &tg, None).unwrap();
    let mlp = train_ensemble(&cfg(LayerKind::Mlp), &tg, None).unwrap();
    let manifest = Manifest {
        format_version: FORMAT_VERSION,
        library_version: "test".into(),
        model: "node-pose".into(),
        backbone: BackboneKind::EfficientNetLite0,
        weights_sha256: "ab".repeat(32),
        preprocess: BackboneKind::EfficientNetLite0.preprocess(),
        k: K,
        exclude_adjacent: 2,
        input_dim: DIM,
        train: cfg(kind),
        training: TrainingSummary {
            dataset: "synthetic".into(),
            n_images: 60,
            position_min: [-1.0; 3],
            position_max: [1.0; 3],
            seconds: gnn[0].seconds,
            final_loss: gnn[0].final_loss,
            mlp_final_loss: mlp[0].final_loss,
            median_nn_feature_distance: 0.1,
            low_confidence_distance: 0.3,
        },
        validation: None,
        graph_pose: None,
        tensors_sha256: None,
        geometry: None,
        tensors_file: None,
        previous_tensors_files: Vec::new(),
        hnsw: None,
        history: Vec::new(),
    };
    let ids = frames.iter().map(|f| f.id.clone()).collect();
    let map = Map::new(
        manifest,
        parameters(&gnn).unwrap(),
        parameters(&mlp).unwrap(),
        features,
        poses,
        ids,
        &graph,
    )
    .unwrap();
    let (queries, _, _) = synthetic(13, 99);
    (map, queries)
}

fn assert_same_poses(a: &[Pose], b: &[Pose], tol: f64) {
    assert_eq!(a.len(), b.len());
    for (x, y) in a.iter().zip(b) {
        for (u, v) in x.position.iter().zip(&y.position) {
            assert!((u - v).abs() <= tol, "{x:?} vs {y:?}");
        }
        for (u, v) in x.rotation.iter().zip(&y.rotation) {
            assert!((u - v).abs() <= tol, "{x:?} vs {y:?}");
        }
    }
}

#[test]
fn cached_query_path_equals_the_explicit_test_graph() {
    for kind in [LayerKind::Wl, LayerKind::Gcn] {
        let (map, queries) = synthetic_map(kind);
        let fast: Vec<Pose> = poses_of(&map, &queries);
        let explicit = map.localize_explicit(&queries).unwrap();
        assert_same_poses(&fast, &explicit, 1e-5);
        // One query at a time gives the same answer as a batch: queries never see each other.
        let dim = map.index().dim();
        let single = common::localize_all(&map, &queries[..dim], None, None).unwrap();
        assert_same_poses(&[single[0].pose], &fast[..1], 1e-6);
        println!("{kind}: {} queries agree", fast.len());
    }
}

#[test]
fn the_ensemble_answer_is_the_members_mean_and_spread() {
    let (map, queries) = synthetic_map(LayerKind::Wl);
    let ensemble = common::localize_all(&map, &queries, None, None).unwrap();
    // The same three networks, each alone in a map of its own.
    let (features, poses, frames) = synthetic(60, 1);
    let (graph, tg) = train_graph(&features, &poses, &frames, Exclusion { adjacent: 2 });
    let mut single = map.manifest.clone();
    single.train.ensemble = 1;
    let mlp = train(&config(LayerKind::Mlp, 1), &tg, None).unwrap();
    let alone: Vec<Vec<Pose>> = (0..3)
        .map(|i| {
            let cfg = TrainConfig {
                seed: 3 + i,
                ..config(LayerKind::Wl, 40)
            };
            let gnn = train(&cfg, &tg, None).unwrap();
            let one = Map::new(
                single.clone(),
                vec![gnn.parameters().unwrap()],
                vec![mlp.parameters().unwrap()],
                features.clone(),
                poses.clone(),
                frames.iter().map(|f| f.id.clone()).collect(),
                &graph,
            )
            .unwrap();
            let locs = common::localize_all(&one, &queries, None, None).unwrap();
            assert!(locs.iter().all(|l| l.spread_m == 0.0));
            locs.into_iter().map(|l| l.pose).collect()
        })
        .collect();
    for (b, e) in ensemble.iter().enumerate() {
        let mean: [f64; 3] =
            std::array::from_fn(|a| alone.iter().map(|m| m[b].position[a]).sum::<f64>() / 3.0);
        let spread = (alone
            .iter()
            .map(|m| {
                (0..3)
                    .map(|a| (m[b].position[a] - mean[a]).powi(2))
                    .sum::<f64>()
            })
            .sum::<f64>()
            / 3.0)
            .sqrt();
        for a in 0..3 {
            assert!(
                (e.pose.position[a] - mean[a]).abs() < 1e-5,
                "{e:?} vs {mean:?}"
            );
        }
        assert!(
            (e.spread_m - spread).abs() < 1e-5,
            "{} vs {spread}",
            e.spread_m
        );
        assert!(
            spread > 0.0,
            "differently seeded members should disagree a little"
        );
        // The mean rotation lies between the members': no further from each than they are
        // from one another.
        let worst = alone
            .iter()
            .map(|m| e.pose.rotation_error_deg(&m[b]))
            .fold(0.0, f64::max);
        let widest = alone
            .iter()
            .flat_map(|x| alone.iter().map(|y| x[b].rotation_error_deg(&y[b])))
            .fold(0.0, f64::max);
        assert!(worst <= widest + 1e-6, "{worst} > {widest}");
    }
}

#[test]
fn neighbours_are_sorted_and_k_is_checked() {
    let (map, queries) = synthetic_map(LayerKind::Wl);
    let loc = &common::localize_all(&map, &queries[..DIM], None, Some(7)).unwrap()[0];
    assert_eq!(loc.neighbors.len(), 7);
    assert!(
        loc.neighbors
            .windows(2)
            .all(|w| w[0].distance <= w[1].distance)
    );
    assert!(matches!(
        common::localize_all(&map, &queries[..DIM], None, Some(0)),
        Err(MapError::BadK { .. })
    ));
    assert!(matches!(
        common::localize_all(&map, &queries[..DIM], None, Some(61)),
        Err(MapError::BadK { .. })
    ));
    assert!(common::localize_all(&map, &queries[..DIM - 1], None, None).is_err());
}

#[test]
fn map_round_trips_through_disk_and_refuses_mismatches() {
    let (map, queries) = synthetic_map(LayerKind::Wl);
    let dir = common::scratch("map-round-trip").join("map");
    map.save(&dir).unwrap();
    // Saving again over an existing map replaces it: new tensors under their own name, then
    // the manifest.
    map.save(&dir).unwrap();
    let loaded = Map::load(&dir, Some(&"ab".repeat(32))).unwrap();
    // The saved manifest carries the tensor file's checksum; otherwise it is the same.
    let checksum = loaded.manifest.tensors_sha256.clone().unwrap();
    assert!(checksum.starts_with(loaded.version()) && checksum.len() == 64);
    let mut without = loaded.manifest.clone();
    without.tensors_sha256 = None;
    let tensors_file = without.tensors_file.take().unwrap();
    assert!(tensors_file.starts_with("map-") && tensors_file.ends_with(".safetensors"));
    // The first save's tensors are kept for replicas still reading that version.
    assert_eq!(
        std::mem::take(&mut without.previous_tensors_files),
        vec![posegnn::map::TENSORS_FILE.to_string()]
    );
    assert_eq!(without, map.manifest);
    assert_eq!(loaded.frame_ids(), map.frame_ids());
    let a: Vec<Pose> = poses_of(&map, &queries);
    let b: Vec<Pose> = poses_of(&loaded, &queries);
    assert_same_poses(&a, &b, 0.0);
    assert_same_poses(
        &map.mlp(&queries).unwrap(),
        &loaded.mlp(&queries).unwrap(),
        0.0,
    );

    let err = Map::load(&dir, Some("0123")).err().unwrap();
    assert!(matches!(err, MapError::WeightsMismatch { .. }), "{err}");

    // A damaged tensor file is refused with the file named: one flipped bit, or cut short.
    let tensors = dir.join(&tensors_file);
    let good = std::fs::read(&tensors).unwrap();
    let mut flipped = good.clone();
    flipped[good.len() / 2] ^= 0x10;
    for damaged in [flipped, good[..good.len() - 100].to_vec()] {
        std::fs::write(&tensors, &damaged).unwrap();
        let err = Map::load(&dir, None).err().unwrap();
        assert!(matches!(err, MapError::Corrupt { .. }), "{err}");
        assert!(err.to_string().contains(&tensors_file), "{err}");
    }
    std::fs::write(&tensors, &good).unwrap();
    assert!(Map::load(&dir, None).is_ok());
    // A map written before the checksum existed still loads.
    let manifest = std::fs::read_to_string(dir.join("manifest.json")).unwrap();
    let mut json: serde_json::Value = serde_json::from_str(&manifest).unwrap();
    json.as_object_mut().unwrap().remove("tensors_sha256");
    std::fs::write(
        dir.join("manifest.json"),
        serde_json::to_string_pretty(&json).unwrap(),
    )
    .unwrap();
    assert!(
        Map::load(&dir, None)
            .unwrap()
            .manifest
            .tensors_sha256
            .is_none()
    );
    let manifest = std::fs::read_to_string(dir.join("manifest.json")).unwrap();
    std::fs::write(
        dir.join("manifest.json"),
        manifest.replace(
            &format!("\"format_version\": {FORMAT_VERSION}"),
            "\"format_version\": 99",
        ),
    )
    .unwrap();
    let err = Map::load(&dir, None).err().unwrap();
    assert!(matches!(err, MapError::Version { found: 99, .. }), "{err}");
    assert!(err.to_string().contains("manifest.json"), "{err}");
}

#[test]
fn training_is_reproducible_for_a_seed() {
    let (features, poses, frames) = synthetic(40, 5);
    let (_, tg) = train_graph(&features, &poses, &frames, Exclusion::default());
    let a = train(&config(LayerKind::Wl, 30), &tg, None).unwrap();
    let b = train(&config(LayerKind::Wl, 30), &tg, None).unwrap();
    assert_eq!(a.losses, b.losses);
    assert!(
        a.losses.last().unwrap() < a.losses.first().unwrap(),
        "{:?}",
        a.losses
    );
}

#[test]
fn train_and_eval_binaries_on_the_fixture() {
    let (Some(dataset), Some(weights), Some(xfeat)) = (
        common::file("data/fixtures/redkitchen-40"),
        common::file("weights/efficientnet_lite0.safetensors"),
        common::file("weights/xfeat.safetensors"),
    ) else {
        return;
    };
    let dir = common::scratch("e2e-fixture");
    let map = dir.join("map");
    let run = |bin: &str, args: &[&str]| {
        let out = Command::new(bin)
            .args(args)
            .env("POSEGNN_CACHE_DIR", dir.join("cache"))
            .output()
            .unwrap();
        let text = format!(
            "{}{}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        );
        assert!(out.status.success(), "{bin} failed:\n{text}");
        text
    };
    let d = dataset.to_str().unwrap();
    let w = weights.to_str().unwrap();
    let m = map.to_str().unwrap();
    let train_bin = env!("CARGO_BIN_EXE_posegnn-train");
    let out = run(
        train_bin,
        &[
            "--dataset",
            d,
            "--weights",
            w,
            "--out",
            m,
            "--k",
            "5",
            "--epochs",
            "150",
            "--ensemble",
            "2",
            "--xfeat-weights",
            xfeat.to_str().unwrap(),
            "--quiet",
        ],
    );
    println!("{out}");
    let json = dir.join("report.json");
    let plot = dir.join("report.png");
    let args = [
        "--map",
        m,
        "--dataset",
        d,
        "--weights",
        w,
        "--json",
        json.to_str().unwrap(),
        "--plot",
        plot.to_str().unwrap(),
        "--xfeat-weights",
        xfeat.to_str().unwrap(),
        "--quiet",
    ];
    let out = run(env!("CARGO_BIN_EXE_posegnn-eval"), &args);
    println!("{out}");
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    assert_eq!(report["n"], 10);
    for block in [
        &report,
        &report["baselines"]["nearest_neighbor"],
        &report["baselines"]["mlp"],
    ] {
        for key in [
            "median_translation_m",
            "median_rotation_deg",
            "mean_translation_m",
            "mean_rotation_deg",
        ] {
            let v = block[key].as_f64().unwrap();
            assert!(v.is_finite() && v >= 0.0, "{key} = {v}");
        }
    }
    // The map has geometry (the fixture has depth): the served answers are refined where the
    // evidence allows, reported beside the coarse GNN's.
    let refined = &report["refined"];
    assert!(refined.is_object(), "no refined block: {report}");
    let share = refined["share_refined"].as_f64().unwrap();
    assert!((0.0..=1.0).contains(&share), "{share}");
    let statuses: u64 = refined["statuses"]
        .as_object()
        .unwrap()
        .values()
        .map(|v| v.as_u64().unwrap())
        .sum();
    assert_eq!(statuses, 10, "{refined}");
    for key in ["median_translation_m", "within_5cm_5deg", "within_2cm_2deg"] {
        let v = refined["answer"][key].as_f64().unwrap();
        assert!(v.is_finite() && v >= 0.0, "{key} = {v}");
    }
    assert!(
        std::fs::metadata(&plot).unwrap().len() > 10_000,
        "the plot is empty"
    );
    let sha = posegnn::weights::sha256_file(&weights).unwrap();
    let loaded = Map::load(&map, Some(&sha)).unwrap();
    assert_eq!(loaded.len(), 30);
    let points = loaded.points().expect("a geometric map");
    assert_eq!(points.images(), 30);
    assert!(
        points.stats().points_per_image > 100.0,
        "{:?}",
        points.stats()
    );
    // The second run finds every feature in the cache.
    assert!(std::fs::read_dir(dir.join("cache")).unwrap().count() == 1);
}
