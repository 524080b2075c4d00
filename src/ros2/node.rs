//! The node itself: DDS entities on ros2-client (RustDDS), the frames in, one gRPC call at a
//! time to `posegnn-server`, the answers out. Everything it decides is in the pure modules
//! beside it (`input`, `output`, `frames`); this file only wires them to the bus.

use std::net::IpAddr;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use futures::StreamExt;
use ros2_client::dds::rustdds::DomainParticipantBuilder;
use ros2_client::qos::{Durability, History, WhenFull};
use ros2_client::{
    Context, MessageTypeName, Name, NodeName, NodeOptions, QosProfile, ServiceMapping,
    ServiceTypeName,
};
use tokio::sync::mpsc;

use super::frames::{self, History as TfHistory, StaticTree, Transform};
use super::input::{self, InputError};
use super::msg::{
    self, CameraInfo, CompressedImage, DiagnosticArray, DiagnosticStatus, Empty, Header, Image,
    KeyValue, PoseWithCovarianceStamped, TfMessage, Time, TriggerRequest, TriggerResponse,
};
use super::output::{self, FrameChain, PublishOptions};
use crate::service::client::Client;
use crate::service::proto;

/// When the node localizes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mode {
    /// After a trigger (the `~/relocalize` service or the `~/trigger` topic): the next image.
    OnDemand,
    /// Every image, at most `max_rate` per second.
    Continuous,
}

/// How the node reads images.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Transport {
    /// `sensor_msgs/Image` on the image topic.
    Raw,
    /// `sensor_msgs/CompressedImage` on `<image topic>/compressed`.
    Compressed,
}

/// Everything the node is told (the binary's flags).
#[derive(Debug, Clone)]
pub struct Config {
    /// DDS domain (`ROS_DOMAIN_ID`).
    pub domain_id: u16,
    /// The node's namespace.
    pub namespace: String,
    /// The node's name.
    pub node_name: String,
    /// Only these local addresses carry DDS traffic (None: every interface).
    pub only_networks: Option<Vec<IpAddr>>,
    /// How service requests are framed (by the peer's middleware).
    pub service_mapping: ServiceMapping,
    /// The map to localize in (empty: the server's only map).
    pub map_id: String,
    /// Topic of raw images (compressed ones on `<topic>/compressed`).
    pub image_topic: String,
    /// Raw or compressed images.
    pub transport: Transport,
    /// Topic of the camera info.
    pub camera_info_topic: String,
    /// The image is rectified: intrinsics from `p`, no distortion.
    pub rectified: bool,
    /// When to localize.
    pub mode: Mode,
    /// Continuous mode: most calls per second.
    pub max_rate: f64,
    /// How long a trigger waits for an image and its answer.
    pub trigger_timeout: Duration,
    /// Deadline of one Localize call.
    pub call_timeout: Duration,
    /// What to publish.
    pub publish: PublishOptions,
    /// The robot's base frame (the published pose is this frame's).
    pub base_frame: String,
    /// `T_base<-optical` given on the command line; otherwise looked up on `/tf_static`.
    pub camera_in_base: Option<Transform>,
    /// `T_map<-posegnn`.
    pub map_from_posegnn: Transform,
    /// Broadcast `map -> odom` on `/tf`.
    pub broadcast_map_odom: bool,
    /// Ask the service for the coarse pose only.
    pub skip_refinement: bool,
}

/// Why the node could not start.
#[derive(Debug, thiserror::Error)]
pub enum NodeError {
    /// A DDS entity could not be made.
    #[error("DDS: {0}")]
    Dds(String),
    /// A topic or node name ROS does not allow.
    #[error("invalid ROS name {name:?}: {reason}")]
    Name {
        /// The resolved name.
        name: String,
        /// Why not.
        reason: String,
    },
}

fn dds<E: std::fmt::Debug>(e: E) -> NodeError {
    NodeError::Dds(format!("{e:?}"))
}

