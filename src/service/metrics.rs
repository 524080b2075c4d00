//! Prometheus metrics: a latency histogram per stage, the batch-size histogram, the queue depth,
//! requests by map and status code, and `posegnn_build_info` (the version and the kernels'
//! backend, so an operator can see why two servers differ in speed), served as text on
//! `/metrics`.

use std::convert::Infallible;
use std::sync::Arc;
use std::time::Duration;

use http_body_util::Full;
use hyper::body::Bytes;
use hyper::{Response, StatusCode};
use prometheus_client::encoding::EncodeLabelSet;
use prometheus_client::metrics::counter::Counter;
use prometheus_client::metrics::family::Family;
use prometheus_client::metrics::gauge::Gauge;
use prometheus_client::metrics::histogram::{Histogram, exponential_buckets};
use prometheus_client::metrics::info::Info;
use prometheus_client::registry::Registry;
use tokio::net::TcpListener;

/// Labels of the stage histogram.
#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
struct StageLabel {
    stage: String,
}

/// Labels of the request counter.
#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
struct RequestLabels {
    map: String,
    code: String,
}

/// Labels of `posegnn_build_info`.
#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
struct BuildLabels {
    version: String,
    /// The vector backend of the kernels (`avx512`, `avx2`, `scalar`).
    kernels: String,
    /// `POSEGNN_KERNELS`' choice (`fast`, `direct`, `bf16`, `stock`).
    choice: String,
    /// Whether the AMX tiles may be used (`POSEGNN_KERNELS=bf16` then runs on them).
    amx: String,
}

/// The server's metrics.
pub struct Metrics {
    registry: Registry,
    stages: Family<StageLabel, Histogram>,
    batch_size: Histogram,
    queue_depth: Gauge,
    in_flight: Gauge,
    requests: Family<RequestLabels, Counter>,
}

fn latency_histogram() -> Histogram {
    // 10 us to ~42 s in factors of 2: the whole range from a search to a stalled queue.
    Histogram::new(exponential_buckets(1e-5, 2.0, 22))
}

impl Default for Metrics {
    fn default() -> Self {
        Self::new()
    }
}

impl Metrics {
    /// Registers every metric.
    pub fn new() -> Self {
        let mut registry = Registry::with_prefix("posegnn");
        let stages = Family::<StageLabel, Histogram>::new_with_constructor(
            latency_histogram as fn() -> Histogram,
        );
        registry.register(
            "stage_seconds",
            "Latency per request stage (decode, queue, extract, search, graph, refine_queue, keypoints = xfeat + detection, refine_wait, matching, pose, total)",
            stages.clone(),
        );
        let batch_size = Histogram::new(exponential_buckets(1.0, 2.0, 8));
        registry.register(
            "batch_size",
            "Images per backbone forward pass",
            batch_size.clone(),
        );
        let queue_depth = Gauge::default();
        registry.register(
            "queue_depth",
            "Requests waiting for a backbone pass",
            queue_depth.clone(),
        );
        let in_flight = Gauge::default();
        registry.register(
            "in_flight",
            "Localize requests admitted and not yet answered",
            in_flight.clone(),
        );
        let requests = Family::<RequestLabels, Counter>::default();
        registry.register(
            "requests",
            "Localize requests by map and gRPC status code",
            requests.clone(),
        );
        use crate::kernels::dispatch;
        registry.register(
            "build",
            "Version and the compute kernels' backend (value 1)",
            Info::new(BuildLabels {
                version: env!("CARGO_PKG_VERSION").into(),
                kernels: dispatch::isa().name().into(),
                choice: dispatch::kernels().name().into(),
                amx: dispatch::amx().to_string(),
            }),
        );
        Self {
            registry,
            stages,
            batch_size,
            queue_depth,
            in_flight,
            requests,
        }
    }

    /// Records one stage's duration.
    pub fn stage(&self, stage: &str, d: Duration) {
        self.stages
            .get_or_create(&StageLabel {
                stage: stage.to_string(),
            })
            .observe(d.as_secs_f64());
    }

    /// Records one backbone pass's batch size.
    pub fn batch(&self, size: usize) {
        self.batch_size.observe(size as f64);
    }

    /// The queue-depth gauge (the batcher moves it).
    pub fn queue_depth(&self) -> &Gauge {
        &self.queue_depth
    }

    /// The gauge of requests in flight (admission moves it; the model queues read it to
    /// decide whether waiting for company can pay).
    pub fn in_flight(&self) -> &Gauge {
        &self.in_flight
    }

    /// Counts one finished request.
    pub fn request(&self, map: &str, code: tonic::Code) {
        self.requests
            .get_or_create(&RequestLabels {
                map: map.to_string(),
                code: format!("{code:?}"),
            })
            .inc();
    }

    /// The metrics in the Prometheus text format.
    pub fn render(&self) -> String {
        let mut out = String::new();
        // Writing into a String cannot fail.
        let _ = prometheus_client::encoding::text::encode(&mut out, &self.registry);
        out
    }
}

/// Serves `/metrics` over HTTP/1 until the task is dropped.
pub async fn serve(listener: TcpListener, metrics: Arc<Metrics>) {
    loop {
        let Ok((stream, _)) = listener.accept().await else {
            continue;
        };
        let metrics = metrics.clone();
        tokio::spawn(async move {
            let service = hyper::service::service_fn(move |req: hyper::Request<_>| {
                let metrics = metrics.clone();
                async move {
                    let response = if req.uri().path() == "/metrics" {
                        Response::builder()
                            .header("content-type", "text/plain; version=0.0.4; charset=utf-8")
                            .body(Full::new(Bytes::from(metrics.render())))
                    } else {
                        Response::builder()
                            .status(StatusCode::NOT_FOUND)
                            .body(Full::new(Bytes::from_static(b"try /metrics\n")))
                    };
                    Ok::<_, Infallible>(response.unwrap_or_default())
                }
            });
            let io = hyper_util::rt::TokioIo::new(stream);
            if let Err(e) = hyper::server::conn::http1::Builder::new()
                .serve_connection(io, service)
                .await
            {
                tracing::debug!("metrics connection: {e}");
            }
        });
    }
}
