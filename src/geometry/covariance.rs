//! How certain a refined pose is: the covariance of the pose from the normal equations of its
//! reprojection errors, carried to the camera-to-world pose in the order ROS's
//! `PoseWithCovariance` uses (x, y, z, then rotation about the world's fixed X, Y, Z axes;
//! metres and radians).
//!
//! The normal equations assume independent pixel errors; a pose's real errors also come from
//! the map (depth noise, calibration) and are correlated across its inliers, so callers inflate
//! this covariance by a model fitted on held-out data (see `map::localize`).

use nalgebra::{Matrix3, Matrix6, Vector3};

use super::refine::jacobian;
use super::{Correspondence, Rigid};

/// The covariance of a pose in the left perturbation (w, v) of [`super::refine`], from its
/// inliers: sigma^2 (J^T J)^-1 with sigma^2 the residuals' variance per coordinate
/// (sum r^2 / (2n - 6)). None with fewer than 4 usable correspondences or a singular system.
pub fn perturbation_covariance(
    pose: &Rigid,
    inliers: &[Correspondence],
    focal: [f64; 2],
) -> Option<(Matrix6<f64>, f64)> {
    let mut h = Matrix6::<f64>::zeros();
    let mut sq = 0.0;
    let mut n = 0usize;
    for c in inliers {
        let Some((r, [ju, jv])) = jacobian(pose, c, focal) else {
            continue;
        };
        h += ju * ju.transpose() + jv * jv.transpose();
        sq += r[0] * r[0] + r[1] * r[1];
        n += 1;
    }
    if n < 4 {
        return None;
    }
    let sigma2 = sq / (2 * n - 6) as f64;
    let inverse = h.try_inverse()?;
    let cov = inverse * sigma2;
    // Symmetric by construction; rounding is removed so consumers can test symmetry exactly.
    Some(((cov + cov.transpose()) * 0.5, sigma2.sqrt()))
}

/// The covariance of the camera-to-world pose of `after ∘ camera` (position, then rotation
/// about the world's fixed axes) given `cov` of `camera`'s left perturbation (w, v).
///
/// `camera` is a world-to-camera motion; `after` maps camera coordinates to those of the frame
/// the pose describes (a map's `camera_to_pose`, identity for the camera itself). First order:
/// with R = camera.r and d the pose frame's origin in camera coordinates, a perturbation (w, v)
/// moves the position by R^T [d]x w - R^T v and the orientation by -R^T w, about world axes.
pub fn to_world(camera: &Rigid, after: &Rigid, cov: &Matrix6<f64>) -> Matrix6<f64> {
    let j = world_jacobian(camera, after);
    let out = j * cov * j.transpose();
    (out + out.transpose()) * 0.5
}

/// d(position, world rotation) / d(w, v), see [`to_world`].
pub fn world_jacobian(camera: &Rigid, after: &Rigid) -> Matrix6<f64> {
    let rt: Matrix3<f64> = camera.r.transpose().into_inner();
    // The pose frame's origin in camera coordinates: after^-1 applied to 0.
    let d: Vector3<f64> = after.inverse().t;
    let mut j = Matrix6::<f64>::zeros();
    j.fixed_view_mut::<3, 3>(0, 0)
        .copy_from(&(rt * d.cross_matrix()));
    j.fixed_view_mut::<3, 3>(0, 3).copy_from(&(-rt));
    j.fixed_view_mut::<3, 3>(3, 0).copy_from(&(-rt));
    j
}

/// The squared Mahalanobis distance of an error (position, world rotation vector) under `cov`;
/// None when `cov` is singular.
pub fn mahalanobis2(error: &nalgebra::Vector6<f64>, cov: &Matrix6<f64>) -> Option<f64> {
    let chol = cov.cholesky()?;
    Some(error.dot(&chol.solve(error)))
}

/// The error of an estimated camera-to-world pose against the truth in the order of
/// [`to_world`]: position difference, then the rotation vector phi with
/// R_estimate = exp(phi) R_truth (world axes).
pub fn pose_error(
    estimate: &crate::pose::Pose,
    truth: &crate::pose::Pose,
) -> nalgebra::Vector6<f64> {
    let re = Rigid::from_pose(estimate).r.transpose();
    let rt = Rigid::from_pose(truth).r.transpose();
    // Through the quaternion: the matrix's own log takes acos of its trace, imprecise near 0.
    let phi = nalgebra::UnitQuaternion::from_rotation_matrix(&(re * rt.transpose())).scaled_axis();
    let p = Vector3::from(estimate.position) - Vector3::from(truth.position);
    nalgebra::Vector6::new(p.x, p.y, p.z, phi.x, phi.y, phi.z)
}

