//! What a map learns about its own errors from held-out images with known poses: the
//! covariance model of `map::localize` (the normal equations' scale and a floor in the answer's
//! own axes), and the answers' shared bias in their own axes (reported by the study: on the
//! redkitchen validation block 3 cm sideways with 1.2 degrees of pan, which did not carry over
//! to the test frames, so no correction is applied). Pure functions over (estimate, truth)
//! samples; the study fits them on a validation block.

use nalgebra::{Matrix3, Matrix6, UnitQuaternion, Vector3, Vector6};

use crate::geometry::covariance::{CHI2_6_95, mahalanobis2};
use crate::pose::Pose;

/// A 6x6 covariance of a camera-to-world pose in ROS's `PoseWithCovariance` order (x, y, z,
/// rotation about the map's fixed X, Y, Z axes), m^2 and rad^2, row-major.
pub type Covariance = [[f64; 6]; 6];

fn rotation(p: &Pose) -> UnitQuaternion<f64> {
    let [w, x, y, z] = p.rotation;
    UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(w, x, y, z))
}

/// The error of `estimate` against `truth` in the estimate's own axes: position difference,
/// then the rotation vector of R_truth^T R_estimate (both in the estimate's axes to first
/// order).
pub fn local_error(estimate: &Pose, truth: &Pose) -> Vector6<f64> {
    let re = rotation(estimate);
    let rt = rotation(truth);
    let p = re.inverse() * (Vector3::from(estimate.position) - Vector3::from(truth.position));
    let phi = (rt.inverse() * re).scaled_axis();
    Vector6::new(p.x, p.y, p.z, phi.x, phi.y, phi.z)
}

/// The per-axis median of `samples`' local errors (estimate, truth): a bias shared by the
/// answers, as a calibration error would cause.
pub fn median_bias(samples: &[(Pose, Pose)]) -> [f64; 6] {
    let errors: Vec<Vector6<f64>> = samples.iter().map(|(e, t)| local_error(e, t)).collect();
    std::array::from_fn(|i| {
        let mut v: Vec<f64> = errors.iter().map(|e| e[i]).collect();
        crate::metrics::median(&mut v)
    })
}

/// A view distance below this counts as this: an answer at a map view still carries the map's
/// own errors.
pub const MIN_VIEW_DISTANCE_M: f64 = 0.05;
/// The view distance at which a floor that grows with it is `floor` itself.
pub const REFERENCE_VIEW_DISTANCE_M: f64 = 0.5;

/// The largest view power served: a map file's power comes from its manifest, and a huge one
/// would turn the floor into zeros or infinities.
pub const MAX_VIEW_POWER: f64 = 4.0;

/// How much a floor grows at `view_distance_m` (the answer's distance to the map's nearest
/// view, `Evidence::view_distance_m`): (d / 0.5 m)^power, d at least 5 cm, the power at most
/// [`MAX_VIEW_POWER`]; 1 for a power of 0 or below (or NaN) or an unknown distance.
pub fn view_factor(view_distance_m: f64, power: f64) -> f64 {
    if power.is_nan() || power <= 0.0 || !view_distance_m.is_finite() {
        return 1.0;
    }
    (view_distance_m.max(MIN_VIEW_DISTANCE_M) / REFERENCE_VIEW_DISTANCE_M)
        .powf(power.min(MAX_VIEW_POWER))
}

/// A covariance model: `scale` times the normal equations' covariance plus `floor`, a
/// covariance in the answer's own axes rotated into the map's, grown by [`view_factor`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CovarianceModel {
    /// Times the normal equations' covariance.
    pub scale: f64,
    /// In the answer's own axes (m^2, rad^2), at the reference view distance.
    pub floor: Covariance,
    /// The floor grows as the view distance to this power (0: a constant floor). Answers
    /// drift as the map's views move away (docs/refine-study.md).
    pub view_power: f64,
}

/// The 6x6 block rotation taking the answer's axes to the map's, for position and rotation.
fn block_rotation(pose: &Pose) -> Matrix6<f64> {
    let r: Matrix3<f64> = rotation(pose).to_rotation_matrix().into_inner();
    let mut rr = Matrix6::zeros();
    rr.fixed_view_mut::<3, 3>(0, 0).copy_from(&r);
    rr.fixed_view_mut::<3, 3>(3, 3).copy_from(&r);
    rr
}