/// A ROS name resolved against the node, as ros2-client's `Name`.
fn name(config: &Config, topic: &str) -> Result<Name, NodeError> {
    let full = frames::resolve_name(topic, &config.namespace, &config.node_name);
    let (ns, base) = full.rsplit_once('/').unwrap_or(("", full.as_str()));
    let ns = if ns.is_empty() { "/" } else { ns };
    Name::new(ns, base).map_err(|e| NodeError::Name {
        name: full.clone(),
        reason: format!("{e:?}"),
    })
}

/// Makes the node's topics, subscriptions and publishers by ROS name and message type.
struct Ends<'a> {
    node: &'a mut ros2_client::Node,
    config: &'a Config,
}

impl Ends<'_> {
    fn topic(
        &self,
        topic: &str,
        (package, ty): (&str, &str),
        qos: &QosProfile,
    ) -> Result<ros2_client::dds::rustdds::Topic, NodeError> {
        self.node
            .create_topic(
                &name(self.config, topic)?,
                MessageTypeName::new(package, ty),
                qos,
            )
            .map_err(dds)
    }

    fn subscribe<T: 'static>(
        &mut self,
        topic: &str,
        ty: (&str, &str),
        qos: &QosProfile,
    ) -> Result<ros2_client::Subscription<T>, NodeError> {
        let t = self.topic(topic, ty, qos)?;
        self.node.create_subscription::<T>(&t, None).map_err(dds)
    }

    fn publisher<T: serde::Serialize>(
        &mut self,
        topic: &str,
        ty: (&str, &str),
        qos: &QosProfile,
    ) -> Result<ros2_client::Publisher<T>, NodeError> {
        let t = self.topic(topic, ty, qos)?;
        self.node.create_publisher::<T>(&t, None).map_err(dds)
    }
}

const SENSOR_QOS: QosProfile =
    QosProfile::subscription_default().history(History::KeepLast { depth: 5 });
const RELIABLE_QOS: QosProfile = QosProfile::publisher_default()
    .reliability_reliable(WhenFull::DEFAULT)
    .durability(Durability::Volatile)
    .history(History::KeepLast { depth: 10 });

/// An image received, the newest only.
enum Frame {
    Raw(Image),
    Compressed(CompressedImage),
}

impl Frame {
    fn header(&self) -> &Header {
        match self {
            Frame::Raw(i) => &i.header,
            Frame::Compressed(i) => &i.header,
        }
    }
}

/// A trigger waiting for an answer: a service request (answered) or a topic message (not).
struct Trigger {
    request: Option<ros2_client::service::RmwRequestId>,
    deadline: Instant,
}

/// What a finished call reports to the loop.
struct Done {
    stamp: Time,
    camera_frame: String,
    received: Instant,
    round_trip: Duration,
    result: Result<proto::LocalizeResponse, tonic::Status>,
}

/// The node's counters and last outcome, for the status topic.
#[derive(Default)]
struct Stats {
    frames: u64,
    dropped: u64,
    calls: u64,
    refined: u64,
    published: u64,
}

fn now_stamp() -> Time {
    let ns = SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as i64);
    Time::from_nanos(ns)
}

