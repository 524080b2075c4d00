//! Runs a backbone on the `input` tensor of a safetensors file and writes `pooled` and
//! `feature_map` next to it: the hook for comparing against other frameworks.
//!
//! `cargo run --release --example dump_features -- BACKBONE WEIGHTS IN.safetensors OUT.safetensors`

use std::collections::HashMap;

use anyhow::{Context, Result, bail};
use candle_core::Device;
use posegnn::backbone::{self, BackboneKind};

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let [kind, weights, input, output] = args.as_slice() else {
        bail!("usage: dump_features BACKBONE WEIGHTS IN.safetensors OUT.safetensors");
    };
    let kind: BackboneKind = kind.parse()?;
    let net = backbone::load(kind, weights.as_ref())?;
    let tensors = candle_core::safetensors::load(input, &Device::Cpu)?;
    let x = tensors.get("input").context("no `input` tensor")?;
    let f = net.forward(x)?;
    let out = HashMap::from([
        ("pooled".to_string(), f.pooled),
        ("feature_map".to_string(), f.map),
    ]);
    candle_core::safetensors::save(&out, output)?;
    Ok(())
}
