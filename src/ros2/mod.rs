//! `posegnn-ros2`: the service on a robot's ROS 2 bus. Images and camera info in, one gRPC call
//! to `posegnn-server` per frame it decides to localize, the verified pose out as
//! `PoseWithCovarianceStamped` in the robot's frames. The messages, the inputs' conversion, the
//! frame changes and what to publish are plain modules (tested without DDS); `node` wires them
//! to ros2-client and is built with the `ros2` feature only.

pub mod frames;
pub mod input;
pub mod msg;
#[cfg(feature = "ros2")]
pub mod node;
pub mod output;