/// Runs the node until `shutdown` resolves.
pub async fn run(
    config: Config,
    client: Client,
    shutdown: impl std::future::Future<Output = ()>,
) -> Result<(), NodeError> {
    let mut builder = DomainParticipantBuilder::new(config.domain_id);
    if let Some(nets) = &config.only_networks {
        builder = builder.with_only_networks(nets.iter().copied());
    }
    let participant = builder.build().map_err(dds)?;
    let context = Context::from_domain_participant(participant).map_err(dds)?;
    let node_name =
        NodeName::new(&config.namespace, &config.node_name).map_err(|e| NodeError::Name {
            name: config.node_name.clone(),
            reason: format!("{e:?}"),
        })?;
    let mut node = context
        .new_node(node_name, NodeOptions::new().enable_rosout(false))
        .map_err(dds)?;
    let spinner = node.spinner().map_err(dds)?;
    tokio::spawn(spinner.spin());

    let tf_static_qos = QosProfile::publisher_default()
        .durability(Durability::TransientLocal)
        .history(History::KeepLast { depth: 100 });
    let tf_in_qos = QosProfile::subscription_default().history(History::KeepLast { depth: 100 });
    let mut ends = Ends {
        node: &mut node,
        config: &config,
    };

    // Inputs.
    let (raw_sub, compressed_sub) = match config.transport {
        Transport::Raw => (
            Some(ends.subscribe::<Image>(&config.image_topic, msg::names::IMAGE, &SENSOR_QOS)?),
            None,
        ),
        Transport::Compressed => {
            let topic = format!("{}/compressed", config.image_topic.trim_end_matches('/'));
            let sub = ends.subscribe::<CompressedImage>(
                &topic,
                msg::names::COMPRESSED_IMAGE,
                &SENSOR_QOS,
            )?;
            (None, Some(sub))
        }
    };
    let info_sub = ends.subscribe::<CameraInfo>(
        &config.camera_info_topic,
        msg::names::CAMERA_INFO,
        &SENSOR_QOS,
    )?;
    let trigger_sub = ends.subscribe::<Empty>("~/trigger", msg::names::EMPTY, &RELIABLE_QOS)?;
    let tf_static_sub =
        ends.subscribe::<TfMessage>("/tf_static", msg::names::TF_MESSAGE, &tf_static_qos)?;
    let tf_sub = ends.subscribe::<TfMessage>("/tf", msg::names::TF_MESSAGE, &tf_in_qos)?;
    let (srv_pkg, srv_ty) = msg::names::TRIGGER;
    let server = ends
        .node
        .create_server::<TriggerRequest, TriggerResponse>(
            config.service_mapping,
            &name(&config, "~/relocalize")?,
            &ServiceTypeName::new(srv_pkg, srv_ty),
            RELIABLE_QOS,
            RELIABLE_QOS,
        )
        .map_err(dds)?;

    // Outputs.
    let pose = msg::names::POSE_WITH_COVARIANCE_STAMPED;
    let pose_pub = ends.publisher::<PoseWithCovarianceStamped>("~/pose", pose, &RELIABLE_QOS)?;
    let initial_pub = if config.publish.initialpose {
        Some(ends.publisher::<PoseWithCovarianceStamped>("/initialpose", pose, &RELIABLE_QOS)?)
    } else {
        None
    };
    let diag_pub = ends.publisher::<DiagnosticArray>(
        "/diagnostics",
        msg::names::DIAGNOSTIC_ARRAY,
        &RELIABLE_QOS,
    )?;
    let tf_pub = if config.broadcast_map_odom {
        let qos = RELIABLE_QOS.history(History::KeepLast { depth: 100 });
        Some(ends.publisher::<TfMessage>("/tf", msg::names::TF_MESSAGE, &qos)?)
    } else {
        None
    };

    // ros2-client's streams are not Unpin; select! polls them by reference.
    let mut raw_stream = raw_sub.as_ref().map(|s| Box::pin(s.async_stream()));
    let mut compressed_stream = compressed_sub.as_ref().map(|s| Box::pin(s.async_stream()));
    let mut info_stream = Box::pin(info_sub.async_stream());
    let mut trigger_stream = Box::pin(trigger_sub.async_stream());
    let mut tf_static_stream = Box::pin(tf_static_sub.async_stream());
    let mut tf_stream = Box::pin(tf_sub.async_stream());
    let mut request_stream = Box::pin(server.receive_request_stream());
    let (done_tx, mut done_rx) = mpsc::channel::<Done>(4);
    let mut tick = tokio::time::interval(Duration::from_millis(100));
    tokio::pin!(shutdown);

    let mut state = State {
        config: &config,
        client,
        map_info: None,
        camera_info: None,
        tree: StaticTree::default(),
        odom: TfHistory::new(200),
        waiting: Vec::new(),
        in_call: Vec::new(),
        busy: false,
        last_start: None,
        stats: Stats::default(),
        last_status: None,
    };
    tracing::info!(
        node = %node_path(&config),
        domain = config.domain_id,
        mode = ?config.mode,
        "posegnn-ros2 running"
    );
    let mut last_diag = Instant::now();
    loop {
        tokio::select! {
            _ = &mut shutdown => break,
            Some(m) = next(&mut raw_stream) => {
                if let Ok((img, _)) = m { state.on_frame(Frame::Raw(img), &done_tx); }
            }
            Some(m) = next(&mut compressed_stream) => {
                if let Ok((img, _)) = m { state.on_frame(Frame::Compressed(img), &done_tx); }
            }
            Some(m) = info_stream.next() => {
                if let Ok((info, _)) = m { state.camera_info = Some(info); }
            }
            Some(m) = trigger_stream.next() => {
                if m.is_ok() { state.trigger(None); }
            }
            Some(m) = request_stream.next() => {
                match m {
                    Ok((id, _)) => state.trigger(Some(id)),
                    Err(e) => tracing::warn!("a relocalize request could not be read: {e:?}"),
                }
            }
            Some(m) = tf_static_stream.next() => {
                if let Ok((tf, _)) = m { state.on_tf_static(&tf); }
            }
            Some(m) = tf_stream.next() => {
                if let Ok((tf, _)) = m { state.on_tf(&tf); }
            }
            Some(done) = done_rx.recv() => {
                let replies = state.on_done(done, &pose_pub, initial_pub.as_ref(), tf_pub.as_ref(), &diag_pub).await;
                for (id, resp) in replies {
                    if let Err(e) = server.async_send_response(id, resp).await {
                        tracing::warn!("a relocalize reply could not be sent: {e:?}");
                    }
                }
                last_diag = Instant::now();
            }
            _ = tick.tick() => {
                for (id, resp) in state.expire() {
                    if let Err(e) = server.async_send_response(id, resp).await {
                        tracing::warn!("a relocalize reply could not be sent: {e:?}");
                    }
                }
                if last_diag.elapsed() >= Duration::from_secs(1) {
                    let status = state.idle_status();
                    publish_diag(&diag_pub, status);
                    last_diag = Instant::now();
                }
            }
        }
    }
    tracing::info!("posegnn-ros2 stopping");
    Ok(())
}

