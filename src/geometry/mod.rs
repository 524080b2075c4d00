//! Multi-view geometry on `nalgebra` types: cameras, the absolute pose of a camera from 2-D/3-D
//! correspondences (a minimal P3P solver inside LO-RANSAC, then non-linear refinement), and
//! points triangulated from several posed views. Pure functions, each checked on synthetic
//! cases with known answers.
//!
//! - [`camera`]: pinhole intrinsics with optional radial distortion, pixels <-> bearings;
//! - [`p3p`]: Lambda Twist (Persson & Nordberg, ECCV 2018), up to four poses from three points;
//! - [`refine`]: Levenberg-Marquardt on the reprojection error with a Cauchy loss;
//! - [`ransac`]: LO-RANSAC around both, adaptive iteration count;
//! - [`covariance`]: how certain a refined pose is, in ROS's `PoseWithCovariance` order;
//! - [`triangulate`]: DLT then Gauss-Newton, with the checks a map point must pass.
//!
//! Poses here are world-to-camera rigid motions ([`Rigid`]: `x_cam = r * x_world + t`), the
//! form the projection needs; [`Rigid::to_pose`] gives the camera-to-world [`Pose`] of the rest
//! of the crate.

pub mod camera;
pub mod covariance;
pub mod p3p;
pub mod ransac;
pub mod refine;
pub mod triangulate;

use nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector3};

use crate::pose::{Pose, PoseError};

pub use camera::Camera;

/// A world-to-camera rigid motion: `x_cam = r * x_world + t`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Rigid {
    /// Rotation from world to camera axes.
    pub r: Rotation3<f64>,
    /// The world origin in camera coordinates.
    pub t: Vector3<f64>,
}

impl Rigid {
    /// The identity (camera at the world origin, axes aligned).
    pub fn identity() -> Self {
        Self {
            r: Rotation3::identity(),
            t: Vector3::zeros(),
        }
    }

    /// A world point in camera coordinates.
    #[inline]
    pub fn apply(&self, x: &Vector3<f64>) -> Vector3<f64> {
        self.r * x + self.t
    }

    /// The camera centre in world coordinates: -r^T t.
    pub fn center(&self) -> Vector3<f64> {
        -(self.r.transpose() * self.t)
    }

    /// The inverse motion (camera-to-world as a rigid motion).
    pub fn inverse(&self) -> Self {
        let r = self.r.transpose();
        Self {
            r,
            t: -(r * self.t),
        }
    }

    /// `self` after `first`: x -> self(first(x)).
    pub fn compose(&self, first: &Rigid) -> Self {
        Self {
            r: self.r * first.r,
            t: self.r * first.t + self.t,
        }
    }

    /// From a camera-to-world [`Pose`].
    pub fn from_pose(pose: &Pose) -> Self {
        let [w, x, y, z] = pose.rotation;
        let q = UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(w, x, y, z));
        let cam_to_world = q.to_rotation_matrix();
        let r = cam_to_world.transpose();
        let c = Vector3::from(pose.position);
        Self { r, t: -(r * c) }
    }

    /// The camera-to-world [`Pose`] (w >= 0).
    pub fn to_pose(&self) -> Result<Pose, PoseError> {
        let q = UnitQuaternion::from_rotation_matrix(&self.r.transpose());
        let c = self.center();
        Pose::new([c.x, c.y, c.z], [q.w, q.i, q.j, q.k])
    }

    /// From a row-major 4x4 world-to-camera matrix whose rotation block is orthonormal.
    pub fn from_matrix(m: &[[f64; 4]; 4]) -> Self {
        let r = Matrix3::from_fn(|i, j| m[i][j]);
        Self {
            r: Rotation3::from_matrix_unchecked(r),
            t: Vector3::new(m[0][3], m[1][3], m[2][3]),
        }
    }

    /// The row-major 4x4 matrix.
    pub fn to_matrix(&self) -> [[f64; 4]; 4] {
        let r = self.r.matrix();
        std::array::from_fn(|i| {
            if i == 3 {
                [0.0, 0.0, 0.0, 1.0]
            } else {
                [r[(i, 0)], r[(i, 1)], r[(i, 2)], self.t[i]]
            }
        })
    }

    /// Distance between camera centres, and rotation angle between the two in degrees.
    pub fn errors(&self, other: &Rigid) -> (f64, f64) {
        let dt = (self.center() - other.center()).norm();
        // From the relative rotation's quaternion by atan2: acos of the trace loses ~1e-8 rad
        // near zero and can leave its domain.
        let q = UnitQuaternion::from_rotation_matrix(&(self.r * other.r.transpose()));
        let dr = 2.0 * q.imag().norm().atan2(q.w.abs());
        (dt, dr.to_degrees())
    }
}

