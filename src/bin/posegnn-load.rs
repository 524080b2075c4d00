//! `posegnn-load`: a load generator for `posegnn-server`, closed or open loop, bounded in count
//! and time, with latency percentiles, errors by status code and, where the images have ground
//! truth, the accuracy of the answers.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use clap::Parser;
use hdrhistogram::Histogram;
use posegnn::dataset::seven_scenes::SplitFiles;
use posegnn::pose::Pose;

use posegnn::service::client::{Client, Headers};
use posegnn::service::proto::{LocalizeRequest, LocalizeResponse, localize_request::Image};
use serde::Serialize;
use tokio::sync::Mutex;

/// Load-test a posegnn server with real images.
#[derive(Parser)]
#[command(version)]
struct Args {
    /// Server address (`https://` with the TLS flags).
    #[arg(long, default_value = "http://127.0.0.1:50051")]
    target: String,
    #[command(flatten)]
    tls: posegnn::cli::ClientTlsArgs,
    /// A dataset directory (its test split is sent, with ground truth), a directory of JPEG /
    /// PNG files, or a text file listing image paths.
    #[arg(long)]
    images: PathBuf,
    /// Test split file, for a dataset directory.
    #[arg(long)]
    split_test: Option<PathBuf>,
    /// Map id (empty: the server's only map).
    #[arg(long, default_value = "")]
    map: String,
    /// Ask for the coarse pose only (the request's `skip_refinement`), to compare both paths.
    #[arg(long)]
    skip_refinement: bool,
    /// Requests in flight at once (closed loop: this many clients back to back).
    #[arg(long, default_value_t = 1)]
    concurrency: usize,
    /// Stop after this many seconds.
    #[arg(long)]
    duration: Option<f64>,
    /// Stop after this many requests.
    #[arg(long)]
    requests: Option<u64>,
    /// Open loop: start requests at this rate per second, whatever the answers do; latency is
    /// measured from each request's scheduled start, so a stalled server is not hidden.
    #[arg(long)]
    rate: Option<f64>,
    /// Send through LocalizeStream (one stream per client) instead of unary calls.
    #[arg(long)]
    stream: bool,
    /// Per-request deadline, milliseconds.
    #[arg(long, default_value_t = 30_000)]
    timeout_ms: u64,
    /// Bearer token for a server started with an auth token.
    #[arg(long, env = "POSEGNN_AUTH_TOKEN", hide_env_values = true)]
    token: Option<String>,
    /// Write the report as JSON here.
    #[arg(long)]
    json: Option<PathBuf>,
}

/// One image to send, with its true pose when known.
struct Item {
    bytes: Vec<u8>,
    truth: Option<Pose>,
}

fn read_images(path: &Path, split_test: Option<PathBuf>) -> Result<Vec<Item>> {
    let read = |p: &Path| std::fs::read(p).with_context(|| format!("reading {}", p.display()));
    if path.is_dir() {
        let split = SplitFiles {
            train: None,
            test: split_test,
        };
        if let Ok(s) = posegnn::dataset::load(path, &split)
            && !s.test.is_empty()
        {
            return s
                .test
                .iter()
                .map(|f| {
                    Ok(Item {
                        bytes: read(&f.image)?,
                        truth: Some(f.pose),
                    })
                })
                .collect();
        }
        let mut files: Vec<PathBuf> = std::fs::read_dir(path)
            .with_context(|| format!("listing {}", path.display()))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| {
                p.extension().and_then(|x| x.to_str()).is_some_and(|x| {
                    matches!(x.to_ascii_lowercase().as_str(), "jpg" | "jpeg" | "png")
                })
            })
            .collect();
        files.sort();
        return files
            .iter()
            .map(|p| {
                Ok(Item {
                    bytes: read(p)?,
                    truth: None,
                })
            })
            .collect();
    }
    let list =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let base = path.parent().unwrap_or(Path::new("."));
    list.lines()
        .map(str::trim)
        .filter(|l| !l.is_empty() && !l.starts_with('#'))
        .map(|l| {
            Ok(Item {
                bytes: read(&base.join(l))?,
                truth: None,
            })
        })
        .collect()
}

