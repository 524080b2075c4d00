//! `posegnn-ros2` against an independent DDS implementation: Eclipse Cyclone DDS through its
//! Python package (tests/ros2/peer.py) publishes real frames with their camera info, the node
//! localizes them through a real `posegnn-server`, and the peer records what the node
//! publishes: poses, initial poses, `map -> odom`, diagnostics and the trigger service's
//! replies. This file checks them against the offline answer (a direct gRPC call with the same
//! bytes) carried through the frames the node was given.
//!
//! DDS traffic stays on loopback: the whole test re-runs itself inside a private network
//! namespace (`unshare -n`, only `lo`) where the host allows it, and both peers are pinned to
//! 127.0.0.1 either way (RustDDS `--only-networks`, Cyclone through `CYCLONEDDS_URI`).

mod common;

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::Duration;

use nalgebra::{Isometry3, Matrix6, Quaternion, Translation3, UnitQuaternion};
use posegnn::ros2::frames::{self, Transform};
use posegnn::service::proto;
use posegnn::service::proto::relocalizer_client::RelocalizerClient;
use serde_json::Value;

const NETNS_ENV: &str = "POSEGNN_TEST_NETNS";

/// A child process killed when dropped.
struct Proc(Child);

impl Drop for Proc {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn python() -> Option<String> {
    let python = std::env::var("PYTHON").unwrap_or_else(|_| "python3".into());
    let ok = Command::new(&python)
        .args(["-c", "import cyclonedds, PIL"])
        .output()
        .is_ok_and(|o| o.status.success());
    if ok {
        return Some(python);
    }
    if common::in_ci() {
        panic!(
            "CI=true but {python} lacks cyclonedds / pillow (pip install -r tests/ros2/requirements.txt)"
        );
    }
    common::skipped("python3 lacks cyclonedds (pip install -r tests/ros2/requirements.txt)");
    None
}

/// Whether this process may make a private network namespace.
fn can_unshare() -> bool {
    Command::new("unshare")
        .args(["-n", "sh", "-c", "ip link set lo up"])
        .output()
        .is_ok_and(|o| o.status.success())
}

#[test]
fn ros2_node_against_cyclone_dds() {
    if std::env::var_os(NETNS_ENV).is_none() && can_unshare() {
        // Run this very test again inside a namespace that has only loopback.
        let exe = std::env::current_exe().unwrap();
        let status = Command::new("unshare")
            .args(["-n", "sh", "-c", "ip link set lo up && exec \"$0\" \"$@\""])
            .arg(exe)
            .args(["ros2_node_against_cyclone_dds", "--exact", "--nocapture"])
            .env(NETNS_ENV, "1")
            .status()
            .unwrap();
        assert!(
            status.success(),
            "the test failed inside its network namespace"
        );
        return;
    }
    if std::env::var_os(NETNS_ENV).is_none() {
        eprintln!("no private network namespace here: both peers pinned to 127.0.0.1 only");
    }
    let Some(python) = python() else { return };
    let Some(dataset) = common::file("data/fixtures/redkitchen-40") else {
        return;
    };
    let Some(weights) = common::file("weights/efficientnet_lite0.safetensors") else {
        return;
    };
    let Some(xfeat) = common::file("weights/xfeat.safetensors") else {
        return;
    };
    let dir = common::scratch("ros2-node");
    let maps = dir.join("maps");
    let out = Command::new(env!("CARGO_BIN_EXE_posegnn-train"))
        .arg("--dataset")
        .arg(&dataset)
        .arg("--weights")
        .arg(&weights)
        .arg("--xfeat-weights")
        .arg(&xfeat)
        .arg("--out")
        .arg(maps.join("kitchen"))
        .args(["--k", "5", "--epochs", "100", "--quiet"])
        .env("POSEGNN_CACHE_DIR", dir.join("cache"))
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "training the fixture map failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let frames_dir = dataset.join("seq-01");
    let mut files: Vec<PathBuf> = std::fs::read_dir(&frames_dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.to_string_lossy().ends_with(".color.jpg"))
        .collect();
    files.sort();
    let files: Vec<PathBuf> = files.into_iter().step_by(7).take(4).collect();

    let port = free_port();
    let t = Test {
        python,
        dir: dir.clone(),
        files,
        target: format!("http://127.0.0.1:{port}"),
    };

    // The server is down: the node keeps running, says so, and recovers when it is up.
    let node = t.node(&["--mode", "on-demand", "--trigger-timeout", "4"]);
    let down = t.peer("down", &["--calls", "1", "--duration", "8"]);
    let replies = down["trigger_replies"].as_array().unwrap();
    assert_eq!(replies.len(), 1, "{down}");
    assert_eq!(replies[0]["success"], false, "{down}");
    let msg = replies[0]["message"].as_str().unwrap_or_default();
    assert!(msg.contains("server"), "a down server is named: {msg}");
    assert!(down["poses"].as_array().unwrap().is_empty());
    assert!(
        diagnostics(&down).iter().any(|s| s["level"] == 2),
        "status says ERROR: {down}"
    );
    let _server = start_server(&maps, &weights, &xfeat, port);
    let up = t.peer(
        "up",
        &["--calls", "1", "--duration", "10", "--call-timeout", "15"],
    );
    assert_eq!(up["trigger_replies"][0]["success"], true, "recovered: {up}");
    drop(node);

    let runtime = tokio::runtime::Runtime::new().unwrap();
    let mut client = runtime.block_on(async {
        let c = RelocalizerClient::connect(t.target.clone()).await.unwrap();
        c.max_decoding_message_size(64 << 20)
    });
    let info = runtime
        .block_on(client.get_map(proto::GetMapRequest {
            map_id: "kitchen".into(),
        }))
        .unwrap()
        .into_inner();
    // 7-Scenes maps are posed by the depth camera: camera_to_pose is the calibration's
    // colour -> depth transform (the inverse of depth_to_color), not identity.
    let pose_from_optical = frames::from_matrix(&info.camera_to_pose).unwrap();
    let calib: Value =
        serde_json::from_str(&std::fs::read_to_string(dataset.join("calibration.json")).unwrap())
            .unwrap();
    let d2c: Vec<f64> = calib["depth_to_color"]
        .as_array()
        .unwrap()
        .iter()
        .flat_map(|r| r.as_array().unwrap().iter().map(|v| v.as_f64().unwrap()))
        .collect();
    let want = frames::from_matrix(&d2c).unwrap().inverse();
    assert!(
        (pose_from_optical.to_homogeneous() - want.to_homogeneous())
            .abs()
            .max()
            < 1e-6,
        "MapInfo.camera_to_pose {:?}",
        info.camera_to_pose
    );
    assert_ne!(info.pose_frame, "image camera");

    // On demand, compressed JPEG frames, the camera on a base through /tf_static, the robot's
    // map rotated against the posegnn map, initial poses and map -> odom.
    let base_link = "0.1 0.0 0.4 0 0 0 1";
    let link_optical = "0 0 0 -0.5 0.5 -0.5 0.5";
    let map_to_posegnn = "1.5 -0.5 0.2 0 0 0.3826834323650898 0.9238795325112867";
    let odom_base = "0.3 0.2 0 0 0 0.0998334166468282 0.9950041652780258";
    let node = t.node(&[
        "--mode",
        "on-demand",
        "--image-transport",
        "compressed",
        "--publish-initialpose",
        "--broadcast-map-odom",
        "--map-to-posegnn",
        map_to_posegnn,
        "--call-timeout",
        "15",
        "--trigger-timeout",
        "15",
    ]);
    let run = t.peer(
        "on-demand",
        &[
            "--transport",
            "compressed",
            "--calls",
            "3",
            "--duration",
            "25",
            "--call-timeout",
            "20",
            "--tf-static",
            &format!("base_link camera_link {base_link}"),
            "--tf-static",
            &format!("camera_link camera_optical {link_optical}"),
            "--odom-tf",
            odom_base,
        ],
    );
    drop(node);
    passes_nav2(&run);
    let replies = run["trigger_replies"].as_array().unwrap();
    assert_eq!(replies.len(), 3, "{run}");
    let poses = run["poses"].as_array().unwrap();
    let refined = replies.iter().filter(|r| r["success"] == true).count();
    assert!(refined >= 2, "training frames are REFINED: {replies:?}");
    assert_eq!(poses.len(), refined, "one pose per REFINED answer: {run}");
    let initial = run["initialposes"].as_array().unwrap();
    assert_eq!(initial.len(), refined, "{run}");
    let base_from_optical = frames::parse_transform(base_link).unwrap()
        * frames::parse_transform(link_optical).unwrap();
    let map_from_posegnn = frames::parse_transform(map_to_posegnn).unwrap();
    let odom_from_base = frames::parse_transform(odom_base).unwrap();
    let published = run["published"].as_array().unwrap();
    for (n, pose) in poses.iter().enumerate() {
        let stamp = pose["stamp"].clone();
        let image = published
            .iter()
            .find(|p| p["stamp"] == stamp)
            .unwrap_or_else(|| panic!("pose {n} has the stamp of no image: {stamp}"));
        assert_eq!(pose["frame_id"], "map");
        // The offline answer: the same JPEG bytes, the same intrinsics.
        let bytes = std::fs::read(image["file"].as_str().unwrap()).unwrap();
        let answer = runtime
            .block_on(client.localize(proto::LocalizeRequest {
                map_id: String::new(),
                image: Some(proto::localize_request::Image::Encoded(bytes)),
                camera: Some(proto::CameraIntrinsics {
                    fx: 525.0,
                    fy: 525.0,
                    cx: 320.0,
                    cy: 240.0,
                    k1: 0.0,
                    k2: 0.0,
                }),
                ..Default::default()
            }))
            .unwrap()
            .into_inner();
        assert_eq!(
            answer.refinement.as_ref().unwrap().status,
            proto::refinement::Status::Refined as i32
        );
        let p = posegnn::ros2::output::pose_of(answer.pose.as_ref().unwrap()).unwrap();
        let cov = Matrix6::from_row_slice(&answer.pose_covariance);
        let want = frames::change_frames(
            &frames::PoseCov { pose: p, cov },
            &map_from_posegnn,
            &(pose_from_optical * base_from_optical.inverse()),
        );
        let got = transform_of(&pose["position"], &pose["orientation"]);
        let diff = got.inverse() * want.pose;
        assert!(
            diff.translation.vector.norm() < 1e-6 && diff.rotation.angle() < 1e-6,
            "pose {n}: published {got} vs offline {}",
            want.pose
        );
        let safe = frames::nav2_safe(&want.cov).unwrap();
        let published_cov = Matrix6::from_row_slice(&floats(&pose["covariance"]));
        assert!(
            (published_cov - safe).abs().max() <= 1e-9 * safe.abs().max().max(1e-12),
            "pose {n}: the covariance carried through the frames"
        );
        // /initialpose: the same pose, the diagonal only.
        let init = initial.iter().find(|i| i["stamp"] == stamp).unwrap();
        let init_cov = Matrix6::from_row_slice(&floats(&init["covariance"]));
        assert_eq!(init_cov, Matrix6::from_diagonal(&published_cov.diagonal()));
        // map -> odom * odom -> base = map -> base.
        let tf = run["tf"]
            .as_array()
            .unwrap()
            .iter()
            .find(|t| t["stamp"] == stamp && t["child_frame_id"] == "odom")
            .unwrap_or_else(|| panic!("no map -> odom for pose {n}: {}", run["tf"]));
        assert_eq!(tf["frame_id"], "map");
        let map_odom = transform_of(&tf["translation"], &tf["rotation"]);
        let d = (map_odom * odom_from_base).inverse() * want.pose;
        assert!(d.translation.vector.norm() < 1e-6 && d.rotation.angle() < 1e-6);
    }
    let latencies: Vec<f64> = diagnostics(&run)
        .iter()
        .filter(|s| s["values"]["status"] == "REFINED")
        .filter_map(|s| {
            let l = s["values"]["latency_ms"].as_str()?.parse::<f64>().ok()?;
            let g = s["values"]["grpc_ms"].as_str()?.parse::<f64>().ok()?;
            Some(l - g)
        })
        .collect();
    assert!(!latencies.is_empty(), "diagnostics report latency: {run}");
    eprintln!("node overhead beyond the gRPC round trip, ms: {latencies:?}");

    // Continuous raw bgr8 frames faster than the service answers: frames are dropped, never
    // queued, and every pose names an image that was published. 120 per second, because the
    // service must be slower than the frames on every CPU: at 30 a 2-vCPU Zen 5 answered every
    // frame (a refined Localize there takes ~20 ms; 8 ms between frames is below any refined
    // answer this service gives on two cores).
    let node = t.node(&[
        "--mode",
        "continuous",
        "--max-rate",
        "100",
        "--publish-coarse",
    ]);
    let run = t.peer(
        "continuous",
        &["--encoding", "bgr8", "--rate", "120", "--duration", "8"],
    );
    drop(node);
    passes_nav2(&run);
    let poses = run["poses"].as_array().unwrap();
    let sent = run["published"].as_array().unwrap().len();
    assert!(!poses.is_empty(), "continuous mode publishes: {run}");
    assert!(
        poses.len() < sent,
        "{} poses for {sent} frames",
        poses.len()
    );
    let dropped = diagnostics(&run)
        .iter()
        .filter_map(|s| s["values"]["frames_dropped"].as_str()?.parse::<u64>().ok())
        .max()
        .unwrap_or(0);
    assert!(dropped > 0, "the status counts dropped frames: {run}");
    let mut stamps: Vec<String> = poses.iter().map(|p| p["stamp"].to_string()).collect();
    stamps.dedup();
    assert_eq!(stamps.len(), poses.len(), "no frame answered twice");

    // The `~/trigger` topic (std_msgs/Empty): each localizes the next image, with no reply.
    let node = t.node(&["--mode", "on-demand", "--trigger-timeout", "15"]);
    let run = t.peer("empty", &["--empty-triggers", "2", "--duration", "12"]);
    drop(node);
    passes_nav2(&run);
    let poses = run["poses"].as_array().unwrap();
    assert_eq!(poses.len(), 2, "one pose per trigger: {run}");
    assert_ne!(poses[0]["stamp"], poses[1]["stamp"]);

    // Malformed input: the status says why and nothing is published.
    for (bad, expect) in [
        ("unknown-encoding", "yuv422"),
        ("short-data", "bytes"),
        ("distortion", "cannot be represented"),
    ] {
        let node = t.node(&["--mode", "on-demand"]);
        let run = t.peer(bad, &["--bad", bad, "--calls", "1", "--duration", "6"]);
        drop(node);
        let reply = &run["trigger_replies"][0];
        assert_eq!(reply["success"], false, "{bad}: {run}");
        let message = reply["message"].as_str().unwrap_or_default();
        assert!(message.contains(expect), "{bad}: {message}");
        assert!(run["poses"].as_array().unwrap().is_empty(), "{bad}");
        assert!(
            diagnostics(&run)
                .iter()
                .any(|s| s["level"] == 2 && s["message"].as_str().unwrap_or("").contains(expect)),
            "{bad}: the status says why: {run}"
        );
    }
}

struct Test {
    python: String,
    dir: PathBuf,
    files: Vec<PathBuf>,
    target: String,
}

impl Test {
    fn node(&self, extra: &[&str]) -> Proc {
        let child = Command::new(env!("CARGO_BIN_EXE_posegnn-ros2"))
            .args(["--target", &self.target, "--only-networks", "127.0.0.1"])
            .args(["--service-mapping", "cyclone", "--map", "kitchen"])
            .args(extra)
            .env("RUST_LOG", "warn,rustdds=error")
            .env("ROS_DOMAIN_ID", "17")
            .stdout(Stdio::null())
            .spawn()
            .unwrap();
        Proc(child)
    }