/// Why a geometric estimate could not be made.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum GeometryError {
    /// Fewer correspondences than the estimate needs.
    #[error("{got} correspondences, at least {need} needed")]
    TooFew {
        /// Given.
        got: usize,
        /// Needed.
        need: usize,
    },
    /// The inputs do not fit together (lengths, non-finite values).
    #[error("bad input: {0}")]
    BadInput(String),
    /// No sample gave a pose (degenerate configuration: collinear points, all behind the
    /// camera, pure outliers).
    #[error("no pose explains {0} correspondences")]
    NoModel(usize),
}

/// A 2-D/3-D correspondence: a unit bearing in the camera frame (from the pixel, undistorted)
/// and a world point.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Correspondence {
    /// Unit direction of the pixel's ray in camera coordinates.
    pub bearing: Vector3<f64>,
    /// The 3-D point in world coordinates.
    pub point: Vector3<f64>,
}

#[cfg(test)]
pub(crate) mod testing {
    //! Synthetic scenes with known answers, shared by the solvers' tests.
    use super::*;
    use rand::{Rng, SeedableRng, rngs::StdRng};

    /// A seeded generator.
    pub fn rng(seed: u64) -> StdRng {
        StdRng::seed_from_u64(seed)
    }

    /// A random rotation (uniform enough for tests: a random unit quaternion).
    pub fn rotation(rng: &mut StdRng) -> Rotation3<f64> {
        let q = nalgebra::Quaternion::new(
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
        );
        UnitQuaternion::from_quaternion(q).to_rotation_matrix()
    }

    /// A random camera looking at the world origin region from 2-6 m away.
    pub fn pose(rng: &mut StdRng) -> Rigid {
        Rigid {
            r: rotation(rng),
            t: Vector3::new(
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
                rng.random_range(2.0..6.0),
            ),
        }
    }

    /// A world point whose camera coordinates lie inside the view of `camera` at depth 1-8 m.
    pub fn point_in_view(rng: &mut StdRng, pose: &Rigid, camera: &Camera) -> Vector3<f64> {
        let z = rng.random_range(1.0..8.0);
        let u = rng.random_range(0.0..camera.width as f64);
        let v = rng.random_range(0.0..camera.height as f64);
        let b = camera.bearing([u, v]);
        let xc = b / b.z * z;
        pose.inverse().apply(&xc)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rigid_round_trips_through_pose_and_matrix() {
        let mut rng = testing::rng(1);
        for _ in 0..20 {
            let g = testing::pose(&mut rng);
            let back = Rigid::from_pose(&g.to_pose().unwrap());
            let (dt, dr) = g.errors(&back);
            assert!(dt < 1e-12 && dr < 1e-9, "{dt} {dr}");
            let m = Rigid::from_matrix(&g.to_matrix());
            assert!((m.t - g.t).norm() < 1e-15);
            let p = Vector3::new(0.3, -1.2, 4.0);
            assert!((g.inverse().apply(&g.apply(&p)) - p).norm() < 1e-12);
            assert!((g.compose(&g.inverse()).t).norm() < 1e-12);
            // The centre projects to the camera's origin.
            assert!(g.apply(&g.center()).norm() < 1e-12);
        }
    }
}
