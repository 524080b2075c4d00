//! Maps that grow: images added one by one give the map a build over the union gives (same
//! neighbours, messages, answers, with the same frozen networks); removing them gives the
//! original back; a batch with a bad item changes nothing; the update survives save and load.

mod common;

use std::path::PathBuf;

use posegnn::backbone::BackboneKind;
use posegnn::dataset::Frame;
use posegnn::dataset::depth::DepthImage;
use posegnn::graph::{Exclusion, training_graph};
use posegnn::index::ExactIndex;
use posegnn::local::LocalFeatures;
use posegnn::map::points::{DescriptorPrecision, MapPoints, PointSource, PointStats};
use posegnn::map::update::UpdateError;
use posegnn::map::{
    FORMAT_VERSION, GeometrySpec, Manifest, Map, NewImage, RefineSettings, Residency, TrainConfig,
    TrainingSummary,
};
use posegnn::model::{Aggregation, HIDDEN, LayerKind};
use posegnn::pose::Pose;
use posegnn::train::{TrainGraph, parameters, train_ensemble};
use rand::{Rng, SeedableRng, rngs::StdRng};

const DIM: usize = 24;
const K: usize = 5;
const EXCLUDE: usize = 2;

fn frames(n: usize, seed: u64) -> (Vec<f32>, Vec<Frame>) {
    let mut rng = StdRng::seed_from_u64(seed);
    let mut features = Vec::with_capacity(n * DIM);
    let mut frames = Vec::with_capacity(n);
    for i in 0..n {
        let t = i as f64 / n as f64 * 6.0;
        let pose = Pose::new([t.cos(), 0.3 * t, t.sin()], [1.0, 0.1 * t, 0.2, -0.1 * t]).unwrap();
        for d in 0..DIM {
            let v = (t * (d as f64 + 1.0) * 0.3).sin() + rng.random_range(-0.05..0.05);
            features.push(v as f32);
        }
        // Two interleaved sequences, so the temporal exclusion matters.
        let seq = i % 2;
        frames.push(Frame {
            id: format!("seq-{:02}/frame-{:06}", seq + 1, i / 2),
            image: PathBuf::new(),
            depth: None,
            pose,
            sequence: format!("seq-{:02}", seq + 1),
            index: i / 2,
        });
    }
    (features, frames)
}

fn graph(features: &[f32], frames: &[Frame]) -> Vec<u32> {
    let index = ExactIndex::new(features.to_vec(), DIM).unwrap();
    training_graph(&index, frames, K, Exclusion { adjacent: EXCLUDE })
        .unwrap()
        .indices
}

