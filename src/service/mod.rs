//! The relocalization gRPC service (`posegnn-server`): maps loaded in the background behind a
//! health check, a batching queue per backbone on model threads, the `Relocalizer` RPCs, health,
//! reflection, Prometheus metrics and a graceful, bounded shutdown.

pub mod admin;
pub mod auth;
pub mod batcher;
pub mod client;
pub mod error;
pub mod grpc;
pub mod maps;
pub mod metrics;
pub mod queue;
pub mod refiner;
pub mod reload;
pub mod tls;
pub mod update;
pub mod watch;

use std::future::Future;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use tokio::net::TcpListener;
use tokio_stream::StreamExt;
use tokio_stream::wrappers::TcpListenerStream;
use tonic_health::ServingStatus;

pub use error::ServeError;
pub use grpc::{Limits, Relocalizer};
pub use maps::LoadOptions;
pub use metrics::Metrics;
pub use queue::BatchConfig;

/// Generated protocol types, client and server.
#[allow(missing_docs, clippy::all, clippy::pedantic)]
pub mod proto {
    tonic::include_proto!("posegnn.v1");

    /// The encoded descriptor set of `posegnn.v1`, served by reflection.
    pub const FILE_DESCRIPTOR_SET: &[u8] =
        include_bytes!(concat!(env!("OUT_DIR"), "/posegnn_descriptor.bin"));
}

/// The service name health reports under, besides the server-wide "".
pub const SERVICE_NAME: &str = "posegnn.v1.Relocalizer";

/// Everything the server is configured with.
#[derive(Debug, Clone)]
pub struct ServerConfig {
    /// A map directory, or a directory of them.
    pub maps: PathBuf,
    /// Weights and index options.
    pub load: LoadOptions,
    /// Batching.
    pub batch: BatchConfig,
    /// Request limits.
    pub limits: Limits,
    /// After the shutdown signal, how long in-flight requests may take to finish.
    pub shutdown_grace: Duration,
    /// Bearer token every relocalizer and admin call must carry; `None` leaves the
    /// relocalizer open and turns the admin service off.
    pub auth_token: Option<String>,
    /// TLS on the gRPC port; `None` serves plaintext (put TLS in front of it then).
    pub tls: Option<tls::ServerTls>,
    /// Reload the maps on SIGHUP (the server binary; not for a server inside another program).
    pub reload_on_sighup: bool,
    /// Several servers on one maps directory.
    pub fleet: FleetConfig,
}

/// How a server shares its maps directory with others (a fleet of replicas, one writer).
#[derive(Debug, Clone)]
pub struct FleetConfig {
    /// How often to look for a newly committed version of any map and swap it in (None:
    /// only on ReloadMaps or SIGHUP).
    pub watch_interval: Option<Duration>,
    /// The writer lease an update holds on its map (`map::lease`), renewed while it runs.
    pub writer_lease: Duration,
    /// This server's name in a lease (a pod's name; default host:pid).
    pub instance: String,
    /// Versions of a map's tensors kept after an update (the new one included).
    pub keep_versions: usize,
    /// A reader replica: updates are refused (FAILED_PRECONDITION) and nothing is written into
    /// the maps directory, so it runs on a read-only mount beside the group's one writer.
    pub read_only: bool,
}

impl Default for FleetConfig {
    fn default() -> Self {
        FleetConfig {
            watch_interval: None,
            writer_lease: Duration::from_secs(30),
            instance: default_instance(),
            keep_versions: crate::map::KEEP_VERSIONS,
            read_only: false,
        }
    }
}

/// `<host>:<pid>`: unique on a host, and says where the holder runs.
pub fn default_instance() -> String {
    let host = std::fs::read_to_string("/proc/sys/kernel/hostname")
        .map(|h| h.trim().to_string())
        .unwrap_or_else(|_| "localhost".into());
    format!("{host}:{}", std::process::id())
}

