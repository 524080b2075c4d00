//! What the node publishes for one answer of the service: the pose of `base_link` (or of the
//! camera, without a base transform) in the robot's map frame with its covariance carried
//! through every frame change, `/initialpose` for REFINED answers, `map -> odom`, and the
//! status line. Pure: the node only sends what this returns.

use nalgebra::{Isometry3, Matrix6, Quaternion as NQuaternion, Translation3, UnitQuaternion};

use super::frames::{self, PoseCov, Transform};
use super::msg::{
    Header, Point, Pose, PoseWithCovariance, PoseWithCovarianceStamped, Quaternion, Time,
    TransformStamped,
};
use crate::service::proto;

/// The fixed transforms between the service's answer and the robot's frames.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrameChain {
    /// `T_posegnn_map<-robot_map`'s inverse: the posegnn map's pose in the robot's map frame
    /// (`T_map<-posegnn`), identity when the two are the same.
    pub map_from_posegnn: Transform,
    /// The image's optical frame in the frame the map's poses describe (`T_pose<-optical`, the
    /// map's `camera_to_pose`: identity unless the map was posed by another camera, such as
    /// 7-Scenes' depth camera).
    pub pose_from_optical: Transform,
    /// `base_link` in the image's optical frame (`T_optical<-base`); None publishes the
    /// optical frame's pose itself.
    pub optical_from_base: Option<Transform>,
}

/// How answers are published.
#[derive(Debug, Clone, PartialEq)]
pub struct PublishOptions {
    /// `header.frame_id` of every pose (the robot's map frame).
    pub map_frame: String,
    /// The odometry frame, for `map -> odom`.
    pub odom_frame: String,
    /// Publish answers that are not REFINED on `~/pose` too: the map's unverified pose or the
    /// coarse one, with its wide covariance.
    pub publish_coarse: bool,
    /// Also publish REFINED answers on `/initialpose`.
    pub initialpose: bool,
}

/// The messages for one answer.
#[derive(Debug, Clone, PartialEq)]
pub struct Outgoing {
    /// For `~/pose`: REFINED answers, and the others (unverified or coarse) when asked for.
    pub pose: Option<PoseWithCovarianceStamped>,
    /// For `/initialpose`: REFINED answers when asked for, the diagonal only.
    pub initialpose: Option<PoseWithCovarianceStamped>,
    /// `map -> odom`, when asked for, REFINED, and `odom -> base` known at the stamp.
    pub map_to_odom: Option<TransformStamped>,
    /// REFINED or not.
    pub refined: bool,
    /// The answer's status name (REFINED, TOO_FEW_INLIERS, ...).
    pub status: String,
    /// Why not REFINED, or empty.
    pub reason: String,
    /// Why nothing was published, when nothing was.
    pub withheld: Option<String>,
}

/// Why an answer could not be turned into messages at all.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum OutputError {
    /// No pose in the answer.
    #[error("the answer has no pose")]
    NoPose,
    /// A pose that is not a rigid transform.
    #[error("the answer's pose is not finite or its quaternion not unit length")]
    BadPose,
    /// A covariance of the wrong length.
    #[error("the answer's covariance has {0} values, not 36")]
    Covariance(usize),
    /// A covariance with NaN or infinity.
    #[error("the answer's covariance is not finite")]
    CovarianceNotFinite,
}

/// A service pose (camera-to-world of the map's pose frame) as a transform.
pub fn pose_of(p: &proto::Pose) -> Result<Transform, OutputError> {
    let t = p.position.as_ref().ok_or(OutputError::NoPose)?;
    let q = p.orientation.as_ref().ok_or(OutputError::NoPose)?;
    let quat = NQuaternion::new(q.w, q.x, q.y, q.z);
    let all = [t.x, t.y, t.z, q.w, q.x, q.y, q.z];
    if all.iter().any(|v| !v.is_finite()) || (quat.norm() - 1.0).abs() > 1e-6 {
        return Err(OutputError::BadPose);
    }
    Ok(Isometry3::from_parts(
        Translation3::new(t.x, t.y, t.z),
        UnitQuaternion::from_quaternion(quat),
    ))
}

/// The name of a refinement status.
pub fn status_name(r: Option<&proto::Refinement>) -> String {
    r.and_then(|r| proto::refinement::Status::try_from(r.status).ok())
        .map_or("UNSPECIFIED".to_string(), |s| {
            s.as_str_name().trim_start_matches("STATUS_").to_string()
        })
}

