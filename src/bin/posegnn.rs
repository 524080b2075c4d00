//! `posegnn`: the main job on the built-in default (`cargo run --release`). Fetches the backbone
//! and XFeat weights, renders the synthetic demo scene, trains a geometric map, serves it over
//! gRPC on a local port, localizes the demo test sequence through the service, prints the
//! refined, coarse and retrieval errors and stops.

use std::path::PathBuf;

use anyhow::Result;
use clap::{Parser, Subcommand};
use posegnn::dataset::synthetic::{self, SceneConfig};
use posegnn::demo::{DemoOptions, run};
use posegnn::weights;

/// Camera relocalization with graph neural networks: the end-to-end demo, or a demo scene alone.
#[derive(Parser)]
#[command(version, about)]
struct Cli {
    #[command(subcommand)]
    command: Option<Cmd>,
    #[command(flatten)]
    demo: DemoArgs,
}

#[derive(clap::Args)]
struct DemoArgs {
    /// Output directory of the demo (scene, map, plot, report).
    #[arg(long, default_value = "models/demo")]
    dir: PathBuf,
    /// Weights directory (fetched there when missing).
    #[arg(long, env = weights::WEIGHTS_DIR_ENV, default_value = "models/weights")]
    weights_dir: PathBuf,
    #[command(flatten)]
    scene: SceneArgs,
    /// Training epochs.
    #[arg(long, default_value_t = 400)]
    epochs: usize,
    /// Neighbours per node.
    #[arg(long, default_value_t = 10)]
    k: usize,
    /// Hide progress bars.
    #[arg(long)]
    quiet: bool,
}

#[derive(clap::Args, Clone)]
struct SceneArgs {
    /// Seed of the demo scene (room, textures, trajectories).
    #[arg(long, default_value_t = SceneConfig::default().seed)]
    seed: u64,
    /// Frames per sequence.
    #[arg(long, default_value_t = SceneConfig::default().frames)]
    frames: usize,
    /// Training sequences.
    #[arg(long, default_value_t = SceneConfig::default().train_sequences)]
    train_sequences: usize,
    /// Test sequences.
    #[arg(long, default_value_t = SceneConfig::default().test_sequences)]
    test_sequences: usize,
}

impl SceneArgs {
    fn config(&self) -> SceneConfig {
        SceneConfig {
            seed: self.seed,
            frames: self.frames,
            train_sequences: self.train_sequences,
            test_sequences: self.test_sequences,
            ..SceneConfig::default()
        }
    }
}

#[derive(Subcommand)]
enum Cmd {
    /// Only write a synthetic scene in the 7-Scenes layout.
    Scene {
        /// Output directory.
        #[arg(long)]
        out: PathBuf,
        #[command(flatten)]
        scene: SceneArgs,
    },
}

fn main() -> Result<()> {
    posegnn::cli::init_logging();
    posegnn::cli::check_kernels()?;
    let cli = Cli::parse();
    if let Some(Cmd::Scene { out, scene }) = cli.command {
        let config = scene.config();
        let t = std::time::Instant::now();
        let n = synthetic::write(&out, &config, || {})?;
        println!(
            "wrote {n} frames to {} in {:.1} s",
            out.display(),
            t.elapsed().as_secs_f64()
        );
        return Ok(());
    }
    let d = cli.demo;
    let report = run(&DemoOptions {
        dir: d.dir,
        weights_dir: d.weights_dir,
        scene: d.scene.config(),
        k: d.k,
        epochs: d.epochs,
        progress: !d.quiet,
        ..DemoOptions::default()
    })?;
    let m = |x: &posegnn::metrics::Metrics| {
        format!(
            "median {:.3} m / {:.2} deg (mean {:.3} m / {:.2} deg)",
            x.median_translation_m,
            x.median_rotation_deg,
            x.mean_translation_m,
            x.mean_rotation_deg
        )
    };
    println!(
        "demo: {} training and {} test images of the synthetic room",
        report.train_images, report.test_images
    );
    println!(
        "  posegnn over gRPC (after the update):  {}",
        m(&report.served)
    );
    println!(
        "    REFINED {:.0} % of answers, those: {}",
        100.0 * report.share_refined,
        m(&report.refined_only)
    );
    println!("  coarse (the GNN):   {}", m(&report.coarse));
    println!(
        "  the last training loop ({} images) added live through AddImages in {:.1} s:",
        report.added_images, report.add_seconds
    );
    println!("    all test frames, before: {}", m(&report.served_before));
    println!(
        "    the {} test frames nearest the added loop: before {}",
        report.near_added_after.n,
        m(&report.near_added_before)
    );
    println!(
        "    {:>w$}after  {}",
        "",
        m(&report.near_added_after),
        w = 38 + report.near_added_after.n.to_string().len()
    );
    println!("  nearest neighbour:  {}", m(&report.nearest_neighbor));
    println!(
        "  median Localize round trip: {:.1} ms",
        report.median_rpc_ms
    );
    println!("  scene:  {}", report.scene_dir.display());
    println!("  map:    {}", report.map_dir.display());
    println!("  plot:   {}", report.plot.display());
    println!("  report: {}", report.report_json.display());
    Ok(())
}
