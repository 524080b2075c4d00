//! The gRPC service end to end: `posegnn-server` started on ephemeral ports over a map trained
//! on the 40-frame fixture, driven by a tonic client (and by a Python grpcio client).

mod common;

use std::io::{BufRead, BufReader, Read, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

use posegnn::backbone;
use posegnn::dataset::features::extract;
use posegnn::dataset::seven_scenes::SplitFiles;
use posegnn::map::Map;
use posegnn::pose::Pose;
use posegnn::service::proto;
use posegnn::service::proto::admin_client::AdminClient;
use posegnn::service::proto::map_reload::Outcome;
use posegnn::service::proto::relocalizer_client::RelocalizerClient;
use tonic::Code;
use tonic::transport::Channel;

/// The trained fixture map, built once per test binary.
struct Fixture {
    dataset: PathBuf,
    weights: PathBuf,
    maps: PathBuf,
}

fn fixture() -> Option<&'static Fixture> {
    static FIXTURE: OnceLock<Option<Fixture>> = OnceLock::new();
    FIXTURE
        .get_or_init(|| {
            let dataset = common::file("data/fixtures/redkitchen-40")?;
            let weights = common::file("weights/efficientnet_lite0.safetensors")?;
            let dir = common::scratch("server-fixture");
            let maps = dir.join("maps");
            let out = Command::new(env!("CARGO_BIN_EXE_posegnn-train"))
                .args([
                    "--dataset",
                    dataset.to_str()?,
                    "--weights",
                    weights.to_str()?,
                ])
                .args(["--out", maps.join("kitchen").to_str()?])
                .args(["--k", "5", "--epochs", "150", "--ensemble", "2", "--quiet"])
                // The coarse service; the geometric one is `geo_fixture`'s.
                .args(["--geometry", "none"])
                .env("POSEGNN_CACHE_DIR", dir.join("cache"))
                .output()
                .ok()?;
            assert!(
                out.status.success(),
                "training the fixture map failed:\n{}",
                String::from_utf8_lossy(&out.stderr)
            );
            Some(Fixture {
                dataset,
                weights,
                maps,
            })
        })
        .as_ref()
}

impl Fixture {
    /// The same dataset and weights with another maps directory.
    fn with_maps(&self, maps: &Path) -> Fixture {
        Fixture {
            dataset: self.dataset.clone(),
            weights: self.weights.clone(),
            maps: maps.to_path_buf(),
        }
    }
}

/// A running server process, killed when dropped.
struct Server {
    child: Child,
    addr: String,
    metrics: String,
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

impl Server {
    fn start(f: &Fixture, extra: &[&str]) -> Server {
        Server::start_with_env(f, extra, &[])
    }

    fn start_with_env(f: &Fixture, extra: &[&str], env: &[(&str, &str)]) -> Server {
        let mut child = Command::new(env!("CARGO_BIN_EXE_posegnn-server"))
            .envs(env.iter().copied())
            .arg("--maps")
            .arg(&f.maps)
            .arg("--weights")
            .arg(&f.weights)
            .args(["--listen", "127.0.0.1:0", "--metrics-listen", "127.0.0.1:0"])
            .args(extra)
            .env("POSEGNN_WEIGHTS_DIR", f.maps.join("no-weights-here"))
            .env("RUST_LOG", "warn")
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .unwrap();
        let stdout = child.stdout.take().unwrap();
        let mut lines = BufReader::new(stdout).lines();
        let mut next = |prefix: &str| {
            let line = lines.next().unwrap().unwrap();
            line.strip_prefix(prefix)
                .unwrap_or_else(|| panic!("unexpected server output {line:?}"))
                .to_string()
        };
        let addr = next("listening on ");
        let metrics = next("metrics on http://")
            .trim_end_matches("/metrics")
            .to_string();
        // Keep draining stdout so a late line never meets a closed pipe.
        std::thread::spawn(move || lines.for_each(drop));
        Server {
            child,
            addr,
            metrics,
        }
    }

    /// A channel to the server once it is SERVING.
    async fn channel(&self) -> Channel {
        let channel = Channel::from_shared(format!("http://{}", self.addr))
            .unwrap()
            .connect()
            .await
            .unwrap();
        wait_serving(channel.clone()).await;
        channel
    }