/// The messages for `answer` of an image stamped `stamp`; `odom_from_base` is `odom ->
/// base_link` at that stamp (from `/tf`) when `map -> odom` is wanted.
pub fn outgoing(
    answer: &proto::LocalizeResponse,
    stamp: Time,
    chain: &FrameChain,
    options: &PublishOptions,
    odom_from_base: Option<&Transform>,
) -> Result<Outgoing, OutputError> {
    let pose = pose_of(answer.pose.as_ref().ok_or(OutputError::NoPose)?)?;
    let cov = frames::from_rows(&answer.pose_covariance)
        .ok_or(OutputError::Covariance(answer.pose_covariance.len()))?;
    if cov.iter().any(|v| !v.is_finite()) {
        return Err(OutputError::CovarianceNotFinite);
    }
    let refinement = answer.refinement.as_ref();
    let refined = refinement.is_some_and(|r| r.status == proto::refinement::Status::Refined as i32);
    let status = status_name(refinement);
    let reason = if refined {
        String::new()
    } else {
        refinement.map_or(String::new(), |r| r.message.clone())
    };
    let right = match &chain.optical_from_base {
        Some(b) => chain.pose_from_optical * b,
        None => chain.pose_from_optical,
    };
    let robot = frames::change_frames(&PoseCov { pose, cov }, &chain.map_from_posegnn, &right);
    let header = Header {
        stamp,
        frame_id: options.map_frame.clone(),
    };
    let message = |c: Matrix6<f64>| PoseWithCovarianceStamped {
        header: header.clone(),
        pose: PoseWithCovariance {
            pose: ros_pose(&robot.pose),
            covariance: frames::to_rows(&c),
        },
    };
    let safe = frames::nav2_safe(&robot.cov).ok_or(OutputError::CovarianceNotFinite)?;
    let publish = refined || options.publish_coarse;
    let map_to_odom = match (refined, odom_from_base) {
        (true, Some(odom_base)) => Some(TransformStamped {
            header: header.clone(),
            child_frame_id: options.odom_frame.clone(),
            transform: ros_transform(&(robot.pose * odom_base.inverse())),
        }),
        _ => None,
    };
    Ok(Outgoing {
        pose: publish.then(|| message(safe)),
        initialpose: (refined && options.initialpose)
            .then(|| message(frames::diagonal_only(&safe))),
        map_to_odom,
        refined,
        status,
        reason,
        withheld: (!publish)
            .then(|| "a coarse answer (publish it with --publish-coarse)".to_string()),
    })
}

/// A transform as `geometry_msgs/Pose` (unit quaternion, w >= 0).
pub fn ros_pose(t: &Transform) -> Pose {
    let tr = ros_transform(t);
    Pose {
        position: tr.translation,
        orientation: tr.rotation,
    }
}

/// A transform as `geometry_msgs/Transform` (unit quaternion, w >= 0).
pub fn ros_transform(t: &Transform) -> super::msg::Transform {
    let mut q = t.rotation.into_inner().normalize();
    if q.w < 0.0 {
        q = -q;
    }
    super::msg::Transform {
        translation: Point {
            x: t.translation.x,
            y: t.translation.y,
            z: t.translation.z,
        },
        rotation: Quaternion {
            x: q.i,
            y: q.j,
            z: q.k,
            w: q.w,
        },
    }
}

/// A `geometry_msgs/Transform` as a transform; None when it is not finite or not unit.
pub fn from_ros(t: &super::msg::Transform) -> Option<Transform> {
    let p = t.translation;
    let q = t.rotation;
    frames::transform([p.x, p.y, p.z], [q.x, q.y, q.z, q.w])
}

#[cfg(test)]
mod tests {
    use super::*;

    fn answer(status: proto::refinement::Status, cov: Vec<f64>) -> proto::LocalizeResponse {
        let q = UnitQuaternion::from_euler_angles(0.1, -0.4, 1.2);
        proto::LocalizeResponse {
            pose: Some(proto::Pose {
                position: Some(proto::Vector3 {
                    x: 1.0,
                    y: 2.0,
                    z: 0.5,
                }),
                orientation: Some(proto::Quaternion {
                    w: q.w,
                    x: q.i,
                    y: q.j,
                    z: q.k,
                }),
            }),
            refinement: Some(proto::Refinement {
                status: status as i32,
                message: "why".into(),
                ..Default::default()
            }),
            pose_covariance: cov,
            ..Default::default()
        }
    }

    fn cov() -> Vec<f64> {
        let a = Matrix6::<f64>::from_fn(|i, k| (((i * 5 + k * 11) % 7) as f64 - 3.0) * 0.01);
        let c = a * a.transpose() + Matrix6::identity() * 1e-4;
        (0..36).map(|i| c[(i / 6, i % 6)]).collect()
    }

    fn options() -> PublishOptions {
        PublishOptions {
            map_frame: "map".into(),
            odom_frame: "odom".into(),
            publish_coarse: false,
            initialpose: true,
        }
    }