/// What every client records.
struct Tally {
    /// Answers with a pose.
    latency_us: Histogram<u64>,
    /// Calls that ended in an error status (refusals, timeouts), kept apart so a fast refusal
    /// does not flatter the answers' percentiles.
    error_latency_us: Histogram<u64>,
    errors: BTreeMap<String, u64>,
    ok: u64,
    translation_m: Vec<f64>,
    rotation_deg: Vec<f64>,
    batch_sizes: Vec<u32>,
}

impl Tally {
    fn new() -> Result<Self> {
        Ok(Self {
            latency_us: Histogram::new_with_bounds(1, 3_600_000_000, 3)?,
            error_latency_us: Histogram::new_with_bounds(1, 3_600_000_000, 3)?,
            errors: BTreeMap::new(),
            ok: 0,
            translation_m: Vec::new(),
            rotation_deg: Vec::new(),
            batch_sizes: Vec::new(),
        })
    }

    fn record(
        &mut self,
        started: Instant,
        item: &Item,
        answer: Result<LocalizeResponse, tonic::Status>,
    ) {
        let us = (started.elapsed().as_micros().max(1) as u64).min(3_600_000_000);
        match answer {
            Ok(r) => {
                let _ = self.latency_us.record(us);
                self.ok += 1;
                self.batch_sizes.push(r.batch_size);
                if let (Some(truth), Some(p)) = (item.truth, r.pose)
                    && let (Some(t), Some(q)) = (p.position, p.orientation)
                    && let Ok(pose) = Pose::new([t.x, t.y, t.z], [q.w, q.x, q.y, q.z])
                {
                    self.translation_m.push(pose.translation_error(&truth));
                    self.rotation_deg.push(pose.rotation_error_deg(&truth));
                }
            }
            Err(s) => {
                let _ = self.error_latency_us.record(us);
                *self.errors.entry(format!("{:?}", s.code())).or_default() += 1;
            }
        }
    }
}

/// The report `--json` writes.
#[derive(Serialize)]
struct Report {
    mode: String,
    concurrency: usize,
    rate: Option<f64>,
    seconds: f64,
    requests: u64,
    ok: u64,
    errors: BTreeMap<String, u64>,
    throughput_per_s: f64,
    /// Percentiles of the answers with a pose.
    latency_ms: BTreeMap<String, f64>,
    /// Percentiles of the calls that ended in an error (empty when none did).
    error_latency_ms: BTreeMap<String, f64>,
    mean_batch_size: f64,
    median_translation_m: Option<f64>,
    median_rotation_deg: Option<f64>,
}

fn median(v: &mut [f64]) -> Option<f64> {
    if v.is_empty() {
        return None;
    }
    v.sort_by(f64::total_cmp);
    Some(v[v.len() / 2])
}

/// Hands out request numbers until the count or the time runs out.
struct Budget {
    next: AtomicU64,
    max: Option<u64>,
    until: Option<Instant>,
}

impl Budget {
    fn take(&self) -> Option<u64> {
        if self.until.is_some_and(|u| Instant::now() >= u) {
            return None;
        }
        let n = self.next.fetch_add(1, Ordering::Relaxed);
        match self.max {
            Some(m) if n >= m => None,
            _ => Some(n),
        }
    }
}

/// Request `n`: image `n mod len` into the run's `template` (map id, skip_refinement).
fn request(items: &[Item], n: u64, template: &LocalizeRequest) -> (usize, LocalizeRequest) {
    let i = (n % items.len() as u64) as usize;
    (
        i,
        LocalizeRequest {
            image: Some(Image::Encoded(items[i].bytes.clone())),
            request_id: n.to_string(),
            ..template.clone()
        },
    )
}

