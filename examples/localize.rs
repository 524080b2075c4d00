//! Localize one image with a running `posegnn-server`, from Rust:
//!
//! ```text
//! cargo run --release --example localize -- --addr http://127.0.0.1:50051 --image frame.png
//! ```

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Parser;
use posegnn::service::proto::relocalizer_client::RelocalizerClient;
use posegnn::service::proto::{LocalizeRequest, localize_request::Image};

/// Send one image to the Localize RPC and print the pose.
#[derive(Parser)]
struct Args {
    /// Server address.
    #[arg(long, default_value = "http://127.0.0.1:50051")]
    addr: String,
    /// A JPEG or PNG file.
    #[arg(long)]
    image: PathBuf,
    /// Map id (empty: the server's only map).
    #[arg(long, default_value = "")]
    map_id: String,
    /// Send the image this many more times, one after another, and print the median latency.
    #[arg(long, default_value_t = 0)]
    repeat: usize,
}

#[tokio::main]
async fn main() -> Result<()> {
    let a = Args::parse();
    let bytes =
        std::fs::read(&a.image).with_context(|| format!("reading {}", a.image.display()))?;
    let mut client = RelocalizerClient::connect(a.addr.clone())
        .await
        .with_context(|| format!("connecting to {}", a.addr))?;
    let request = LocalizeRequest {
        map_id: a.map_id,
        image: Some(Image::Encoded(bytes)),
        request_id: "rust-example".into(),
        return_neighbors: true,
        ..Default::default()
    };
    let r = client.localize(request.clone()).await?.into_inner();
    let pose = r.pose.context("answer without a pose")?;
    let (p, q) = (
        pose.position.context("pose without a position")?,
        pose.orientation.context("pose without an orientation")?,
    );
    println!("map {} (version {})", r.map_id, r.map_version);
    println!("position    x {:.4}  y {:.4}  z {:.4}  m", p.x, p.y, p.z);
    println!(
        "orientation w {:.5}  x {:.5}  y {:.5}  z {:.5}",
        q.w, q.x, q.y, q.z
    );
    if let Some(c) = r.confidence {
        println!(
            "confidence  {:?}: nearest {:.3} (threshold {:.3}), neighbours spread {:.3} m",
            c.status(),
            c.nearest_distance,
            c.low_confidence_distance,
            c.neighbor_spread_m
        );
    }
    for n in &r.neighbors {
        println!("neighbour   {} at {:.3}", n.frame_id, n.distance);
    }
    if let Some(t) = r.timing {
        println!(
            "timing      decode {} us, queue {} us, extract {} us, search {} us, graph {} us, total {} us",
            t.decode_us, t.queue_us, t.extract_us, t.search_us, t.graph_us, t.total_us
        );
    }
    if a.repeat > 0 {
        let mut wall = Vec::with_capacity(a.repeat);
        let mut server = Vec::with_capacity(a.repeat);
        for _ in 0..a.repeat {
            let start = std::time::Instant::now();
            let r = client.localize(request.clone()).await?.into_inner();
            wall.push(start.elapsed().as_secs_f64() * 1e3);
            server.push(r.timing.map_or(0.0, |t| t.total_us as f64 / 1e3));
        }
        let median = |v: &mut Vec<f64>| {
            v.sort_by(f64::total_cmp);
            v[v.len() / 2]
        };
        println!(
            "{} sequential requests: median {:.1} ms at the client, {:.1} ms in the server",
            a.repeat,
            median(&mut wall),
            median(&mut server)
        );
    }
    Ok(())
}
