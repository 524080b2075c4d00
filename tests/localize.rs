//! The geometric stage in passes on real frames (redkitchen fixture, calibrated depth): later
//! passes only ever raise the support, a single pass is the first pass alone, every answer
//! carries a usable covariance, a first pass seeded with a far image still ends in an answer
//! with its evidence, and a training frame comes back at its own ground truth.

mod common;

use std::path::{Path, PathBuf};

use posegnn::backbone::BackboneKind;
use posegnn::dataset::features::extract_local;
use posegnn::dataset::seven_scenes::SplitFiles;
use posegnn::eval::{EvalQueries, evaluate};
use posegnn::local::{DetectOptions, Extractor};
use posegnn::map::{Query, QueryOptions, RefineSettings, TrainConfig};
use posegnn::pose::Pose;
use posegnn::train::{Family, GeometryOptions, MapOptions, build_map};

/// A symmetric matrix whose Cholesky factor exists: positive definite.
fn positive_definite(c: &posegnn::map::Covariance) -> bool {
    let m = nalgebra::Matrix6::from_fn(|i, j| c[i][j]);
    (0..6).all(|i| (0..6).all(|j| m[(i, j)] == m[(j, i)] && m[(i, j)].is_finite()))
        && m.cholesky().is_some()
}

/// The redkitchen fixture, its backbone's weights and XFeat's, where the shared files are.
fn fixture() -> Option<(PathBuf, PathBuf, PathBuf)> {
    match (
        common::file("data/fixtures/redkitchen-40"),
        common::file("weights/efficientnet_lite0.safetensors"),
        common::file("weights/xfeat.safetensors"),
    ) {
        (Some(dataset), Some(weights), Some(xfeat)) => Some((dataset, weights, xfeat)),
        _ => None,
    }
}

/// A node-pose map of the fixture (K = 5, trained `epochs`) with this geometry.
fn fixture_map(
    dataset: &Path,
    weights: &Path,
    epochs: usize,
    geometry: GeometryOptions,
) -> MapOptions {
    MapOptions {
        family: Family::NodePose,
        dataset: dataset.to_path_buf(),
        split: SplitFiles::default(),
        backbone: BackboneKind::EfficientNetLite0,
        weights: weights.to_path_buf(),
        k: 5,
        exclude_adjacent: 0,
        train: TrainConfig {
            epochs,
            ensemble: 1,
            ..TrainConfig::default()
        },
        validation_fraction: 0.0,
        cache_dir: None,
        batch_size: 8,
        progress: false,
        geometry: Some(geometry),
    }
}

/// Query `i` of a batch (`dim` features each, its local features), refinement on.
fn refined_query<'a>(
    features: &'a [f32],
    local: &'a [posegnn::local::LocalFeatures],
    dim: usize,
    i: usize,
) -> Query<'a> {
    Query {
        features: &features[i * dim..(i + 1) * dim],
        cells: None,
        local: Some(&local[i]),
        camera: None,
        options: QueryOptions::refined(),
    }
}

