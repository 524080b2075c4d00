//! A 3-D point from its observations in several posed views: the linear (DLT) estimate, then
//! Gauss-Newton on the reprojection error, then the checks a map point must pass (seen from
//! far enough apart, in front of every camera, close to every observation).

use nalgebra::{Matrix3, Matrix4, SymmetricEigen, Vector3};

use super::Rigid;

/// One observation of a point: the view's world-to-camera pose, the unit bearing of the pixel
/// and the view's focal lengths (to measure errors in pixels).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct View {
    /// World-to-camera pose of the view.
    pub pose: Rigid,
    /// Unit direction of the observation in the view's camera frame.
    pub bearing: Vector3<f64>,
    /// The view's focal lengths, pixels.
    pub focal: [f64; 2],
}

/// What a map point must satisfy.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PointChecks {
    /// Views at least.
    pub min_views: usize,
    /// The widest angle between two of its rays, at least, degrees.
    pub min_angle_deg: f64,
    /// Reprojection error in every view, at most, pixels.
    pub max_reprojection_px: f64,
}

impl Default for PointChecks {
    fn default() -> Self {
        Self {
            min_views: 2,
            min_angle_deg: 2.0,
            max_reprojection_px: 4.0,
        }
    }
}

/// Why a point was not kept.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum Rejected {
    /// Too few views.
    #[error("{0} views")]
    TooFewViews(usize),
    /// The linear system had no finite solution (parallel rays from one centre).
    #[error("no finite solution")]
    Degenerate,
    /// The rays meet at too small an angle: depth is ill-determined.
    #[error("triangulation angle {0:.2} deg")]
    SmallAngle(f64),
    /// Behind a camera that observes it.
    #[error("behind a camera")]
    BehindCamera,
    /// Too far from an observation.
    #[error("reprojection error {0:.2} px")]
    Reprojection(f64),
}

/// The linear estimate: the point minimising the algebraic error of x (P3 X) - (P1 X) = 0 and
/// y (P3 X) - (P2 X) = 0 over the views, P = [R | t], (x, y) = the bearing's image coordinates.
pub fn dlt(views: &[View]) -> Option<Vector3<f64>> {
    let mut ata = Matrix4::<f64>::zeros();
    for v in views {
        if v.bearing.z <= 1e-12 {
            return None;
        }
        let (x, y) = (v.bearing.x / v.bearing.z, v.bearing.y / v.bearing.z);
        let r = v.pose.r.matrix();
        let row = |i: usize| nalgebra::Vector4::new(r[(i, 0)], r[(i, 1)], r[(i, 2)], v.pose.t[i]);
        let (p1, p2, p3) = (row(0), row(1), row(2));
        for a in [p3 * x - p1, p3 * y - p2] {
            ata += a * a.transpose();
        }
    }
    let eig = SymmetricEigen::new(ata);
    let k = eig.eigenvalues.imin();
    let h = eig.eigenvectors.column(k);
    if h[3].abs() < 1e-12 {
        return None;
    }
    let p = Vector3::new(h[0] / h[3], h[1] / h[3], h[2] / h[3]);
    p.iter().all(|v| v.is_finite()).then_some(p)
}

/// Pixel residual of `p` in one view.
fn residual(v: &View, p: &Vector3<f64>) -> Option<([f64; 2], Vector3<f64>)> {
    let xc = v.pose.apply(p);
    if xc.z <= 1e-9 {
        return None;
    }
    Some((
        [
            v.focal[0] * (xc.x / xc.z - v.bearing.x / v.bearing.z),
            v.focal[1] * (xc.y / xc.z - v.bearing.y / v.bearing.z),
        ],
        xc,
    ))
}

/// Gauss-Newton on the sum of squared pixel errors, from `p`.
pub fn refine_point(views: &[View], mut p: Vector3<f64>, iterations: usize) -> Vector3<f64> {
    for _ in 0..iterations {
        let mut h = Matrix3::<f64>::zeros();
        let mut g = Vector3::<f64>::zeros();
        for v in views {
            let Some((r, xc)) = residual(v, &p) else {
                return p;
            };
            let iz = 1.0 / xc.z;
            // d(residual)/d(x_cam), times d(x_cam)/dp = R.
            let rm = v.pose.r.matrix();
            let du =
                nalgebra::RowVector3::new(v.focal[0] * iz, 0.0, -v.focal[0] * xc.x * iz * iz) * rm;
            let dv =
                nalgebra::RowVector3::new(0.0, v.focal[1] * iz, -v.focal[1] * xc.y * iz * iz) * rm;
            h += du.transpose() * du + dv.transpose() * dv;
            g += du.transpose() * r[0] + dv.transpose() * r[1];
        }
        let Some(step) = h.cholesky().map(|c| c.solve(&g)) else {
            return p;
        };
        p -= step;
        if step.norm() < 1e-12 * (1.0 + p.norm()) {
            break;
        }
    }
    p
}

