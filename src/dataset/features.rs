//! Backbone features of a dataset's frames, extracted in batches and cached on disk.
//!
//! One safetensors file per (dataset, backbone, weights hash) holds one tensor per frame, keyed
//! by frame id; a second run loads it instead of running the backbone again, and frames added
//! later are extracted and appended.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};
use indicatif::ProgressBar;
use sha2::{Digest, Sha256};

use super::Frame;
use crate::backbone::{Backbone, BackboneError};
use crate::image::{DecodeLimits, ImageError};

/// Environment variable naming the feature-cache directory (default `models/cache`).
pub const CACHE_DIR_ENV: &str = "POSEGNN_CACHE_DIR";

/// Why features could not be produced.
#[derive(Debug, thiserror::Error)]
pub enum FeatureError {
    /// A frame's image could not be read or decoded.
    #[error("{path}: {source}")]
    Image {
        /// The image file.
        path: PathBuf,
        /// Why.
        source: ImageError,
    },
    /// A file could not be read.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// The backbone failed.
    #[error(transparent)]
    Backbone(#[from] BackboneError),
    /// XFeat failed.
    #[error(transparent)]
    Local(#[from] crate::local::LocalError),
    /// The cache file is unreadable or inconsistent.
    #[error("feature cache {path}: {source}")]
    Cache {
        /// The cache file.
        path: PathBuf,
        /// Why.
        source: candle_core::Error,
    },
}

/// Where extracted features are cached, and under which key.
#[derive(Debug, Clone)]
pub struct FeatureCache {
    /// The cache file.
    pub path: PathBuf,
}

impl FeatureCache {
    /// The cache file for `dataset_dir` with this backbone and weights hash, in `cache_dir`.
    pub fn new(cache_dir: &Path, dataset_dir: &Path, backbone: &str, weights_sha256: &str) -> Self {
        let canonical = dataset_dir
            .canonicalize()
            .unwrap_or_else(|_| dataset_dir.to_path_buf());
        // 16 hex digits of the path's hash tell datasets with the same folder name apart.
        let key = format!(
            "{:x}",
            Sha256::digest(canonical.to_string_lossy().as_bytes())
        );
        // bf16 features differ from f32 ones by more than rounding: never served for each other.
        let precision = match crate::kernels::dispatch::kernels() {
            crate::kernels::dispatch::Kernels::Bf16 => "-bf16",
            _ => "",
        };
        let name = format!(
            "{}-{}-{backbone}-{}{precision}.safetensors",
            canonical
                .file_name()
                .and_then(|n| n.to_str())
                .unwrap_or("dataset"),
            &key[..16],
            &weights_sha256[..weights_sha256.len().min(16)]
        );
        Self {
            path: cache_dir.join(name),
        }
    }

    /// `$POSEGNN_CACHE_DIR`, else `models/cache`.
    pub fn default_dir() -> PathBuf {
        std::env::var_os(CACHE_DIR_ENV)
            .map(PathBuf::from)
            .unwrap_or_else(|| PathBuf::from("models/cache"))
    }

    fn load(&self) -> Result<HashMap<String, Tensor>, FeatureError> {
        if !self.path.is_file() {
            return Ok(HashMap::new());
        }
        candle_core::safetensors::load(&self.path, &Device::Cpu).map_err(|source| {
            FeatureError::Cache {
                path: self.path.clone(),
                source,
            }
        })
    }

    fn store(&self, tensors: &HashMap<String, Tensor>) -> Result<(), FeatureError> {
        let io = |source| FeatureError::Io {
            path: self.path.clone(),
            source,
        };
        if let Some(dir) = self.path.parent() {
            std::fs::create_dir_all(dir).map_err(io)?;
        }
        let tmp = self.path.with_extension("partial");
        candle_core::safetensors::save(tensors, &tmp).map_err(|source| FeatureError::Cache {
            path: tmp.clone(),
            source,
        })?;
        std::fs::rename(&tmp, &self.path).map_err(|source| FeatureError::Io {
            path: self.path.clone(),
            source,
        })
    }
}

/// Which of the backbone's outputs to extract.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Output {
    /// The pooled vector, D values per frame (node-pose's nodes).
    Pooled,
    /// The last feature map's cells channels-last, h*w x D values per frame (graph-pose's
    /// nodes); 49 cells at 224x224.
    Cells,
}

impl FeatureCache {
    /// The cache of the feature maps' cells beside this pooled-feature cache.
    pub fn cells(&self) -> Self {
        Self {
            path: self.path.with_extension("cells.safetensors"),
        }
    }
}

/// Pooled features of `frames`, (M x D) row-major in frame order, from the cache where present.
pub fn extract(
    backbone: &dyn Backbone,
    frames: &[Frame],
    cache: Option<&FeatureCache>,
    batch_size: usize,
    progress: bool,
) -> Result<Vec<f32>, FeatureError> {
    extract_output(
        backbone,
        frames,
        cache,
        batch_size,
        progress,
        Output::Pooled,
    )
}

/// Feature-map cells of `frames`, (M x cells x D) row-major in frame order, and the number of
/// cells per frame; cached in [`FeatureCache::cells`] of `cache`.
pub fn extract_cells(
    backbone: &dyn Backbone,
    frames: &[Frame],
    cache: Option<&FeatureCache>,
    batch_size: usize,
    progress: bool,
) -> Result<(Vec<f32>, usize), FeatureError> {
    let cells = cache.map(FeatureCache::cells);
    let out = extract_output(
        backbone,
        frames,
        cells.as_ref(),
        batch_size,
        progress,
        Output::Cells,
    )?;
    let per_frame = out.len() / (frames.len() * backbone.feature_dim()).max(1);
    Ok((out, per_frame))
}

fn extract_output(
    backbone: &dyn Backbone,
    frames: &[Frame],
    cache: Option<&FeatureCache>,
    batch_size: usize,
    progress: bool,
    output: Output,
) -> Result<Vec<f32>, FeatureError> {
    let dim = backbone.feature_dim();
    let mut cached = match cache {
        Some(c) => c.load()?,
        None => HashMap::new(),
    };
    let fits = |t: &Tensor| match output {
        Output::Pooled => t.dims() == [dim],
        Output::Cells => t.dims().len() == 2 && t.dims()[1] == dim,
    };
    let missing: Vec<&Frame> = frames
        .iter()
        .filter(|f| cached.get(&f.id).is_none_or(|t| !fits(t)))
        .collect();
    if !missing.is_empty() {
        let bar = if progress {
            crate::progress::bar(
                missing.len() as u64,
                format!("extracting {} features", backbone.kind()),
            )
        } else {
            ProgressBar::hidden()
        };
        let pre = backbone.preprocess();
        for chunk in missing.chunks(batch_size.max(1)) {
            let images = chunk
                .iter()
                .map(|f| {
                    let bytes = std::fs::read(&f.image).map_err(|source| FeatureError::Io {
                        path: f.image.clone(),
                        source,
                    })?;
                    crate::image::decode(&bytes, DecodeLimits::default()).map_err(|source| {
                        FeatureError::Image {
                            path: f.image.clone(),
                            source,
                        }
                    })
                })
                .collect::<Result<Vec<_>, _>>()?;
            let batch = pre.batch(&images).map_err(|source| FeatureError::Image {
                path: chunk[0].image.clone(),
                source,
            })?;
            let features = backbone.forward(&batch)?;
            for (i, f) in chunk.iter().enumerate() {
                let row = match output {
                    Output::Pooled => features.pooled.get(i),
                    Output::Cells => features
                        .map
                        .get(i)
                        .and_then(|m| crate::model::graph_pose::cells(&m)),
                }
                .map_err(BackboneError::from)?;
                cached.insert(f.id.clone(), row);
            }
            bar.inc(chunk.len() as u64);
        }
        bar.finish_and_clear();
        if let Some(c) = cache {
            c.store(&cached)?;
        }
    }
    let mut out = Vec::with_capacity(frames.len() * dim);
    for f in frames {
        let row = cached[&f.id]
            .flatten_all()
            .and_then(|t| t.to_vec1::<f32>())
            .map_err(BackboneError::from)?;
        out.extend_from_slice(&row);
    }
    Ok(out)
}

/// XFeat keypoints and descriptors of `frames`, in frame order; frames of one size are run
/// `batch_size` at a time. Not cached: 4096 keypoints of a frame take ~1 MB.
pub fn extract_local(
    extractor: &crate::local::Extractor,
    frames: &[Frame],
    batch_size: usize,
    progress: bool,
) -> Result<Vec<crate::local::LocalFeatures>, FeatureError> {
    let bar = if progress {
        crate::progress::bar(frames.len() as u64, "extracting XFeat keypoints")
    } else {
        ProgressBar::hidden()
    };
    let mut out = Vec::with_capacity(frames.len());
    for chunk in frames.chunks(batch_size.max(1)) {
        let images = chunk
            .iter()
            .map(|f| {
                let bytes = std::fs::read(&f.image).map_err(|source| FeatureError::Io {
                    path: f.image.clone(),
                    source,
                })?;
                crate::image::decode(&bytes, DecodeLimits::default()).map_err(|source| {
                    FeatureError::Image {
                        path: f.image.clone(),
                        source,
                    }
                })
            })
            .collect::<Result<Vec<_>, _>>()?;
        // A batch runs images of one size; a mixed chunk goes one image at a time.
        let same = images
            .windows(2)
            .all(|w| w[0].dimensions() == w[1].dimensions());
        if same {
            out.extend(extractor.extract(&images)?);
        } else {
            for img in &images {
                out.extend(extractor.extract(std::slice::from_ref(img))?);
            }
        }
        bar.inc(chunk.len() as u64);
    }
    bar.finish_and_clear();
    Ok(out)
}