impl CovarianceModel {
    /// The served covariance (map axes) of an answer at `pose`, `view_distance_m` from the
    /// map's nearest view, whose normal equations gave `normal` (map axes, unscaled).
    pub fn apply(&self, pose: &Pose, normal: &Matrix6<f64>, view_distance_m: f64) -> Matrix6<f64> {
        let rr = block_rotation(pose);
        let grow = view_factor(view_distance_m, self.view_power);
        let floor = Matrix6::from_fn(|i, j| self.floor[i][j] * grow);
        let m = normal * self.scale + rr * floor * rr.transpose();
        (m + m.transpose()) * 0.5
    }
}

/// One answer to fit or check a covariance on: its pose, the truth, and its normal equations'
/// covariance (map axes, unscaled).
#[derive(Debug, Clone, Copy)]
pub struct Sample {
    /// The answer.
    pub estimate: Pose,
    /// Its true pose.
    pub truth: Pose,
    /// `geometry::covariance::to_world` of its inliers' normal equations.
    pub normal: Covariance,
    /// Its distance to the map's nearest view (`Evidence::view_distance_m`).
    pub view_m: f64,
}

/// The share of `samples` whose error lies inside the 95 % ellipsoid of `model`, and the RMS
/// z-score per axis of the answers' own frames.
pub fn coverage(samples: &[Sample], model: &CovarianceModel) -> (f64, [f64; 6]) {
    let mut inside = 0usize;
    let mut z2 = [0.0f64; 6];
    for s in samples {
        let normal = Matrix6::from_fn(|i, j| s.normal[i][j]);
        let world = model.apply(&s.estimate, &normal, s.view_m);
        let rr = block_rotation(&s.estimate);
        let local = rr.transpose() * world * rr;
        let e = local_error(&s.estimate, &s.truth);
        if mahalanobis2(&e, &local).is_some_and(|d| d < CHI2_6_95) {
            inside += 1;
        }
        for i in 0..6 {
            z2[i] += e[i] * e[i] / local[(i, i)];
        }
    }
    let n = samples.len().max(1) as f64;
    (inside as f64 / n, z2.map(|v| (v / n).sqrt()))
}

/// The floor's shape in [`fit_covariance`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Shape {
    /// The samples' full second moment of local errors (axes correlated).
    Full,
    /// Its diagonal: each axis's mean squared error, no correlation.
    Diagonal,
    /// One variance for the position axes and one for the rotation axes (the means of the
    /// diagonal's halves): no axis preferred, so no block's direction of bias is carried.
    Isotropic,
}

/// `k` times the second moment of `samples`' local errors, in `shape`; each error's outer
/// product divided by its [`view_factor`] at `view_power`, so that the moment is the floor at
/// the reference distance.
pub fn second_moment(samples: &[Sample], shape: Shape, k: f64, view_power: f64) -> Covariance {
    let n = samples.len().max(1) as f64;
    let m: Matrix6<f64> = samples
        .iter()
        .map(|s| {
            let e = local_error(&s.estimate, &s.truth);
            e * e.transpose() / view_factor(s.view_m, view_power)
        })
        .sum::<Matrix6<f64>>()
        / n;
    let m = match shape {
        Shape::Full => m,
        Shape::Diagonal => Matrix6::from_diagonal(&m.diagonal()),
        Shape::Isotropic => {
            let d = m.diagonal();
            let p = (d[0] + d[1] + d[2]) / 3.0;
            let r = (d[3] + d[4] + d[5]) / 3.0;
            Matrix6::from_diagonal(&Vector6::new(p, p, p, r, r, r))
        }
    };
    std::array::from_fn(|i| std::array::from_fn(|j| k * m[(i, j)]))
}