#[tokio::main]
async fn main() -> Result<()> {
    posegnn::cli::init_logging();
    let a = Args::parse();
    if a.duration.is_none() && a.requests.is_none() {
        bail!("give --duration SECONDS or --requests N (the run must end by itself)");
    }
    if a.concurrency == 0 {
        bail!("--concurrency must be at least 1");
    }
    if a.stream && a.rate.is_some() {
        bail!("--stream runs closed loop; drop --rate");
    }
    let items = Arc::new(read_images(&a.images, a.split_test.clone())?);
    if items.is_empty() {
        bail!("no images found in {}", a.images.display());
    }
    let channel = a
        .tls
        .tls()
        .endpoint(&a.target)?
        .connect()
        .await
        .with_context(|| format!("connecting to {}", a.target))?;
    let headers = Headers::new(a.token.as_deref())?.with_map(&a.map)?;
    let client = posegnn::service::client::with_headers(channel, headers);
    let timeout = Duration::from_millis(a.timeout_ms);
    let start = Instant::now();
    let budget = Arc::new(Budget {
        next: AtomicU64::new(0),
        max: a.requests,
        until: a.duration.map(|d| start + Duration::from_secs_f64(d)),
    });
    let tally = Arc::new(Mutex::new(Tally::new()?));
    let template = LocalizeRequest {
        map_id: a.map.clone(),
        skip_refinement: a.skip_refinement,
        ..Default::default()
    };
    let mut tasks = Vec::new();
    match a.rate {
        None => {
            for _ in 0..a.concurrency {
                let (client, items, budget, tally, map) = (
                    client.clone(),
                    items.clone(),
                    budget.clone(),
                    tally.clone(),
                    template.clone(),
                );
                let stream = a.stream;
                tasks.push(tokio::spawn(async move {
                    if stream {
                        stream_client(client, &items, &budget, &tally, &map).await
                    } else {
                        unary_client(client, &items, &budget, &tally, &map, timeout).await
                    }
                }));
            }
        }
        Some(rate) => {
            if rate <= 0.0 {
                bail!("--rate must be positive");
            }
            let permits = Arc::new(tokio::sync::Semaphore::new(a.concurrency));
            let interval = Duration::from_secs_f64(1.0 / rate);
            let mut k = 0u32;
            while let Some(n) = budget.take() {
                let scheduled = start + interval * k;
                k = k.saturating_add(1);
                tokio::time::sleep_until(scheduled.into()).await;
                // More than --concurrency outstanding: the client itself is the bottleneck.
                let Ok(permit) = permits.clone().try_acquire_owned() else {
                    *tally
                        .lock()
                        .await
                        .errors
                        .entry("ClientSaturated".into())
                        .or_default() += 1;
                    continue;
                };
                let (mut client, items, tally, map) = (
                    client.clone(),
                    items.clone(),
                    tally.clone(),
                    template.clone(),
                );
                tasks.push(tokio::spawn(async move {
                    let (i, req) = request(&items, n, &map);
                    let mut req = tonic::Request::new(req);
                    req.set_timeout(timeout);
                    let answer = client.localize(req).await.map(|r| r.into_inner());
                    tally.lock().await.record(scheduled, &items[i], answer);
                    drop(permit);
                }));
            }
        }
    }
    for t in tasks {
        t.await?;
    }
    let seconds = start.elapsed().as_secs_f64();
    let mut t = tally.lock().await;
    let percentiles = |h: &Histogram<u64>| -> BTreeMap<String, f64> {
        if h.is_empty() {
            return BTreeMap::new();
        }
        let ms = |q: f64| h.value_at_quantile(q) as f64 / 1e3;
        [
            ("p50", ms(0.5)),
            ("p90", ms(0.9)),
            ("p99", ms(0.99)),
            ("p99.9", ms(0.999)),
            ("max", h.max() as f64 / 1e3),
            ("mean", h.mean() / 1e3),
        ]
        .into_iter()
        .map(|(k, v)| (k.to_string(), v))
        .collect()
    };
    let latency_ms = percentiles(&t.latency_us);
    let error_latency_ms = percentiles(&t.error_latency_us);
    let errors = t.errors.clone();
    let requests = t.ok + errors.values().sum::<u64>();
    let mean_batch = if t.batch_sizes.is_empty() {
        0.0
    } else {
        t.batch_sizes.iter().map(|&b| f64::from(b)).sum::<f64>() / t.batch_sizes.len() as f64
    };
    let report = Report {
        mode: match (a.stream, a.rate) {
            (true, _) => "stream".into(),
            (false, Some(_)) => "open-loop".into(),
            (false, None) => "closed-loop".into(),
        },
        concurrency: a.concurrency,
        rate: a.rate,
        seconds,
        requests,
        ok: t.ok,
        errors,
        throughput_per_s: t.ok as f64 / seconds,
        latency_ms,
        error_latency_ms,
        mean_batch_size: mean_batch,
        median_translation_m: median(&mut t.translation_m),
        median_rotation_deg: median(&mut t.rotation_deg),
    };
    println!(
        "{} requests in {:.1} s ({}, concurrency {}): {} ok, {:.1}/s",
        report.requests,
        report.seconds,
        report.mode,
        report.concurrency,
        report.ok,
        report.throughput_per_s
    );
    let line = |l: &BTreeMap<String, f64>| {
        format!(
            "p50 {:.1}  p90 {:.1}  p99 {:.1}  p99.9 {:.1}  max {:.1}",
            l["p50"], l["p90"], l["p99"], l["p99.9"], l["max"]
        )
    };
    if !report.latency_ms.is_empty() {
        println!(
            "latency ms: {}  (mean batch {:.2})",
            line(&report.latency_ms),
            report.mean_batch_size
        );
    }
    if !report.errors.is_empty() {
        println!("errors: {:?}", report.errors);
        if !report.error_latency_ms.is_empty() {
            println!("errors' latency ms: {}", line(&report.error_latency_ms));
        }
    }
    if let (Some(tr), Some(rot)) = (report.median_translation_m, report.median_rotation_deg) {
        println!("accuracy: median {tr:.3} m, {rot:.2} deg");
    }
    if let Some(path) = &a.json {
        std::fs::write(path, serde_json::to_string_pretty(&report)?)
            .with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}

async fn unary_client(
    mut client: Client,
    items: &[Item],
    budget: &Budget,
    tally: &Mutex<Tally>,
    map: &LocalizeRequest,
    timeout: Duration,
) {
    while let Some(n) = budget.take() {
        let (i, req) = request(items, n, map);
        let mut req = tonic::Request::new(req);
        req.set_timeout(timeout);
        let started = Instant::now();
        let answer = client.localize(req).await.map(|r| r.into_inner());
        tally.lock().await.record(started, &items[i], answer);
    }
}

/// One stream per client, one frame outstanding at a time (closed loop).
async fn stream_client(
    mut client: Client,
    items: &[Item],
    budget: &Budget,
    tally: &Mutex<Tally>,
    map: &LocalizeRequest,
) {
    let (tx, rx) = tokio::sync::mpsc::channel(1);
    let mut answers = match client
        .localize_stream(tokio_stream::wrappers::ReceiverStream::new(rx))
        .await
    {
        Ok(r) => r.into_inner(),
        Err(s) => {
            *tally
                .lock()
                .await
                .errors
                .entry(format!("{:?}", s.code()))
                .or_default() += 1;
            return;
        }
    };
    while let Some(n) = budget.take() {
        let (i, req) = request(items, n, map);
        let started = Instant::now();
        if tx.send(req).await.is_err() {
            break;
        }
        let answer = match answers.message().await {
            Ok(Some(r)) => Ok(r),
            Ok(None) => Err(tonic::Status::unavailable("the stream ended early")),
            Err(s) => Err(s),
        };
        let failed = answer.is_err();
        tally.lock().await.record(started, &items[i], answer);
        if failed {
            break;
        }
    }
}