    fn chain() -> FrameChain {
        FrameChain {
            map_from_posegnn: frames::parse_transform(
                "1 0 0 0 0 0.7071067811865476 0.7071067811865476",
            )
            .unwrap(),
            pose_from_optical: frames::parse_transform("0.025 0 0.002 0.004 0.004 0.001 1")
                .unwrap(),
            // A camera looking forward from 0.3 m above the base: base axes in optical terms.
            optical_from_base: Some(
                frames::parse_transform("0 0 0 -0.5 0.5 -0.5 0.5")
                    .unwrap()
                    .inverse()
                    * frames::parse_transform("0 0 -0.3 0 0 0 1").unwrap(),
            ),
        }
    }

    fn check_nav2(m: &PoseWithCovarianceStamped) {
        let c = m.pose.covariance.concat();
        assert!(c.iter().all(|v| v.is_finite() && (0.0..=1e9).contains(v)));
        let q = m.pose.pose.orientation;
        let n = (q.x * q.x + q.y * q.y + q.z * q.z + q.w * q.w).sqrt();
        assert!((n - 1.0).abs() < 1e-4);
        assert!(!m.header.frame_id.is_empty());
    }

    #[test]
    fn refined_answers_are_published_in_the_robot_frames() {
        let a = answer(proto::refinement::Status::Refined, cov());
        let stamp = Time {
            sec: 1001,
            nanosec: 250_000_000,
        };
        let c = chain();
        let odom_base = frames::parse_transform("0.5 0.1 0 0 0 0.0998334 0.9950042").unwrap();
        let out = outgoing(&a, stamp, &c, &options(), Some(&odom_base)).unwrap();
        assert!(out.refined);
        let pose = out.pose.clone().unwrap();
        check_nav2(&pose);
        check_nav2(out.initialpose.as_ref().unwrap());
        assert_eq!(pose.header.stamp, stamp);
        assert_eq!(pose.header.frame_id, "map");
        // The pose is map <- posegnn * answer * pose <- optical * optical <- base.
        let p = pose_of(a.pose.as_ref().unwrap()).unwrap();
        let want = c.map_from_posegnn * p * c.pose_from_optical * c.optical_from_base.unwrap();
        let got = from_ros(&super::super::msg::Transform {
            translation: pose.pose.pose.position,
            rotation: pose.pose.pose.orientation,
        })
        .unwrap();
        assert!((got.to_homogeneous() - want.to_homogeneous()).abs().max() < 1e-9);
        // The covariance was carried, not copied: its trace of the rotation block is kept
        // (rotations preserve it) while the matrix itself changed.
        let c_in = Matrix6::from_row_slice(&a.pose_covariance);
        let c_out = Matrix6::from_fn(|i, k| pose.pose.covariance[i][k]);
        assert!(c_in != c_out);
        let init = out.initialpose.unwrap().pose.covariance;
        for (i, row) in init.iter().enumerate() {
            for (k, v) in row.iter().enumerate() {
                if i != k {
                    assert_eq!(*v, 0.0);
                } else {
                    assert_eq!(*v, pose.pose.covariance[i][i]);
                }
            }
        }
        // map -> odom composed with odom -> base gives the published base pose.
        let mo = from_ros(&out.map_to_odom.unwrap().transform).unwrap();
        assert!(
            ((mo * odom_base).to_homogeneous() - want.to_homogeneous())
                .abs()
                .max()
                < 1e-9
        );
    }

    #[test]
    fn coarse_answers_are_withheld_unless_asked_for() {
        let a = answer(proto::refinement::Status::TooFewInliers, cov());
        let out = outgoing(&a, Time::default(), &chain(), &options(), None).unwrap();
        assert!(out.pose.is_none() && out.initialpose.is_none() && out.map_to_odom.is_none());
        assert_eq!(out.status, "TOO_FEW_INLIERS");
        assert_eq!(out.reason, "why");
        assert!(out.withheld.is_some());
        let mut o = options();
        o.publish_coarse = true;
        let out = outgoing(&a, Time::default(), &chain(), &o, None).unwrap();
        check_nav2(out.pose.as_ref().unwrap());
        assert!(out.initialpose.is_none(), "never a coarse initial pose");
    }

    #[test]
    fn broken_answers_are_refused() {
        let a = answer(proto::refinement::Status::Refined, vec![0.0; 35]);
        assert_eq!(
            outgoing(&a, Time::default(), &chain(), &options(), None),
            Err(OutputError::Covariance(35))
        );
        let mut bad = cov();
        bad[7] = f64::INFINITY;
        let a = answer(proto::refinement::Status::Refined, bad);
        assert_eq!(
            outgoing(&a, Time::default(), &chain(), &options(), None),
            Err(OutputError::CovarianceNotFinite)
        );
        let mut a = answer(proto::refinement::Status::Refined, cov());
        a.pose = None;
        assert_eq!(
            outgoing(&a, Time::default(), &chain(), &options(), None),
            Err(OutputError::NoPose)
        );
    }
}
