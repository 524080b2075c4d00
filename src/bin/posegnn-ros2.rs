//! `posegnn-ros2`: a ROS 2 node (pure Rust, no ROS installation) that localizes a robot's
//! camera images through `posegnn-server` and publishes the verified pose with its covariance.
//! Built with `--features ros2`.

use std::net::IpAddr;
use std::time::Duration;

use anyhow::{Context, Result, bail};
use clap::{Parser, ValueEnum};
use posegnn::cli::LogFormat;
use posegnn::ros2::frames;
use posegnn::ros2::node::{self, Config, Mode, Transport};
use posegnn::ros2::output::PublishOptions;

#[derive(Clone, Copy, Debug, ValueEnum)]
enum ModeArg {
    /// Localize the next image after a trigger (`~/relocalize` service, `~/trigger` topic).
    OnDemand,
    /// Localize images as they come, at most --max-rate per second.
    Continuous,
}

#[derive(Clone, Copy, Debug, ValueEnum)]
enum TransportArg {
    /// sensor_msgs/Image on the image topic.
    Raw,
    /// sensor_msgs/CompressedImage on <image topic>/compressed.
    Compressed,
}

/// How service requests and replies are framed on the wire, by the peer's middleware.
#[derive(Clone, Copy, Debug, ValueEnum)]
enum MappingArg {
    /// Fast DDS, the ROS 2 default (RPC over DDS "enhanced": the request id in the sample).
    Fastdds,
    /// Cyclone DDS (a 16-byte header in the payload).
    Cyclone,
    /// RPC over DDS "basic" (RTI Connext with basic mapping).
    Basic,
}

/// Relocalize a robot's camera on its ROS 2 bus through posegnn-server.
#[derive(Parser)]
#[command(version)]
struct Args {
    /// posegnn-server address (`https://` with the TLS flags).
    #[arg(long, env = "POSEGNN_TARGET", default_value = "http://127.0.0.1:50051")]
    target: String,
    #[command(flatten)]
    tls: posegnn::cli::ClientTlsArgs,
    /// Bearer token for a server started with an auth token.
    #[arg(long, env = "POSEGNN_AUTH_TOKEN", hide_env_values = true)]
    token: Option<String>,
    /// Map id (empty: the server's only map).
    #[arg(long, env = "POSEGNN_MAP", default_value = "")]
    map: String,
    /// DDS domain.
    #[arg(long, env = "ROS_DOMAIN_ID", default_value_t = 0)]
    domain_id: u16,
    /// Node name.
    #[arg(long, default_value = "posegnn")]
    node_name: String,
    /// Node namespace (relative topic names resolve in it).
    #[arg(long, default_value = "/")]
    namespace: String,
    /// Local IP addresses DDS may use, comma-separated (default: every interface). Pin to
    /// 127.0.0.1 for a node and peers on one host.
    #[arg(long, env = "POSEGNN_ROS2_NETWORKS", value_delimiter = ',')]
    only_networks: Vec<IpAddr>,
    /// Service framing of the peer's middleware.
    #[arg(long, value_enum, default_value = "fastdds")]
    service_mapping: MappingArg,
    /// Image topic (raw images; compressed ones on <topic>/compressed).
    #[arg(long, default_value = "image")]
    image_topic: String,
    #[arg(long, value_enum, default_value = "raw")]
    image_transport: TransportArg,
    /// Camera info topic.
    #[arg(long, default_value = "camera_info")]
    camera_info_topic: String,
    /// The images are rectified (image_rect): intrinsics from camera_info's P, no distortion.
    #[arg(long)]
    rectified: bool,
    #[arg(long, value_enum, default_value = "on-demand")]
    mode: ModeArg,
    /// Continuous mode: most localizations per second.
    #[arg(long, default_value_t = 2.0)]
    max_rate: f64,
    /// How long a trigger waits for an image and its answer, seconds.
    #[arg(long, default_value_t = 5.0)]
    trigger_timeout: f64,
    /// Deadline of one Localize call, seconds.
    #[arg(long, default_value_t = 5.0)]
    call_timeout: f64,
    /// Frame id of the published poses.
    #[arg(long, default_value = "map")]
    map_frame: String,
    /// The robot's base frame (the published pose is this frame's).
    #[arg(long, default_value = "base_link")]
    base_frame: String,
    /// The odometry frame (for --broadcast-map-odom).
    #[arg(long, default_value = "odom")]
    odom_frame: String,
    /// The camera's optical frame in the base frame, "x y z qx qy qz qw" (default: looked up on
    /// /tf_static from the base frame to the image's frame_id; without either the camera's own
    /// pose is published).
    #[arg(long)]
    camera_in_base: Option<String>,
    /// The posegnn map's frame in the robot's map frame, "x y z qx qy qz qw" (identity).
    #[arg(long, default_value = "0 0 0 0 0 0 1")]
    map_to_posegnn: String,
    /// Also publish REFINED answers on /initialpose (off-diagonal covariance zeroed).
    #[arg(long)]
    publish_initialpose: bool,
    /// Publish coarse answers on ~/pose too (with their wide covariance).
    #[arg(long)]
    publish_coarse: bool,
    /// Broadcast map -> odom on /tf for REFINED answers (needs odom -> base on /tf).
    #[arg(long)]
    broadcast_map_odom: bool,
    /// Ask for the coarse pose only.
    #[arg(long)]
    skip_refinement: bool,
    /// Log format.
    #[arg(long, env = "POSEGNN_LOG_FORMAT", value_enum, default_value_t = LogFormat::Plain)]
    log_format: LogFormat,
}

