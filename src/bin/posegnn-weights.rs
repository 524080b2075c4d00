//! `posegnn-weights`: obtain backbone weights, or convert a legacy PyTorch checkpoint.

use std::collections::HashMap;
use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};
use posegnn::backbone::{self, BackboneKind, weights};

#[derive(Parser)]
#[command(version, about = "Obtain and convert posegnn backbone weights")]
struct Cli {
    #[command(subcommand)]
    command: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Download (and convert) a backbone's ImageNet weights into the weights directory.
    Fetch {
        /// resnet50, efficientnet-lite0 or mobilenetv2 (or `all`).
        backbone: String,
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
    /// Load a weights file into a backbone and report its tensors and output dimension.
    Check {
        /// The backbone the file is for.
        backbone: String,
        /// The .safetensors file.
        path: PathBuf,
    },
}

fn main() -> Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::from_default_env())
        .with_writer(std::io::stderr)
        .init();
    match Cli::parse().command {
        Cmd::Fetch {
            backbone,
            dir,
            quiet,
        } => {
            let kinds: Vec<BackboneKind> = if backbone == "all" {
                BackboneKind::ALL.to_vec()
            } else {
                vec![backbone.parse()?]
            };
            let opts = weights::FetchOptions {
                progress: !quiet,
                ..Default::default()
            };
            for kind in kinds {
                let path = weights::fetch(kind, &dir, &opts)?;
                println!("{kind}: {}", path.display());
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
        Cmd::Check { backbone, path } => {
            let kind: BackboneKind = backbone.parse()?;
            let net = backbone::load(kind, &path)?;
            let pre = net.preprocess();
            let x = candle_core::Tensor::zeros(
                (1, 3, pre.height as usize, pre.width as usize),
                candle_core::DType::F32,
                &candle_core::Device::Cpu,
            )?;
            let f = net.forward(&x)?;
            println!(
                "{kind}: loaded {}, pooled {:?}, map {:?}, sha256 {}",
                path.display(),
                f.pooled.dims(),
                f.map.dims(),
                weights::sha256_file(&path)?
            );
        }
    }
    Ok(())
}
