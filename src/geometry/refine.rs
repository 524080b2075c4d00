//! Non-linear refinement of a camera pose on its correspondences: Levenberg-Marquardt on the
//! reprojection error in pixels, under a Cauchy loss so that the few outliers left among the
//! inliers pull the pose little.
//!
//! A step perturbs the pose on the left, x_cam' = exp([w]x) x_cam + v, six parameters (w, v);
//! the residual of a correspondence is (fx (x/z - bx/bz), fy (y/z - by/bz)), the pixel error of a
//! pinhole camera (for a distorted one, the error measured on the undistorted image).

use nalgebra::{Matrix6, Rotation3, Vector3, Vector6};

use super::{Correspondence, Rigid};

/// How the refinement runs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RefineOptions {
    /// Levenberg-Marquardt iterations at most.
    pub max_iterations: usize,
    /// Scale of the Cauchy loss, pixels: residuals well above it count less and less.
    pub loss_scale_px: f64,
}

impl Default for RefineOptions {
    fn default() -> Self {
        Self {
            max_iterations: 25,
            loss_scale_px: 2.0,
        }
    }
}

/// What a refinement did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Refined {
    /// The refined pose.
    pub pose: Rigid,
    /// Robust cost before.
    pub initial_cost: f64,
    /// Robust cost after (never above `initial_cost`).
    pub cost: f64,
    /// Iterations run.
    pub iterations: usize,
}

/// Residuals of a point not in front of the camera count as this many pixels.
const BEHIND_PX: f64 = 1e4;

/// The pixel residual of one correspondence under `pose`, and its camera point.
#[inline]
pub fn residual(pose: &Rigid, c: &Correspondence, focal: [f64; 2]) -> ([f64; 2], Vector3<f64>) {
    let xc = pose.apply(&c.point);
    if xc.z <= 1e-9 || c.bearing.z <= 1e-12 {
        return ([BEHIND_PX, BEHIND_PX], xc);
    }
    let r = [
        focal[0] * (xc.x / xc.z - c.bearing.x / c.bearing.z),
        focal[1] * (xc.y / xc.z - c.bearing.y / c.bearing.z),
    ];
    (r, xc)
}

/// The squared pixel error of one correspondence (BEHIND_PX^2 x 2 behind the camera).
#[inline]
pub fn squared_error(pose: &Rigid, c: &Correspondence, focal: [f64; 2]) -> f64 {
    let (r, _) = residual(pose, c, focal);
    r[0] * r[0] + r[1] * r[1]
}

/// The Cauchy cost sum of c^2 ln(1 + s / c^2) over squared residuals s.
pub fn cost(pose: &Rigid, corr: &[Correspondence], focal: [f64; 2], scale_px: f64) -> f64 {
    let c2 = scale_px * scale_px;
    corr.iter()
        .map(|c| c2 * (squared_error(pose, c, focal) / c2).ln_1p())
        .sum()
}

/// The pixel residual of one correspondence and its two Jacobian rows with respect to the
/// left perturbation (w, v); None for a point not in front of the camera.
#[inline]
pub fn jacobian(
    pose: &Rigid,
    c: &Correspondence,
    focal: [f64; 2],
) -> Option<([f64; 2], [Vector6<f64>; 2])> {
    let (r, xc) = residual(pose, c, focal);
    if xc.z <= 1e-9 || c.bearing.z <= 1e-12 {
        return None;
    }
    let (x, y, z) = (xc.x, xc.y, xc.z);
    let iz = 1.0 / z;
    // d(residual)/d(x_cam), then d(x_cam)/d(w, v) = [-[x_cam]x, I].
    let du = [focal[0] * iz, 0.0, -focal[0] * x * iz * iz];
    let dv = [0.0, focal[1] * iz, -focal[1] * y * iz * iz];
    let row = |d: [f64; 3]| {
        Vector6::new(
            d[2] * y - d[1] * z,
            d[0] * z - d[2] * x,
            d[1] * x - d[0] * y,
            d[0],
            d[1],
            d[2],
        )
    };
    Some((r, [row(du), row(dv)]))
}

/// `pose` moved by the left perturbation (w, v).
pub fn step(pose: &Rigid, d: &Vector6<f64>) -> Rigid {
    let w = Vector3::new(d[0], d[1], d[2]);
    let v = Vector3::new(d[3], d[4], d[5]);
    let e = Rotation3::from_scaled_axis(w);
    Rigid {
        r: e * pose.r,
        t: e * pose.t + v,
    }
}

