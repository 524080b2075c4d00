//! `posegnn-map`: what a map holds, and posed images added to or removed from it without
//! retraining (`Map::add_images` / `Map::remove_images`); the map is rewritten atomically with
//! a new content version and a history entry.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};
use posegnn::dataset::seven_scenes::{SplitFiles, frames_from_stems};
use posegnn::map::Map;
use posegnn::weights;

/// Inspect a map, or grow it with new posed images without retraining.
#[derive(Parser)]
#[command(version, about)]
struct Cli {
    #[command(subcommand)]
    command: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Add a dataset's posed frames (7-Scenes layout) to a map.
    Add {
        /// The map directory (rewritten in place, atomically).
        #[arg(long)]
        map: PathBuf,
        /// The scene the frames come from.
        #[arg(long)]
        dataset: PathBuf,
        /// Frame stems to add, one per line (default: the scene's training frames the map
        /// does not hold yet).
        #[arg(long)]
        frames: Option<PathBuf>,
        /// Backbone weights (default: <weights dir>/<backbone>.safetensors).
        #[arg(long, env = "POSEGNN_WEIGHTS")]
        weights: Option<PathBuf>,
        /// XFeat weights, for a map with geometry (default: <weights dir>/xfeat.safetensors).
        #[arg(long)]
        xfeat_weights: Option<PathBuf>,
        /// Hide progress bars.
        #[arg(long)]
        quiet: bool,
    },
    /// Remove frames from a map.
    Remove {
        /// The map directory (rewritten in place, atomically).
        #[arg(long)]
        map: PathBuf,
        /// Frame ids to remove, one per line.
        #[arg(long)]
        frames: PathBuf,
    },
    /// Send a dataset's posed frames to a running server's Admin/AddImages, in batches (each
    /// batch one call, one new version served).
    Push {
        /// Server address (`https://` with the TLS flags).
        #[arg(long, default_value = "http://127.0.0.1:50051")]
        target: String,
        #[command(flatten)]
        tls: posegnn::cli::ClientTlsArgs,
        /// The admin token.
        #[arg(long, env = "POSEGNN_AUTH_TOKEN")]
        token: String,
        /// The map id on the server.
        #[arg(long)]
        map_id: String,
        /// The scene the frames come from (7-Scenes layout).
        #[arg(long)]
        dataset: PathBuf,
        /// Frame stems to send, one per line.
        #[arg(long)]
        frames: PathBuf,
        /// Images per AddImages call.
        #[arg(long, default_value_t = 10)]
        batch: usize,
        /// Send each frame's depth PNG too.
        #[arg(long)]
        depth: bool,
    },
    /// What a map holds: images, sizes, versions, memory, history.
    Info {
        /// The map directory.
        map: PathBuf,
        /// Print the manifest's facts as JSON instead.
        #[arg(long)]
        json: bool,
    },
}

/// Sends `frames` to a server in calls of `batch` images; prints each call's answer.
async fn push(
    endpoint: tonic::transport::Endpoint,
    token: &str,
    map_id: &str,
    frames: &[posegnn::dataset::Frame],
    batch: usize,
    depth: bool,
) -> Result<()> {
    use posegnn::service::proto;
    let channel = endpoint.connect().await.context("connecting")?;
    let mut admin = proto::admin_client::AdminClient::new(channel);
    for chunk in frames.chunks(batch.max(1)) {
        let items = chunk
            .iter()
            .map(|f| posegnn::service::update::add_image_request(map_id, f, depth))
            .collect::<std::io::Result<Vec<_>>>()?;
        let mut request = tonic::Request::new(tokio_stream::iter(items));
        request.metadata_mut().insert(
            "authorization",
            format!("Bearer {token}").parse().context("the token")?,
        );
        // The routing header, so a gateway sends the update to the map's writer.
        request.metadata_mut().insert(
            posegnn::service::grpc::MAP_HEADER,
            map_id.parse().context("the map id in a header")?,
        );
        let sent = Instant::now();
        let r = admin
            .add_images(request)
            .await
            .map_err(|s| anyhow::anyhow!("AddImages: {}: {}", s.code(), s.message()))?
            .into_inner();
        println!(
            "{} images -> {} ({} -> {}), {:.2} s at the client, {:.2} s in the server",
            r.added,
            r.images,
            r.previous_version,
            r.map_version,
            sent.elapsed().as_secs_f64(),
            r.seconds
        );
    }
    Ok(())
}