fn main() -> Result<()> {
    let a = Args::parse();
    // RustDDS warns about every remote reader it has no route to yet, several times a second
    // during discovery: its errors only, unless RUST_LOG asks for more.
    posegnn::cli::init_logging_filtered(a.log_format, "info,rustdds=error");
    if !(a.max_rate.is_finite() && a.max_rate > 0.0) {
        bail!("--max-rate must be positive");
    }
    for (flag, v) in [
        ("--trigger-timeout", a.trigger_timeout),
        ("--call-timeout", a.call_timeout),
    ] {
        if !(v.is_finite() && v > 0.0) {
            bail!("{flag} must be a positive number of seconds");
        }
    }
    let camera_in_base = a
        .camera_in_base
        .as_deref()
        .map(frames::parse_transform)
        .transpose()
        .map_err(anyhow::Error::msg)
        .context("--camera-in-base")?;
    let map_from_posegnn = frames::parse_transform(&a.map_to_posegnn)
        .map_err(anyhow::Error::msg)
        .context("--map-to-posegnn")?;
    let config = Config {
        domain_id: a.domain_id,
        namespace: a.namespace,
        node_name: a.node_name,
        only_networks: (!a.only_networks.is_empty()).then_some(a.only_networks),
        service_mapping: match a.service_mapping {
            MappingArg::Fastdds => ros2_client::ServiceMapping::Enhanced,
            MappingArg::Cyclone => ros2_client::ServiceMapping::Cyclone,
            MappingArg::Basic => ros2_client::ServiceMapping::Basic,
        },
        map_id: a.map.clone(),
        image_topic: a.image_topic,
        transport: match a.image_transport {
            TransportArg::Raw => Transport::Raw,
            TransportArg::Compressed => Transport::Compressed,
        },
        camera_info_topic: a.camera_info_topic,
        rectified: a.rectified,
        mode: match a.mode {
            ModeArg::OnDemand => Mode::OnDemand,
            ModeArg::Continuous => Mode::Continuous,
        },
        max_rate: a.max_rate,
        trigger_timeout: Duration::from_secs_f64(a.trigger_timeout),
        call_timeout: Duration::from_secs_f64(a.call_timeout),
        publish: PublishOptions {
            map_frame: a.map_frame,
            odom_frame: a.odom_frame,
            publish_coarse: a.publish_coarse,
            initialpose: a.publish_initialpose,
        },
        base_frame: a.base_frame,
        camera_in_base,
        map_from_posegnn,
        broadcast_map_odom: a.broadcast_map_odom,
        skip_refinement: a.skip_refinement,
    };
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .worker_threads(2)
        .build()?;
    let map = a.map;
    runtime.block_on(async move {
        let client =
            posegnn::service::client::lazy(&a.target, &a.tls.tls(), a.token.as_deref(), &map)?;
        node::run(config, client, shutdown()).await?;
        Ok(())
    })
}

/// SIGINT or SIGTERM.
async fn shutdown() {
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending().await,
        }
    };
    tokio::select! {
        _ = tokio::signal::ctrl_c() => {}
        _ = term => {}
    }
}