/// The 95 % quantile of the chi-square distribution with 6 degrees of freedom: an error lies
/// inside its 95 % ellipsoid when its squared Mahalanobis distance is below this.
pub const CHI2_6_95: f64 = 12.591_587;

#[cfg(test)]
mod tests {
    use super::super::refine::{RefineOptions, refine_pose, step};
    use super::super::{Camera, testing};
    use super::*;
    use nalgebra::{Rotation3, Vector6};
    use rand::Rng;

    fn gaussian(rng: &mut impl Rng) -> f64 {
        // Box-Muller: rand's own normal distribution lives in another crate.
        let u: f64 = rng.random_range(1e-12..1.0);
        let v: f64 = rng.random_range(0.0..1.0);
        (-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()
    }

    #[test]
    fn the_world_jacobian_matches_finite_differences() {
        let mut rng = testing::rng(11);
        let camera = testing::pose(&mut rng);
        let after = Rigid {
            r: Rotation3::from_scaled_axis(Vector3::new(0.02, -0.01, 0.03)),
            t: Vector3::new(0.05, -0.02, 0.01),
        };
        let served = |c: &Rigid| after.compose(c).inverse();
        let j = world_jacobian(&camera, &after);
        let eps = 1e-6;
        for k in 0..6 {
            let mut d = Vector6::zeros();
            d[k] = eps;
            let plus = served(&step(&camera, &d));
            d[k] = -eps;
            let minus = served(&step(&camera, &d));
            let dp = (plus.t - minus.t) / (2.0 * eps);
            let dr =
                nalgebra::UnitQuaternion::from_rotation_matrix(&(plus.r * minus.r.transpose()))
                    .scaled_axis()
                    / (2.0 * eps);
            for i in 0..3 {
                assert!((dp[i] - j[(i, k)]).abs() < 1e-6, "p {i} {k}");
                assert!(
                    (dr[i] - j[(i + 3, k)]).abs() < 1e-6,
                    "r {i} {k}: {} vs {}",
                    dr[i],
                    j[(i + 3, k)]
                );
            }
        }
    }

    #[test]
    fn the_covariance_predicts_the_spread_of_noisy_refinements() {
        // 300 draws of Gaussian pixel noise (1 px) on 150 points: the refined poses' errors
        // fall inside their own 95 % ellipsoids about 95 % of the time, and the predicted
        // position standard deviation matches the spread.
        let cam = Camera::pinhole(640, 480, 525.0, 525.0, 320.0, 240.0);
        let mut rng = testing::rng(21);
        let truth = testing::pose(&mut rng);
        let points: Vec<Vector3<f64>> = (0..150)
            .map(|_| testing::point_in_view(&mut rng, &truth, &cam))
            .collect();
        let after = Rigid::identity();
        let truth_pose = after.compose(&truth).to_pose().unwrap();
        let (mut inside, draws) = (0usize, 300usize);
        let mut predicted_x = 0.0;
        let mut observed_x = 0.0;
        for _ in 0..draws {
            let corr: Vec<Correspondence> = points
                .iter()
                .map(|p| {
                    let px = cam.project(&truth.apply(p)).unwrap();
                    let noisy = [px[0] + gaussian(&mut rng), px[1] + gaussian(&mut rng)];
                    Correspondence {
                        bearing: cam.bearing(noisy),
                        point: *p,
                    }
                })
                .collect();
            let opts = RefineOptions {
                max_iterations: 25,
                loss_scale_px: 1e3, // least squares: the covariance's own assumption
            };
            let est = refine_pose(&truth, &corr, [cam.fx, cam.fy], opts).pose;
            let (cov, sigma) = perturbation_covariance(&est, &corr, [cam.fx, cam.fy]).unwrap();
            assert!((sigma - 1.0).abs() < 0.15, "sigma {sigma}");
            let world = to_world(&est, &after, &cov);
            let e = pose_error(&after.compose(&est).to_pose().unwrap(), &truth_pose);
            if mahalanobis2(&e, &world).unwrap() < CHI2_6_95 {
                inside += 1;
            }
            predicted_x += world[(0, 0)];
            observed_x += e[0] * e[0];
        }
        let share = inside as f64 / draws as f64;
        assert!((0.90..=0.99).contains(&share), "{share}");
        let ratio = (observed_x / predicted_x).sqrt();
        assert!((0.8..1.25).contains(&ratio), "{ratio}");
    }
}