#[test]
fn passes_raise_the_support_and_every_answer_has_a_covariance() {
    let Some((dataset, weights, xfeat)) = fixture() else {
        return;
    };
    let built = build_map(&fixture_map(
        &dataset,
        &weights,
        60,
        GeometryOptions::new(xfeat.clone()),
    ))
    .unwrap();
    let map = built.map;
    let split = posegnn::dataset::load(&dataset, &SplitFiles::default()).unwrap();
    let net = posegnn::backbone::load(BackboneKind::EfficientNetLite0, &weights).unwrap();
    let features =
        posegnn::dataset::features::extract(net.as_ref(), &split.test, None, 8, false).unwrap();
    let extractor = Extractor::load(&xfeat, DetectOptions::default()).unwrap();
    let local = extract_local(&extractor, &split.test, 4, false).unwrap();
    let truth: Vec<Pose> = split.test.iter().map(|f| f.pose).collect();
    let settings = map.manifest.geometry.as_ref().unwrap().refine;
    assert!(settings.passes > 1, "the map's default runs later passes");

    let run = |s: RefineSettings| {
        let q = EvalQueries {
            local: Some(&local),
            settings: Some(s),
            ..EvalQueries::coarse(&features, None)
        };
        evaluate(&map, &q, &truth).unwrap()
    };
    let one = run(RefineSettings {
        passes: 1,
        min_inliers: 0,
        ..settings
    });
    let many = run(RefineSettings {
        min_inliers: 0,
        ..settings
    });
    // `posegnn-eval --per-query`: one row per answer, in order, with that answer's errors.
    let ids: Vec<&str> = split.test.iter().map(|f| f.id.as_str()).collect();
    let rows = posegnn::eval::query_rows(&ids, &many.answers, &truth);
    assert_eq!(rows.len(), truth.len());
    for ((row, a), t) in rows.iter().zip(&many.answers).zip(&truth) {
        assert_eq!(row.status, a.status.name());
        assert_eq!(row.served_m, a.pose.translation_error(t));
        assert_eq!(row.coarse_deg, a.coarse.pose.rotation_error_deg(t));
        let e = a.evidence.as_ref();
        assert_eq!(row.inliers, e.map(|e| e.inliers));
        assert_eq!(
            row.geometric_m,
            e.and_then(|e| e.pose).map(|p| p.translation_error(t))
        );
        // Every answer's covariance is positive definite (below), so each has a distance.
        assert!(row.mahalanobis2.is_some_and(|d| d >= 0.0 && d.is_finite()));
    }
    assert_eq!(rows[0].frame, split.test[0].id);
    let coarse = map.coarse_covariance();
    let mut grew = 0;
    for (a, b) in one.answers.iter().zip(&many.answers) {
        let (Some(e1), Some(en)) = (&a.evidence, &b.evidence) else {
            continue;
        };
        // One pass is the first pass alone; the same first pass starts the longer run.
        if e1.pose.is_some() {
            assert_eq!(e1.passes, 1);
            assert_eq!(e1.inliers, e1.first_inliers);
        }
        assert_eq!(en.first_inliers, e1.first_inliers);
        assert!(en.passes <= settings.passes);
        // A later pass is kept only when it raises the support.
        assert!(en.inliers >= e1.inliers, "{} < {}", en.inliers, e1.inliers);
        if en.passes > 1 {
            grew += 1;
            assert!(en.inliers > en.first_inliers);
        }
        if let Some(c) = &en.covariance {
            assert!(positive_definite(c), "{c:?}");
        }
        // The distance to the nearest view is the view index's, equal to a full search.
        if let Some(p) = &en.pose {
            let nearest = map
                .poses()
                .iter()
                .map(|v| posegnn::map::points::pose_distance(p, v))
                .fold(f64::INFINITY, f64::min);
            assert_eq!(en.view_distance_m, nearest);
        } else {
            assert!(en.view_distance_m.is_nan());
        }
    }
    assert!(
        grew * 2 >= split.test.len(),
        "{grew} of {} grew",
        split.test.len()
    );
    for a in &many.answers {
        assert!(positive_definite(&a.covariance), "{:?}", a.covariance);
        let served_unverified = settings
            .serve_unverified_min_inliers
            .zip(a.evidence.as_ref().filter(|e| e.pose.is_some()))
            .is_some_and(|(min, e)| e.inliers >= min);
        if a.status.is_refined() {
            // A verified pose is far more certain than the coarse one.
            assert!(a.covariance[0][0] < coarse[0][0] / 10.0);
        } else if !served_unverified {
            assert_eq!(a.covariance, coarse);
        }
    }

    // A first pass seeded with the training image farthest from the query: the stage still
    // answers, with its evidence, and never claims more than it found.
    let dim = map.index().dim();
    for (i, f) in split.test.iter().enumerate().take(3) {
        let far = (0..map.len())
            .max_by(|&a, &b| {
                map.poses()[a]
                    .translation_error(&f.pose)
                    .total_cmp(&map.poses()[b].translation_error(&f.pose))
            })
            .unwrap();
        let query = refined_query(&features, &local, dim, i);
        let a = map.localize_seeded(&query, Some(&[far])).unwrap();
        if let Some(ev) = &a.evidence {
            assert!(!ev.images.is_empty());
            assert!(ev.inliers <= ev.matches);
        }
        if a.status.is_refined() {
            assert!(a.evidence.as_ref().unwrap().inliers >= settings.min_inliers);
        }
    }

    // A training frame against the map that holds it: its colour keypoints meet the points its
    // own depth gave, so the answer is its ground truth (the depth camera's pose) within
    // rounding: the points are built and the answers given through the same colour-to-pose
    // transform. The colour camera sits 2.6 cm beside the depth camera in 7-Scenes, so an
    // answer that skipped it comes back 2.8 cm / 0.66 deg off (tried). (A wrong calibration
    // used alike in both places would not show here; validation chose the calibrated model.)
    // Measured: 2.7 mm / 0.08 deg on this fixture, 1 mm / 0.05 deg median on the 600-image
    // redkitchen map (20 frames).
    let own: Vec<usize> = (0..split.train.len()).step_by(7).collect();
    let frames: Vec<_> = own.iter().map(|&i| split.train[i].clone()).collect();
    let own_features =
        posegnn::dataset::features::extract(net.as_ref(), &frames, None, 8, false).unwrap();
    let own_local = extract_local(&extractor, &frames, 4, false).unwrap();
    for (k, (&i, f)) in own.iter().zip(&frames).enumerate() {
        assert_eq!(map.poses()[i], f.pose, "the map keeps the training order");
        let query = refined_query(&own_features, &own_local, dim, k);
        let a = map.localize_seeded(&query, Some(&[i])).unwrap();
        let (t, r) = (
            a.pose.translation_error(&f.pose),
            a.pose.rotation_error_deg(&f.pose),
        );
        assert!(a.status.is_refined(), "frame {i}: {:?}", a.status);
        assert!(
            t < 0.01 && r < 0.5,
            "frame {i}: {t} m, {r} deg from its own pose"
        );
        // Its own view is the nearest, or one nearer still.
        let ev = a.evidence.as_ref().unwrap();
        let own = posegnn::map::points::pose_distance(&a.pose, &f.pose);
        assert!(ev.view_distance_m <= own, "frame {i}: {ev:?}");
    }

    // The REFINED rule's bounds on the first pass and on the normal equations' position
    // sigma: each, set at the median of what the answers show, turns exactly the answers
    // beyond it coarse with its own reason, and changes nothing else.
    let open = RefineSettings {
        min_inliers: 0,
        min_first_inliers: 0,
        max_position_sigma_m: f64::MAX,
        max_pass_change_m: f64::MAX,
        max_pass_change_deg: f64::MAX,
        serve_unverified_min_inliers: None,
        verdict: None,
        ..settings
    };
    let all = run(open);
    let evidence: Vec<&posegnn::map::Evidence> = all
        .answers
        .iter()
        .filter_map(|a| a.evidence.as_ref().filter(|e| e.covariance.is_some()))
        .collect();
    assert!(evidence.len() * 2 >= split.test.len(), "{}", evidence.len());
    for a in &all.answers {
        if let Some(e) = a.evidence.as_ref().filter(|e| e.covariance.is_some()) {
            assert!(a.status.is_refined(), "{:?}", a.status);
            let sigma = e.position_sigma_m;
            assert!(sigma.is_finite() && sigma > 0.0, "{sigma}");
        }
    }
    // A verdict model decides after the bounds: a constant score (zero weights) below its
    // threshold turns every answer with evidence `unlikely`, one at it changes nothing.
    let constant = |threshold: f64| posegnn::map::verdict::Verdict {
        weights: [0.0; posegnn::map::verdict::FEATURES],
        mean: [0.0; posegnn::map::verdict::FEATURES],
        scale: [1.0; posegnn::map::verdict::FEATURES],
        threshold,
    };
    let none = run(RefineSettings {
        verdict: Some(constant(1.0)),
        ..open
    });
    let every = run(RefineSettings {
        verdict: Some(constant(0.0)),
        ..open
    });
    for ((a, n), e) in all.answers.iter().zip(&none.answers).zip(&every.answers) {
        assert_eq!(a.status, e.status);
        assert_eq!(a.pose, e.pose);
        if a.status.is_refined() {
            assert_eq!(n.status.name(), "unlikely");
            assert_eq!(n.pose, n.coarse.pose, "not served unverified in `open`");
        } else {
            assert_eq!(a.status, n.status);
        }
    }
    let median = |mut v: Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    let sigma = median(evidence.iter().map(|e| e.position_sigma_m).collect());
    let first = median(evidence.iter().map(|e| e.first_inliers as f64).collect()) as usize;
    for (bounded, reason) in [
        (
            RefineSettings {
                max_position_sigma_m: sigma,
                ..open
            },
            "uncertain",
        ),
        (
            RefineSettings {
                min_first_inliers: first,
                ..open
            },
            "weak-first-pass",
        ),
    ] {
        let out = run(bounded);
        // The same rule with unverified poses served: the same statuses, and where the
        // first run served the coarse pose this one serves the stage's own pose with the
        // map's unverified covariance rotated into the map frame.
        let floor = [
            [0.04, 0.0, 0.0, 0.0, 0.0, 0.0],
            [0.0, 0.09, 0.0, 0.0, 0.0, 0.0],
            [0.0, 0.0, 0.16, 0.0, 0.0, 0.0],
            [0.0, 0.0, 0.0, 0.01, 0.0, 0.0],
            [0.0, 0.0, 0.0, 0.0, 0.02, 0.0],
            [0.0, 0.0, 0.0, 0.0, 0.0, 0.03],
        ];
        let unverified = run(RefineSettings {
            serve_unverified_min_inliers: Some(0),
            unverified_covariance: floor,
            ..bounded
        });
        for (b, u) in out.answers.iter().zip(&unverified.answers) {
            assert_eq!(b.status, u.status);
            assert_eq!(b.coarse.pose, u.coarse.pose);
            let pose = u.evidence.as_ref().and_then(|e| e.pose);
            match pose.filter(|_| !u.status.is_refined()) {
                Some(p) => {
                    assert_eq!(u.pose, p, "an unverified answer serves its own pose");
                    let model = posegnn::map::calibrate::CovarianceModel {
                        scale: 0.0,
                        floor,
                        view_power: 0.0,
                    };
                    let want = model.apply(&p, &nalgebra::Matrix6::zeros(), f64::NAN);
                    let got = nalgebra::Matrix6::from_fn(|i, j| u.covariance[i][j]);
                    assert!((got - want).norm() < 1e-12, "{got} vs {want}");
                    // The trace is the floor's: a rotation keeps it.
                    assert!((got.trace() - 0.35).abs() < 1e-12);
                    assert!(positive_definite(&u.covariance));
                }
                None => {
                    assert_eq!(b.pose, u.pose);
                    assert_eq!(b.covariance, u.covariance);
                }
            }
        }
        let mut turned = 0;
        for (a, b) in all.answers.iter().zip(&out.answers) {
            assert_eq!(
                a.evidence.as_ref().map(|e| e.inliers),
                b.evidence.as_ref().map(|e| e.inliers)
            );
            if !a.status.is_refined() {
                assert_eq!(a.status, b.status);
                continue;
            }
            let e = a.evidence.as_ref().unwrap();
            let beyond = match reason {
                "uncertain" => e.position_sigma_m > sigma,
                _ => e.first_inliers < first,
            };
            if beyond {
                turned += 1;
                assert_eq!(b.status.name(), reason);
                assert_eq!(
                    b.pose, b.coarse.pose,
                    "a coarse answer serves the coarse pose"
                );
            } else {
                assert!(b.status.is_refined(), "{:?}", b.status);
                assert_eq!(a.pose, b.pose);
            }
        }
        assert!(
            turned > 0 || reason == "weak-first-pass",
            "{reason}: none beyond {sigma}"
        );
    }
}

