//! `posegnn-server`: the relocalization gRPC service over a directory of trained maps.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

use anyhow::{Context, Result};
use clap::Parser;
use posegnn::cli::LogFormat;
use posegnn::index::{HnswParams, Precision};
use posegnn::service::tls::ServerTls;
use posegnn::service::{BatchConfig, FleetConfig, Limits, LoadOptions, ServerConfig, serve};
use posegnn::weights;
use tokio::net::TcpListener;

/// Serve camera relocalization over gRPC (posegnn.v1.Relocalizer, health, reflection).
#[derive(Parser)]
#[command(version)]
struct Args {
    /// A map directory, or a directory of map directories (each id = its directory name).
    #[arg(long, env = "POSEGNN_MAPS", default_value = "models/maps")]
    maps: PathBuf,
    /// gRPC address.
    #[arg(long, env = "POSEGNN_LISTEN", default_value = "0.0.0.0:50051")]
    listen: SocketAddr,
    /// Prometheus `/metrics` address.
    #[arg(long, env = "POSEGNN_METRICS_LISTEN", default_value = "0.0.0.0:9090")]
    metrics_listen: SocketAddr,
    /// Backbone weight files (matched to each map by SHA-256); comma-separated in the variable.
    #[arg(long, env = "POSEGNN_SERVER_WEIGHTS", value_delimiter = ',')]
    weights: Vec<PathBuf>,
    /// Directory searched for weight files (default: models/weights).
    #[arg(long, env = weights::WEIGHTS_DIR_ENV)]
    weights_dir: Option<PathBuf>,
    /// Most images per backbone pass.
    #[arg(long, env = "POSEGNN_MAX_BATCH", default_value_t = 8)]
    max_batch: usize,
    /// Longest a request waits for others to share its batch, microseconds.
    #[arg(long, env = "POSEGNN_MAX_WAIT_US", default_value_t = 1000)]
    max_wait_us: u64,
    /// Requests admitted at once (decoding, queued or computing); beyond it RESOURCE_EXHAUSTED.
    #[arg(long, env = "POSEGNN_QUEUE_CAPACITY", default_value_t = 64)]
    queue_capacity: usize,
    /// Largest request message, bytes.
    #[arg(long, env = "POSEGNN_MAX_MESSAGE_BYTES", default_value_t = 16 << 20)]
    max_message_bytes: usize,
    /// Images one Admin/AddImages call may carry.
    #[arg(long, env = "POSEGNN_UPDATE_MAX_IMAGES", default_value_t = 256)]
    update_max_images: usize,
    /// Bytes (images and depth PNGs) one Admin/AddImages call may carry.
    #[arg(long, env = "POSEGNN_UPDATE_MAX_BYTES", default_value_t = 512 << 20)]
    update_max_bytes: usize,
    /// Largest image, width * height (decompression bombs are refused from the header).
    #[arg(long, env = "POSEGNN_MAX_PIXELS", default_value_t = 40_000_000)]
    max_pixels: u64,
    /// Largest k a request may ask for.
    #[arg(long, env = "POSEGNN_MAX_K", default_value_t = 256)]
    max_k: usize,
    /// Maps with more training images than this search with HNSW instead of exactly.
    #[arg(long, env = "POSEGNN_HNSW_THRESHOLD", default_value_t = 20_000)]
    hnsw_threshold: usize,
    /// HNSW candidate list while building.
    #[arg(long, env = "POSEGNN_HNSW_EF_CONSTRUCTION", default_value_t = 100)]
    hnsw_ef_construction: usize,
    /// HNSW candidate list while searching (at least the largest k used).
    #[arg(long, env = "POSEGNN_HNSW_EF_SEARCH", default_value_t = 100)]
    hnsw_ef_search: usize,
    /// How training features are kept in memory: f32, or f16 (half the memory, see BENCHMARKS.md).
    #[arg(long, env = "POSEGNN_INDEX_PRECISION", default_value = "f32")]
    index_precision: Precision,
    /// Where a map's geometry (keypoints, points, descriptors) lives: `mapped` from its tensor
    /// file (resident memory is what queries touch; the file must never be overwritten in
    /// place) or `memory` (read in at load).
    #[arg(long, env = "POSEGNN_MAP_RESIDENCY", default_value = "mapped")]
    map_residency: posegnn::map::Residency,
    /// After SIGINT/SIGTERM, how long in-flight requests may take to finish, milliseconds.
    #[arg(long, env = "POSEGNN_SHUTDOWN_GRACE_MS", default_value_t = 10_000)]
    shutdown_grace_ms: u64,
    /// File holding the bearer token every Localize / ListMaps / GetMap call must carry
    /// (`authorization: Bearer <token>`); health stays open. POSEGNN_AUTH_TOKEN gives it directly.
    #[arg(long, env = "POSEGNN_AUTH_TOKEN_FILE")]
    auth_token_file: Option<PathBuf>,
    /// PEM certificate chain for TLS on the gRPC port (with --tls-key); plaintext without.
    #[arg(long, env = "POSEGNN_TLS_CERT", requires = "tls_key")]
    tls_cert: Option<PathBuf>,
    /// PEM private key of --tls-cert.
    #[arg(long, env = "POSEGNN_TLS_KEY", requires = "tls_cert")]
    tls_key: Option<PathBuf>,
    /// PEM CA certificate(s): clients must present a certificate signed by one (mutual TLS).
    #[arg(long, env = "POSEGNN_TLS_CLIENT_CA", requires = "tls_cert")]
    tls_client_ca: Option<PathBuf>,
    /// Log format.
    #[arg(long, env = "POSEGNN_LOG_FORMAT", value_enum, default_value_t = LogFormat::Plain)]
    log_format: LogFormat,
    /// Look for newly committed map versions (another server's AddImages) this often, seconds,
    /// and serve them; 0 turns it off (ReloadMaps and SIGHUP still reload).
    #[arg(long, env = "POSEGNN_WATCH_INTERVAL_SECONDS", default_value_t = 10.0)]
    watch_interval_seconds: f64,
    /// Length of the writer lease an update takes on its map, seconds: a second writer is
    /// refused (ABORTED) while it is held; a writer that dies frees it after this long.
    #[arg(long, env = "POSEGNN_WRITER_LEASE_SECONDS", default_value_t = 30.0)]
    writer_lease_seconds: f64,
    /// This server's name in writer leases (default host:pid; on Kubernetes the pod's name).
    #[arg(long, env = "POSEGNN_INSTANCE")]
    instance: Option<String>,
    /// Versions of a map's tensors kept on disk after an update, the new one included (a
    /// replica still reading an older one keeps finding it).
    #[arg(long, env = "POSEGNN_KEEP_VERSIONS", default_value_t = posegnn::map::KEEP_VERSIONS)]
    keep_versions: usize,
    /// A reader replica (POSEGNN_READ_ONLY=true): AddImages and RemoveImages are refused with
    /// FAILED_PRECONDITION and nothing is written under --maps; it still follows the writer's
    /// versions (--watch-interval-seconds) and answers ReloadMaps.
    #[arg(long, env = "POSEGNN_READ_ONLY")]
    read_only: bool,
}