/// The map's writer lease for this tool (30 s, renewed while it works); refused, naming the
/// holder, while a server or another tool changes the map.
fn writer_lease(dir: &std::path::Path) -> Result<posegnn::map::lease::RenewedLease> {
    let holder = format!("posegnn-map@{}", posegnn::service::default_instance());
    posegnn::map::lease::RenewedLease::acquire(dir, &holder, std::time::Duration::from_secs(30))
        .with_context(|| format!("taking the writer lease on {}", dir.display()))
}

fn main() -> Result<()> {
    posegnn::cli::init_logging();
    posegnn::cli::check_kernels()?;
    match Cli::parse().command {
        Cmd::Push {
            target,
            tls,
            token,
            map_id,
            dataset,
            frames,
            batch,
            depth,
        } => {
            let frames = frames_from_stems(&dataset, &frames)?;
            let endpoint = tls.tls().endpoint(&target)?;
            tokio::runtime::Builder::new_multi_thread()
                .worker_threads(1)
                .enable_all()
                .build()?
                .block_on(push(endpoint, &token, &map_id, &frames, batch, depth))?;
        }
        Cmd::Add {
            map: dir,
            dataset,
            frames,
            weights: w,
            xfeat_weights,
            quiet,
        } => {
            let start = Instant::now();
            // One writer per map across a fleet (servers on the same volume included).
            let lease = writer_lease(&dir)?;
            let map = Map::load(&dir, None)?;
            let frames = match frames {
                Some(file) => frames_from_stems(&dataset, &file)?,
                None => {
                    let split = posegnn::dataset::load(&dataset, &SplitFiles::default())?;
                    let have: std::collections::HashSet<&str> =
                        map.frame_ids().iter().map(String::as_str).collect();
                    split
                        .train
                        .into_iter()
                        .filter(|f| !have.contains(f.id.as_str()))
                        .collect()
                }
            };
            anyhow::ensure!(!frames.is_empty(), "no frames to add");
            let w = w.unwrap_or_else(|| weights::default_path(map.manifest.backbone));
            let xfeat = map.manifest.geometry.as_ref().map(|_| {
                xfeat_weights
                    .clone()
                    .unwrap_or_else(|| weights::default_path(weights::Network::XFeat))
            });
            let t = Instant::now();
            let images = posegnn::train::images_to_add(
                &map,
                &dataset,
                &frames,
                &w,
                xfeat.as_deref(),
                8,
                !quiet,
            )?;
            let features_s = t.elapsed().as_secs_f64();
            let (grown, report) = map.add_images(images, "cli")?;
            let t = Instant::now();
            lease.check()?;
            grown
                .save(&dir)
                .with_context(|| format!("writing {}", dir.display()))?;
            let write_s = t.elapsed().as_secs_f64();
            let written = Map::load(&dir, None)?;
            println!(
                "added {} images to {} ({} -> {} images; version {} -> {}): {} neighbourhoods changed, {} points added",
                report.added,
                dir.display(),
                map.len(),
                written.len(),
                map.version(),
                written.version(),
                report.neighborhoods_changed,
                report.points_added
            );
            let per = |s: f64| 1e3 * s / report.added.max(1) as f64;
            println!(
                "ms per image: features and keypoints {:.1}, neighbours {:.2}, messages {:.2}, points {:.2}, write {:.1}; total {:.1} s",
                per(features_s),
                per(report.neighbors_time.as_secs_f64()),
                per(report.messages_time.as_secs_f64()),
                per(report.points_time.as_secs_f64()),
                per(write_s),
                start.elapsed().as_secs_f64()
            );
        }
        Cmd::Remove { map: dir, frames } => {
            let lease = writer_lease(&dir)?;
            let map = Map::load(&dir, None)?;
            let text = std::fs::read_to_string(&frames)
                .with_context(|| format!("reading {}", frames.display()))?;
            let ids: Vec<String> = text
                .lines()
                .map(str::trim)
                .filter(|l| !l.is_empty() && !l.starts_with('#'))
                .map(str::to_string)
                .collect();
            let (smaller, report) = map.remove_images(&ids, "cli")?;
            lease.check()?;
            smaller
                .save(&dir)
                .with_context(|| format!("writing {}", dir.display()))?;
            let written = Map::load(&dir, None)?;
            println!(
                "removed {} images from {} ({} -> {} images; version {} -> {}): {} neighbourhoods re-searched",
                report.removed,
                dir.display(),
                map.len(),
                written.len(),
                map.version(),
                written.version(),
                report.neighborhoods_changed
            );
        }
        Cmd::Info { map: dir, json } => {
            let map = Map::load(&dir, None)?;
            // Nothing else is loaded here: close to what the map costs a server beside its
            // networks.
            let resident = posegnn::map::storage::resident();
            let m = &map.manifest;
            let tensors = dir.join(
                m.tensors_file
                    .as_deref()
                    .unwrap_or(posegnn::map::TENSORS_FILE),
            );
            let bytes = std::fs::metadata(&tensors).map(|md| md.len()).unwrap_or(0);
            let geometry = map.points().map(|p| p.stats());
            if json {
                let v = serde_json::json!({
                    "map": dir.display().to_string(),
                    "version": map.version(),
                    "format_version": m.format_version,
                    "library_version": m.library_version,
                    "model": m.model,
                    "kind": m.train.kind.name(),
                    "backbone": m.backbone.name(),
                    "images": map.len(),
                    "k": m.k,
                    "feature_dim": m.input_dim,
                    "tensor_file_bytes": bytes,
                    "geometry": geometry,
                    "low_confidence_distance": m.training.low_confidence_distance,
                    "search_graph": m.hnsw,
                    "resident_after_load": resident.map(|r| serde_json::json!({
                        "anonymous_bytes": r.anonymous,
                        "file_bytes": r.file,
                    })),
                    "history": m.history,
                });
                println!("{}", serde_json::to_string_pretty(&v)?);
                return Ok(());
            }
            println!("map {} (version {})", dir.display(), map.version());
            println!(
                "  {} {} on {}, K = {}, format {}, written by posegnn {}",
                m.model,
                m.train.kind.name(),
                m.backbone.name(),
                m.k,
                m.format_version,
                m.library_version
            );
            println!(
                "  {} training images, features of {} values, tensors {:.1} MiB",
                map.len(),
                m.input_dim,
                bytes as f64 / (1024.0 * 1024.0)
            );
            match geometry {
                Some(g) => println!(
                    "  geometry: {:.0} points per image, {:.1} KiB per image, descriptors {:?}",
                    g.points_per_image,
                    g.bytes_per_image / 1024.0,
                    g.descriptors
                ),
                None => println!("  no geometry (answers are coarse only)"),
            }
            println!(
                "  low-confidence distance {:.3}",
                m.training.low_confidence_distance
            );
            match m.hnsw {
                Some(p) => println!(
                    "  search graph stored (HNSW, ef_construction {}, ef_search {}): loaded, not built, by a server with these parameters",
                    p.ef_construction, p.ef_search
                ),
                None => println!("  no stored search graph"),
            }
            if let Some(r) = resident {
                println!(
                    "  resident after loading it (this process, no networks): {:.1} MiB anonymous, {:.1} MiB file-backed{}",
                    r.anonymous as f64 / (1024.0 * 1024.0),
                    r.file as f64 / (1024.0 * 1024.0),
                    if geometry.is_some() {
                        " (the geometry stays memory-mapped)"
                    } else {
                        ""
                    }
                );
            }
            for h in &m.history {
                println!(
                    "  {} {} images by {} at {} (unix), {} after, from version {}",
                    h.action,
                    h.frames.len(),
                    h.by,
                    h.unix_seconds,
                    h.images_after,
                    h.from_version
                );
            }
        }
    }
    Ok(())
}