#[test]
fn a_colour_camera_given_replaces_the_calibrations_at_build_and_when_images_are_added() {
    let Some((dataset, weights, xfeat)) = fixture() else {
        return;
    };
    let file = posegnn::dataset::calibration(&dataset).unwrap().unwrap();
    let options = |camera| {
        let geometry = GeometryOptions {
            camera: Some(camera),
            ..GeometryOptions::new(xfeat.clone())
        };
        fixture_map(&dataset, &weights, 2, geometry)
    };
    let moved = posegnn::geometry::Camera {
        cx: file.color.cx + 6.0,
        cy: file.color.cy - 4.0,
        ..file.color
    };
    // Another image size than the file's is refused, not stretched.
    let wide = posegnn::geometry::Camera {
        width: file.color.width + 12,
        ..moved
    };
    assert!(build_map(&options(wide)).is_err());

    let map = build_map(&options(moved)).unwrap().map;
    assert_eq!(map.manifest.geometry.as_ref().unwrap().camera, moved);
    // An image added later takes its depth through the map's colour camera, as the build did.
    let split = posegnn::dataset::load(&dataset, &SplitFiles::default()).unwrap();
    let frame = &split.test[0];
    let added = posegnn::train::images_to_add(
        &map,
        &dataset,
        std::slice::from_ref(frame),
        &weights,
        Some(&xfeat),
        4,
        false,
    )
    .unwrap();
    let raw = posegnn::dataset::depth::read_depth_png(frame.depth.as_ref().unwrap(), &[0, 65535])
        .unwrap();
    let want = posegnn::dataset::depth::depth_in_color(
        &raw,
        &posegnn::dataset::depth::Calibration {
            color: moved,
            ..file
        },
    );
    let got = added[0].depth.as_ref().unwrap();
    assert_eq!(got.metres, want.metres);
    assert_ne!(
        got.metres,
        posegnn::dataset::depth::depth_in_color(&raw, &file).metres,
        "the file's camera would give other depth"
    );
}