/// The widest angle, degrees, between the rays from two views' centres to `p`.
pub fn angle_deg(views: &[View], p: &Vector3<f64>) -> f64 {
    let rays: Vec<Vector3<f64>> = views
        .iter()
        .map(|v| (p - v.pose.center()).normalize())
        .collect();
    let mut widest = 0f64;
    for (i, a) in rays.iter().enumerate() {
        for b in &rays[i + 1..] {
            widest = widest.max(a.dot(b).clamp(-1.0, 1.0).acos());
        }
    }
    widest.to_degrees()
}

/// A point seen in `views`, refined and checked.
pub fn triangulate(views: &[View], checks: &PointChecks) -> Result<Vector3<f64>, Rejected> {
    if views.len() < checks.min_views.max(2) {
        return Err(Rejected::TooFewViews(views.len()));
    }
    let p = dlt(views).ok_or(Rejected::Degenerate)?;
    let p = refine_point(views, p, 5);
    let angle = angle_deg(views, &p);
    if angle.is_nan() || angle < checks.min_angle_deg {
        return Err(Rejected::SmallAngle(angle));
    }
    for v in views {
        let (r, _) = residual(v, &p).ok_or(Rejected::BehindCamera)?;
        let e = (r[0] * r[0] + r[1] * r[1]).sqrt();
        if e.is_nan() || e > checks.max_reprojection_px {
            return Err(Rejected::Reprojection(e));
        }
    }
    Ok(p)
}

#[cfg(test)]
mod tests {
    use super::super::{Camera, testing};
    use super::*;
    use rand::Rng;

    #[test]
    fn noise_free_views_give_the_point_and_noisy_ones_a_close_one() {
        let cam = Camera::pinhole(640, 480, 525.0, 525.0, 320.0, 240.0);
        let mut rng = testing::rng(11);
        for noise in [0.0, 0.5] {
            for _ in 0..50 {
                let p = Vector3::new(
                    rng.random_range(-1.0..1.0),
                    rng.random_range(-1.0..1.0),
                    rng.random_range(2.0..4.0),
                );
                // Three cameras 20-40 cm apart looking down +z at the point's region.
                let views: Vec<View> = (0..3)
                    .map(|k| {
                        let c =
                            Vector3::new(0.2 * k as f64 - 0.2, rng.random_range(-0.1..0.1), 0.0);
                        let pose = Rigid {
                            r: nalgebra::Rotation3::identity(),
                            t: -c,
                        };
                        let px = cam.project(&pose.apply(&p)).unwrap();
                        let px = [
                            px[0] + rng.random_range(-noise..=noise),
                            px[1] + rng.random_range(-noise..=noise),
                        ];
                        View {
                            pose,
                            bearing: cam.bearing(px),
                            focal: [cam.fx, cam.fy],
                        }
                    })
                    .collect();
                let got = triangulate(&views, &PointChecks::default()).unwrap();
                // Depth uncertainty of a 0.4 m baseline: z^2 noise / (f b); three sigmas.
                let tol = if noise == 0.0 {
                    1e-9
                } else {
                    3.0 * p.z * p.z * noise / (cam.fx * 0.4)
                };
                assert!(
                    (got - p).norm() < tol,
                    "noise {noise}: {} off",
                    (got - p).norm()
                );
            }
        }
    }

    #[test]
    fn points_failing_a_check_are_rejected_with_the_reason() {
        let cam = Camera::pinhole(640, 480, 525.0, 525.0, 320.0, 240.0);
        let p = Vector3::new(0.1, 0.2, 5.0);
        let view = |cx: f64, px_off: f64| {
            let pose = Rigid {
                r: nalgebra::Rotation3::identity(),
                t: Vector3::new(-cx, 0.0, 0.0),
            };
            let px = cam.project(&pose.apply(&p)).unwrap();
            View {
                pose,
                bearing: cam.bearing([px[0] + px_off, px[1]]),
                focal: [cam.fx, cam.fy],
            }
        };
        let checks = PointChecks::default();
        assert_eq!(
            triangulate(&[view(0.0, 0.0)], &checks),
            Err(Rejected::TooFewViews(1))
        );
        // 1 cm baseline at 5 m: 0.11 deg.
        assert!(matches!(
            triangulate(&[view(0.0, 0.0), view(0.01, 0.0)], &checks),
            Err(Rejected::SmallAngle(_))
        ));
        // Observations that disagree by 40 px: no point is within 4 px of all three.
        let r = triangulate(&[view(-0.5, 0.0), view(0.0, 40.0), view(0.5, 0.0)], &checks);
        assert!(matches!(r, Err(Rejected::Reprojection(_))), "{r:?}");
        // Two cameras facing away from each other's point: behind one of them.
        let front = view(0.0, 0.0);
        let turned = View {
            pose: Rigid {
                r: nalgebra::Rotation3::from_axis_angle(&Vector3::y_axis(), std::f64::consts::PI),
                t: Vector3::new(0.0, 0.0, 1.0),
            },
            bearing: Vector3::new(0.0, 0.0, 1.0),
            focal: [cam.fx, cam.fy],
        };
        assert!(triangulate(&[front, turned], &checks).is_err());
    }
}