/// The model over a small grid: the floor's shape is the second moment of the samples' local
/// errors (`shape`), its size and the normal equations' scale those whose 95 % ellipsoids hold
/// closest to 95 % of the errors with per-axis z-scores nearest 1. None with fewer than 20
/// samples.
pub fn fit_covariance(
    samples: &[Sample],
    shape: Shape,
    view_power: f64,
) -> Option<(CovarianceModel, f64, [f64; 6])> {
    if samples.len() < 20 {
        return None;
    }
    let empirical = second_moment(samples, shape, 1.0, view_power);
    let mut best: Option<(f64, CovarianceModel, f64, [f64; 6])> = None;
    for scale in [0.0, 1.0, 10.0, 100.0, 1000.0] {
        for k in [0.6, 0.8, 0.9, 1.0, 1.1, 1.2, 1.4, 1.7, 2.0] {
            let model = CovarianceModel {
                scale,
                floor: empirical.map(|row| row.map(|v| k * v)),
                view_power,
            };
            let (inside, z) = coverage(samples, &model);
            let loss = (inside - 0.95).abs() * 10.0
                + z.iter().map(|v| v.max(1e-12).ln().abs()).sum::<f64>() / 6.0;
            if best.as_ref().is_none_or(|b| loss < b.0) {
                best = Some((loss, model, inside, z));
            }
        }
    }
    best.map(|(_, m, inside, z)| (m, inside, z))
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    fn random_pose(rng: &mut rand::rngs::StdRng) -> Pose {
        Pose::new(
            [
                rng.random_range(-2.0..2.0),
                rng.random_range(-2.0..2.0),
                rng.random_range(-1.0..1.0),
            ],
            [
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
            ],
        )
        .unwrap()
    }

    #[test]
    fn a_constant_bias_in_the_answers_axes_is_measured_as_it_was_made() {
        // Every estimate is its truth moved by the same local offset (3 cm sideways, 1.2
        // degrees of pan), whatever the truth's orientation.
        let mut rng = rand::rngs::StdRng::seed_from_u64(4);
        let bias = [-0.03, 0.004, -0.008, 0.0, 0.021, -0.003];
        let samples: Vec<(Pose, Pose)> = (0..50)
            .map(|_| {
                let truth = random_pose(&mut rng);
                let r = rotation(&truth);
                let q =
                    r * UnitQuaternion::from_scaled_axis(Vector3::new(bias[3], bias[4], bias[5]));
                let p = Vector3::from(truth.position) + q * Vector3::new(bias[0], bias[1], bias[2]);
                (
                    Pose::new([p.x, p.y, p.z], [q.w, q.i, q.j, q.k]).unwrap(),
                    truth,
                )
            })
            .collect();
        let measured = median_bias(&samples);
        for i in 0..6 {
            assert!((measured[i] - bias[i]).abs() < 1e-9, "{i}: {measured:?}");
        }
    }

    #[test]
    fn the_isotropic_floor_spreads_each_half_of_the_diagonal_evenly() {
        // Errors only along the local x axis (1 cm) and about the local y axis (0.01 rad):
        // the diagonal keeps them there, the isotropic floor shares each over three axes.
        let mut rng = rand::rngs::StdRng::seed_from_u64(5);
        let samples: Vec<Sample> = (0..10)
            .map(|_| {
                let truth = random_pose(&mut rng);
                with_error(truth, &[0.01, 0.0, 0.0, 0.0, 0.01, 0.0], 0.3)
            })
            .collect();
        let d = second_moment(&samples, Shape::Diagonal, 1.0, 0.0);
        let i = second_moment(&samples, Shape::Isotropic, 2.0, 0.0);
        let close = |a: f64, b: f64| (a - b).abs() <= 1e-9 * b.abs().max(1e-12);
        assert!(close(d[0][0], 1e-4) && d[1][1].abs() < 1e-12 && close(d[4][4], 1e-4));
        for k in 0..3 {
            assert!(close(i[k][k], 2.0 * 1e-4 / 3.0), "{i:?}");
            assert!(close(i[k + 3][k + 3], 2.0 * 1e-4 / 3.0), "{i:?}");
        }
        assert!(i[0][1] == 0.0 && i[0][3] == 0.0);
    }

    /// A standard normal draw (Box-Muller).
    fn gaussian(rng: &mut rand::rngs::StdRng) -> f64 {
        let u: f64 = rng.random_range(1e-12..1.0);
        let v: f64 = rng.random_range(0.0..1.0);
        (-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()
    }

    /// `truth` moved by the local error `e` (position, then rotation vector, its own axes).
    fn with_error(truth: Pose, e: &[f64], view_m: f64) -> Sample {
        let q = rotation(&truth) * UnitQuaternion::from_scaled_axis(Vector3::new(e[3], e[4], e[5]));
        let p = Vector3::from(truth.position) + q * Vector3::new(e[0], e[1], e[2]);
        Sample {
            estimate: Pose::new([p.x, p.y, p.z], [q.w, q.i, q.j, q.k]).unwrap(),
            truth,
            normal: [[0.0; 6]; 6],
            view_m,
        }
    }

    #[test]
    fn gaussian_errors_are_covered_as_their_covariance_says() {
        // Errors drawn from a known local covariance: the fitted model holds about 95 % of
        // them (an independent second draw) with z-scores near 1.
        let mut rng = rand::rngs::StdRng::seed_from_u64(9);
        let sigma = [0.02, 0.01, 0.015, 0.01, 0.02, 0.005];
        let draw = |rng: &mut rand::rngs::StdRng| -> Vec<Sample> {
            (0..400)
                .map(|_| {
                    let truth = random_pose(rng);
                    let e: Vec<f64> = sigma.iter().map(|s| s * gaussian(rng)).collect();
                    with_error(truth, &e, 0.3)
                })
                .collect()
        };
        let fit = draw(&mut rng);
        let (model, inside, _) = fit_covariance(&fit, Shape::Full, 0.0).unwrap();
        assert!((0.92..=0.98).contains(&inside), "{inside}");
        let (inside, z) = coverage(&draw(&mut rng), &model);
        assert!((0.90..=0.99).contains(&inside), "{inside}");
        assert!(z.iter().all(|v| (0.8..1.25).contains(v)), "{z:?}");
    }

    #[test]
    fn errors_that_grow_with_the_view_distance_are_covered_near_and_far_only_by_a_growing_floor() {
        // Errors whose variance grows linearly with the distance to the nearest view, 0.1 to
        // 1.0 m: a floor fitted with view power 1 holds ~95 % of the near half and of the far
        // half; a constant floor holds too many near and too few far.
        let mut rng = rand::rngs::StdRng::seed_from_u64(12);
        let sigma = [0.02, 0.01, 0.015, 0.01, 0.02, 0.005];
        let draw = |rng: &mut rand::rngs::StdRng| -> Vec<Sample> {
            (0..1200)
                .map(|_| {
                    let truth = random_pose(rng);
                    let d: f64 = rng.random_range(0.1..1.0);
                    let grow = (d / REFERENCE_VIEW_DISTANCE_M).sqrt();
                    let e: Vec<f64> = sigma.iter().map(|s| s * grow * gaussian(rng)).collect();
                    with_error(truth, &e, d)
                })
                .collect()
        };
        let fit = draw(&mut rng);
        let check = draw(&mut rng);
        let (near, far): (Vec<Sample>, Vec<Sample>) = check.iter().partition(|s| s.view_m < 0.55);
        let model = |power: f64| CovarianceModel {
            scale: 0.0,
            floor: second_moment(&fit, Shape::Full, 1.0, power),
            view_power: power,
        };
        let (n1, f1) = (
            coverage(&near, &model(1.0)).0,
            coverage(&far, &model(1.0)).0,
        );
        assert!(
            (0.91..=0.99).contains(&n1) && (0.91..=0.99).contains(&f1),
            "{n1} {f1}"
        );
        let (n0, f0) = (
            coverage(&near, &model(0.0)).0,
            coverage(&far, &model(0.0)).0,
        );
        assert!(n0 > 0.98 && f0 < 0.9, "constant floor: near {n0}, far {f0}");
        // A floor at the reference distance is the floor itself; below 5 cm it stops shrinking.
        assert_eq!(view_factor(REFERENCE_VIEW_DISTANCE_M, 2.0), 1.0);
        assert_eq!(view_factor(0.0, 1.0), view_factor(MIN_VIEW_DISTANCE_M, 1.0));
        assert_eq!(view_factor(f64::NAN, 1.0), 1.0);
        // What a damaged manifest might hold stays finite and positive.
        for power in [f64::NAN, -3.0, 1e300, f64::INFINITY] {
            for d in [0.0, 0.5, 30.0] {
                let f = view_factor(d, power);
                assert!(f.is_finite() && f > 0.0, "{d} m, power {power}: {f}");
            }
        }
    }
}
