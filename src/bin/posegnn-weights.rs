//! `posegnn-weights`: obtain network weights (the backbones and XFeat), or convert a legacy
//! PyTorch checkpoint.

use std::collections::HashMap;
use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};
use posegnn::backbone;
use posegnn::local::{DetectOptions, Extractor};
use posegnn::weights::{self, Network};

#[derive(Parser)]
#[command(version, about = "Obtain and convert posegnn network weights")]
struct Cli {
    #[command(subcommand)]
    command: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Download (and convert) a network's pretrained weights into the weights directory, then
    /// load them and run one forward pass to prove they work.
    Fetch {
        /// resnet50, efficientnet-lite0, mobilenetv2 or xfeat (or `all`).
        #[arg(default_value = "efficientnet-lite0")]
        network: String,
        /// Weights directory.
        #[arg(long, env = weights::WEIGHTS_DIR_ENV, default_value = "models/weights")]
        dir: PathBuf,
        /// Hide download progress bars.
        #[arg(long)]
        quiet: bool,
    },
    /// Convert a legacy (non-zip) PyTorch .pth state dict to safetensors.
    Convert {
        /// The .pth / .pt file.
        input: PathBuf,
        /// The .safetensors file to write.
        output: PathBuf,
        /// Keep only tensors whose name starts with this prefix.
        #[arg(long)]
        prefix: Option<String>,
    },
    /// Load a weights file into its network and run it once on a blank image.
    Check {
        /// The network the file is for (a backbone or xfeat).
        network: String,
        /// The .safetensors file.
        path: PathBuf,
    },
}

fn main() -> Result<()> {
    posegnn::cli::init_logging();
    match Cli::parse().command {
        Cmd::Fetch {
            network,
            dir,
            quiet,
        } => {
            let kinds: Vec<Network> = if network == "all" {
                Network::ALL.to_vec()
            } else {
                vec![network.parse()?]
            };
            let opts = weights::FetchOptions {
                progress: !quiet,
                ..Default::default()
            };
            for kind in kinds {
                let path = weights::fetch(kind, &dir, &opts)?;
                check(kind, &path)?;
            }
        }
        Cmd::Convert {
            input,
            output,
            prefix,
        } => {
            let bytes =
                std::fs::read(&input).with_context(|| format!("reading {}", input.display()))?;
            let tensors: HashMap<_, _> =
                weights::convert_legacy_pth(&bytes, &input.display().to_string())?
                    .into_iter()
                    .filter(|(name, _)| prefix.as_ref().is_none_or(|p| name.starts_with(p)))
                    .collect();
            weights::save_safetensors(&tensors, &output)?;
            println!("wrote {} tensors to {}", tensors.len(), output.display());
        }
        Cmd::Check { network, path } => check(network.parse()?, &path)?,
    }
    Ok(())
}

/// Loads the weights into their network and runs one forward pass on a blank image.
fn check(network: Network, path: &std::path::Path) -> Result<()> {
    let start;
    let what = match network {
        Network::Backbone(kind) => {
            let net = backbone::load(kind, path)?;
            let pre = net.preprocess();
            let x = candle_core::Tensor::zeros(
                (1, 3, pre.height as usize, pre.width as usize),
                candle_core::DType::F32,
                &candle_core::Device::Cpu,
            )?;
            start = std::time::Instant::now();
            let f = net.forward(&x)?;
            format!(
                "pooled {:?}, feature map {:?}",
                f.pooled.dims(),
                f.map.dims()
            )
        }
        Network::XFeat => {
            let xfeat = Extractor::load(path, DetectOptions::default())?;
            let x = candle_core::Tensor::zeros(
                (1, 3, 480, 640),
                candle_core::DType::F32,
                &candle_core::Device::Cpu,
            )?;
            start = std::time::Instant::now();
            let out = xfeat.net().forward(&x)?;
            format!(
                "descriptors {:?}, keypoint logits {:?}, heatmap {:?} at 640x480",
                out.feats.dims(),
                out.keypoint_logits.dims(),
                out.heatmap.dims()
            )
        }
    };
    println!(
        "{network}: {} works: {what}, forward {:.0} ms, sha256 {}",
        path.display(),
        start.elapsed().as_secs_f64() * 1e3,
        weights::sha256_file(path)?
    );
    Ok(())
}