/// The next item of an optional stream (pending forever when there is none).
async fn next<S: futures::Stream + Unpin>(s: &mut Option<S>) -> Option<S::Item> {
    match s {
        Some(s) => s.next().await,
        None => std::future::pending().await,
    }
}

fn publish_diag(p: &ros2_client::Publisher<DiagnosticArray>, status: DiagnosticStatus) {
    let msg = DiagnosticArray {
        header: Header {
            stamp: now_stamp(),
            frame_id: String::new(),
        },
        status: vec![status],
    };
    if let Err(e) = p.publish(msg) {
        tracing::warn!("diagnostics not published: {e:?}");
    }
}

/// The node's full name, e.g. `/posegnn`.
fn node_path(config: &Config) -> String {
    frames::resolve_name(&config.node_name, &config.namespace, "")
}

fn kv(key: &str, value: impl ToString) -> KeyValue {
    KeyValue {
        key: key.to_string(),
        value: value.to_string(),
    }
}

/// The loop's state between events.
struct State<'a> {
    config: &'a Config,
    client: Client,
    map_info: Option<proto::MapInfo>,
    camera_info: Option<CameraInfo>,
    tree: StaticTree,
    odom: TfHistory,
    /// Triggers waiting for the next image.
    waiting: Vec<Trigger>,
    /// Triggers the call in flight will answer.
    in_call: Vec<Trigger>,
    busy: bool,
    last_start: Option<Instant>,
    stats: Stats,
    /// The last outcome (level, message), repeated by the idle status.
    last_status: Option<(u8, String)>,
}

