//! The geometric map on real frames: points triangulated from the training poses against the
//! points the depth camera measured for the same keypoints (redkitchen fixture, calibrated).

mod common;

use posegnn::dataset::depth::{DepthModel, read_depth_png};
use posegnn::dataset::features::extract_local;
use posegnn::dataset::seven_scenes::SplitFiles;
use posegnn::local::{DetectOptions, Extractor};
use posegnn::map::points::{DescriptorPrecision, MapPoints};
use posegnn::pose::Pose;

#[test]
fn triangulated_points_agree_with_depth_on_redkitchen() {
    let (Some(dataset), Some(xfeat)) = (
        common::file("data/fixtures/redkitchen-40"),
        common::file("weights/xfeat.safetensors"),
    ) else {
        return;
    };
    let split = posegnn::dataset::load(&dataset, &SplitFiles::default()).unwrap();
    let frames = &split.train;
    let extractor = Extractor::load(
        &xfeat,
        DetectOptions {
            top_k: 2048,
            ..Default::default()
        },
    )
    .unwrap();
    let features = extract_local(&extractor, frames, 4, false).unwrap();
    let poses: Vec<Pose> = frames.iter().map(|f| f.pose).collect();
    let calib = posegnn::dataset::calibration(&dataset).unwrap().unwrap();
    let mut depth = |i: usize| {
        frames[i]
            .depth
            .as_ref()
            .map(|p| read_depth_png(p, &[0, 65535]))
            .transpose()
    };
    let measured = MapPoints::from_depth(
        &features,
        &poses,
        &mut depth,
        &calib,
        DepthModel::Calibrated,
        DescriptorPrecision::F32,
    )
    .unwrap();
    let (triangulated, stats) = MapPoints::triangulated(
        &features,
        &poses,
        calib.color,
        calib.color_to_pose_frame(),
        &Default::default(),
        DescriptorPrecision::F32,
    )
    .unwrap();
    // The same keypoint of the same image in both maps: the distance between its two points.
    let (mut s1, mut s2) = (Vec::new(), Vec::new());
    let mut distances = Vec::new();
    for i in 0..frames.len() {
        let (t, d) = (triangulated.image(i, &mut s1), measured.image(i, &mut s2));
        for (k, p) in t.keypoints.iter().zip(t.points) {
            if let Some(j) = d.keypoints.iter().position(|q| q == k) {
                let q = d.points[j];
                let e = (0..3).map(|a| (p[a] - q[a]).powi(2)).sum::<f32>().sqrt();
                distances.push(e as f64);
            }
        }
    }
    distances.sort_by(f64::total_cmp);
    let q = |f: f64| distances[((distances.len() as f64 * f) as usize).min(distances.len() - 1)];
    println!(
        "{} triangulated points ({} with a depth point): distance to the depth point median {:.3} m, 75 % {:.3} m, 90 % {:.3} m; {stats:?}",
        triangulated.len(),
        distances.len(),
        q(0.5),
        q(0.75),
        q(0.9)
    );
    assert!(
        distances.len() > 500,
        "{} comparable points",
        distances.len()
    );
    // Measured on the fixture (frames 20 apart): median 0.10 m, 90 % within 0.54 m. Two-view
    // tracks cannot refuse a mismatch that lies along its epipolar line, and these baselines
    // are wide; a wrong camera frame or depth model would put the median at metres.
    assert!(q(0.5) < 0.2, "median {} m", q(0.5));
}
