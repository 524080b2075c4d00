//! Pose-error statistics and the evaluation report (the model and its baselines), as
//! `posegnn-eval` prints them and a map's manifest stores its validation run.

use serde::{Deserialize, Serialize};

use crate::pose::Pose;

/// Error statistics of predicted poses against ground truth.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Metrics {
    /// Number of poses.
    pub n: usize,
    /// Median camera-centre error, metres.
    pub median_translation_m: f64,
    /// Median rotation error, degrees.
    pub median_rotation_deg: f64,
    /// Mean camera-centre error, metres.
    pub mean_translation_m: f64,
    /// Mean rotation error, degrees.
    pub mean_rotation_deg: f64,
    /// Fraction within 2 cm and 2 degrees (0 in reports written before it existed).
    #[serde(default)]
    pub within_2cm_2deg: f64,
    /// Fraction within 5 cm and 5 degrees.
    pub within_5cm_5deg: f64,
    /// Fraction within 10 cm and 10 degrees.
    pub within_10cm_10deg: f64,
}

/// Median (mean of the middle two for an even count); NaN when empty.
pub(crate) fn median(v: &mut [f64]) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    let m = v.len() / 2;
    if v.len() % 2 == 1 {
        v[m]
    } else {
        0.5 * (v[m - 1] + v[m])
    }
}

/// Per-pose (translation m, rotation deg) errors.
pub fn errors(predicted: &[Pose], truth: &[Pose]) -> Vec<(f64, f64)> {
    predicted
        .iter()
        .zip(truth)
        .map(|(p, t)| (p.translation_error(t), p.rotation_error_deg(t)))
        .collect()
}

impl Metrics {
    /// Statistics of `predicted` against `truth` (same order, same length).
    pub fn new(predicted: &[Pose], truth: &[Pose]) -> Self {
        let e = errors(predicted, truth);
        let n = e.len();
        let mut t: Vec<f64> = e.iter().map(|x| x.0).collect();
        let mut r: Vec<f64> = e.iter().map(|x| x.1).collect();
        let within = |m: f64, d: f64| {
            e.iter().filter(|x| x.0 <= m && x.1 <= d).count() as f64 / n.max(1) as f64
        };
        Self {
            n,
            mean_translation_m: t.iter().sum::<f64>() / n.max(1) as f64,
            mean_rotation_deg: r.iter().sum::<f64>() / n.max(1) as f64,
            median_translation_m: median(&mut t),
            median_rotation_deg: median(&mut r),
            within_2cm_2deg: within(0.02, 2.0),
            within_5cm_5deg: within(0.05, 5.0),
            within_10cm_10deg: within(0.10, 10.0),
        }
    }
}

/// The baselines reported next to the model.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Baselines {
    /// The pose of the closest training image (retrieval).
    pub nearest_neighbor: Metrics,
    /// The same heads on the query's own features, no graph (PoseNet-style).
    pub mlp: Metrics,
}

/// What `posegnn-eval --json` writes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Report {
    /// The model's metrics (the GNN's coarse pose).
    #[serde(flatten)]
    pub model: Metrics,
    /// Both baselines, from the same run.
    pub baselines: Baselines,
    /// The answers of the geometric stage, when the map has one and refinement ran.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub refined: Option<RefinedReport>,
}

/// The geometric stage's answers: what a client gets (the verified pose where REFINED, the
/// coarse one elsewhere) and the REFINED ones alone.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RefinedReport {
    /// Every answer as served.
    pub answer: Metrics,
    /// The REFINED answers alone.
    pub refined_only: Metrics,
    /// 95th percentile translation error of the REFINED answers, metres.
    pub refined_p95_translation_m: f64,
    /// 95th percentile rotation error of the REFINED answers, degrees.
    pub refined_p95_rotation_deg: f64,
    /// Share of answers that are REFINED.
    pub share_refined: f64,
    /// Answers by status name (`refined`, `too-few-inliers`, ...).
    pub statuses: std::collections::BTreeMap<String, usize>,
    /// Median inliers over the queries a pose was found for.
    pub median_inliers: f64,
    /// Median matches (2-D/3-D correspondences) per query.
    pub median_matches: f64,
    /// Share of the REFINED answers worse than 10 cm or 5 degrees (the precision the REFINED
    /// rule is held to).
    #[serde(default)]
    pub refined_worse_10cm_5deg: f64,
    /// Whether the answers' covariances describe their errors.
    #[serde(default)]
    pub covariance: CovarianceReport,
    /// Mean time per query of the geometric stage's matching and of its pose solving (RANSAC,
    /// every pass's refinement), milliseconds, on the machine that ran the evaluation.
    #[serde(default)]
    pub mean_matching_ms: f64,
    /// See `mean_matching_ms`.
    #[serde(default)]
    pub mean_pose_ms: f64,
}