/// Refines `pose` on `corr` (ideally its inliers). The result never costs more than the start:
/// a perfect pose stays where it is.
pub fn refine_pose(
    pose: &Rigid,
    corr: &[Correspondence],
    focal: [f64; 2],
    opts: RefineOptions,
) -> Refined {
    let c2 = opts.loss_scale_px * opts.loss_scale_px;
    let initial_cost = cost(pose, corr, focal, opts.loss_scale_px);
    let mut current = *pose;
    let mut current_cost = initial_cost;
    let mut lambda = 1e-3;
    let mut iterations = 0;
    if corr.len() < 3 {
        return Refined {
            pose: current,
            initial_cost,
            cost: current_cost,
            iterations,
        };
    }
    while iterations < opts.max_iterations {
        iterations += 1;
        let mut h = Matrix6::<f64>::zeros();
        let mut g = Vector6::<f64>::zeros();
        for c in corr {
            let Some((r, [ju, jv])) = jacobian(&current, c, focal) else {
                continue;
            };
            let w = 1.0 / (1.0 + (r[0] * r[0] + r[1] * r[1]) / c2);
            h += (ju * ju.transpose() + jv * jv.transpose()) * w;
            g += (ju * r[0] + jv * r[1]) * w;
        }
        let mut accepted = false;
        while lambda < 1e12 {
            let mut damped = h;
            for i in 0..6 {
                damped[(i, i)] += lambda * h[(i, i)].max(1e-12);
            }
            let Some(d) = damped.cholesky().map(|ch| ch.solve(&(-g))) else {
                lambda *= 10.0;
                continue;
            };
            let candidate = step(&current, &d);
            let candidate_cost = cost(&candidate, corr, focal, opts.loss_scale_px);
            if candidate_cost < current_cost {
                let gain = current_cost - candidate_cost;
                current = candidate;
                current_cost = candidate_cost;
                lambda = (lambda / 10.0).max(1e-12);
                accepted = true;
                if d.norm() < 1e-12 || gain < 1e-12 * current_cost.max(1e-300) {
                    return Refined {
                        pose: current,
                        initial_cost,
                        cost: current_cost,
                        iterations,
                    };
                }
                break;
            }
            lambda *= 10.0;
        }
        if !accepted {
            break;
        }
    }
    Refined {
        pose: current,
        initial_cost,
        cost: current_cost,
        iterations,
    }
}

#[cfg(test)]
mod tests {
    use super::super::{Camera, testing};
    use super::*;
    use rand::Rng;

    fn scene(seed: u64, n: usize, noise_px: f64) -> (Rigid, Vec<Correspondence>, Camera) {
        let mut rng = testing::rng(seed);
        let cam = Camera::pinhole(640, 480, 525.0, 525.0, 320.0, 240.0);
        let pose = testing::pose(&mut rng);
        let corr = (0..n)
            .map(|_| {
                let p = testing::point_in_view(&mut rng, &pose, &cam);
                let px = cam.project(&pose.apply(&p)).unwrap();
                let noisy = [
                    px[0] + rng.random_range(-noise_px..=noise_px),
                    px[1] + rng.random_range(-noise_px..=noise_px),
                ];
                Correspondence {
                    bearing: cam.bearing(noisy),
                    point: p,
                }
            })
            .collect();
        (pose, corr, cam)
    }

    #[test]
    fn a_perfect_pose_stays_and_a_perturbed_one_comes_back() {
        let (truth, corr, cam) = scene(3, 200, 0.0);
        let focal = [cam.fx, cam.fy];
        let same = refine_pose(&truth, &corr, focal, RefineOptions::default());
        let (dt, dr) = same.pose.errors(&truth);
        assert!(dt < 1e-9 && dr < 1e-7, "{dt} {dr}");
        assert!(same.cost <= same.initial_cost);
        let off = step(&truth, &Vector6::new(0.02, -0.03, 0.01, 0.05, 0.04, -0.08));
        let back = refine_pose(&off, &corr, focal, RefineOptions::default());
        assert!(
            back.cost < back.initial_cost * 1e-6,
            "{} -> {}",
            back.initial_cost,
            back.cost
        );
        let (dt, dr) = back.pose.errors(&truth);
        assert!(dt < 1e-6 && dr < 1e-5, "{dt} {dr}");
    }

    #[test]
    fn with_noise_and_outliers_the_cost_decreases_and_the_pose_is_close() {
        let (truth, mut corr, cam) = scene(5, 300, 1.0);
        let mut rng = testing::rng(99);
        for c in corr.iter_mut().take(30) {
            c.point += Vector3::new(
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
                0.5,
            );
        }
        let off = step(&truth, &Vector6::new(0.01, 0.01, -0.01, 0.03, -0.02, 0.02));
        let r = refine_pose(&off, &corr, [cam.fx, cam.fy], RefineOptions::default());
        assert!(r.cost < r.initial_cost);
        let (dt, dr) = r.pose.errors(&truth);
        assert!(dt < 0.01 && dr < 0.1, "{dt} m {dr} deg");
    }
}
