//! The graph-pose model in a map: it learns a pose that only the arrangement of an image's
//! cells carries, survives save / load bit for bit, refuses queries without cells, and is
//! reproducible for a seed.

mod common;

use std::path::PathBuf;

use posegnn::backbone::BackboneKind;
use posegnn::dataset::Frame;
use posegnn::dataset::seven_scenes::SplitFiles;
use posegnn::map::TrainConfig;
use posegnn::map::{Map, MapError};
use posegnn::model::Readout;
use posegnn::pose::Pose;
use posegnn::train::{Cells, Extracted, Family, MapOptions, build_map_from_features};
use rand::{Rng, SeedableRng, rngs::StdRng};

const DIM: usize = 6;
const CELLS: usize = 9;

/// Images along a path: each image's 9 cells are noisy copies of a few pose-dependent
/// patterns, the pooled feature is their mean.
fn scene(n: usize, seed: u64) -> (Vec<Frame>, Vec<f32>, Vec<f32>) {
    let mut rng = StdRng::seed_from_u64(seed);
    let mut frames = Vec::new();
    let mut pooled = Vec::new();
    let mut cells = Vec::new();
    for i in 0..n {
        let t = i as f64 / n as f64 * 4.0;
        let pose = Pose::new([t.cos(), 0.2 * t, t.sin()], [1.0, 0.1 * t, 0.0, 0.05]).unwrap();
        let mut mean = [0f32; DIM];
        for c in 0..CELLS {
            for (d, m) in mean.iter_mut().enumerate() {
                let v = ((t + c as f64 * 0.7) * (d as f64 + 1.0) * 0.5).sin()
                    + rng.random_range(-0.05..0.05);
                cells.push(v as f32);
                *m += v as f32 / CELLS as f32;
            }
        }
        pooled.extend_from_slice(&mean);
        frames.push(Frame {
            id: format!("seq-01/frame-{i:06}"),
            image: PathBuf::new(),
            depth: None,
            pose,
            sequence: "seq-01".into(),
            index: i,
        });
    }
    (frames, pooled, cells)
}

fn build(seed: u64, epochs: usize) -> (Map, Vec<f32>, Vec<f32>, Vec<Pose>) {
    let (frames, pooled, cells) = scene(100, 1);
    let (train, test) = (80, 20);
    let opts = MapOptions {
        family: Family::GraphPose {
            k: 3,
            readout: Readout::Mean,
        },
        dataset: "synthetic".into(),
        split: SplitFiles::default(),
        backbone: BackboneKind::EfficientNetLite0,
        weights: PathBuf::new(),
        k: 4,
        exclude_adjacent: 0,
        train: TrainConfig {
            hidden: vec![32, 16, 16],
            epochs,
            graph_batch: 16,
            alpha: 1.0,
            seed,
            ..TrainConfig::default()
        },
        validation_fraction: 0.0,
        cache_dir: None,
        batch_size: 1,
        progress: false,
        geometry: None,
    };
    // Every fourth image is held out, so the test images lie between training images.
    let (mut tf, mut tp, mut tc) = (Vec::new(), Vec::new(), Vec::new());
    let (mut qf, mut qp, mut qc) = (Vec::new(), Vec::new(), Vec::new());
    for (i, f) in frames.iter().enumerate() {
        let (frames, p, c) = if i % 5 == 2 {
            (&mut qf, &mut qp, &mut qc)
        } else {
            (&mut tf, &mut tp, &mut tc)
        };
        frames.push(f.clone());
        p.extend_from_slice(&pooled[i * DIM..(i + 1) * DIM]);
        c.extend_from_slice(&cells[i * CELLS * DIM..(i + 1) * CELLS * DIM]);
    }
    assert_eq!((tf.len(), qf.len()), (train, test));
    let built = build_map_from_features(
        &opts,
        Extracted {
            train_frames: &tf,
            train_features: &tp,
            val_frames: &[],
            val_features: &[],
            cells: Some(Cells {
                train: &tc,
                val: &[],
                per_image: CELLS,
            }),
            dim: DIM,
            weights_sha256: "cd".repeat(32),
            preprocess: BackboneKind::EfficientNetLite0.preprocess(),
        },
    )
    .unwrap();
    let truth = qf.iter().map(|f| f.pose).collect();
    (built.map, qp, qc, truth)
}

fn poses(map: &Map, pooled: &[f32], cells: &[f32]) -> Vec<Pose> {
    common::localize_all(map, pooled, Some(cells), None)
        .unwrap()
        .into_iter()
        .map(|l| l.pose)
        .collect()
}

#[test]
fn graph_pose_learns_poses_between_its_training_images() {
    let (map, pooled, cells, truth) = build(0, 150);
    assert_eq!(map.manifest.model, "graph-pose");
    let spec = map.manifest.graph_pose.unwrap();
    assert_eq!((spec.cells, spec.k), (CELLS, 3));
    let m = posegnn::metrics::Metrics::new(&poses(&map, &pooled, &cells), &truth);
    // Against the answer that knows nothing of the image: the training images' mean position.
    let train = map.poses();
    let centre: [f64; 3] = std::array::from_fn(|a| {
        train.iter().map(|p| p.position[a]).sum::<f64>() / train.len() as f64
    });
    let constant = vec![Pose::new(centre, [1.0, 0.0, 0.0, 0.0]).unwrap(); truth.len()];
    let blind = posegnn::metrics::Metrics::new(&constant, &truth);
    eprintln!("graph-pose {m:?}\nmean position {blind:?}");
    assert!(
        m.median_translation_m < 0.4 * blind.median_translation_m,
        "{m:?} vs {blind:?}"
    );
    let t = &map.manifest.training;
    assert!(t.final_loss < 0.5, "final loss {}", t.final_loss);
}

#[test]
fn a_graph_pose_map_round_trips_and_refuses_queries_without_cells() {
    let (map, pooled, cells, _) = build(0, 20);
    let dir = common::scratch("graph-pose-map");
    map.save(&dir).unwrap();
    let loaded = Map::load(&dir, None).unwrap();
    assert_eq!(loaded.manifest.graph_pose, map.manifest.graph_pose);
    assert_eq!(
        poses(&loaded, &pooled, &cells),
        poses(&map, &pooled, &cells)
    );
    assert!(matches!(
        common::localize_all(&loaded, &pooled, None, None),
        Err(MapError::NeedsCells {
            cells: CELLS,
            dim: DIM
        })
    ));
    assert!(matches!(
        common::localize_all(&loaded, &pooled, Some(&cells[1..]), None),
        Err(MapError::NeedsCells { .. })
    ));
    // Its nearest training images still come with the answer (the confidence needs them).
    let one = common::localize_all(
        &loaded,
        &pooled[..DIM],
        Some(&cells[..CELLS * DIM]),
        Some(2),
    )
    .unwrap();
    assert_eq!(one[0].neighbors.len(), 2);
}

#[test]
fn graph_pose_training_is_reproducible_for_a_seed() {
    let (a, pooled, cells, _) = build(5, 5);
    let (b, ..) = build(5, 5);
    let (c, ..) = build(6, 5);
    assert_eq!(poses(&a, &pooled, &cells), poses(&b, &pooled, &cells));
    assert_ne!(poses(&a, &pooled, &cells), poses(&c, &pooled, &cells));
}
