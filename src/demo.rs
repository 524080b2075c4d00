//! The main job on the built-in default: fetch the backbone and XFeat weights, generate the
//! synthetic demo scene (colour, exact depth, poses), train a geometric map on all but its last
//! training loop, serve it with `posegnn-server`'s code on a local port, localize the scene's
//! test sequence through gRPC like any client would, add the last loop live through
//! `Admin/AddImages`, localize again, report the refined, coarse (GNN) and retrieval errors
//! before and after, and stop.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use serde::Serialize;

use crate::backbone::BackboneKind;
use crate::dataset::Frame;
use crate::dataset::seven_scenes::SplitFiles;
use crate::dataset::synthetic::{self, SceneConfig};
use crate::index::{HnswParams, Precision};
use crate::map::TrainConfig;
use crate::metrics::Metrics;
use crate::pose::Pose;
use crate::service::proto::relocalizer_client::RelocalizerClient;
use crate::service::proto::{self, localize_request::Image};
use crate::service::{BatchConfig, Limits, LoadOptions, ServerConfig};
use crate::train::MapOptions;
use crate::weights::{self, FetchOptions};

/// What the demo does, and where.
#[derive(Debug, Clone)]
pub struct DemoOptions {
    /// Everything is written under here: `scene/`, `maps/demo/`, `plot.png`, `report.json`.
    pub dir: PathBuf,
    /// Where the backbone weights are looked for, and fetched to when missing.
    pub weights_dir: PathBuf,
    /// An EfficientNet-Lite0 weights file to use instead of looking in `weights_dir`.
    pub weights: Option<PathBuf>,
    /// An XFeat weights file to use instead of looking in `weights_dir`.
    pub xfeat: Option<PathBuf>,
    /// The synthetic scene.
    pub scene: SceneConfig,
    /// Neighbours per node.
    pub k: usize,
    /// Training epochs.
    pub epochs: usize,
    /// Show progress bars.
    pub progress: bool,
    /// How missing weights are downloaded.
    pub fetch: FetchOptions,
}

impl Default for DemoOptions {
    fn default() -> Self {
        Self {
            dir: PathBuf::from("models/demo"),
            weights_dir: weights::default_dir(),
            weights: None,
            xfeat: None,
            scene: SceneConfig::default(),
            k: 10,
            epochs: 400,
            progress: true,
            fetch: FetchOptions::default(),
        }
    }
}