/// Why the server stopped with an error.
#[derive(Debug, thiserror::Error)]
pub enum ServerError {
    /// The maps could not be loaded.
    #[error("loading maps: {0}")]
    Load(#[from] maps::LoadError),
    /// The gRPC transport failed.
    #[error("gRPC transport: {0}")]
    Transport(#[from] tonic::transport::Error),
    /// Building the reflection service failed.
    #[error("reflection: {0}")]
    Reflection(#[from] tonic_reflection::server::Error),
    /// The TLS files were refused.
    #[error(transparent)]
    Tls(#[from] tls::TlsError),
    /// Starting a model thread failed.
    #[error("starting a model thread: {0}")]
    Thread(#[from] std::io::Error),
}

/// Reports `status` for the relocalizer and for the server as a whole ("").
async fn set_health(reporter: &tonic_health::server::HealthReporter, status: ServingStatus) {
    reporter.set_service_status(SERVICE_NAME, status).await;
    reporter.set_service_status("", status).await;
}

/// Serves on `listener` (and `/metrics` on `metrics_listener`) until `shutdown` resolves, then
/// refuses new requests, lets admitted ones finish within the grace period, and returns.
///
/// The maps load in the background; until they are loaded and warmed up, health says
/// NOT_SERVING and Localize answers UNAVAILABLE. A map that fails to load is left out (logged,
/// and its id answers NOT_FOUND with the reason); the server stops only if none loads.
pub async fn serve(
    config: ServerConfig,
    listener: TcpListener,
    metrics_listener: Option<TcpListener>,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> Result<(), ServerError> {
    // Bad TLS files fail the start at once, before minutes of map loading.
    let tls = config
        .tls
        .as_ref()
        .map(tls::ServerTls::config)
        .transpose()?;
    let metrics = Arc::new(Metrics::new());
    let service = Relocalizer::new(config.limits, metrics.clone());
    let (reporter, health) = tonic_health::server::health_reporter();
    set_health(&reporter, ServingStatus::NotServing).await;
    let reflection = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(proto::FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
        .build_v1()?;
    let metrics_task = metrics_listener.map(|l| tokio::spawn(metrics::serve(l, metrics.clone())));

    let reloader = Arc::new(reload::Reloader::new(
        config.maps.clone(),
        config.load.clone(),
        config.batch,
        metrics.clone(),
        service.clone(),
        config.fleet.clone(),
    ));
    // Fingerprinted before the first load, so a version committed while it runs is noticed.
    let watch_task = config
        .fleet
        .watch_interval
        .map(|every| tokio::spawn(watch::watch(reloader.clone(), every)));
    let load = {
        let reloader = reloader.clone();
        tokio::spawn(async move { reloader.load_initial().await })
    };
    let sighup_task = config
        .reload_on_sighup
        .then(|| tokio::spawn(reload_on_sighup(reloader.clone())));

    // Our own listener bypasses tonic's socket set-up: without TCP_NODELAY, Nagle's algorithm
    // and the client's delayed ACK added ~40 ms to every answer (measured: 104 ms at the client
    // for 62 ms in the server; with it the two differ by 1-2 ms).
    let incoming = TcpListenerStream::new(listener).map(|conn| {
        conn.and_then(|s| {
            s.set_nodelay(true)?;
            Ok(s)
        })
    });
    let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
    let auth = auth::BearerAuth::new(config.auth_token.as_deref());
    let admin = admin::Admin::new(reloader, config.auth_token.is_some());
    let mut builder = tonic::transport::Server::builder();
    if let Some(tls) = tls {
        builder = builder.tls_config(tls)?;
    }
    let server = builder
        .add_service(health)
        .add_service(reflection)
        .add_service(tonic::service::interceptor::InterceptedService::new(
            proto::relocalizer_server::RelocalizerServer::new(service.clone())
                .max_decoding_message_size(config.limits.max_message_bytes),
            {
                let auth = auth.clone();
                move |req| auth.check(req)
            },
        ))
        .add_service(tonic::service::interceptor::InterceptedService::new(
            proto::admin_server::AdminServer::new(admin)
                .max_decoding_message_size(config.limits.max_message_bytes),
            move |req| auth.check(req),
        ))
        .serve_with_incoming_shutdown(incoming, async {
            let _ = stop_rx.await;
        });
    tokio::pin!(server);
    tokio::pin!(shutdown);
    let mut load = Some(load);
    loop {
        tokio::select! {
            result = &mut server => return result.map_err(ServerError::from),
            () = &mut shutdown => break,
            joined = async {
                match load.as_mut() {
                    Some(task) => task.await,
                    None => std::future::pending().await,
                }
            }, if load.is_some() => {
                load = None;
                let ready = joined
                    .map_err(|e| ServerError::Thread(std::io::Error::other(e.to_string())))??;
                tracing::info!(maps = ready.maps.len(), "maps loaded and warmed up; serving");
                service.set_ready(ready);
                set_health(&reporter, ServingStatus::Serving).await;
            }
        }
    }
    tracing::info!(grace = ?config.shutdown_grace, "shutting down: refusing new requests");
    service.begin_shutdown();
    set_health(&reporter, ServingStatus::NotServing).await;
    // Drain before closing the transport: while admitted requests finish, connections stay open
    // and new calls are answered UNAVAILABLE (a client can tell "retry elsewhere" from a
    // cancelled call, which is what an HTTP/2 GOAWAY makes of a request sent after it).
    let deadline = tokio::time::Instant::now() + config.shutdown_grace;
    let drained = tokio::time::timeout_at(deadline, async {
        tokio::select! {
            () = service.idle() => None,
            r = &mut server => Some(r),
        }
    })
    .await;
    if let Ok(Some(r)) = drained {
        return r.map_err(ServerError::from);
    }
    let _ = stop_tx.send(());
    let result = match tokio::time::timeout_at(deadline, &mut server).await {
        Ok(r) => r.map_err(ServerError::from),
        Err(_) => {
            tracing::warn!("grace period over; dropping the requests still in flight");
            Ok(())
        }
    };
    if let Some(t) = metrics_task {
        t.abort();
    }
    if let Some(t) = sighup_task {
        t.abort();
    }
    if let Some(t) = watch_task {
        t.abort();
    }
    result
}

/// Reloads the maps on every SIGHUP; a failed reload is logged and the old maps keep serving.
async fn reload_on_sighup(reloader: Arc<reload::Reloader>) {
    let mut hup = match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::hangup()) {
        Ok(s) => s,
        Err(e) => {
            tracing::warn!("cannot listen for SIGHUP, reload by signal is off: {e}");
            return;
        }
    };
    while hup.recv().await.is_some() {
        tracing::info!("SIGHUP: reloading the maps");
        if let Err(e) = reloader.reload().await {
            tracing::error!("reload failed: {e}");
        }
    }
}
