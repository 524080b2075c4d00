//! Pretrained CNN backbones: an image batch in, a pooled vector and the last feature map out.
//!
//! Each network is a plain struct with `new(vb)` and `forward`, named like its checkpoint; the
//! [`Backbone`] trait is the one interface the rest of the crate sees.

pub mod efficientnet_lite;
pub mod mobilenet_v2;
pub mod resnet;

use std::fmt;
use std::path::Path;
use std::str::FromStr;

use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};

pub use efficientnet_lite::EfficientNetLite0;
pub use mobilenet_v2::MobileNetV2;
pub use resnet::ResNet50;

use crate::image::{Preprocess, ResizePolicy};
use crate::kernels::units;

/// What a backbone produces for a batch of N images.
#[derive(Debug, Clone)]
pub struct Features {
    /// Globally average-pooled features, (N, D).
    pub pooled: Tensor,
    /// The last feature map, (N, D, h, w): 7x7 at 224x224 input.
    pub map: Tensor,
}

/// Why a backbone could not be built or run.
#[derive(Debug, thiserror::Error)]
pub enum BackboneError {
    /// The name is not one of the known backbones.
    #[error("unknown backbone '{0}': expected one of resnet50, efficientnet-lite0, mobilenetv2")]
    UnknownName(String),
    /// The weights file is missing or unreadable.
    #[error("cannot read backbone weights {path}: {source}")]
    Weights {
        /// The weights path.
        path: String,
        /// What went wrong (missing tensor, wrong shape, I/O).
        source: candle_core::Error,
    },
    /// The forward pass failed (a bad input shape, for instance).
    #[error("backbone forward pass failed: {0}")]
    Forward(#[from] candle_core::Error),
}

/// The backbones this crate implements.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum BackboneKind {
    /// ResNet50, 2048-d: the paper's backbone.
    #[serde(rename = "resnet50")]
    ResNet50,
    /// EfficientNet-Lite0, 1280-d.
    #[serde(rename = "efficientnet-lite0")]
    EfficientNetLite0,
    /// MobileNetV2 1.0 trunk, 1280-d.
    #[serde(rename = "mobilenetv2")]
    MobileNetV2,
}

impl BackboneKind {
    /// Every kind, in a fixed order.
    pub const ALL: [BackboneKind; 3] = [
        BackboneKind::ResNet50,
        BackboneKind::EfficientNetLite0,
        BackboneKind::MobileNetV2,
    ];

    /// The name used on command lines and in map manifests.
    pub fn name(self) -> &'static str {
        match self {
            BackboneKind::ResNet50 => "resnet50",
            BackboneKind::EfficientNetLite0 => "efficientnet-lite0",
            BackboneKind::MobileNetV2 => "mobilenetv2",
        }
    }

    /// Pooled feature dimension.
    pub fn feature_dim(self) -> usize {
        match self {
            BackboneKind::ResNet50 => ResNet50::DIM,
            BackboneKind::EfficientNetLite0 => EfficientNetLite0::DIM,
            BackboneKind::MobileNetV2 => MobileNetV2::DIM,
        }
    }

    /// The preprocessing the network was trained with, at the paper's 224x224 input.
    pub fn preprocess(self) -> Preprocess {
        match self {
            BackboneKind::ResNet50 | BackboneKind::MobileNetV2 => Preprocess::imagenet(224),
            // The TF-trained Lite models expect (x * 255 - 127) / 128.
            BackboneKind::EfficientNetLite0 => Preprocess {
                width: 224,
                height: 224,
                resize: ResizePolicy::Stretch,
                mean: [127.0 / 255.0; 3],
                std: [128.0 / 255.0; 3],
            },
        }
    }
}

impl fmt::Display for BackboneKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for BackboneKind {
    type Err = BackboneError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s.to_ascii_lowercase().replace('_', "-").as_str() {
            "resnet50" | "resnet-50" => Ok(BackboneKind::ResNet50),
            "efficientnet-lite0" | "efficientnetlite0" => Ok(BackboneKind::EfficientNetLite0),
            "mobilenetv2" | "mobilenet-v2" => Ok(BackboneKind::MobileNetV2),
            _ => Err(BackboneError::UnknownName(s.to_string())),
        }
    }
}

/// A feature extractor: preprocessed images in, [`Features`] out.
pub trait Backbone: Send + Sync {
    /// Which network this is.
    fn kind(&self) -> BackboneKind;

    /// How images must be prepared for it (input size, resize policy, statistics).
    fn preprocess(&self) -> Preprocess {
        self.kind().preprocess()
    }

    /// Pooled feature dimension D.
    fn feature_dim(&self) -> usize {
        self.kind().feature_dim()
    }

    /// One batched forward pass over an (N, 3, H, W) f32 tensor.
    fn forward(&self, images: &Tensor) -> Result<Features, BackboneError>;
}

impl Backbone for ResNet50 {
    fn kind(&self) -> BackboneKind {
        BackboneKind::ResNet50
    }
    fn forward(&self, images: &Tensor) -> Result<Features, BackboneError> {
        units::on_pool(|| Ok(ResNet50::forward(self, images)?))
    }
}

impl Backbone for EfficientNetLite0 {
    fn kind(&self) -> BackboneKind {
        BackboneKind::EfficientNetLite0
    }
    fn forward(&self, images: &Tensor) -> Result<Features, BackboneError> {
        units::on_pool(|| Ok(EfficientNetLite0::forward(self, images)?))
    }
}

impl Backbone for MobileNetV2 {
    fn kind(&self) -> BackboneKind {
        BackboneKind::MobileNetV2
    }
    fn forward(&self, images: &Tensor) -> Result<Features, BackboneError> {
        units::on_pool(|| Ok(MobileNetV2::forward(self, images)?))
    }
}

/// Memory-maps a safetensors file as f32 weights on the CPU.
pub fn var_builder(path: &Path) -> Result<VarBuilder<'static>, BackboneError> {
    let weights_err = |source| BackboneError::Weights {
        path: path.display().to_string(),
        source,
    };
    if !path.is_file() {
        return Err(weights_err(candle_core::Error::Msg(
            "no such file (run `posegnn-weights fetch` to obtain it)".into(),
        )));
    }
    // Read into memory rather than mmap: no `unsafe`, and the weights are copied into the
    // model's own tensors either way.
    let bytes = std::fs::read(path).map_err(|e| weights_err(e.into()))?;
    VarBuilder::from_buffered_safetensors(bytes, DType::F32, &Device::Cpu).map_err(weights_err)
}

/// Loads the named backbone from a safetensors file (any float dtype; run in f32 on the CPU).
pub fn load(kind: BackboneKind, path: &Path) -> Result<Box<dyn Backbone>, BackboneError> {
    tracing::debug!(%kind, path = %path.display(), "loading backbone");
    let vb = var_builder(path)?;
    let weights_err = |source| BackboneError::Weights {
        path: path.display().to_string(),
        source,
    };
    Ok(match kind {
        BackboneKind::ResNet50 => Box::new(ResNet50::new(vb).map_err(weights_err)?),
        BackboneKind::EfficientNetLite0 => {
            Box::new(EfficientNetLite0::new(vb).map_err(weights_err)?)
        }
        BackboneKind::MobileNetV2 => Box::new(MobileNetV2::new(vb).map_err(weights_err)?),
    })
}