/// Why the demo stopped.
#[derive(Debug, thiserror::Error)]
pub enum DemoError {
    /// The weights could not be had.
    #[error("backbone weights: {0}")]
    Weights(#[from] weights::WeightsError),
    /// The scene could not be written.
    #[error("demo scene: {0}")]
    Scene(#[from] synthetic::SceneError),
    /// Training failed.
    #[error("training: {0}")]
    Build(#[from] Box<crate::train::BuildError>),
    /// The map could not be saved.
    #[error("saving the map: {0}")]
    Map(#[from] crate::map::MapError),
    /// Reading the scene back failed.
    #[error(transparent)]
    Dataset(#[from] crate::dataset::DatasetError),
    /// The server failed or did not come up.
    #[error("server: {0}")]
    Server(String),
    /// A Localize call failed.
    #[error("Localize {frame}: {status}")]
    Localize {
        /// The test frame.
        frame: String,
        /// The gRPC status.
        status: Box<tonic::Status>,
    },
    /// A file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// The plot could not be drawn.
    #[error(transparent)]
    Plot(#[from] crate::eval::PlotError),
}

/// What the demo measured.
#[derive(Debug, Clone, Serialize)]
pub struct DemoReport {
    /// The scene written.
    pub scene_dir: PathBuf,
    /// The map trained.
    pub map_dir: PathBuf,
    /// Ground truth against the answers, top view.
    pub plot: PathBuf,
    /// This report as JSON.
    pub report_json: PathBuf,
    /// Training images.
    pub train_images: usize,
    /// Test images localized.
    pub test_images: usize,
    /// Training images added live (the last training loop) through `Admin/AddImages`.
    pub added_images: usize,
    /// Seconds from that call to its answer (the new version served).
    pub add_seconds: f64,
    /// The served answers before the loop was added.
    pub served_before: Metrics,
    /// The test frames whose nearest training camera is on the added loop: before and after.
    pub near_added_before: Metrics,
    /// See `near_added_before`.
    pub near_added_after: Metrics,
    /// The nearest training image's pose for those frames (retrieval), before and after.
    pub near_added_retrieval_before: Metrics,
    /// See `near_added_retrieval_before`.
    pub near_added_retrieval_after: Metrics,
    /// The service's answers (refined where verified, else the GNN's) against ground truth,
    /// after the loop was added.
    pub served: Metrics,
    /// The coarse answers (the GNN) the service returned beside them.
    pub coarse: Metrics,
    /// The REFINED answers alone.
    pub refined_only: Metrics,
    /// Share of answers that are REFINED.
    pub share_refined: f64,
    /// The nearest training image's pose (from the neighbours the service returned).
    pub nearest_neighbor: Metrics,
    /// Median Localize round trip at the client, milliseconds.
    pub median_rpc_ms: f64,
    /// Seconds spent per step: weights, scene, train, serve (start-up), localize.
    pub seconds: HashMap<&'static str, f64>,
}

/// Runs the demo end to end.
pub fn run(opts: &DemoOptions) -> Result<DemoReport, DemoError> {
    let mut seconds = HashMap::new();
    let io = |path: &Path| {
        let path = path.to_path_buf();
        move |source| DemoError::Io { path, source }
    };
    std::fs::create_dir_all(&opts.dir).map_err(io(&opts.dir))?;

    let t = Instant::now();
    let backbone = BackboneKind::EfficientNetLite0;
    let weights_file = match &opts.weights {
        Some(file) => file.clone(),
        None => weights::fetch(backbone, &opts.weights_dir, &opts.fetch)?,
    };
    let xfeat_file = match &opts.xfeat {
        Some(file) => file.clone(),
        None => weights::fetch(weights::Network::XFeat, &opts.weights_dir, &opts.fetch)?,
    };
    seconds.insert("weights", t.elapsed().as_secs_f64());

    let t = Instant::now();
    let scene_dir = opts.dir.join("scene");
    ensure_scene(&scene_dir, &opts.scene, opts.progress)?;
    seconds.insert("scene", t.elapsed().as_secs_f64());

    let t = Instant::now();
    let maps_dir = opts.dir.join("maps");
    let map_dir = maps_dir.join("demo");
    // The map learns all training loops but the last, which is added while it is served.
    let split = crate::dataset::load(&scene_dir, &SplitFiles::default())?;
    let last = split
        .train
        .last()
        .map(|f| f.sequence.clone())
        .unwrap_or_default();
    let (later, first): (Vec<Frame>, Vec<Frame>) = split
        .train
        .iter()
        .cloned()
        .partition(|f| f.sequence == last);
    let stems = opts.dir.join("train-but-last-loop.txt");
    let list: String = first.iter().map(|f| format!("{}\n", f.id)).collect();
    std::fs::write(&stems, list).map_err(io(&stems))?;
    let built = crate::train::build_map(&MapOptions {
        family: crate::train::Family::NodePose,
        dataset: scene_dir.clone(),
        split: SplitFiles {
            train: Some(stems),
            test: None,
        },
        backbone,
        weights: weights_file.clone(),
        k: opts.k,
        exclude_adjacent: 5,
        train: TrainConfig {
            epochs: opts.epochs,
            ..TrainConfig::default()
        },
        validation_fraction: 0.0,
        cache_dir: Some(opts.dir.join("cache")),
        batch_size: 8,
        progress: opts.progress,
        // The renderer writes exact depth and its calibration: points from depth.
        geometry: Some(crate::train::GeometryOptions::new(xfeat_file.clone())),
    })
    .map_err(Box::new)?;
    built.map.save(&map_dir)?;
    let train_images = built.map.len();
    seconds.insert("train", t.elapsed().as_secs_f64());

    let train_poses: HashMap<String, Pose> =
        split.train.iter().map(|f| (f.id.clone(), f.pose)).collect();
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .map_err(io(&opts.dir))?;
    let config = ServerConfig {
        maps: maps_dir,
        load: LoadOptions {
            weights: vec![weights_file, xfeat_file],
            weights_dir: opts.weights_dir.clone(),
            hnsw_threshold: 20_000,
            hnsw: HnswParams::default(),
            precision: Precision::F32,
            residency: Default::default(),
        },
        batch: BatchConfig {
            max_batch: 8,
            max_wait: Duration::from_micros(1000),
            capacity: 64,
        },
        limits: Limits::default(),
        shutdown_grace: Duration::from_secs(5),
        // The admin calls need a token; this one lives as long as the demo's server.
        auth_token: Some(DEMO_TOKEN.into()),
        tls: None,
        reload_on_sighup: false,
        fleet: Default::default(),
    };
    let Served {
        before,
        after,
        add_seconds,
        startup_s,
        localize_s,
    } = runtime.block_on(serve_and_localize(
        config,
        &split.test,
        &later,
        &train_poses,
    ))?;
    let Answers {
        served,
        coarse,
        refined,
        nearest,
        mut rpc_ms,
        covariance,
    } = after;
    seconds.insert("serve", startup_s);
    seconds.insert("localize", localize_s);

    let truth: Vec<Pose> = split.test.iter().map(|f| f.pose).collect();
    // The test frames nearer a camera of the added loop than any of the first loops'.
    let nearest_of = |t: &Pose, set: &[Frame]| {
        set.iter()
            .map(|f| t.translation_error(&f.pose))
            .fold(f64::INFINITY, f64::min)
    };
    let near: Vec<bool> = truth
        .iter()
        .map(|t| nearest_of(t, &later) < nearest_of(t, &first))
        .collect();
    let subset = |poses: &[Pose]| -> Metrics {
        let (p, t): (Vec<Pose>, Vec<Pose>) = poses
            .iter()
            .zip(&truth)
            .zip(&near)
            .filter(|(_, n)| **n)
            .map(|((p, t), _)| (*p, *t))
            .unzip();
        Metrics::new(&p, &t)
    };
    let plot = opts.dir.join("plot.png");
    let ellipses: Vec<(Pose, crate::map::Covariance, bool)> = served
        .iter()
        .zip(&covariance)
        .zip(&refined)
        .map(|((p, c), r)| (*p, *c, *r))
        .collect();
    crate::eval::plot_with_uncertainty(
        &plot,
        &truth,
        &[
            ("posegnn (gRPC, served)", &served),
            ("coarse (GNN)", &coarse),
            ("nearest neighbour", &nearest),
        ],
        &ellipses,
    )?;
    let (refined_poses, refined_truth): (Vec<Pose>, Vec<Pose>) = served
        .iter()
        .zip(&truth)
        .zip(&refined)
        .filter(|(_, r)| **r)
        .map(|((p, t), _)| (*p, *t))
        .unzip();
    let report_json = opts.dir.join("report.json");
    let report = DemoReport {
        scene_dir,
        map_dir,
        plot,
        report_json: report_json.clone(),
        train_images,
        test_images: truth.len(),
        added_images: later.len(),
        add_seconds,
        served_before: Metrics::new(&before.served, &truth),
        near_added_before: subset(&before.served),
        near_added_after: subset(&served),
        near_added_retrieval_before: subset(&before.nearest),
        near_added_retrieval_after: subset(&nearest),
        served: Metrics::new(&served, &truth),
        coarse: Metrics::new(&coarse, &truth),
        refined_only: Metrics::new(&refined_poses, &refined_truth),
        share_refined: refined.iter().filter(|r| **r).count() as f64 / truth.len().max(1) as f64,
        nearest_neighbor: Metrics::new(&nearest, &truth),
        median_rpc_ms: crate::metrics::median(&mut rpc_ms),
        seconds,
    };
    let json = serde_json::to_string_pretty(&report).unwrap_or_default();
    std::fs::write(&report_json, json).map_err(io(&report_json))?;
    Ok(report)
}

/// Writes the scene unless the same one (its config.json stamp matches) is already there.
fn ensure_scene(dir: &Path, config: &SceneConfig, progress: bool) -> Result<(), DemoError> {
    let stamp = dir.join("config.json");
    let wanted = format!("{config:?}");
    if std::fs::read_to_string(&stamp).is_ok_and(|s| s == wanted) {
        tracing::info!(dir = %dir.display(), "demo scene already generated");
        return Ok(());
    }
    if dir.exists() {
        std::fs::remove_dir_all(dir).map_err(|source| DemoError::Io {
            path: dir.to_path_buf(),
            source,
        })?;
    }
    let total = (config.train_sequences + config.test_sequences) * config.frames;
    let bar = if progress {
        crate::progress::bar(total as u64, "rendering the demo scene")
    } else {
        indicatif::ProgressBar::hidden()
    };
    synthetic::write(dir, config, || bar.inc(1))?;
    bar.finish_and_clear();
    std::fs::write(&stamp, wanted).map_err(|source| DemoError::Io {
        path: stamp.clone(),
        source,
    })?;
    Ok(())
}

/// The demo server's admin (and client) token.
const DEMO_TOKEN: &str = "posegnn-demo";

/// What came back over gRPC, per test frame.
struct Answers {
    served: Vec<Pose>,
    coarse: Vec<Pose>,
    refined: Vec<bool>,
    nearest: Vec<Pose>,
    rpc_ms: Vec<f64>,
    /// Each answer's covariance as served (row-major 6x6).
    covariance: Vec<crate::map::Covariance>,
}

/// The test sequence's answers before and after the last loop was added.
struct Served {
    before: Answers,
    after: Answers,
    add_seconds: f64,
    startup_s: f64,
    localize_s: f64,
}

type Channel = tonic::service::interceptor::InterceptedService<
    tonic::transport::Channel,
    fn(tonic::Request<()>) -> Result<tonic::Request<()>, tonic::Status>,
>;

fn with_token(mut r: tonic::Request<()>) -> Result<tonic::Request<()>, tonic::Status> {
    let value = format!("Bearer {DEMO_TOKEN}")
        .parse()
        .map_err(|_| tonic::Status::internal("token"))?;
    r.metadata_mut().insert("authorization", value);
    Ok(r)
}

fn read(path: &Path) -> Result<Vec<u8>, DemoError> {
    std::fs::read(path).map_err(|source| DemoError::Io {
        path: path.to_path_buf(),
        source,
    })
}

/// Every test frame through Localize.
async fn localize_all(
    client: &mut RelocalizerClient<Channel>,
    test: &[crate::dataset::Frame],
    train_poses: &HashMap<String, Pose>,
) -> Result<Answers, DemoError> {
    let mut a = Answers {
        served: Vec::new(),
        coarse: Vec::new(),
        refined: Vec::new(),
        nearest: Vec::new(),
        rpc_ms: Vec::new(),
        covariance: Vec::new(),
    };
    for frame in test {
        let bytes = read(&frame.image)?;
        let sent = Instant::now();
        let answer = client
            .localize(proto::LocalizeRequest {
                image: Some(Image::Encoded(bytes)),
                request_id: frame.id.clone(),
                return_neighbors: true,
                ..Default::default()
            })
            .await
            .map_err(|status| DemoError::Localize {
                frame: frame.id.clone(),
                status: Box::new(status),
            })?
            .into_inner();
        a.rpc_ms.push(sent.elapsed().as_secs_f64() * 1e3);
        let bad = |what: &str| DemoError::Server(format!("{}: {what}", frame.id));
        let pose_of = |pose: Option<proto::Pose>| -> Result<Pose, DemoError> {
            let pose = pose.ok_or_else(|| bad("answer without a pose"))?;
            let (p, q) = (
                pose.position.ok_or_else(|| bad("no position"))?,
                pose.orientation.ok_or_else(|| bad("no orientation"))?,
            );
            Pose::new([p.x, p.y, p.z], [q.w, q.x, q.y, q.z])
                .map_err(|e| bad(&format!("invalid pose: {e}")))
        };
        if answer.pose_covariance.len() != 36
            || answer.pose_covariance.iter().any(|v| !v.is_finite())
        {
            return Err(bad("the answer's covariance is not 36 finite values"));
        }
        a.covariance.push(std::array::from_fn(|i| {
            std::array::from_fn(|j| answer.pose_covariance[6 * i + j])
        }));
        a.served.push(pose_of(answer.pose)?);
        a.coarse.push(pose_of(answer.coarse_pose)?);
        a.refined.push(
            answer
                .refinement
                .is_some_and(|r| r.status == proto::refinement::Status::Refined as i32),
        );
        let first = answer
            .neighbors
            .first()
            .and_then(|n| train_poses.get(&n.frame_id))
            .ok_or_else(|| bad("no known nearest neighbour"))?;
        a.nearest.push(*first);
    }
    Ok(a)
}

/// Starts the server on a free local port, waits for SERVING, sends every test frame as an
/// encoded PNG, adds `added` through `Admin/AddImages`, sends the test frames again, and
/// stops the server gracefully.
async fn serve_and_localize(
    config: ServerConfig,
    test: &[crate::dataset::Frame],
    added: &[Frame],
    train_poses: &HashMap<String, Pose>,
) -> Result<Served, DemoError> {
    let server_err = |e: &dyn std::fmt::Display| DemoError::Server(e.to_string());
    let t = Instant::now();
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0")
        .await
        .map_err(|e| server_err(&e))?;
    let addr = listener.local_addr().map_err(|e| server_err(&e))?;
    let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
    let server = tokio::spawn(crate::service::serve(config, listener, None, async {
        let _ = stopped.await;
    }));
    let channel = tonic::transport::Endpoint::from_shared(format!("http://{addr}"))
        .map_err(|e| server_err(&e))?
        .connect()
        .await
        .map_err(|e| server_err(&e))?;
    wait_serving(channel.clone(), &server).await?;
    let startup_s = t.elapsed().as_secs_f64();
    tracing::info!(%addr, "demo server serving");

    let t = Instant::now();
    let token: fn(tonic::Request<()>) -> Result<tonic::Request<()>, tonic::Status> = with_token;
    let mut client = RelocalizerClient::with_interceptor(channel.clone(), token);
    let before = localize_all(&mut client, test, train_poses).await?;
    let sent = Instant::now();
    let mut admin =
        crate::service::proto::admin_client::AdminClient::with_interceptor(channel, token);
    let grown = admin
        .add_images(tokio_stream::iter(
            added
                .iter()
                .map(|f| crate::service::update::add_image_request("demo", f, true))
                .collect::<Result<Vec<_>, _>>()
                .map_err(|e| DemoError::Server(format!("reading the added loop: {e}")))?,
        ))
        .await
        .map_err(|status| DemoError::Localize {
            frame: "AddImages".into(),
            status: Box::new(status),
        })?
        .into_inner();
    let add_seconds = sent.elapsed().as_secs_f64();
    tracing::info!(
        added = grown.added,
        images = grown.images,
        version = %grown.map_version,
        seconds = add_seconds,
        "the last loop added live"
    );
    let mut poses = train_poses.clone();
    poses.extend(added.iter().map(|f| (f.id.clone(), f.pose)));
    let after = localize_all(&mut client, test, &poses).await?;
    let localize_s = t.elapsed().as_secs_f64();
    let _ = stop.send(());
    server
        .await
        .map_err(|e| server_err(&e))?
        .map_err(|e| server_err(&e))?;
    Ok(Served {
        before,
        after,
        add_seconds,
        startup_s,
        localize_s,
    })
}

/// Polls grpc.health.v1 until the relocalizer is SERVING (the maps load and warm up first).
async fn wait_serving(
    channel: tonic::transport::Channel,
    server: &tokio::task::JoinHandle<Result<(), crate::service::ServerError>>,
) -> Result<(), DemoError> {
    use tonic_health::pb::health_check_response::ServingStatus;
    use tonic_health::pb::{HealthCheckRequest, health_client::HealthClient};
    let mut health = HealthClient::new(channel);
    let deadline = Instant::now() + Duration::from_secs(300);
    while Instant::now() < deadline {
        if server.is_finished() {
            return Err(DemoError::Server(
                "the server stopped while loading the map (see the log above)".into(),
            ));
        }
        let status = health
            .check(HealthCheckRequest {
                service: crate::service::SERVICE_NAME.into(),
            })
            .await
            .map(|r| r.into_inner().status);
        if status.is_ok_and(|s| s == ServingStatus::Serving as i32) {
            return Ok(());
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    Err(DemoError::Server("not SERVING after 300 s".into()))
}