/// A node-pose map trained on `features` / `frames` (standardised inputs, an ensemble of 2).
fn trained(features: &[f32], frames: &[Frame]) -> Map {
    let poses: Vec<Pose> = frames.iter().map(|f| f.pose).collect();
    let neighbors = graph(features, frames);
    let config = |kind| TrainConfig {
        kind,
        aggregation: Aggregation::Mean,
        hidden: HIDDEN.to_vec(),
        epochs: 30,
        standardize: true,
        ensemble: 2,
        seed: 5,
        ..TrainConfig::default()
    };
    let model_features = config(LayerKind::Wl).model_input(features, features, DIM);
    let tg = TrainGraph::new(&model_features, DIM, &neighbors, K, &poses).unwrap();
    let gnn = train_ensemble(&config(LayerKind::Wl), &tg, None).unwrap();
    let mlp = train_ensemble(&config(LayerKind::Mlp), &tg, None).unwrap();
    let manifest = Manifest {
        format_version: FORMAT_VERSION,
        library_version: "test".into(),
        model: "node-pose".into(),
        backbone: BackboneKind::EfficientNetLite0,
        weights_sha256: "ab".repeat(32),
        preprocess: BackboneKind::EfficientNetLite0.preprocess(),
        k: K,
        exclude_adjacent: EXCLUDE,
        input_dim: DIM,
        train: config(LayerKind::Wl),
        training: TrainingSummary {
            dataset: "synthetic".into(),
            n_images: frames.len(),
            position_min: [-1.0; 3],
            position_max: [1.0; 3],
            seconds: 0.0,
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
    let graph = posegnn::graph::Neighborhoods {
        k: K,
        indices: neighbors,
    };
    Map::new(
        manifest,
        parameters(&gnn).unwrap(),
        parameters(&mlp).unwrap(),
        features.to_vec(),
        poses,
        ids,
        &graph,
    )
    .unwrap()
}

fn new_image(features: &[f32], frame: &Frame) -> NewImage {
    NewImage {
        id: frame.id.clone(),
        pose: frame.pose,
        features: features.to_vec(),
        local: None,
        depth: None,
    }
}

fn answers(map: &Map, queries: &[f32]) -> Vec<Pose> {
    common::localize_all(map, queries, None, None)
        .unwrap()
        .into_iter()
        .map(|l| l.pose)
        .collect()
}

fn assert_same_answers(a: &[Pose], b: &[Pose], tol: f64, what: &str) {
    for (x, y) in a.iter().zip(b) {
        assert!(
            x.translation_error(y) < tol && x.rotation_error_deg(y) < tol * 100.0,
            "{what}: {x:?} vs {y:?}"
        );
    }
}

fn assert_same_messages(a: &Map, b: &Map, tol: f32) {
    let (ma, mb) = (a.cached_messages().unwrap(), b.cached_messages().unwrap());
    assert_eq!(ma.len(), mb.len());
    for (la, lb) in ma.iter().zip(&mb) {
        for (x, y) in la.iter().zip(lb) {
            assert_eq!(x.len(), y.len());
            let worst = x
                .iter()
                .zip(y)
                .map(|(p, q)| (p - q).abs())
                .fold(0f32, f32::max);
            assert!(worst <= tol, "messages differ by {worst}");
        }
    }
}

#[test]
fn images_added_one_by_one_give_the_map_of_the_union() {
    let (features, frames) = frames(60, 1);
    let n0 = 44;
    let base = trained(&features[..n0 * DIM], &frames[..n0]);
    let (queries, _) = self::frames(8, 9);

    let mut grown: Option<Map> = None;
    for i in n0..60 {
        let from = grown.as_ref().unwrap_or(&base);
        let (next, report) = from
            .add_images(
                vec![new_image(&features[i * DIM..(i + 1) * DIM], &frames[i])],
                "test",
            )
            .unwrap();
        assert_eq!((report.added, report.images), (1, i + 1));
        grown = Some(next);
    }
    let map = grown.unwrap();
    assert_eq!(map.len(), 60);
    assert_eq!(map.manifest.history.len(), 60 - n0);

    // The reference: the same frozen networks over the union, its graph searched from scratch
    // by the training code, every message computed anew.
    let poses: Vec<Pose> = frames.iter().map(|f| f.pose).collect();
    let ids: Vec<String> = frames.iter().map(|f| f.id.clone()).collect();
    let union = base
        .with_training_set(
            features.clone(),
            poses,
            ids,
            graph(&features, &frames),
            None,
        )
        .unwrap();
    assert_eq!(map.training_neighbors(), union.training_neighbors());
    assert_same_messages(&map, &union, 1e-5);
    assert_eq!(
        map.manifest.training.low_confidence_distance,
        union.manifest.training.low_confidence_distance
    );
    assert_same_answers(
        &answers(&map, &queries),
        &answers(&union, &queries),
        1e-6,
        "union",
    );
    // The networks did not change, and the answers did (the map knows more images).
    assert_ne!(answers(&map, &queries), answers(&base, &queries));

    // Removing what was added gives the original map back.
    let added: Vec<String> = frames[n0..].iter().map(|f| f.id.clone()).collect();
    let (back, report) = map.remove_images(&added, "test").unwrap();
    assert_eq!((report.removed, back.len()), (60 - n0, n0));
    assert_eq!(back.training_neighbors(), base.training_neighbors());
    assert_same_messages(&back, &base, 1e-5);
    assert_same_answers(
        &answers(&back, &queries),
        &answers(&base, &queries),
        1e-6,
        "removed",
    );

    // Saved and loaded: the frozen input statistics travel with the map (refitting them on
    // the grown set would change every answer).
    let dir = common::scratch("update-save");
    base.save(&dir.join("m")).unwrap();
    map.save(&dir.join("m")).unwrap();
    let loaded = Map::load(&dir.join("m"), None).unwrap();
    assert_eq!(loaded.len(), 60);
    assert_eq!(loaded.manifest.history.len(), 60 - n0);
    assert_same_answers(
        &answers(&loaded, &queries),
        &answers(&map, &queries),
        1e-9,
        "loaded",
    );
    // The tensor file the manifest names and the previous version's, which the manifest lists
    // as kept (a replica that read the previous manifest can still load it)...
    let files = |d: &std::path::Path| -> Vec<String> {
        let mut f: Vec<String> = std::fs::read_dir(d)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().to_string())
            .filter(|f| f.ends_with(".safetensors"))
            .collect();
        f.sort();
        f
    };
    let mut want = vec![loaded.manifest.tensors_file.clone().unwrap()];
    want.extend(loaded.manifest.previous_tensors_files.clone());
    want.sort();
    assert_eq!(
        loaded.manifest.previous_tensors_files,
        vec!["map.safetensors"]
    );
    assert_eq!(files(&dir.join("m")), want);
    // ...and keeping one version leaves the committed file alone.
    loaded.save_keeping(&dir.join("m"), 1).unwrap();
    let again = Map::load(&dir.join("m"), None).unwrap();
    assert!(again.manifest.previous_tensors_files.is_empty());
    assert_eq!(
        files(&dir.join("m")),
        vec![again.manifest.tensors_file.clone().unwrap()]
    );
}

#[test]
fn a_batch_with_one_bad_image_changes_nothing() {
    let (features, frames) = frames(40, 2);
    let base = trained(&features[..30 * DIM], &frames[..30]);
    let good = |i: usize| new_image(&features[i * DIM..(i + 1) * DIM], &frames[i]);
    let mut bad_dim = good(31);
    bad_dim.features.pop();
    let mut nan = good(32);
    nan.features[3] = f32::NAN;
    let mut dup = good(33);
    dup.id = frames[0].id.clone();
    let mut twice = good(34);
    twice.id = frames[30].id.clone();
    for (bad, what) in [
        (bad_dim, "features"),
        (nan, "finite"),
        (dup, "already"),
        (twice, "already"),
    ] {
        let Err(err) = base.add_images(vec![good(30), bad], "test") else {
            panic!("{what}: accepted");
        };
        assert!(
            matches!(&err, UpdateError::Invalid { reason, .. } if reason.contains(what)),
            "{what}: {err}"
        );
    }
    assert!(base.add_images(vec![], "test").is_err());
    let Err(err) = base.remove_images(&["seq-09/frame-000001".into()], "test") else {
        panic!("an unknown frame removed");
    };
    assert!(matches!(err, UpdateError::Invalid { .. }), "{err}");
    let all: Vec<String> = frames[..27].iter().map(|f| f.id.clone()).collect();
    let Err(err) = base.remove_images(&all, "test") else {
        panic!("all but K removed");
    };
    assert!(matches!(err, UpdateError::Unsupported(_)), "{err}");
    assert_eq!(base.len(), 30);
}

#[test]
fn added_images_bring_their_points_from_depth() {
    let (features, frames) = frames(30, 3);
    let mut base = trained(&features[..24 * DIM], &frames[..24]);
    let camera = posegnn::geometry::Camera::pinhole(64, 48, 50.0, 50.0, 31.5, 23.5);
    let spec = GeometrySpec {
        source: PointSource::Depth {
            model: posegnn::dataset::depth::DepthModel::Registered,
        },
        keypoints_per_image: 16,
        descriptors: DescriptorPrecision::I8,
        xfeat_sha256: "cd".repeat(32),
        camera,
        camera_to_pose: posegnn::geometry::Rigid::identity().to_matrix(),
        refine: RefineSettings::default(),
        stats: PointStats {
            images: 24,
            points: 0,
            points_per_image: 0.0,
            bytes_per_image: 0.0,
            descriptors: DescriptorPrecision::I8,
        },
    };
    base.set_points(
        MapPoints::empty(
            24,
            camera,
            posegnn::geometry::Rigid::identity(),
            DescriptorPrecision::I8,
        ),
        spec,
    )
    .unwrap();
    // Keypoints on a 2 m plane, half of them where the depth has a hole.
    let local = |seed: u64| {
        let mut rng = StdRng::seed_from_u64(seed);
        let keypoints: Vec<[f32; 2]> = (0..16)
            .map(|_| {
                [
                    rng.random_range(1.0..62.0f32).round(),
                    rng.random_range(1.0..46.0f32).round(),
                ]
            })
            .collect();
        let mut descriptors: Vec<f32> = (0..16 * 64).map(|_| rng.random_range(-1.0..1.0)).collect();
        for row in descriptors.chunks_exact_mut(64) {
            let n = row.iter().map(|v| v * v).sum::<f32>().sqrt();
            row.iter_mut().for_each(|v| *v /= n);
        }
        LocalFeatures {
            keypoints,
            scores: vec![1.0; 16],
            descriptors,
            image_size: (64, 48),
        }
    };
    let depth = DepthImage {
        width: 64,
        height: 48,
        metres: (0..64 * 48)
            .map(|i| if i % 64 < 32 { 2.0 } else { 0.0 })
            .collect(),
    };
    let image = |i: usize| NewImage {
        local: Some(local(i as u64)),
        depth: Some(depth.clone()),
        ..new_image(&features[i * DIM..(i + 1) * DIM], &frames[i])
    };
    // Keypoints without them are refused: the map has geometry.
    let mut bare = image(24);
    bare.local = None;
    assert!(base.add_images(vec![bare], "test").is_err());
    let mut wrong = image(24);
    wrong.depth = Some(DepthImage {
        width: 32,
        height: 24,
        metres: vec![1.0; 32 * 24],
    });
    assert!(base.add_images(vec![wrong], "test").is_err());

    let (map, report) = base
        .add_images((24..30).map(image).collect(), "test")
        .unwrap();
    let points = map.points().unwrap();
    assert_eq!(points.images(), 30);
    let mut scratch = Vec::new();
    let mut total = 0;
    for (i, frame) in frames.iter().enumerate().skip(24) {
        let img = points.image(i, &mut scratch);
        let want = local(i as u64)
            .keypoints
            .iter()
            .filter(|k| k[0] < 31.5)
            .count();
        assert_eq!(img.keypoints.len(), want, "image {i}");
        // Each point 2 m in front of the camera along its keypoint's ray.
        let pose = &frame.pose;
        for (k, p) in img.keypoints.iter().zip(img.points) {
            let cam = posegnn::geometry::Rigid::from_pose(pose);
            let c = cam.apply(&nalgebra::Vector3::new(
                p[0] as f64,
                p[1] as f64,
                p[2] as f64,
            ));
            assert!((c.z - 2.0).abs() < 1e-4, "{c:?}");
            let u = 50.0 * c.x / c.z + 31.5;
            assert!((u - k[0] as f64).abs() < 1e-3);
        }
        total += img.keypoints.len();
    }
    assert_eq!(report.points_added, total);
    assert_eq!(map.manifest.geometry.as_ref().unwrap().stats.points, total);
    // Removing an image takes its points with it.
    let (smaller, _) = map.remove_images(&[frames[25].id.clone()], "test").unwrap();
    let p = smaller.points().unwrap();
    assert_eq!(p.images(), 29);
    assert_eq!(
        p.len(),
        total - points.image(25, &mut scratch).keypoints.len()
    );

    // Saved, then loaded mapped (the default) and read into memory: the same geometry, only
    // the mapped one borrowing from the file; growing a mapped map copies its arrays out and
    // gives what growing the read-in one gives.
    let dir = common::scratch("update-mapped");
    map.save(&dir.join("m")).unwrap();
    let mapped = Map::load(&dir.join("m"), None).unwrap();
    let read_in = Map::load_with(&dir.join("m"), None, Residency::Memory).unwrap();
    let (pm, pr) = (mapped.points().unwrap(), read_in.points().unwrap());
    assert!(pm.is_mapped() && !pr.is_mapped());
    assert_eq!(pm, points);
    assert_eq!(pr, points);
    let grow = |m: &Map| {
        m.remove_images(&[frames[26].id.clone()], "test")
            .unwrap()
            .0
            .points()
            .unwrap()
            .clone()
    };
    assert_eq!(grow(&mapped), grow(&read_in));

    // A search graph saved with the map is loaded, not rebuilt, by a server asking for the
    // same parameters, and searches as the one built; other parameters rebuild it.
    let params = posegnn::index::HnswParams {
        ef_search: 20,
        ..Default::default()
    };
    let mut with_graph = map;
    assert!(!with_graph.use_hnsw(params));
    with_graph.save(&dir.join("g")).unwrap();
    let queries = &features[..6 * DIM];
    let mut loaded = Map::load(&dir.join("g"), None).unwrap();
    assert_eq!(loaded.manifest.hnsw, Some(params));
    assert!(loaded.use_hnsw(params));
    assert_eq!(loaded.search_kind(), "hnsw");
    assert_same_answers(
        &answers(&loaded, queries),
        &answers(&with_graph, queries),
        1e-12,
        "stored graph",
    );
    let mut other = Map::load(&dir.join("g"), None).unwrap();
    assert!(!other.use_hnsw(posegnn::index::HnswParams {
        ef_search: 21,
        ..params
    }));
    // A changed map drops the graph of the version it came from.
    let (changed, _) = loaded
        .remove_images(&[frames[3].id.clone()], "test")
        .unwrap();
    changed.save(&dir.join("g")).unwrap();
    assert_eq!(Map::load(&dir.join("g"), None).unwrap().manifest.hnsw, None);
}