    /// Runs the Cyclone DDS peer and returns what it recorded.
    fn peer(&self, name: &str, extra: &[&str]) -> Value {
        let out_file = self.dir.join(format!("peer-{name}.json"));
        let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/ros2/peer.py");
        let out = Command::new(&self.python)
            .arg(script)
            .arg("--frames")
            .args(&self.files)
            .args(extra)
            .arg("--out")
            .arg(&out_file)
            .env("ROS_DOMAIN_ID", "17")
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "peer {name} failed:\n{}",
            String::from_utf8_lossy(&out.stderr)
        );
        serde_json::from_str(&std::fs::read_to_string(&out_file).unwrap()).unwrap()
    }
}

/// Every pose the peer received passed nav2's message checks (the peer lists violations).
fn passes_nav2(run: &Value) {
    let violations = run["violations"].as_array().unwrap();
    assert!(violations.is_empty(), "nav2 rules: {violations:?}");
}

fn diagnostics(run: &Value) -> Vec<Value> {
    run["diagnostics"]
        .as_array()
        .unwrap()
        .iter()
        .flat_map(|d| d["status"].as_array().cloned().unwrap_or_default())
        .collect()
}

fn floats(v: &Value) -> Vec<f64> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect()
}

fn transform_of(t: &Value, q: &Value) -> Transform {
    let t = floats(t);
    let q = floats(q);
    Isometry3::from_parts(
        Translation3::new(t[0], t[1], t[2]),
        UnitQuaternion::from_quaternion(Quaternion::new(q[3], q[0], q[1], q[2])),
    )
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

fn start_server(maps: &Path, weights: &Path, xfeat: &Path, port: u16) -> Proc {
    let mut child = Command::new(env!("CARGO_BIN_EXE_posegnn-server"))
        .arg("--maps")
        .arg(maps)
        .arg("--weights")
        .arg(weights)
        .arg("--weights")
        .arg(xfeat)
        .args(["--listen", &format!("127.0.0.1:{port}")])
        .args(["--metrics-listen", "127.0.0.1:0"])
        .env("RUST_LOG", "warn")
        .stdout(Stdio::piped())
        .spawn()
        .unwrap();
    let stdout = child.stdout.take().unwrap();
    let mut lines = BufReader::new(stdout).lines();
    let first = lines.next().unwrap().unwrap();
    assert!(first.starts_with("listening on "), "{first}");
    std::thread::spawn(move || lines.for_each(drop));
    wait_serving(port);
    Proc(child)
}

/// Waits until the server on `port` is SERVING (its maps loaded).
fn wait_serving(port: u16) {
    use tonic_health::pb::health_check_response::ServingStatus;
    use tonic_health::pb::{HealthCheckRequest, health_client::HealthClient};
    let runtime = tokio::runtime::Runtime::new().unwrap();
    runtime.block_on(async {
        let start = std::time::Instant::now();
        loop {
            let status =
                match tonic::transport::Channel::from_shared(format!("http://127.0.0.1:{port}"))
                    .unwrap()
                    .connect()
                    .await
                {
                    Ok(ch) => HealthClient::new(ch)
                        .check(HealthCheckRequest {
                            service: posegnn::service::SERVICE_NAME.into(),
                        })
                        .await
                        .map(|r| r.into_inner().status)
                        .ok(),
                    Err(_) => None,
                };
            if status == Some(ServingStatus::Serving as i32) {
                return;
            }
            assert!(
                start.elapsed() < Duration::from_secs(120),
                "never SERVING: {status:?}"
            );
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
    });
}