/// How well the answers' covariances describe their true errors: the share of errors inside
/// their own 95 % ellipsoid (calibrated: about 0.95) and the per-axis z-scores
/// (error / predicted standard deviation; calibrated: RMS about 1).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct CovarianceReport {
    /// REFINED answers with a covariance.
    pub refined: usize,
    /// Share of them whose (position, rotation) error lies inside the 95 % ellipsoid.
    pub refined_inside_95: f64,
    /// RMS z-score per axis (x, y, z, rotation about X, Y, Z).
    pub refined_z_rms: [f64; 6],
    /// Median |z| per axis (calibrated Gaussian: 0.674).
    pub refined_z_median_abs: [f64; 6],
    /// Answers served the coarse pose.
    pub coarse: usize,
    /// Share of them inside their 95 % ellipsoid.
    pub coarse_inside_95: f64,
    /// Answers served their unverified geometric pose (`Answer::unverified_served`).
    #[serde(default)]
    pub unverified: usize,
    /// Share of them inside their 95 % ellipsoid.
    #[serde(default)]
    pub unverified_inside_95: f64,
}

/// The `q`-quantile (0..1, nearest rank) of `v`; NaN when empty.
pub fn quantile(v: &mut [f64], q: f64) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    let i = ((q * v.len() as f64).ceil() as usize).clamp(1, v.len()) - 1;
    v[i]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn metrics_on_hand_computed_errors() {
        let id = [1.0, 0.0, 0.0, 0.0];
        let truth: Vec<Pose> = (0..4).map(|_| Pose::new([0.0; 3], id).unwrap()).collect();
        let (s, c) = (3f64.to_radians().sin(), 3f64.to_radians().cos());
        let predicted = vec![
            Pose::new([0.03, 0.0, 0.0], [c, s, 0.0, 0.0]).unwrap(), // 3 cm, 6 deg
            Pose::new([0.0, 0.04, 0.0], id).unwrap(),               // 4 cm, 0 deg
            Pose::new([0.0, 0.0, 0.2], id).unwrap(),                // 20 cm
            Pose::new([1.0, 0.0, 0.0], id).unwrap(),                // 1 m
        ];
        let m = Metrics::new(&predicted, &truth);
        assert_eq!(m.n, 4);
        assert!((m.median_translation_m - 0.12).abs() < 1e-12);
        assert!((m.mean_translation_m - 1.27 / 4.0).abs() < 1e-12);
        assert!((m.median_rotation_deg - 0.0).abs() < 1e-6);
        assert!((m.mean_rotation_deg - 1.5).abs() < 1e-6);
        assert_eq!(m.within_5cm_5deg, 0.25);
        assert_eq!(m.within_10cm_10deg, 0.5);
    }

    #[test]
    fn report_json_has_the_documented_fields() {
        let m = Metrics::new(&[], &[]);
        let r = Report {
            model: m,
            baselines: Baselines {
                nearest_neighbor: m,
                mlp: m,
            },
            refined: None,
        };
        let v: serde_json::Value = serde_json::to_value(r).unwrap();
        for key in [
            "n",
            "median_translation_m",
            "median_rotation_deg",
            "mean_translation_m",
            "mean_rotation_deg",
            "within_2cm_2deg",
            "within_5cm_5deg",
            "within_10cm_10deg",
        ] {
            assert!(v.get(key).is_some(), "{key}");
            assert!(
                v["baselines"]["nearest_neighbor"].get(key).is_some(),
                "{key}"
            );
            assert!(v["baselines"]["mlp"].get(key).is_some(), "{key}");
        }
    }
}