/// The token from the file, else from POSEGNN_AUTH_TOKEN, trimmed; an empty one is an error
/// rather than an open server the operator did not mean to run.
fn auth_token(file: Option<&std::path::Path>) -> Result<Option<String>> {
    let token = match file {
        Some(path) => Some(
            std::fs::read_to_string(path)
                .with_context(|| format!("reading the auth token file {}", path.display()))?,
        ),
        None => std::env::var("POSEGNN_AUTH_TOKEN").ok(),
    };
    match token.map(|t| t.trim().to_string()) {
        Some(t) if t.is_empty() => anyhow::bail!("the auth token is empty"),
        t => Ok(t),
    }
}

/// Resolves on SIGINT or SIGTERM.
async fn shutdown_signal() {
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(e) => {
                tracing::warn!("cannot listen for SIGTERM: {e}");
                std::future::pending::<()>().await;
            }
        }
    };
    tokio::select! {
        _ = tokio::signal::ctrl_c() => tracing::info!("SIGINT"),
        () = term => tracing::info!("SIGTERM"),
    }
}

#[tokio::main]
async fn main() -> Result<()> {
    let a = Args::parse();
    posegnn::cli::init_logging_as(a.log_format);
    posegnn::cli::check_kernels()?;
    let config = ServerConfig {
        maps: a.maps,
        load: LoadOptions {
            weights: a.weights,
            weights_dir: a.weights_dir.unwrap_or_else(weights::default_dir),
            hnsw_threshold: a.hnsw_threshold,
            hnsw: HnswParams {
                ef_construction: a.hnsw_ef_construction,
                ef_search: a.hnsw_ef_search.max(a.max_k),
                seed: 0,
            },
            precision: a.index_precision,
            residency: a.map_residency,
        },
        batch: BatchConfig {
            max_batch: a.max_batch,
            max_wait: Duration::from_micros(a.max_wait_us),
            capacity: a.queue_capacity,
        },
        limits: Limits {
            max_pixels: a.max_pixels,
            max_k: a.max_k,
            max_message_bytes: a.max_message_bytes,
            max_in_flight: a.queue_capacity,
            max_update_images: a.update_max_images,
            max_update_bytes: a.update_max_bytes,
        },
        shutdown_grace: Duration::from_millis(a.shutdown_grace_ms),
        auth_token: auth_token(a.auth_token_file.as_deref())?,
        tls: match (a.tls_cert, a.tls_key) {
            (Some(cert), Some(key)) => Some(ServerTls {
                cert,
                key,
                client_ca: a.tls_client_ca,
            }),
            _ => None,
        },
        reload_on_sighup: true,
        fleet: FleetConfig {
            watch_interval: (a.watch_interval_seconds > 0.0)
                .then(|| Duration::from_secs_f64(a.watch_interval_seconds)),
            writer_lease: Duration::from_secs_f64(a.writer_lease_seconds),
            instance: a
                .instance
                .unwrap_or_else(posegnn::service::default_instance),
            keep_versions: a.keep_versions,
            read_only: a.read_only,
        },
    };
    let listener = TcpListener::bind(a.listen)
        .await
        .with_context(|| format!("binding {}", a.listen))?;
    let metrics = TcpListener::bind(a.metrics_listen)
        .await
        .with_context(|| format!("binding {}", a.metrics_listen))?;
    // Printed on stdout so scripts and tests that ask for port 0 learn the real ports.
    println!("listening on {}", listener.local_addr()?);
    println!("metrics on http://{}/metrics", metrics.local_addr()?);
    serve(config, listener, Some(metrics), shutdown_signal()).await?;
    tracing::info!("stopped");
    Ok(())
}