    async fn client(&self) -> RelocalizerClient<Channel> {
        RelocalizerClient::new(self.channel().await)
    }
}

/// Polls the standard health service until the relocalizer says SERVING.
async fn wait_serving(channel: Channel) {
    use tonic_health::pb::health_check_response::ServingStatus;
    use tonic_health::pb::{HealthCheckRequest, health_client::HealthClient};
    let mut health = HealthClient::new(channel);
    let start = Instant::now();
    loop {
        let status = health
            .check(HealthCheckRequest {
                service: posegnn::service::SERVICE_NAME.into(),
            })
            .await
            .map(|r| r.into_inner().status);
        if status.as_ref().ok() == Some(&(ServingStatus::Serving as i32)) {
            return;
        }
        assert!(
            start.elapsed() < Duration::from_secs(60),
            "never SERVING: {status:?}"
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

fn test_frames(f: &Fixture) -> Vec<posegnn::dataset::Frame> {
    posegnn::dataset::load(
        &f.dataset,
        &SplitFiles {
            train: None,
            test: None,
        },
    )
    .unwrap()
    .test
}

fn encoded(path: &Path, id: &str) -> proto::LocalizeRequest {
    proto::LocalizeRequest {
        image: Some(proto::localize_request::Image::Encoded(
            std::fs::read(path).unwrap(),
        )),
        request_id: id.into(),
        ..Default::default()
    }
}

fn pose_of(r: &proto::LocalizeResponse) -> ([f64; 3], [f64; 4]) {
    let p = r.pose.as_ref().unwrap();
    let (t, q) = (
        p.position.as_ref().unwrap(),
        p.orientation.as_ref().unwrap(),
    );
    ([t.x, t.y, t.z], [q.w, q.x, q.y, q.z])
}

fn assert_close(got: ([f64; 3], [f64; 4]), want: &Pose, tol: f64, what: &str) {
    for (a, b) in got.0.iter().zip(&want.position) {
        assert!((a - b).abs() <= tol, "{what}: position {got:?} vs {want:?}");
    }
    for (a, b) in got.1.iter().zip(&want.rotation) {
        assert!((a - b).abs() <= tol, "{what}: rotation {got:?} vs {want:?}");
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn serving_and_offline_evaluation_agree_on_every_test_image() {
    let Some(f) = fixture() else { return };
    let server = Server::start(f, &[]);
    let mut client = server.client().await;

    // The offline path: posegnn-eval's feature extraction and Map::localize.
    let frames = test_frames(f);
    let map = Map::load(&f.maps.join("kitchen"), None).unwrap();
    let net = backbone::load(map.manifest.backbone, &f.weights).unwrap();
    let features = extract(net.as_ref(), &frames, None, 8, false).unwrap();
    let offline = common::localize_all(&map, &features, None, None).unwrap();

    for (i, (frame, want)) in frames.iter().zip(&offline).enumerate() {
        let mut req = encoded(&frame.image, &format!("frame-{i}"));
        req.capture_timestamp_ns = 1_000_000 + i as i64;
        req.return_neighbors = true;
        let r = client.localize(req).await.unwrap().into_inner();
        assert_close(pose_of(&r), &want.pose, 1e-5, &frame.id);
        assert_eq!(r.request_id, format!("frame-{i}"));
        assert_eq!(r.capture_timestamp_ns, 1_000_000 + i as i64);
        assert_eq!(r.map_id, "kitchen");
        assert_eq!(r.map_version.len(), 16);
        let c = r.confidence.unwrap();
        assert!(c.nearest_distance > 0.0 && c.low_confidence_distance > 0.0);
        assert!((c.nearest_distance - want.neighbors[0].distance).abs() < 1e-3);
        assert!(c.neighbor_spread_m > 0.0 && c.ensemble_spread_m > 0.0);
        assert_ne!(c.status, proto::confidence::Status::Unspecified as i32);
        assert_eq!(r.neighbors.len(), 5);
        assert_eq!(
            r.neighbors[0].frame_id,
            map.frame_ids()[want.neighbors[0].index]
        );
        let t = r.timing.unwrap();
        assert!(t.total_us >= t.extract_us && t.extract_us > 0, "{t:?}");
    }

    // Raw RGB8 pixels of a frame give the same pose as its JPEG.
    let img = posegnn::image::decode(
        &std::fs::read(&frames[0].image).unwrap(),
        Default::default(),
    )
    .unwrap();
    let req = proto::LocalizeRequest {
        image: Some(proto::localize_request::Image::Raw(proto::RawImage {
            width: img.width(),
            height: img.height(),
            rgb8: img.into_raw(),
        })),
        k: 3,
        ..Default::default()
    };
    let r = client.localize(req).await.unwrap().into_inner();
    let want = common::localize_all(&map, &features[..map.index().dim()], None, Some(3)).unwrap();
    assert_close(pose_of(&r), &want[0].pose, 1e-5, "raw");
    assert!(r.neighbors.is_empty(), "neighbours only when asked for");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_stream_answers_in_request_order() {
    let Some(f) = fixture() else { return };
    let server = Server::start(f, &[]);
    let mut client = server.client().await;
    let frames = test_frames(f);
    let requests: Vec<_> = (0..12)
        .map(|i| encoded(&frames[i % frames.len()].image, &i.to_string()))
        .collect();
    let mut answers = client
        .localize_stream(tokio_stream::iter(requests))
        .await
        .unwrap()
        .into_inner();
    let mut ids = Vec::new();
    while let Some(r) = answers.message().await.unwrap() {
        ids.push(r.request_id);
    }
    let want: Vec<String> = (0..12).map(|i| i.to_string()).collect();
    assert_eq!(ids, want);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn maps_are_listed_and_reflection_and_metrics_work() {
    let Some(f) = fixture() else { return };
    let server = Server::start(f, &[]);
    let mut client = server.client().await;
    let maps = client
        .list_maps(proto::ListMapsRequest {})
        .await
        .unwrap()
        .into_inner()
        .maps;
    assert_eq!(maps.len(), 1);
    let m = &maps[0];
    assert_eq!(
        (m.map_id.as_str(), m.backbone.as_str(), m.k, m.ensemble),
        ("kitchen", "efficientnet-lite0", 5, 2)
    );
    assert_eq!(m.model_kind, "wl");
    assert_eq!(m.search, "exact");
    assert!(m.n_training_images > 0);
    let b = m.training_bounds.as_ref().unwrap();
    assert!(b.min.as_ref().unwrap().x <= b.max.as_ref().unwrap().x);
    let one = client
        .get_map(proto::GetMapRequest {
            map_id: "kitchen".into(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(&one, m);
    let err = client
        .get_map(proto::GetMapRequest {
            map_id: "attic".into(),
        })
        .await
        .unwrap_err();
    assert_eq!(err.code(), Code::NotFound);

    // Reflection lists the relocalizer, admin and health services.
    use tonic_reflection::pb::v1::ServerReflectionRequest;
    use tonic_reflection::pb::v1::server_reflection_client::ServerReflectionClient;
    use tonic_reflection::pb::v1::server_reflection_request::MessageRequest;
    use tonic_reflection::pb::v1::server_reflection_response::MessageResponse;
    let channel = Channel::from_shared(format!("http://{}", server.addr))
        .unwrap()
        .connect()
        .await
        .unwrap();
    let mut reflection = ServerReflectionClient::new(channel);
    let request = ServerReflectionRequest {
        host: String::new(),
        message_request: Some(MessageRequest::ListServices(String::new())),
    };
    let mut replies = reflection
        .server_reflection_info(tokio_stream::iter([request]))
        .await
        .unwrap()
        .into_inner();
    let reply = replies.message().await.unwrap().unwrap();
    let Some(MessageResponse::ListServicesResponse(list)) = reply.message_response else {
        panic!("unexpected reflection reply {reply:?}");
    };
    let names: Vec<String> = list.service.into_iter().map(|s| s.name).collect();
    assert!(
        names.contains(&"posegnn.v1.Relocalizer".to_string()),
        "{names:?}"
    );
    assert!(
        names.contains(&"grpc.health.v1.Health".to_string()),
        "{names:?}"
    );
    assert!(names.contains(&"posegnn.v1.Admin".to_string()), "{names:?}");

    // Without a token the admin calls are off.
    let err = AdminClient::new(server.channel().await)
        .reload_maps(proto::ReloadMapsRequest {})
        .await
        .unwrap_err();
    assert_eq!(err.code(), Code::PermissionDenied, "{}", err.message());

    // The container health probe built from the project agrees.
    let probe = |addr: &str, service: &str| {
        std::process::Command::new(env!("CARGO_BIN_EXE_posegnn-health"))
            .args(["--addr", addr, "--service", service, "--timeout-ms", "2000"])
            .output()
            .unwrap()
    };
    let ok = probe(&server.addr.to_string(), "");
    assert!(ok.status.success(), "{ok:?}");
    assert_eq!(String::from_utf8_lossy(&ok.stdout).trim(), "SERVING");
    let unknown = probe(&server.addr.to_string(), "no.such.Service");
    assert!(!unknown.status.success(), "{unknown:?}");
    let closed = probe("127.0.0.1:1", "");
    assert!(!closed.status.success());
    assert!(String::from_utf8_lossy(&closed.stderr).contains("cannot connect"));

    // One request, then its stages and count show on /metrics.
    let frames = test_frames(f);
    client
        .localize(encoded(&frames[0].image, "m"))
        .await
        .unwrap();
    let _ = client.localize(proto::LocalizeRequest::default()).await;
    let text = http_get(&server.metrics, "/metrics");
    for needle in [
        "posegnn_stage_seconds_count{stage=\"extract\"}",
        "posegnn_stage_seconds_count{stage=\"decode\"}",
        "posegnn_stage_seconds_count{stage=\"total\"}",
        "posegnn_batch_size_bucket",
        "posegnn_queue_depth",
        "posegnn_requests_total{map=\"kitchen\",code=\"Ok\"} 1",
        "posegnn_requests_total{map=\"kitchen\",code=\"InvalidArgument\"} 1",
    ] {
        assert!(text.contains(needle), "{needle} missing from:\n{text}");
    }
    // The kernels' backend, as this process (same CPU, same POSEGNN_ISA) chose it.
    let kernels = format!("kernels=\"{}\"", posegnn::kernels::dispatch::isa().name());
    let info = text
        .lines()
        .find(|l| l.starts_with("posegnn_build_info{"))
        .unwrap_or_else(|| panic!("posegnn_build_info missing from:\n{text}"));
    assert!(info.contains(&kernels) && info.ends_with(" 1"), "{info}");
}

/// A backend the CPU (or this build) lacks is refused at start with a clear message: no x86
/// machine has NEON, and AVX-512 is refused where the CPU has only AVX2.
#[test]
fn a_forced_backend_the_cpu_lacks_is_refused() {
    let mut refused = vec!["neon"];
    if posegnn::kernels::dispatch::check()
        .is_ok_and(|i| i < posegnn::kernels::dispatch::Isa::Avx512)
        && std::env::var_os("POSEGNN_ISA").is_none()
    {
        refused.push("avx512");
    }
    for isa in refused {
        let out = std::process::Command::new(env!("CARGO_BIN_EXE_posegnn-server"))
            .args(["--listen", "127.0.0.1:0"])
            .env("POSEGNN_ISA", isa)
            .output()
            .unwrap();
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{isa}: the server started");
        assert!(
            stderr.contains(&format!("POSEGNN_ISA={isa}: this CPU has no {isa}")),
            "{isa}: {stderr}"
        );
    }
}

/// A plain HTTP/1.1 GET, body returned.
fn http_get(addr: &str, path: &str) -> String {
    let mut s = std::net::TcpStream::connect(addr).unwrap();
    write!(
        s,
        "GET {path} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n\r\n"
    )
    .unwrap();
    let mut out = String::new();
    s.read_to_string(&mut out).unwrap();
    assert!(out.starts_with("HTTP/1.1 200"), "{out}");
    out
}

/// A PNG whose header claims `w` x `h` pixels and whose data is a stub: a decompression bomb
/// as far as the header goes.
fn png_header_only(w: u32, h: u32) -> Vec<u8> {
    let mut ihdr = b"IHDR".to_vec();
    ihdr.extend(w.to_be_bytes());
    ihdr.extend(h.to_be_bytes());
    ihdr.extend([8, 2, 0, 0, 0]);
    let mut png = b"\x89PNG\r\n\x1a\n".to_vec();
    png.extend(13u32.to_be_bytes());
    png.extend(&ihdr);
    png.extend(crc32fast::hash(&ihdr).to_be_bytes());
    png
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_requests_get_the_documented_codes() {
    let Some(f) = fixture() else { return };
    let server = Server::start(f, &["--max-k", "8"]);
    let mut client = server.client().await;
    let frames = test_frames(f);
    let good = encoded(&frames[0].image, "ok");
    let with_image = |image| proto::LocalizeRequest {
        image: Some(image),
        ..Default::default()
    };
    use proto::localize_request::Image;
    let raw = |w, h, n| {
        Image::Raw(proto::RawImage {
            width: w,
            height: h,
            rgb8: vec![7; n],
        })
    };
    let cases: Vec<(&str, proto::LocalizeRequest, Code)> = vec![
        (
            "no image",
            proto::LocalizeRequest::default(),
            Code::InvalidArgument,
        ),
        (
            "empty bytes",
            with_image(Image::Encoded(Vec::new())),
            Code::InvalidArgument,
        ),
        (
            "not an image",
            with_image(Image::Encoded(b"GIF89a is not supported at all".to_vec())),
            Code::InvalidArgument,
        ),
        (
            "truncated jpeg",
            with_image(Image::Encoded(
                std::fs::read(&frames[0].image).unwrap()[..2000].to_vec(),
            )),
            Code::InvalidArgument,
        ),
        (
            "decompression bomb",
            with_image(Image::Encoded(png_header_only(100_000, 100_000))),
            Code::InvalidArgument,
        ),
        (
            "raw length mismatch",
            with_image(raw(4, 4, 47)),
            Code::InvalidArgument,
        ),
        (
            "raw zero size",
            with_image(raw(0, 4, 0)),
            Code::InvalidArgument,
        ),
        (
            "raw too large",
            with_image(raw(10_000, 10_000, 3)),
            Code::InvalidArgument,
        ),
        (
            "k over the server limit",
            proto::LocalizeRequest {
                k: 9,
                ..good.clone()
            },
            Code::InvalidArgument,
        ),
        (
            "unknown map",
            proto::LocalizeRequest {
                map_id: "attic".into(),
                ..good.clone()
            },
            Code::NotFound,
        ),
    ];
    for (what, req, code) in cases {
        let err = client.localize(req).await.expect_err(what);
        assert_eq!(err.code(), code, "{what}: {err}");
        assert!(!err.message().is_empty(), "{what}");
    }
    // After all of that the server still answers.
    client.localize(good).await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sixty_four_concurrent_requests_are_all_answered() {
    let Some(f) = fixture() else { return };
    let server = Server::start(f, &["--queue-capacity", "64"]);
    let client = server.client().await;
    let frames = test_frames(f);
    let tasks: Vec<_> = (0..64)
        .map(|i| {
            let mut c = client.clone();
            let req = encoded(&frames[i % frames.len()].image, &i.to_string());
            tokio::spawn(async move { c.localize(req).await.map(|r| r.into_inner()) })
        })
        .collect();
    let mut batched = 0;
    for (i, t) in tasks.into_iter().enumerate() {
        let r = t.await.unwrap().unwrap();
        assert_eq!(r.request_id, i.to_string());
        batched = batched.max(r.batch_size);
    }
    assert!(
        batched > 1,
        "concurrent requests should share backbone passes"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_full_queue_answers_resource_exhausted_and_the_server_recovers() {
    let Some(f) = fixture() else { return };
    let server = Server::start(f, &["--queue-capacity", "2", "--max-batch", "1"]);
    let client = server.client().await;
    let frames = test_frames(f);
    let tasks: Vec<_> = (0..16)
        .map(|i| {
            let mut c = client.clone();
            let req = encoded(&frames[i % frames.len()].image, &i.to_string());
            tokio::spawn(async move { c.localize(req).await.map(|_| ()) })
        })
        .collect();
    let (mut ok, mut exhausted) = (0, 0);
    for t in tasks {
        match t.await.unwrap() {
            Ok(()) => ok += 1,
            Err(s) if s.code() == Code::ResourceExhausted => exhausted += 1,
            Err(s) => panic!("unexpected {s}"),
        }
    }
    assert!(ok >= 1 && exhausted >= 1, "{ok} ok, {exhausted} refused");
    let mut c = client.clone();
    c.localize(encoded(&frames[0].image, "after"))
        .await
        .unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sigterm_under_load_answers_every_accepted_request() {
    let Some(f) = fixture() else { return };
    let mut server = Server::start(f, &["--max-batch", "4"]);
    let client = server.client().await;
    let frames = test_frames(f);
    let tasks: Vec<_> = (0..24)
        .map(|i| {
            let mut c = client.clone();
            let req = encoded(&frames[i % frames.len()].image, &i.to_string());
            tokio::spawn(async move { c.localize(req).await.map(|r| r.into_inner()) })
        })
        .collect();
    // Let the requests be admitted, then signal while the model is still working through them.
    tokio::time::sleep(Duration::from_millis(300)).await;
    let pid = server.child.id().to_string();
    assert!(
        Command::new("kill")
            .args(["-TERM", &pid])
            .status()
            .unwrap()
            .success()
    );
    // What a client sends after the signal is refused as UNAVAILABLE (retry elsewhere).
    tokio::time::sleep(Duration::from_millis(100)).await;
    let late = client
        .clone()
        .localize(encoded(&frames[0].image, "late"))
        .await
        .unwrap_err();
    assert_eq!(late.code(), Code::Unavailable, "{}", late.message());
    let mut answered = 0;
    for t in tasks {
        let r = t.await.unwrap().unwrap();
        assert!(r.pose.is_some());
        answered += 1;
    }
    assert_eq!(answered, 24);
    let start = Instant::now();
    let status = loop {
        if let Some(s) = server.child.try_wait().unwrap() {
            break s;
        }
        assert!(
            start.elapsed() < Duration::from_secs(30),
            "server did not exit"
        );
        std::thread::sleep(Duration::from_millis(50));
    };
    assert!(status.success(), "exit status {status}");
    let gone = client
        .clone()
        .localize(encoded(&frames[0].image, "after exit"))
        .await
        .unwrap_err();
    assert_eq!(gone.code(), Code::Unavailable, "{}", gone.message());
}

/// The Python interpreter (`PYTHON`, default python3) when it has grpcio and grpcio-tools;
/// without them the test is skipped, or fails under CI.
fn python_with_grpc() -> Option<String> {
    let python = std::env::var("PYTHON").unwrap_or_else(|_| "python3".into());
    let has_grpc = Command::new(&python)
        .args(["-c", "import grpc, grpc_tools"])
        .status()
        .is_ok_and(|s| s.success());
    if !has_grpc {
        assert!(
            !common::in_ci(),
            "CI=true but {python} lacks grpcio / grpcio-tools (pip install -r examples/python/requirements.txt)"
        );
        common::skipped("python grpcio / grpcio-tools not installed");
        return None;
    }
    Some(python)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_python_grpcio_client_localizes_an_image() {
    let Some(f) = fixture() else { return };
    let Some(python) = python_with_grpc() else {
        return;
    };
    let server = Server::start(f, &[]);
    server.client().await;
    let frames = test_frames(f);
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("examples/python/localize.py");
    let out = Command::new(&python)
        .arg(&script)
        .args(["--addr", &server.addr, "--image"])
        .arg(&frames[0].image)
        .args(["--request-id", "py-1"])
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "python client failed:\n{stdout}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_str(stdout.trim()).unwrap();
    assert_eq!(v["request_id"], "py-1");
    assert_eq!(v["map_id"], "kitchen");
    assert!(v["position"][0].as_f64().unwrap().is_finite());
    let q: Vec<f64> = (0..4)
        .map(|i| v["orientation"][i].as_f64().unwrap())
        .collect();
    let norm = q.iter().map(|x| x * x).sum::<f64>().sqrt();
    assert!((norm - 1.0).abs() < 1e-6, "{q:?}");
    // This map has no geometry: the answer says so and is the coarse pose.
    assert_eq!(v["refinement"]["status"], "NO_GEOMETRY", "{v}");
    assert_eq!(v["coarse_position"], v["position"]);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_request_past_its_deadline_is_answered_deadline_exceeded() {
    let Some(f) = fixture() else { return };
    let server = Server::start(f, &["--max-batch", "1", "--queue-capacity", "128"]);
    let client = server.client().await;
    let frames = test_frames(f);
    // Keep the model thread busy for ~0.8 s, then ask for an answer within 200 ms. (The server
    // answers a tenth of the timeout, here 20 ms, before the deadline; a much shorter timeout
    // lets the client's own timer win, and tonic's client reports that as CANCELLED.) How many requests that takes depends on how
    // fast this machine runs the backbone, so one warm request is timed first.
    let mut warm = client.clone();
    warm.localize(encoded(&frames[0].image, "warm-up"))
        .await
        .unwrap();
    let timing = warm
        .localize(encoded(&frames[0].image, "timed"))
        .await
        .unwrap()
        .into_inner()
        .timing
        .unwrap();
    let per_request_ms = (timing.extract_us as f64 / 1e3).max(1.0);
    let busy_requests = ((800.0 / per_request_ms).ceil() as usize).clamp(10, 120);
    // On a host loaded by the other tests the server's timer can wake later than the 20 ms it
    // has before the client's: that round ends CANCELLED by the client's own transport timeout
    // and is tried again (three rounds lost in a row once in a full CI run on 2 cores, so six).
    // A server that ignored deadlines would give CANCELLED every time.
    const ROUNDS: usize = 6;
    for attempt in 0..ROUNDS {
        let busy: Vec<_> = (0..busy_requests)
            .map(|i| {
                let mut c = client.clone();
                let req = encoded(&frames[i % frames.len()].image, &i.to_string());
                tokio::spawn(async move { c.localize(req).await.map(|_| ()) })
            })
            .collect();
        tokio::time::sleep(Duration::from_millis(30)).await;
        let mut req = tonic::Request::new(encoded(&frames[0].image, "late"));
        req.set_timeout(Duration::from_millis(200));
        let mut c = client.clone();
        let err = c.localize(req).await.unwrap_err();
        for t in busy {
            t.await.unwrap().unwrap();
        }
        let client_timer =
            err.code() == Code::Cancelled && err.message().contains("Timeout expired");
        if client_timer && attempt + 1 < ROUNDS {
            eprintln!("attempt {attempt}: the client's timer won ({err}); again");
            continue;
        }
        assert_eq!(err.code(), Code::DeadlineExceeded, "{err}");
        break;
    }
    // The server is unharmed.
    let mut c = client.clone();
    c.localize(encoded(&frames[0].image, "after"))
        .await
        .unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn hnsw_search_serves_the_same_poses_on_a_small_map() {
    let Some(f) = fixture() else { return };
    // Threshold 0: every map searches with HNSW. On 30 training images its candidate list covers
    // the whole map, so the neighbours, and hence the poses, must be the exact search's.
    let server = Server::start(f, &["--hnsw-threshold", "0"]);
    let mut client = server.client().await;
    let info = client
        .list_maps(proto::ListMapsRequest {})
        .await
        .unwrap()
        .into_inner()
        .maps;
    assert_eq!(info[0].search, "hnsw");
    let frames = test_frames(f);
    let map = Map::load(&f.maps.join("kitchen"), None).unwrap();
    let net = backbone::load(map.manifest.backbone, &f.weights).unwrap();
    let features = extract(net.as_ref(), &frames, None, 8, false).unwrap();
    let exact = common::localize_all(&map, &features, None, None).unwrap();
    for (frame, want) in frames.iter().zip(&exact) {
        let r = client
            .localize(encoded(&frame.image, &frame.id))
            .await
            .unwrap()
            .into_inner();
        assert_close(pose_of(&r), &want.pose, 1e-5, &frame.id);
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_load_generator_runs_a_bounded_test_without_errors() {
    let Some(f) = fixture() else { return };
    let server = Server::start(f, &[]);
    server.client().await;
    let dir = common::scratch("load-generator");
    let run = |args: &[&str], json: &Path| {
        let out = Command::new(env!("CARGO_BIN_EXE_posegnn-load"))
            .args(["--target", &format!("http://{}", server.addr), "--images"])
            .arg(&f.dataset)
            .args(args)
            .arg("--json")
            .arg(json)
            .env("RUST_LOG", "warn")
            .output()
            .unwrap();
        let text = String::from_utf8_lossy(&out.stdout).into_owned();
        assert!(
            out.status.success(),
            "posegnn-load failed:\n{text}{}",
            String::from_utf8_lossy(&out.stderr)
        );
        println!("{text}");
        let v: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(json).unwrap()).unwrap();
        v
    };
    // Ten seconds, closed loop, four clients: bounded in time, stops by itself, zero errors.
    let start = Instant::now();
    let v = run(
        &["--concurrency", "4", "--duration", "10"],
        &dir.join("closed.json"),
    );
    assert!(start.elapsed() < Duration::from_secs(40));
    assert_eq!(v["errors"], serde_json::json!({}), "{v}");
    assert!(v["ok"].as_u64().unwrap() > 10, "{v}");
    assert_eq!(v["ok"], v["requests"]);
    assert!(v["latency_ms"]["p99"].as_f64().unwrap() >= v["latency_ms"]["p50"].as_f64().unwrap());
    assert!(
        v["median_translation_m"].as_f64().unwrap().is_finite(),
        "{v}"
    );
    // Bounded by count, through the stream, and open loop at a fixed rate.
    let v = run(
        &["--stream", "--concurrency", "2", "--requests", "12"],
        &dir.join("stream.json"),
    );
    assert_eq!(
        (v["ok"].as_u64(), v["requests"].as_u64()),
        (Some(12), Some(12)),
        "{v}"
    );
    let v = run(
        &["--rate", "10", "--concurrency", "8", "--requests", "10"],
        &dir.join("open.json"),
    );
    assert_eq!(v["mode"], "open-loop");
    assert_eq!(v["ok"].as_u64(), Some(10), "{v}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_damaged_map_is_refused_by_name_and_the_others_are_served() {
    let Some(f) = fixture() else { return };
    let dir = common::scratch("damaged-map");
    let maps = dir.join("maps");
    for name in ["kitchen", "broken"] {
        copy_map(&f.maps.join("kitchen"), &maps.join(name));
    }
    let tensors = maps.join("broken/map.safetensors");
    let mut bytes = std::fs::read(&tensors).unwrap();
    let middle = bytes.len() / 2;
    bytes[middle] ^= 0x01;
    std::fs::write(&tensors, bytes).unwrap();

    let server = Server::start(&f.with_maps(&maps), &[]);
    let mut client = server.client().await;
    let listed: Vec<String> = client
        .list_maps(proto::ListMapsRequest {})
        .await
        .unwrap()
        .into_inner()
        .maps
        .into_iter()
        .map(|m| m.map_id)
        .collect();
    assert_eq!(listed, ["kitchen"]);
    let frame = &test_frames(f)[0];
    let mut request = encoded(&frame.image, "damaged");
    request.map_id = "broken".into();
    let err = client.localize(request.clone()).await.unwrap_err();
    assert_eq!(err.code(), Code::NotFound);
    assert!(
        err.message().contains("failed to load") && err.message().contains("map.safetensors"),
        "{}",
        err.message()
    );
    // With a map missing, an empty id no longer means "the only map".
    request.map_id = String::new();
    let err = client.localize(request.clone()).await.unwrap_err();
    assert_eq!(err.code(), Code::NotFound, "{}", err.message());
    request.map_id = "kitchen".into();
    client.localize(request).await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_configured_token_is_required_and_health_stays_open() {
    let Some(f) = fixture() else { return };
    let dir = common::scratch("auth-token");
    let token_file = dir.join("token");
    std::fs::write(&token_file, "correct horse\n").unwrap();
    let server = Server::start(f, &["--auth-token-file", token_file.to_str().unwrap()]);
    // client() waits on grpc.health, which needs no token.
    let mut client = server.client().await;
    let frame = &test_frames(f)[0];
    let with = |token: Option<&str>| {
        let mut r = tonic::Request::new(encoded(&frame.image, "auth"));
        if let Some(t) = token {
            r.metadata_mut()
                .insert("authorization", format!("Bearer {t}").parse().unwrap());
        }
        r
    };
    for bad in [None, Some("correct"), Some("correct horse battery")] {
        let err = client.localize(with(bad)).await.unwrap_err();
        assert_eq!(
            err.code(),
            Code::Unauthenticated,
            "{bad:?}: {}",
            err.message()
        );
    }
    let err = client
        .list_maps(proto::ListMapsRequest {})
        .await
        .unwrap_err();
    assert_eq!(err.code(), Code::Unauthenticated);
    client.localize(with(Some("correct horse"))).await.unwrap();
    // The load generator carries the token too.
    let load = |token: &str| {
        let out = Command::new(env!("CARGO_BIN_EXE_posegnn-load"))
            .args(["--target", &format!("http://{}", server.addr), "--images"])
            .arg(&f.dataset)
            .args(["--requests", "3", "--token", token, "--json"])
            .arg(dir.join("load.json"))
            .env("RUST_LOG", "warn")
            .output()
            .unwrap();
        assert!(out.status.success(), "{out:?}");
        serde_json::from_str::<serde_json::Value>(
            &std::fs::read_to_string(dir.join("load.json")).unwrap(),
        )
        .unwrap()
    };
    assert_eq!(load("correct horse")["ok"], 3);
    assert_eq!(load("wrong")["errors"]["Unauthenticated"], 3);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn ten_times_the_capacity_is_refused_fast_and_the_server_stays_up() {
    let Some(f) = fixture() else { return };
    // Capacity on these machines is ~25-40 answers/s; 300/s offered is roughly 10x.
    let server = Server::start(f, &["--queue-capacity", "4"]);
    server.client().await;
    let dir = common::scratch("overload");
    let out = Command::new(env!("CARGO_BIN_EXE_posegnn-load"))
        .args(["--target", &format!("http://{}", server.addr), "--images"])
        .arg(&f.dataset)
        .args(["--rate", "300", "--concurrency", "512", "--duration", "5"])
        .arg("--json")
        .arg(dir.join("overload.json"))
        .env("RUST_LOG", "warn")
        .output()
        .unwrap();
    assert!(out.status.success(), "{out:?}");
    println!("{}", String::from_utf8_lossy(&out.stdout));
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("overload.json")).unwrap()).unwrap();
    // Admitted requests are answered, the excess is refused as RESOURCE_EXHAUSTED, nothing else.
    assert!(v["ok"].as_u64().unwrap() > 0, "{v}");
    let errors = v["errors"].as_object().unwrap();
    assert!(
        errors["ResourceExhausted"].as_u64().unwrap() > v["ok"].as_u64().unwrap(),
        "{v}"
    );
    assert_eq!(errors.len(), 1, "{v}");
    let status = std::fs::read_to_string(format!("/proc/{}/status", server.child.id())).unwrap();
    let peak = status
        .lines()
        .find(|l| l.starts_with("VmHWM"))
        .unwrap_or("");
    println!("server {peak}");
    // Still serving afterwards.
    let probe = Command::new(env!("CARGO_BIN_EXE_posegnn-health"))
        .args(["--addr", &server.addr])
        .output()
        .unwrap();
    assert!(probe.status.success(), "{probe:?}");
}

/// Copies a map directory's two files.
fn copy_map(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for file in ["manifest.json", "map.safetensors"] {
        std::fs::copy(from.join(file), to.join(file)).unwrap();
    }
}

/// Rewrites a map's low-confidence threshold: a valid change of the manifest that every answer
/// shows, so a test can tell which version of the map answered.
fn set_threshold(map: &Path, threshold: f32) {
    let path = map.join("manifest.json");
    let mut m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    m["training"]["low_confidence_distance"] = serde_json::json!(threshold);
    std::fs::write(&path, serde_json::to_string_pretty(&m).unwrap()).unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn maps_reload_under_load_without_a_failed_request() {
    use std::sync::Arc;
    use std::sync::atomic::{AtomicBool, Ordering};
    let Some(f) = fixture() else { return };
    let dir = common::scratch("reload");
    let maps = dir.join("maps");
    let kitchen = maps.join("kitchen");
    copy_map(&f.maps.join("kitchen"), &kitchen);
    set_threshold(&kitchen, 11.0);
    let token_file = dir.join("token");
    std::fs::write(&token_file, "reload me").unwrap();
    let server = Server::start(
        &f.with_maps(&maps),
        &["--auth-token-file", token_file.to_str().unwrap()],
    );
    let channel = server.channel().await;
    let authed = |token: &str| {
        let value: tonic::metadata::MetadataValue<_> = format!("Bearer {token}").parse().unwrap();
        move |mut r: tonic::Request<()>| {
            r.metadata_mut().insert("authorization", value.clone());
            Ok(r)
        }
    };
    let mut admin = AdminClient::with_interceptor(channel.clone(), authed("reload me"));
    let err = AdminClient::with_interceptor(channel.clone(), authed("guess"))
        .reload_maps(proto::ReloadMapsRequest {})
        .await
        .unwrap_err();
    assert_eq!(err.code(), Code::Unauthenticated);

    // Four clients localize in "kitchen" the whole time; every answer must be a pose.
    let stop = Arc::new(AtomicBool::new(false));
    let frames = test_frames(f);
    let load: Vec<_> = (0..4)
        .map(|c| {
            let mut client =
                RelocalizerClient::with_interceptor(channel.clone(), authed("reload me"));
            let stop = stop.clone();
            let frames = frames.clone();
            tokio::spawn(async move {
                let mut seen = Vec::new();
                let mut i = c;
                while !stop.load(Ordering::SeqCst) {
                    let mut req = encoded(&frames[i % frames.len()].image, &i.to_string());
                    req.map_id = "kitchen".into();
                    let r = client.localize(req).await.map(|r| r.into_inner());
                    seen.push(r.map(|r| r.confidence.unwrap().low_confidence_distance));
                    i += 4;
                }
                seen
            })
        })
        .collect();
    let threshold_now = || {
        let mut client = RelocalizerClient::with_interceptor(channel.clone(), authed("reload me"));
        let frame = frames[0].image.clone();
        async move {
            let mut req = encoded(&frame, "probe");
            req.map_id = "kitchen".into();
            let r = client.localize(req).await.unwrap().into_inner();
            r.confidence.unwrap().low_confidence_distance
        }
    };
    let reload = |admin: &mut AdminClient<_>| {
        let mut admin = admin.clone();
        async move {
            admin
                .reload_maps(proto::ReloadMapsRequest {})
                .await
                .map(|r| {
                    r.into_inner()
                        .maps
                        .into_iter()
                        .map(|m| {
                            (
                                m.map_id,
                                Outcome::try_from(m.outcome).unwrap(),
                                m.kept_previous,
                                m.message,
                            )
                        })
                        .collect::<Vec<_>>()
                })
        }
    };
    let outcomes = |v: &[(String, Outcome, bool, String)]| -> Vec<(String, Outcome, bool)> {
        v.iter().map(|(id, o, k, _)| (id.clone(), *o, *k)).collect()
    };
    tokio::time::sleep(Duration::from_millis(300)).await;

    // 1. A changed map and a new one.
    set_threshold(&kitchen, 22.0);
    copy_map(&f.maps.join("kitchen"), &maps.join("annex"));
    let r = reload(&mut admin).await.unwrap();
    assert_eq!(
        outcomes(&r),
        [
            ("annex".into(), Outcome::Loaded, false),
            ("kitchen".into(), Outcome::Updated, false)
        ]
    );
    assert_eq!(threshold_now().await, 22.0);
    let mut client = RelocalizerClient::with_interceptor(channel.clone(), authed("reload me"));
    let listed: Vec<String> = client
        .list_maps(proto::ListMapsRequest {})
        .await
        .unwrap()
        .into_inner()
        .maps
        .into_iter()
        .map(|m| m.map_id)
        .collect();
    assert_eq!(listed, ["annex", "kitchen"]);

    // 2. Nothing changed: nothing is loaded again.
    let r = reload(&mut admin).await.unwrap();
    assert!(r.iter().all(|m| m.1 == Outcome::Unchanged), "{r:?}");

    // 3. A damaged new version: refused by name, the previous one keeps serving.
    set_threshold(&kitchen, 33.0);
    let tensors = kitchen.join("map.safetensors");
    let good = std::fs::read(&tensors).unwrap();
    let mut bad = good.clone();
    let end = bad.len() - 1;
    bad[end] ^= 0x40;
    // As a new file renamed over the old one, as maps are replaced: the served version's file
    // may be memory-mapped, and is never rewritten in place (map::storage).
    let staged = kitchen.join(".map.safetensors.new");
    std::fs::write(&staged, &bad).unwrap();
    std::fs::rename(&staged, &tensors).unwrap();
    std::fs::remove_dir_all(maps.join("annex")).unwrap();
    let r = reload(&mut admin).await.unwrap();
    assert_eq!(
        outcomes(&r),
        [
            ("annex".into(), Outcome::Removed, false),
            ("kitchen".into(), Outcome::Failed, true)
        ]
    );
    assert!(r[1].3.contains("map.safetensors"), "{}", r[1].3);
    assert_eq!(threshold_now().await, 22.0);

    // 4. A maps directory that cannot be read: FAILED_PRECONDITION, nothing changes.
    let moved = dir.join("maps-moved");
    std::fs::rename(&maps, &moved).unwrap();
    let err = reload(&mut admin).await.unwrap_err();
    assert_eq!(err.code(), Code::FailedPrecondition, "{}", err.message());
    std::fs::rename(&moved, &maps).unwrap();
    assert_eq!(threshold_now().await, 22.0);

    // 5. SIGHUP reloads too: the repaired map comes in.
    std::fs::write(&staged, &good).unwrap();
    std::fs::rename(&staged, &tensors).unwrap();
    set_threshold(&kitchen, 44.0);
    let pid = server.child.id().to_string();
    assert!(
        Command::new("kill")
            .args(["-HUP", &pid])
            .status()
            .unwrap()
            .success()
    );
    let start = Instant::now();
    while threshold_now().await != 44.0 {
        assert!(
            start.elapsed() < Duration::from_secs(30),
            "SIGHUP did not reload"
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    }

    stop.store(true, Ordering::SeqCst);
    let mut answers = 0;
    let mut versions = std::collections::BTreeSet::new();
    for t in load {
        for r in t.await.unwrap() {
            let threshold = r.unwrap_or_else(|e| panic!("a request failed during reloads: {e:?}"));
            versions.insert(threshold as u32);
            answers += 1;
        }
    }
    eprintln!("{answers} answers during the reloads, thresholds seen {versions:?}");
    assert!(
        versions.contains(&11) && versions.contains(&22),
        "{versions:?}"
    );
}

/// A test PKI written as PEM files: a CA, a server certificate for localhost / 127.0.0.1, a
/// client certificate from the same CA and one from a CA the server does not trust.
struct Pki {
    ca: PathBuf,
    server: (PathBuf, PathBuf),
    client: (PathBuf, PathBuf),
    stranger: (PathBuf, PathBuf),
}

fn pki(dir: &Path) -> Pki {
    use rcgen::{
        BasicConstraints, CertificateParams, CertifiedIssuer, DnType, ExtendedKeyUsagePurpose,
        IsCa, KeyPair,
    };
    std::fs::create_dir_all(dir).unwrap();
    let write = |name: &str, pem: String| {
        let path = dir.join(name);
        std::fs::write(&path, pem).unwrap();
        path
    };
    let ca = |name: &str| {
        let mut p = CertificateParams::new(Vec::<String>::new()).unwrap();
        p.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
        p.distinguished_name.push(DnType::CommonName, name);
        CertifiedIssuer::self_signed(p, KeyPair::generate().unwrap()).unwrap()
    };
    let leaf = |issuer: &CertifiedIssuer<'_, KeyPair>,
                names: &[&str],
                usage: ExtendedKeyUsagePurpose,
                file: &str| {
        let key = KeyPair::generate().unwrap();
        let mut p = CertificateParams::new(names.iter().map(|s| s.to_string()).collect::<Vec<_>>())
            .unwrap();
        p.extended_key_usages = vec![usage];
        let cert = p.signed_by(&key, issuer).unwrap();
        (
            write(&format!("{file}.crt"), cert.pem()),
            write(&format!("{file}.key"), key.serialize_pem()),
        )
    };
    let trusted = ca("posegnn test CA");
    let other = ca("someone else's CA");
    Pki {
        ca: write("ca.crt", trusted.as_ref().pem()),
        server: leaf(
            &trusted,
            &["localhost", "127.0.0.1"],
            ExtendedKeyUsagePurpose::ServerAuth,
            "server",
        ),
        client: leaf(
            &trusted,
            &["robot-7"],
            ExtendedKeyUsagePurpose::ClientAuth,
            "client",
        ),
        stranger: leaf(
            &other,
            &["intruder"],
            ExtendedKeyUsagePurpose::ClientAuth,
            "stranger",
        ),
    }
}

/// Localizes one frame over `tls`; the error's text when any step fails.
async fn localize_over(
    addr: &str,
    tls: &posegnn::service::tls::ClientTls,
    image: &Path,
) -> Result<proto::LocalizeResponse, String> {
    let channel = tls
        .endpoint(addr)
        .map_err(|e| e.to_string())?
        .connect()
        .await
        .map_err(|e| format!("connect: {e:?}"))?;
    wait_serving(channel.clone()).await;
    RelocalizerClient::new(channel)
        .localize(encoded(image, "tls"))
        .await
        .map(|r| r.into_inner())
        .map_err(|s| format!("{:?}: {}", s.code(), s.message()))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn tls_and_mutual_tls_let_in_only_who_they_should() {
    use posegnn::service::tls::ClientTls;
    let Some(f) = fixture() else { return };
    let dir = common::scratch("tls");
    let pki = pki(&dir);
    let image = test_frames(f)[0].image.clone();
    let path = |p: &PathBuf| p.to_str().unwrap().to_string();
    let trusting = ClientTls {
        ca: Some(pki.ca.clone()),
        domain: Some("localhost".into()),
        ..ClientTls::default()
    };

    // Server TLS: a client that trusts the CA gets its pose; a plaintext client does not.
    let server = Server::start(
        f,
        &[
            "--tls-cert",
            &path(&pki.server.0),
            "--tls-key",
            &path(&pki.server.1),
        ],
    );
    let r = localize_over(&server.addr, &trusting, &image)
        .await
        .unwrap();
    assert!(r.pose.is_some());
    let by_ip = ClientTls {
        domain: None,
        ..trusting.clone()
    };
    localize_over(&server.addr, &by_ip, &image).await.unwrap();
    let plain = tonic::transport::Endpoint::from_shared(format!("http://{}", server.addr))
        .unwrap()
        .connect()
        .await
        .unwrap();
    let err = RelocalizerClient::new(plain)
        .localize(encoded(&image, "plain"))
        .await
        .unwrap_err();
    assert_ne!(err.code(), Code::Ok);
    let untrusting = ClientTls {
        ca: Some(pki.stranger.0.clone()),
        domain: Some("localhost".into()),
        ..ClientTls::default()
    };
    assert!(
        tokio::time::timeout(Duration::from_secs(10), async {
            untrusting.endpoint(&server.addr).unwrap().connect().await
        })
        .await
        .unwrap()
        .is_err(),
        "a client that does not trust the server's CA connected"
    );
    // The tools speak TLS too.
    let health = Command::new(env!("CARGO_BIN_EXE_posegnn-health"))
        .args(["--addr", &server.addr, "--tls-ca", &path(&pki.ca)])
        .args(["--tls-domain", "localhost", "--timeout-ms", "5000"])
        .output()
        .unwrap();
    assert!(health.status.success(), "{health:?}");
    let load = Command::new(env!("CARGO_BIN_EXE_posegnn-load"))
        .args(["--target", &format!("https://{}", server.addr)])
        .args(["--tls-ca", &path(&pki.ca), "--tls-domain", "localhost"])
        .arg("--images")
        .arg(&f.dataset)
        .args(["--requests", "3", "--json"])
        .arg(dir.join("load.json"))
        .env("RUST_LOG", "warn")
        .output()
        .unwrap();
    assert!(load.status.success(), "{load:?}");
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("load.json")).unwrap()).unwrap();
    assert_eq!(report["ok"], 3, "{report}");
    drop(server);

    // Mutual TLS: only a client certificate from the trusted CA gets in.
    let server = Server::start(
        f,
        &[
            "--tls-cert",
            &path(&pki.server.0),
            "--tls-key",
            &path(&pki.server.1),
            "--tls-client-ca",
            &path(&pki.ca),
        ],
    );
    let with_cert = |(cert, key): &(PathBuf, PathBuf)| ClientTls {
        cert: Some(cert.clone()),
        key: Some(key.clone()),
        ..trusting.clone()
    };
    localize_over(&server.addr, &with_cert(&pki.client), &image)
        .await
        .unwrap();
    for (who, tls) in [
        ("no certificate", trusting.clone()),
        ("a stranger's certificate", with_cert(&pki.stranger)),
    ] {
        let attempt = async {
            let channel = tls.endpoint(&server.addr).unwrap().connect().await;
            match channel {
                Err(e) => Err(format!("{e:?}")),
                Ok(c) => RelocalizerClient::new(c)
                    .localize(encoded(&image, "intruder"))
                    .await
                    .map(drop)
                    .map_err(|s| format!("{:?}", s.code())),
            }
        };
        let result = tokio::time::timeout(Duration::from_secs(10), attempt)
            .await
            .unwrap();
        assert!(result.is_err(), "{who} was let in");
    }
    drop(server);

    // A TLS file that cannot be read stops the start at once, naming it.
    let out = Command::new(env!("CARGO_BIN_EXE_posegnn-server"))
        .args(["--maps"])
        .arg(&f.maps)
        .args(["--listen", "127.0.0.1:0", "--metrics-listen", "127.0.0.1:0"])
        .args(["--tls-cert", "/no/such/cert.pem", "--tls-key"])
        .arg(&pki.server.1)
        .output()
        .unwrap();
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("/no/such/cert.pem"), "{stderr}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_graph_pose_map_is_served_through_the_same_protocol() {
    let Some(f) = fixture() else { return };
    let dir = common::scratch("graph-pose-served");
    let maps = dir.join("maps");
    let out = Command::new(env!("CARGO_BIN_EXE_posegnn-train"))
        .arg("--dataset")
        .arg(&f.dataset)
        .arg("--weights")
        .arg(&f.weights)
        .arg("--out")
        .arg(maps.join("cells"))
        .args(["--model", "graph-pose", "--k", "5", "--epochs", "10"])
        .args(["--graph-batch", "8", "--geometry", "none", "--quiet"])
        .env("POSEGNN_CACHE_DIR", dir.join("cache"))
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let map = Map::load(&maps.join("cells"), None).unwrap();
    assert_eq!(map.manifest.model, "graph-pose");
    let net = backbone::load(map.manifest.backbone, &f.weights).unwrap();
    let frames = test_frames(f);
    let features = extract(net.as_ref(), &frames, None, 4, false).unwrap();
    let (cells, _) =
        posegnn::dataset::features::extract_cells(net.as_ref(), &frames, None, 4, false).unwrap();
    let offline = common::localize_all(&map, &features, Some(&cells), None).unwrap();

    let server = Server::start(&f.with_maps(&maps), &[]);
    let mut client = server.client().await;
    let info = client
        .get_map(proto::GetMapRequest {
            map_id: "cells".into(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(info.model_kind, "wl");
    for (frame, want) in frames.iter().zip(&offline) {
        let mut req = encoded(&frame.image, &frame.id);
        req.return_neighbors = true;
        let r = client.localize(req).await.unwrap().into_inner();
        // Decoding the JPEG is the same code on both sides: the server's pose is the offline one.
        assert_close(pose_of(&r), &want.pose, 1e-4, &frame.id);
        assert_eq!(r.neighbors.len(), 5);
    }
    // posegnn-eval reads the cells for such a map by itself.
    let eval = Command::new(env!("CARGO_BIN_EXE_posegnn-eval"))
        .arg("--map")
        .arg(maps.join("cells"))
        .arg("--dataset")
        .arg(&f.dataset)
        .arg("--weights")
        .arg(&f.weights)
        .args(["--quiet", "--no-cache"])
        .output()
        .unwrap();
    assert!(
        eval.status.success(),
        "{}",
        String::from_utf8_lossy(&eval.stderr)
    );
    assert!(String::from_utf8_lossy(&eval.stdout).contains("graph-pose"));
}

/// A map with geometry (the fixture's depth, XFeat) beside a copy of the coarse map marked
/// format 2, in one maps directory; the server gets both weight files.
struct GeoFixture {
    base: &'static Fixture,
    maps: PathBuf,
    xfeat: PathBuf,
}

fn geo_fixture() -> Option<&'static GeoFixture> {
    static GEO: OnceLock<Option<GeoFixture>> = OnceLock::new();
    GEO.get_or_init(|| {
        let base = fixture()?;
        let xfeat = common::file("weights/xfeat.safetensors")?;
        let dir = common::scratch("server-geo-fixture");
        let maps = dir.join("maps");
        let out = Command::new(env!("CARGO_BIN_EXE_posegnn-train"))
            .arg("--dataset")
            .arg(&base.dataset)
            .arg("--weights")
            .arg(&base.weights)
            .arg("--xfeat-weights")
            .arg(&xfeat)
            .arg("--out")
            .arg(maps.join("kitchen"))
            .args(["--k", "5", "--epochs", "150", "--ensemble", "2", "--quiet"])
            .env("POSEGNN_CACHE_DIR", dir.join("cache"))
            .output()
            .ok()?;
        assert!(
            out.status.success(),
            "training the geometric fixture map failed:\n{}",
            String::from_utf8_lossy(&out.stderr)
        );
        // A format-2 map: the coarse map's files under the older version number (format 3
        // added only the geometry, which it has none of).
        let old = maps.join("old");
        copy_map(&base.maps.join("kitchen"), &old);
        let manifest = old.join(posegnn::map::MANIFEST_FILE);
        let mut m: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&manifest).unwrap()).unwrap();
        m["format_version"] = 2.into();
        std::fs::write(&manifest, serde_json::to_string_pretty(&m).unwrap()).unwrap();
        Some(GeoFixture { base, maps, xfeat })
    })
    .as_ref()
}

impl GeoFixture {
    fn start(&self) -> Server {
        self.start_with(&[])
    }

    fn start_with(&self, extra: &[&str]) -> Server {
        let xfeat = self.xfeat.to_str().unwrap().to_string();
        let mut args = vec!["--weights", xfeat.as_str()];
        args.extend_from_slice(extra);
        Server::start(&self.base.with_maps(&self.maps), &args)
    }
}

/// A refined query waits in two queues at once (its XFeat pass runs beside its backbone
/// pass): a flood that fills either one is refused as RESOURCE_EXHAUSTED, every admitted query
/// is answered through the geometric stage, and queries after the flood are answered.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_flood_of_refined_queries_is_answered_or_refused_and_the_server_recovers() {
    let Some(g) = geo_fixture() else { return };
    let server = g.start_with(&["--queue-capacity", "1", "--max-batch", "1"]);
    let client = server.client().await;
    let frames = test_frames(g.base);
    let tasks: Vec<_> = (0..24)
        .map(|i| {
            let mut c = client.clone();
            let mut req = encoded(&frames[i % frames.len()].image, &format!("flood-{i}"));
            req.map_id = "kitchen".into();
            tokio::spawn(async move {
                tokio::time::timeout(Duration::from_secs(120), c.localize(req))
                    .await
                    .map(|r| r.map(|r| r.into_inner()))
            })
        })
        .collect();
    let (mut ok, mut exhausted) = (0, 0);
    for t in tasks {
        match t
            .await
            .unwrap()
            .expect("every query is answered or refused")
        {
            Ok(r) => {
                assert!(went_through_the_geometric_stage(&r), "{r:?}");
                ok += 1
            }
            Err(s) if s.code() == Code::ResourceExhausted => exhausted += 1,
            Err(s) => panic!("unexpected {s}"),
        }
    }
    assert!(ok >= 1 && exhausted >= 1, "{ok} ok, {exhausted} refused");
    for frame in frames.iter().take(3) {
        let mut req = encoded(&frame.image, "after");
        req.map_id = "kitchen".into();
        let mut c = client.clone();
        let r = tokio::time::timeout(Duration::from_secs(60), c.localize(req))
            .await
            .expect("answered after the flood")
            .unwrap()
            .into_inner();
        assert!(went_through_the_geometric_stage(&r), "{r:?}");
    }
}

/// XFeat ran on the query and its keypoints were matched to the map's.
fn went_through_the_geometric_stage(r: &proto::LocalizeResponse) -> bool {
    r.timing.as_ref().is_some_and(|t| t.keypoints_us > 0) && refinement_of(r).matches > 0
}

fn refinement_of(r: &proto::LocalizeResponse) -> &proto::Refinement {
    r.refinement.as_ref().expect("a refinement block")
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn refined_answers_over_grpc_equal_the_offline_path() {
    let Some(g) = geo_fixture() else { return };
    let server = g.start();
    let mut client = server.client().await;

    // posegnn-eval's path: the map's own backbone and XFeat on the decoded image, then
    // Map::localize with refinement.
    let f = g.base;
    let frames = test_frames(f);
    let map = Map::load(&g.maps.join("kitchen"), None).unwrap();
    let geometry = map.manifest.geometry.clone().expect("a geometric map");
    let net = backbone::load(map.manifest.backbone, &f.weights).unwrap();
    let features = extract(net.as_ref(), &frames, None, 8, false).unwrap();
    let extractor = posegnn::local::Extractor::load(
        &g.xfeat,
        posegnn::local::DetectOptions {
            top_k: geometry.refine.query_keypoints,
            ..Default::default()
        },
    )
    .unwrap();
    let dim = map.index().dim();
    let mut refined = 0;
    for (i, frame) in frames.iter().enumerate() {
        let img = posegnn::image::decode(&std::fs::read(&frame.image).unwrap(), Default::default())
            .unwrap();
        let local = extractor.extract(std::slice::from_ref(&img)).unwrap();
        let want = map
            .localize(&posegnn::map::Query {
                features: &features[i * dim..(i + 1) * dim],
                cells: None,
                local: Some(&local[0]),
                camera: None,
                options: posegnn::map::QueryOptions::refined(),
            })
            .unwrap();
        let mut req = encoded(&frame.image, &format!("geo-{i}"));
        req.map_id = "kitchen".into();
        let r = client.localize(req).await.unwrap().into_inner();
        let rf = refinement_of(&r);
        assert_close(pose_of(&r), &want.pose, 1e-5, &frame.id);
        let coarse = r.coarse_pose.as_ref().unwrap();
        let cp = coarse.position.as_ref().unwrap();
        let wc = &want.coarse.pose.position;
        assert!(
            (cp.x - wc[0]).abs() < 1e-5
                && (cp.y - wc[1]).abs() < 1e-5
                && (cp.z - wc[2]).abs() < 1e-5,
            "coarse {cp:?} vs {wc:?}"
        );
        let ev = want.evidence.as_ref().expect("evidence");
        assert_eq!(rf.matches as usize, ev.matches, "{}", frame.id);
        assert_eq!(rf.inliers as usize, ev.inliers, "{}", frame.id);
        assert_eq!(rf.min_inliers as usize, geometry.refine.min_inliers);
        assert_eq!(rf.images_matched.len(), ev.images.len());
        assert_eq!(rf.passes as usize, ev.passes);
        assert_eq!(rf.first_pass_inliers as usize, ev.first_inliers);
        assert_eq!(rf.view_distance_m, ev.pose.map(|_| ev.view_distance_m));
        // The covariance as served: 36 values, the offline answer's, symmetric with a
        // positive diagonal (what a PoseWithCovarianceStamped consumer checks).
        assert_eq!(r.pose_covariance.len(), 36);
        for i in 0..6 {
            assert!(r.pose_covariance[7 * i] > 0.0, "{:?}", r.pose_covariance);
            for j in 0..6 {
                let got = r.pose_covariance[6 * i + j];
                let w = want.covariance[i][j];
                assert!(
                    (got - w).abs() <= 1e-6 * w.abs().max(1e-12),
                    "{i} {j}: {got} vs {w}"
                );
                assert_eq!(got, r.pose_covariance[6 * j + i]);
            }
        }
        match want.status {
            posegnn::map::Status::Refined => {
                refined += 1;
                assert_eq!(rf.status, proto::refinement::Status::Refined as i32);
                assert!(rf.inliers as usize >= geometry.refine.min_inliers);
                assert!(rf.reprojection_rms_px > 0.0 && rf.reprojection_rms_px < 8.0);
                assert!((rf.inlier_ratio - ev.inlier_ratio).abs() < 1e-9);
            }
            posegnn::map::Status::Coarse(_) => {
                assert_ne!(rf.status, proto::refinement::Status::Refined as i32);
                assert!(!rf.message.is_empty());
                // The map's own pose when it serves unverified ones, else the coarse pose.
                assert_eq!(rf.unverified_served, want.unverified_served());
                if rf.unverified_served {
                    assert_eq!(rf.unverified_pose.as_ref(), r.pose.as_ref());
                    assert_close(pose_of(&r), &ev.pose.unwrap(), 1e-5, "an unverified answer");
                } else {
                    assert_close(pose_of(&r), &want.coarse.pose, 1e-5, "a coarse answer");
                }
            }
        }
        let t = r.timing.unwrap();
        assert!(t.keypoints_us > 0 && t.matching_us > 0, "{t:?}");
        // The two passes run side by side; each stage after XFeat runs after both.
        assert!(
            t.total_us >= t.keypoints_us + t.refine_wait_us + t.matching_us + t.pose_us,
            "{t:?}"
        );
        assert!(t.total_us >= t.queue_us + t.extract_us, "{t:?}");
    }
    // The fixture's test frames sit between its training frames: most verify.
    assert!(
        refined * 2 >= frames.len(),
        "{refined} of {} REFINED",
        frames.len()
    );

    // Refinement off: the coarse pose, said so.
    let mut req = encoded(&frames[0].image, "coarse");
    req.map_id = "kitchen".into();
    req.skip_refinement = true;
    let r = client.localize(req).await.unwrap().into_inner();
    assert_eq!(
        refinement_of(&r).status,
        proto::refinement::Status::NotRequested as i32
    );
    assert_eq!(r.pose, r.coarse_pose);
    // A coarse answer's covariance is the wide diagonal one of the coarse stage.
    assert_eq!(r.pose_covariance.len(), 36);
    let coarse_cov = map.coarse_covariance();
    for (i, row) in coarse_cov.iter().enumerate() {
        assert_eq!(r.pose_covariance[7 * i], row[i]);
    }
    assert!(
        r.pose_covariance[0].sqrt() >= 0.05,
        "{:?}",
        r.pose_covariance
    );
    let t = r.timing.unwrap();
    assert_eq!(t.keypoints_us, 0, "no keypoints when refinement is off");

    // GetMap tells the geometry.
    let m = client
        .get_map(proto::GetMapRequest {
            map_id: "kitchen".into(),
        })
        .await
        .unwrap()
        .into_inner();
    assert!(m.has_geometry && m.format_version == 3, "{m:?}");
    assert_eq!(m.keypoints_per_image as usize, geometry.keypoints_per_image);
    assert!(
        m.points_per_image > 100.0 && m.geometry_bytes_per_image > 1000.0,
        "{m:?}"
    );
    assert_eq!(m.points_from, "depth (calibrated)");
    assert_eq!(m.descriptors, "i8");

    // The new stages are in the stage histogram.
    let text = http_get(&server.metrics, "/metrics");
    for stage in [
        "keypoints",
        "matching",
        "pose",
        "refine_queue",
        "refine_wait",
    ] {
        assert!(
            text.contains(&format!("posegnn_stage_seconds_count{{stage=\"{stage}\"}}")),
            "no {stage} stage in\n{text}"
        );
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn nonsense_intrinsics_are_invalid_argument_and_good_ones_are_used() {
    let Some(g) = geo_fixture() else { return };
    let server = g.start();
    let mut client = server.client().await;
    let frames = test_frames(g.base);
    let camera = |fx: f64, fy: f64, cx: f64, cy: f64| proto::CameraIntrinsics {
        fx,
        fy,
        cx,
        cy,
        k1: 0.0,
        k2: 0.0,
    };
    for (bad, what) in [
        (camera(0.0, 525.0, 320.0, 240.0), "zero focal"),
        (camera(-525.0, 525.0, 320.0, 240.0), "negative focal"),
        (camera(f64::NAN, 525.0, 320.0, 240.0), "NaN focal"),
        (
            camera(525.0, 525.0, 700.0, 240.0),
            "principal point right of the image",
        ),
        (
            camera(525.0, 525.0, 320.0, -1.0),
            "principal point above the image",
        ),
        (camera(525.0, f64::INFINITY, 320.0, 240.0), "infinite focal"),
    ] {
        let mut req = encoded(&frames[0].image, what);
        req.map_id = "kitchen".into();
        req.camera = Some(bad);
        let err = client.localize(req).await.unwrap_err();
        assert_eq!(
            err.code(),
            Code::InvalidArgument,
            "{what}: {}",
            err.message()
        );
    }
    let mut req = encoded(&frames[0].image, "k1");
    req.map_id = "kitchen".into();
    req.camera = Some(proto::CameraIntrinsics {
        k1: f64::NAN,
        ..camera(525.0, 525.0, 320.0, 240.0)
    });
    let err = client.localize(req).await.unwrap_err();
    assert_eq!(
        err.code(),
        Code::InvalidArgument,
        "NaN k1: {}",
        err.message()
    );

    // The map's own camera, given explicitly, answers as its default does.
    let mut req = encoded(&frames[0].image, "default");
    req.map_id = "kitchen".into();
    let default = client.localize(req.clone()).await.unwrap().into_inner();
    // (the fixture's calibration.json: fx = fy = 525, cx = 320, cy = 240)
    req.camera = Some(camera(525.0, 525.0, 320.0, 240.0));
    let given = client.localize(req.clone()).await.unwrap().into_inner();
    assert_eq!(default.pose, given.pose);
    // A much wrong focal length gives another (worse-supported) pose, so the camera is used.
    req.camera = Some(camera(300.0, 300.0, 320.0, 240.0));
    let wrong = client.localize(req).await.unwrap().into_inner();
    assert_ne!(default.pose, wrong.pose);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_format_2_map_is_answered_coarse_with_its_status() {
    let Some(g) = geo_fixture() else { return };
    let server = g.start();
    let mut client = server.client().await;
    let frames = test_frames(g.base);
    let mut req = encoded(&frames[0].image, "old");
    req.map_id = "old".into();
    let r = client.localize(req).await.unwrap().into_inner();
    let rf = refinement_of(&r);
    assert_eq!(
        rf.status,
        proto::refinement::Status::NoGeometry as i32,
        "{rf:?}"
    );
    assert!(rf.message.contains("geometry"), "{}", rf.message);
    assert_eq!(r.pose, r.coarse_pose);
    // The same pose as the coarse map's own answer.
    let map = Map::load(&g.base.maps.join("kitchen"), None).unwrap();
    let net = backbone::load(map.manifest.backbone, &g.base.weights).unwrap();
    let features = extract(net.as_ref(), &frames[..1], None, 1, false).unwrap();
    let want = common::localize_all(&map, &features, None, None).unwrap();
    assert_close(pose_of(&r), &want[0].pose, 1e-5, "format 2");
    let m = client
        .get_map(proto::GetMapRequest {
            map_id: "old".into(),
        })
        .await
        .unwrap()
        .into_inner();
    assert!(!m.has_geometry && m.format_version == 2, "{m:?}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_python_client_prints_the_refinement() {
    let Some(g) = geo_fixture() else { return };
    let Some(python) = python_with_grpc() else {
        return;
    };
    let server = g.start();
    server.client().await;
    let frames = test_frames(g.base);
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("examples/python/localize.py");
    let out = Command::new(&python)
        .arg(&script)
        .args(["--addr", &server.addr, "--map-id", "kitchen", "--image"])
        .arg(&frames[0].image)
        .args(["--camera", "525,525,320,240"])
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "python client failed:\n{stdout}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_str(stdout.trim()).unwrap();
    let rf = &v["refinement"];
    let status = rf["status"].as_str().unwrap();
    assert!(
        [
            "REFINED",
            "TOO_FEW_INLIERS",
            "TOO_FEW_MATCHES",
            "NO_POSE",
            "PASSES_DISAGREE",
            "WEAK_FIRST_PASS",
            "UNCERTAIN",
        ]
        .contains(&status),
        "{v}"
    );
    assert!(rf["matches"].as_u64().unwrap() > 0, "{v}");
    assert!(v["keypoints_us"].as_u64().unwrap() > 0, "{v}");
    let cov = v["pose_covariance"].as_array().unwrap();
    assert_eq!(cov.len(), 36, "{v}");
    assert!(cov.iter().all(|c| c.as_f64().unwrap().is_finite()), "{v}");
}

const TOKEN: &str = "grow the map";

fn with_token<T>(message: T) -> tonic::Request<T> {
    let mut r = tonic::Request::new(message);
    r.metadata_mut()
        .insert("authorization", format!("Bearer {TOKEN}").parse().unwrap());
    r
}

/// A copy of the geometric fixture map alone in a maps directory, served with an admin token.
fn growing_server(g: &GeoFixture, name: &str, env: &[(&str, &str)]) -> (Server, PathBuf) {
    let dir = common::scratch(name);
    let maps = dir.join("maps");
    copy_map(&g.maps.join("kitchen"), &maps.join("kitchen"));
    let token = dir.join("token");
    std::fs::write(&token, TOKEN).unwrap();
    (serve_growing(g, &maps, &token, env), maps.join("kitchen"))
}

/// `maps` served with XFeat's weights and the admin token in `token`.
fn serve_growing(g: &GeoFixture, maps: &Path, token: &Path, env: &[(&str, &str)]) -> Server {
    let xfeat = g.xfeat.to_str().unwrap().to_string();
    Server::start_with_env(
        &g.base.with_maps(maps),
        &[
            "--weights",
            &xfeat,
            "--auth-token-file",
            token.to_str().unwrap(),
        ],
        env,
    )
}

fn add_request(frame: &posegnn::dataset::Frame) -> proto::AddImageRequest {
    // The fixture's depth is the depth camera's; sent as is it is not registered with the
    // colour image, which only makes its points a little worse (this map's own points are
    // calibrated).
    posegnn::service::update::add_image_request("kitchen", frame, true).unwrap()
}

async fn add(
    admin: &mut AdminClient<Channel>,
    items: Vec<proto::AddImageRequest>,
) -> Result<proto::UpdateMapResponse, tonic::Status> {
    admin
        .add_images(with_token(tokio_stream::iter(items)))
        .await
        .map(|r| r.into_inner())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn images_added_and_removed_while_serving() {
    let Some(g) = geo_fixture() else { return };
    let (server, dir) = growing_server(g, "grow-served", &[]);
    let channel = server.channel().await;
    let mut client = RelocalizerClient::new(channel.clone());
    let mut admin = AdminClient::new(channel);
    let info = |m: proto::MapInfo| (m.n_training_images, m.map_version.clone());
    let get = || proto::GetMapRequest {
        map_id: "kitchen".into(),
    };
    let (n0, v0) = info(
        client
            .get_map(with_token(get()))
            .await
            .unwrap()
            .into_inner(),
    );
    let frames = test_frames(g.base);

    // Bad batches: each names its frame, and nothing of the batch is applied.
    let good = add_request(&frames[0]);
    let mut not_rotation = add_request(&frames[1]);
    not_rotation
        .pose
        .as_mut()
        .unwrap()
        .orientation
        .as_mut()
        .unwrap()
        .w = 2.0;
    let mut nan = add_request(&frames[1]);
    nan.pose.as_mut().unwrap().position.as_mut().unwrap().x = f64::NAN;
    let mut garbage = add_request(&frames[1]);
    garbage.image = b"not an image".to_vec();
    let mut small_depth = add_request(&frames[1]);
    small_depth.depth_png = {
        let img =
            image::ImageBuffer::<image::Luma<u16>, _>::from_raw(8, 6, vec![1000u16; 48]).unwrap();
        let mut bytes = Vec::new();
        image::DynamicImage::ImageLuma16(img)
            .write_to(
                &mut std::io::Cursor::new(&mut bytes),
                image::ImageFormat::Png,
            )
            .unwrap();
        bytes
    };
    let mut known = add_request(&frames[1]);
    known.frame_id = posegnn::map::Map::load(&dir, None).unwrap().frame_ids()[0].clone();
    let mut wrong_camera = add_request(&frames[1]);
    wrong_camera.camera = Some(proto::CameraIntrinsics {
        fx: 400.0,
        fy: 400.0,
        cx: 320.0,
        cy: 240.0,
        k1: 0.0,
        k2: 0.0,
    });
    for (bad, what) in [
        (not_rotation, "rotation"),
        (nan, "finite"),
        (garbage, "image"),
        (small_depth, "depth"),
        (known, "already"),
        (wrong_camera, "camera"),
    ] {
        let id = bad.frame_id.clone();
        let err = add(&mut admin, vec![good.clone(), bad]).await.unwrap_err();
        assert_eq!(
            err.code(),
            Code::InvalidArgument,
            "{what}: {}",
            err.message()
        );
        assert!(
            err.message().contains(&id) && err.message().contains(what),
            "{what}: {}",
            err.message()
        );
    }
    let mut elsewhere = add_request(&frames[1]);
    elsewhere.map_id = "attic".into();
    let err = add(&mut admin, vec![elsewhere.clone()]).await.unwrap_err();
    assert_eq!(err.code(), Code::NotFound, "{}", err.message());
    let err = add(&mut admin, vec![good.clone(), elsewhere])
        .await
        .unwrap_err();
    assert_eq!(err.code(), Code::InvalidArgument, "{}", err.message());
    let err = admin
        .add_images(tokio_stream::iter(vec![good.clone()]))
        .await
        .unwrap_err();
    assert_eq!(err.code(), Code::Unauthenticated);
    assert_eq!(
        info(
            client
                .get_map(with_token(get()))
                .await
                .unwrap()
                .into_inner()
        ),
        (n0, v0.clone()),
        "a refused batch changed the map"
    );

    // Three test frames added: served at once, on disk, in the history.
    let t = Instant::now();
    let added = add(&mut admin, frames[..3].iter().map(add_request).collect())
        .await
        .unwrap();
    let call = t.elapsed();
    assert_eq!((added.added, added.images), (3, n0 + 3), "{added:?}");
    assert_eq!(added.previous_version, v0);
    assert_ne!(added.map_version, v0);
    assert!(added.points_added > 100, "{added:?}");
    let (n1, v1) = info(
        client
            .get_map(with_token(get()))
            .await
            .unwrap()
            .into_inner(),
    );
    assert_eq!((n1, v1.as_str()), (n0 + 3, added.map_version.as_str()));
    // A query of an added frame finds that frame as its nearest training image.
    let mut req = encoded(&frames[1].image, "after");
    req.return_neighbors = true;
    let r = client.localize(with_token(req)).await.unwrap().into_inner();
    assert_eq!(r.map_version, v1);
    assert_eq!(r.neighbors[0].frame_id, frames[1].id);
    println!(
        "AddImages of 3 images answered in {:.2} s",
        call.as_secs_f64()
    );
    let on_disk = posegnn::map::Map::load(&dir, None).unwrap();
    assert_eq!(on_disk.len() as u32, n0 + 3);
    let h = on_disk.manifest.history.last().unwrap();
    assert_eq!(
        (h.action.as_str(), h.by.as_str(), h.frames.len()),
        ("add", "admin-token", 3)
    );

    // Removed again: an unknown id refuses the call, then the three go.
    let remove = |ids: Vec<String>| proto::RemoveImagesRequest {
        map_id: "kitchen".into(),
        frame_ids: ids,
    };
    let err = admin
        .remove_images(with_token(remove(vec![
            frames[0].id.clone(),
            "seq-99/frame-000000".into(),
        ])))
        .await
        .unwrap_err();
    assert_eq!(err.code(), Code::InvalidArgument, "{}", err.message());
    let removed = admin
        .remove_images(with_token(remove(
            frames[..3].iter().map(|f| f.id.clone()).collect(),
        )))
        .await
        .unwrap()
        .into_inner();
    assert_eq!((removed.removed, removed.images), (3, n0));
    let (n2, _) = info(
        client
            .get_map(with_token(get()))
            .await
            .unwrap()
            .into_inner(),
    );
    assert_eq!(n2, n0);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_server_killed_mid_update_restarts_on_the_previous_version() {
    let Some(g) = geo_fixture() else { return };
    // The update pauses with its new tensors written and the manifest not yet replaced.
    let (mut server, dir) = growing_server(
        g,
        "grow-killed",
        &[
            ("POSEGNN_TEST_PAUSE_BEFORE_COMMIT_MS", "60000"),
            // The killed writer's lease lapses before the restarted server updates.
            ("POSEGNN_WRITER_LEASE_SECONDS", "1"),
        ],
    );
    let channel = server.channel().await;
    let mut admin = AdminClient::new(channel.clone());
    let before = posegnn::map::Map::load(&dir, None).unwrap();
    let (n0, v0) = (before.len(), before.version().to_string());
    drop(before);
    let frames = test_frames(g.base);
    let items: Vec<proto::AddImageRequest> = frames[..2].iter().map(add_request).collect();
    let call = tokio::spawn(async move { add(&mut admin, items).await });
    let start = Instant::now();
    let written = loop {
        let stray: Vec<PathBuf> = std::fs::read_dir(&dir)
            .unwrap()
            .map(|e| e.unwrap().path())
            .filter(|p| {
                let name = p.file_name().unwrap().to_string_lossy().to_string();
                name.starts_with("map-") && name.ends_with(".safetensors")
            })
            .collect();
        if !stray.is_empty() {
            break stray;
        }
        assert!(
            start.elapsed() < Duration::from_secs(60),
            "the update never wrote its tensors"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    };
    server.child.kill().unwrap();
    server.child.wait().unwrap();
    assert!(
        call.await.unwrap().is_err(),
        "the killed server answered the update"
    );
    assert!(!written.is_empty());
    // On disk: the previous version, whole.
    let after = posegnn::map::Map::load(&dir, None).unwrap();
    assert_eq!((after.len(), after.version()), (n0, v0.as_str()));
    drop(after);
    // Restarted, it serves that version, and the next update goes through and tidies up.
    let maps = dir.parent().unwrap().to_path_buf();
    let token = maps.parent().unwrap().join("token");
    let server = serve_growing(g, &maps, &token, &[]);
    let channel = server.channel().await;
    let mut client = RelocalizerClient::new(channel.clone());
    let m = client
        .get_map(with_token(proto::GetMapRequest {
            map_id: "kitchen".into(),
        }))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(
        (m.n_training_images as usize, m.map_version.as_str()),
        (n0, v0.as_str())
    );
    let mut admin = AdminClient::new(channel);
    // The killed writer's lease (1 s) may outlive it briefly: ABORTED until it lapses.
    let start = Instant::now();
    let done = loop {
        match add(&mut admin, frames[..2].iter().map(add_request).collect()).await {
            Ok(r) => break r,
            Err(e) => {
                assert_eq!(e.code(), Code::Aborted, "{}", e.message());
                assert!(start.elapsed() < Duration::from_secs(10), "{}", e.message());
                tokio::time::sleep(Duration::from_millis(200)).await;
            }
        }
    };
    assert_eq!(done.images as usize, n0 + 2);
    // Tidied: the new version's tensors and the previous committed version's (kept for
    // replicas still reading it); the killed save's uncommitted file and partials are gone.
    let mut tensors: Vec<String> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().to_string())
        .filter(|n| n.ends_with(".safetensors") || n.starts_with('.'))
        .collect();
    tensors.sort();
    let now = posegnn::map::Map::read_manifest(&dir).unwrap();
    let mut want = vec![now.tensors_file.clone().unwrap()];
    want.extend(now.previous_tensors_files.clone());
    want.sort();
    assert_eq!(tensors, want);
    assert_eq!(now.previous_tensors_files.len(), 1, "{now:?}");
}

/// The map's version as a server serves it.
async fn served_version(channel: Channel) -> (usize, String) {
    let m = RelocalizerClient::new(channel)
        .get_map(with_token(proto::GetMapRequest {
            map_id: "kitchen".into(),
        }))
        .await
        .unwrap()
        .into_inner();
    (m.n_training_images as usize, m.map_version)
}

/// Polls until `channel` serves `version`; returns how long it took.
async fn until_served(channel: Channel, version: &str, limit: Duration) -> Duration {
    let start = Instant::now();
    loop {
        if served_version(channel.clone()).await.1 == version {
            return start.elapsed();
        }
        assert!(
            start.elapsed() < limit,
            "version {version} not served within {limit:?}"
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn two_servers_on_one_maps_directory_follow_one_writer() {
    let Some(g) = geo_fixture() else { return };
    let dir = common::scratch("fleet");
    let maps = dir.join("maps");
    copy_map(&g.maps.join("kitchen"), &maps.join("kitchen"));
    let token = dir.join("token");
    std::fs::write(&token, TOKEN).unwrap();
    let watch = ("POSEGNN_WATCH_INTERVAL_SECONDS", "0.5");
    let lease = ("POSEGNN_WRITER_LEASE_SECONDS", "2");
    // A's updates pause 3 s before their commit, so a test can act while one is under way.
    let pause = ("POSEGNN_TEST_PAUSE_BEFORE_COMMIT_MS", "3000");
    let mut a = serve_growing(
        g,
        &maps,
        &token,
        &[watch, lease, pause, ("POSEGNN_INSTANCE", "pod-a")],
    );
    let b = serve_growing(
        g,
        &maps,
        &token,
        &[watch, lease, ("POSEGNN_INSTANCE", "pod-b")],
    );
    let (ca, cb) = (a.channel().await, b.channel().await);
    let (n0, v0) = served_version(cb.clone()).await;
    let frames = test_frames(g.base);

    // An update on A is served by B within the watch interval (and a reload).
    let mut admin_a = AdminClient::new(ca.clone());
    let v1 = add(&mut admin_a, frames[..2].iter().map(add_request).collect())
        .await
        .unwrap();
    assert_eq!(v1.images as usize, n0 + 2);
    let took = until_served(cb.clone(), &v1.map_version, Duration::from_secs(30)).await;
    // From the commit (the manifest's rename, which sets its inode's change time) to B
    // serving, at most.
    let committed = {
        use std::os::unix::fs::MetadataExt;
        let m = std::fs::metadata(maps.join("kitchen").join(posegnn::map::MANIFEST_FILE)).unwrap();
        m.ctime() as f64 + m.ctime_nsec() as f64 * 1e-9
    };
    let now = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .as_secs_f64();
    eprintln!(
        "A answered -> served by B: {:.2} s; commit -> served by B: <= {:.2} s",
        took.as_secs_f64(),
        now - committed
    );
    assert_eq!(served_version(ca.clone()).await.1, v1.map_version);

    // While A updates again, B's update is refused, naming A.
    let mut admin_b = AdminClient::new(cb.clone());
    let busy = {
        let items: Vec<_> = frames[2..4].iter().map(add_request).collect();
        let mut admin = admin_a.clone();
        tokio::spawn(async move { add(&mut admin, items).await })
    };
    let lease_file = maps.join("kitchen").join(posegnn::map::lease::LEASE_FILE);
    let start = Instant::now();
    while !lease_file.exists() {
        assert!(
            start.elapsed() < Duration::from_secs(20),
            "A never took the lease"
        );
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    let refused = match add(&mut admin_b, frames[4..5].iter().map(add_request).collect()).await {
        Err(e) => e,
        Ok(r) => panic!(
            "B updated while A held the lease: {r:?}; A's update: {:?}",
            busy.await
        ),
    };
    assert_eq!(refused.code(), Code::Aborted, "{}", refused.message());
    assert!(refused.message().contains("pod-a"), "{}", refused.message());

    // A is killed mid-update: B keeps serving the previous version, and once the dead
    // writer's lease lapses B's own update goes through; A restarted serves the same.
    a.child.kill().unwrap();
    a.child.wait().unwrap();
    assert!(busy.await.unwrap().is_err());
    assert_eq!(served_version(cb.clone()).await.1, v1.map_version);
    let start = Instant::now();
    let v2 = loop {
        match add(&mut admin_b, frames[4..5].iter().map(add_request).collect()).await {
            Ok(r) => break r,
            Err(e) => {
                assert_eq!(e.code(), Code::Aborted, "{}", e.message());
                assert!(
                    start.elapsed() < Duration::from_secs(20),
                    "the lease never lapsed"
                );
                tokio::time::sleep(Duration::from_millis(200)).await;
            }
        }
    };
    eprintln!(
        "the killed writer's lease lapsed after {:.1} s",
        start.elapsed().as_secs_f64()
    );
    assert_eq!(v2.previous_version, v1.map_version);
    assert_eq!(v2.images as usize, n0 + 3);
    // Restarted as a reader (the fleet's read-only replicas): it serves the new version and
    // refuses updates without touching the maps directory.
    let a = serve_growing(
        g,
        &maps,
        &token,
        &[
            watch,
            ("POSEGNN_INSTANCE", "pod-a"),
            ("POSEGNN_READ_ONLY", "true"),
        ],
    );
    let ca = a.channel().await;
    assert_eq!(served_version(ca.clone()).await.1, v2.map_version);
    let refused = add(
        &mut AdminClient::new(ca),
        frames[5..6].iter().map(add_request).collect(),
    )
    .await
    .unwrap_err();
    assert_eq!(
        refused.code(),
        Code::FailedPrecondition,
        "{}",
        refused.message()
    );
    assert!(
        refused.message().contains("read-only"),
        "{}",
        refused.message()
    );
    assert!(!lease_file.exists());
    assert_ne!(v0, v2.map_version);
    // Kept: the new version's tensors and the two before it, for replicas still reading them.
    let kept = posegnn::map::Map::read_manifest(&maps.join("kitchen")).unwrap();
    assert_eq!(kept.previous_tensors_files.len(), 2, "{kept:?}");
    for f in kept
        .previous_tensors_files
        .iter()
        .chain(kept.tensors_file.iter())
    {
        assert!(maps.join("kitchen").join(f).is_file(), "{f}");
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_routing_header_must_agree_with_the_body() {
    let Some(f) = fixture() else { return };
    let server = Server::start(f, &[]);
    let mut client = RelocalizerClient::new(server.channel().await);
    let image = std::fs::read(test_frames(f)[0].image.clone()).unwrap();
    let request = |map: &str, header: Option<&str>| {
        let mut r = tonic::Request::new(proto::LocalizeRequest {
            map_id: map.into(),
            image: Some(proto::localize_request::Image::Encoded(image.clone())),
            ..Default::default()
        });
        if let Some(h) = header {
            r.metadata_mut()
                .insert(posegnn::service::grpc::MAP_HEADER, h.parse().unwrap());
        }
        r
    };
    // Agreeing, or naming the map the body leaves empty: answered by that map.
    for (body, header) in [("kitchen", Some("kitchen")), ("", Some("kitchen"))] {
        let r = client.localize(request(body, header)).await.unwrap();
        assert_eq!(r.into_inner().map_id, "kitchen");
    }
    // Disagreeing: refused, naming both.
    let err = client
        .localize(request("kitchen", Some("lobby")))
        .await
        .unwrap_err();
    assert_eq!(err.code(), Code::InvalidArgument);
    assert!(err.message().contains("lobby") && err.message().contains("kitchen"));
    let mut get = tonic::Request::new(proto::GetMapRequest {
        map_id: "kitchen".into(),
    });
    get.metadata_mut()
        .insert(posegnn::service::grpc::MAP_HEADER, "lobby".parse().unwrap());
    assert_eq!(
        client.get_map(get).await.unwrap_err().code(),
        Code::InvalidArgument
    );
}

#[test]
fn map_info_says_what_a_map_holds_and_costs() {
    let Some(g) = geo_fixture() else { return };
    let out = Command::new(env!("CARGO_BIN_EXE_posegnn-map"))
        .args(["info", "--json"])
        .arg(g.maps.join("kitchen"))
        .output()
        .unwrap();
    assert!(out.status.success(), "{out:?}");
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert!(v["images"].as_u64().unwrap() > 0, "{v}");
    assert!(v["geometry"]["points"].as_u64().unwrap() > 0, "{v}");
    // A small map keeps no search graph (the server searches it exactly).
    assert!(v["search_graph"].is_null(), "{v}");
    let resident = &v["resident_after_load"];
    if !resident.is_null() {
        assert!(resident["anonymous_bytes"].as_u64().unwrap() > 0, "{v}");
    }
}