impl State<'_> {
    fn trigger(&mut self, request: Option<ros2_client::service::RmwRequestId>) {
        self.waiting.push(Trigger {
            request,
            deadline: Instant::now() + self.config.trigger_timeout,
        });
    }

    fn wants_frame(&self) -> bool {
        match self.config.mode {
            Mode::OnDemand => !self.waiting.is_empty(),
            Mode::Continuous => {
                let gap = Duration::from_secs_f64(1.0 / self.config.max_rate.max(1e-3));
                !self.waiting.is_empty() || self.last_start.is_none_or(|t| t.elapsed() >= gap)
            }
        }
    }

    /// A frame arrived: dropped while a call is out (only the newest frame matters, and the next
    /// one will be newer), sent when the mode wants one.
    fn on_frame(&mut self, frame: Frame, done: &mpsc::Sender<Done>) {
        self.stats.frames += 1;
        if self.busy {
            self.stats.dropped += 1;
            return;
        }
        if !self.wants_frame() {
            return;
        }
        let received = Instant::now();
        let header = frame.header().clone();
        self.in_call = std::mem::take(&mut self.waiting);
        self.last_start = Some(received);
        let request = match self.request(frame) {
            Ok(r) => r,
            Err(e) => {
                // Answered at once through the same path as a call's failure.
                let _ = done.try_send(Done {
                    stamp: header.stamp,
                    camera_frame: header.frame_id,
                    received,
                    round_trip: Duration::ZERO,
                    result: Err(tonic::Status::invalid_argument(format!("input: {e}"))),
                });
                self.busy = true;
                return;
            }
        };
        self.busy = true;
        self.stats.calls += 1;
        let mut client = self.client.clone();
        let timeout = self.config.call_timeout;
        let done = done.clone();
        tokio::spawn(async move {
            let start = Instant::now();
            let mut req = tonic::Request::new(request);
            req.set_timeout(timeout);
            let result = client.localize(req).await.map(|r| r.into_inner());
            let round_trip = start.elapsed();
            let _ = done
                .send(Done {
                    stamp: header.stamp,
                    camera_frame: header.frame_id,
                    received,
                    round_trip,
                    result,
                })
                .await;
        });
    }

    fn request(&self, frame: Frame) -> Result<proto::LocalizeRequest, InputError> {
        let (image, width, height, stamp) = match frame {
            Frame::Raw(img) => {
                let raw = input::raw_rgb8(&img)?;
                let (w, h) = (raw.width, raw.height);
                (
                    proto::localize_request::Image::Raw(raw),
                    w,
                    h,
                    img.header.stamp,
                )
            }
            Frame::Compressed(img) => {
                let bytes = input::encoded(&img)?;
                (
                    proto::localize_request::Image::Encoded(bytes),
                    0,
                    0,
                    img.header.stamp,
                )
            }
        };
        let camera = match &self.camera_info {
            Some(info) => input::intrinsics(info, self.config.rectified, width, height)?,
            None => None,
        };
        Ok(proto::LocalizeRequest {
            map_id: self.config.map_id.clone(),
            image: Some(image),
            camera,
            capture_timestamp_ns: stamp.nanos(),
            request_id: format!("{}.{:09}", stamp.sec, stamp.nanosec),
            skip_refinement: self.config.skip_refinement,
            ..Default::default()
        })
    }

    fn on_tf_static(&mut self, tf: &TfMessage) {
        for t in &tf.transforms {
            if let Some(x) = output::from_ros(&t.transform) {
                self.tree.insert(&t.header.frame_id, &t.child_frame_id, x);
            }
        }
    }

    fn on_tf(&mut self, tf: &TfMessage) {
        for t in &tf.transforms {
            let parent = t.header.frame_id.trim_start_matches('/');
            let child = t.child_frame_id.trim_start_matches('/');
            if parent == self.config.publish.odom_frame
                && child == self.config.base_frame
                && let Some(x) = output::from_ros(&t.transform)
            {
                self.odom.insert(t.header.stamp.nanos(), x);
            }
        }
    }

    /// `MapInfo` of the answering map, fetched when missing or when the version changed.
    async fn map_info(&mut self, answer: &proto::LocalizeResponse) -> Option<proto::MapInfo> {
        let stale = self
            .map_info
            .as_ref()
            .is_none_or(|m| m.map_id != answer.map_id || m.map_version != answer.map_version);
        if stale {
            let mut req = tonic::Request::new(proto::GetMapRequest {
                map_id: answer.map_id.clone(),
            });
            req.set_timeout(self.config.call_timeout);
            match self.client.get_map(req).await {
                Ok(m) => self.map_info = Some(m.into_inner()),
                Err(e) => tracing::warn!("GetMap failed: {}", e.message()),
            }
        }
        self.map_info.clone()
    }

    fn chain(&self, info: &proto::MapInfo, camera_frame: &str) -> Result<FrameChain, String> {
        let pose_from_optical = if info.camera_to_pose.is_empty() {
            Transform::identity()
        } else {
            frames::from_matrix(&info.camera_to_pose)
                .ok_or("the map's camera_to_pose is not a rigid transform")?
        };
        let base_from_optical = self
            .config
            .camera_in_base
            .or_else(|| self.tree.lookup(&self.config.base_frame, camera_frame));
        Ok(FrameChain {
            map_from_posegnn: self.config.map_from_posegnn,
            pose_from_optical,
            optical_from_base: base_from_optical.map(|t| t.inverse()),
        })
    }

    async fn on_done(
        &mut self,
        done: Done,
        pose_pub: &ros2_client::Publisher<PoseWithCovarianceStamped>,
        initial_pub: Option<&ros2_client::Publisher<PoseWithCovarianceStamped>>,
        tf_pub: Option<&ros2_client::Publisher<TfMessage>>,
        diag_pub: &ros2_client::Publisher<DiagnosticArray>,
    ) -> Vec<(ros2_client::service::RmwRequestId, TriggerResponse)> {
        self.busy = false;
        let triggers = std::mem::take(&mut self.in_call);
        let mut values = vec![
            kv(
                "stamp",
                format!("{}.{:09}", done.stamp.sec, done.stamp.nanosec),
            ),
            kv(
                "grpc_ms",
                format!("{:.1}", done.round_trip.as_secs_f64() * 1e3),
            ),
        ];
        let (level, message, success) = match done.result {
            Err(status) => {
                let what = if status.message().starts_with("input: ") {
                    status.message().trim_start_matches("input: ").to_string()
                } else {
                    format!("server: {:?}: {}", status.code(), status.message())
                };
                values.push(kv("status", "ERROR"));
                (2u8, what, false)
            }
            Ok(answer) => {
                let info = self.map_info(&answer).await;
                let outcome = match info {
                    None => Err("the map's frames are unknown (GetMap failed)".to_string()),
                    Some(info) => self.chain(&info, &done.camera_frame).and_then(|chain| {
                        let odom_base = self.odom.at(done.stamp.nanos(), 100_000_000);
                        let odom_base = (tf_pub.is_some() && chain.optical_from_base.is_some())
                            .then_some(odom_base)
                            .flatten();
                        output::outgoing(
                            &answer,
                            done.stamp,
                            &chain,
                            &self.config.publish,
                            odom_base.as_ref(),
                        )
                        .map(|o| (o, chain.optical_from_base.is_some()))
                        .map_err(|e| e.to_string())
                    }),
                };
                let r = answer.refinement.clone().unwrap_or_default();
                values.push(kv(
                    "status",
                    output::status_name(answer.refinement.as_ref()),
                ));
                values.push(kv("inliers", r.inliers));
                values.push(kv("matches", r.matches));
                values.push(kv("map_version", &answer.map_version));
                values.push(kv(
                    "server_ms",
                    format!(
                        "{:.1}",
                        answer.timing.as_ref().map_or(0, |t| t.total_us) as f64 / 1e3
                    ),
                ));
                match outcome {
                    Err(e) => (2, e, false),
                    Ok((out, has_base)) => {
                        if let Some(p) = out.pose.clone() {
                            if let Err(e) = pose_pub.publish(p) {
                                tracing::warn!("pose not published: {e:?}");
                            }
                            self.stats.published += 1;
                        }
                        if let (Some(p), Some(m)) = (initial_pub, out.initialpose.clone())
                            && let Err(e) = p.publish(m)
                        {
                            tracing::warn!("initial pose not published: {e:?}");
                        }
                        if let (Some(p), Some(t)) = (tf_pub, out.map_to_odom.clone())
                            && let Err(e) = p.publish(TfMessage {
                                transforms: vec![t],
                            })
                        {
                            tracing::warn!("map -> odom not published: {e:?}");
                        }
                        values.push(kv(
                            "pose_of",
                            if has_base {
                                self.config.base_frame.as_str()
                            } else {
                                done.camera_frame.as_str()
                            },
                        ));
                        values.push(kv("published", out.pose.is_some()));
                        if out.refined {
                            self.stats.refined += 1;
                            (0, format!("REFINED ({} inliers)", r.inliers), true)
                        } else {
                            let mut m = format!("coarse: {}", out.status);
                            if !out.reason.is_empty() {
                                m += &format!(" ({})", out.reason);
                            }
                            if let Some(w) = out.withheld {
                                m += &format!("; not published: {w}");
                            }
                            (1, m, false)
                        }
                    }
                }
            }
        };
        values.push(kv(
            "latency_ms",
            format!("{:.1}", done.received.elapsed().as_secs_f64() * 1e3),
        ));
        values.extend(self.counters());
        self.last_status = Some((level, message.clone()));
        publish_diag(
            diag_pub,
            DiagnosticStatus {
                level,
                name: self.status_name(),
                message: message.clone(),
                hardware_id: self.config.map_id.clone(),
                values,
            },
        );
        triggers
            .into_iter()
            .filter_map(|t| t.request)
            .map(|id| {
                (
                    id,
                    TriggerResponse {
                        success,
                        message: message.clone(),
                    },
                )
            })
            .collect()
    }

    /// Triggers whose time ran out: answered unsuccessfully.
    fn expire(&mut self) -> Vec<(ros2_client::service::RmwRequestId, TriggerResponse)> {
        let now = Instant::now();
        let timeout = self.config.trigger_timeout.as_secs_f64();
        let mut out = Vec::new();
        // A trigger still waiting saw no image taken for it; one in the call waits on the server.
        let lists = [
            (&mut self.waiting, "no image arrived"),
            (&mut self.in_call, "waiting for the server"),
        ];
        for (list, why) in lists {
            list.retain(|t| {
                if t.deadline > now {
                    return true;
                }
                if let Some(id) = t.request {
                    let message = format!("timed out after {timeout:.1} s: {why}");
                    out.push((
                        id,
                        TriggerResponse {
                            success: false,
                            message,
                        },
                    ));
                }
                false
            });
        }
        out
    }

    fn counters(&self) -> Vec<KeyValue> {
        vec![
            kv("frames", self.stats.frames),
            kv("frames_dropped", self.stats.dropped),
            kv("calls", self.stats.calls),
            kv("refined", self.stats.refined),
            kv("poses_published", self.stats.published),
        ]
    }

    fn status_name(&self) -> String {
        format!(
            "{}: relocalization",
            node_path(self.config).trim_start_matches('/')
        )
    }

    /// The once-a-second status between answers.
    fn idle_status(&self) -> DiagnosticStatus {
        let (level, message) = match &self.last_status {
            Some((l, m)) => (*l, format!("last: {m}")),
            None => (0, "waiting for a frame".to_string()),
        };
        let mut values = vec![kv("mode", format!("{:?}", self.config.mode))];
        values.extend(self.counters());
        DiagnosticStatus {
            level,
            name: self.status_name(),
            message,
            hardware_id: self.config.map_id.clone(),
            values,
        }
    }
}
