//! Local features: XFeat keypoints and descriptors of an image, and matching them between
//! images. The geometric stage matches a query's keypoints to those of nearby map images whose
//! 3-D points are known.
//!
//! - [`xfeat`]: the network, as a plain struct named like the original checkpoint;
//! - [`keypoints`]: heatmap, non-maximum suppression, scores, top-k and descriptor sampling;
//! - [`matching`]: mutual nearest neighbours by cosine similarity.
//!
//! [`Extractor`] is the one entry point from images to [`LocalFeatures`].

pub mod draw;
pub mod keypoints;
pub mod matching;
pub mod xfeat;

use std::path::Path;

use candle_core::{DType, Device, Tensor};
use image::RgbImage;

pub use keypoints::DetectOptions;
pub use matching::int8::{Int8Rows, mutual_nearest_i8};
pub use matching::{Match, mutual_nearest};
pub use xfeat::{XFeat, XFeatOutput};

use crate::kernels::{resize, units};
use keypoints::Map2;

/// Why local features could not be extracted.
#[derive(Debug, thiserror::Error)]
pub enum LocalError {
    /// An image is too small for the network (both sides must be at least 32 pixels).
    #[error(
        "image of {width}x{height} is too small for XFeat: both sides must be at least {min} px"
    )]
    TooSmall {
        /// Width.
        width: u32,
        /// Height.
        height: u32,
        /// The smallest side accepted.
        min: u32,
    },
    /// The images of one batch differ in size.
    #[error("one batch needs images of one size: {first} and {other}")]
    MixedSizes {
        /// The first image's size.
        first: String,
        /// Another's.
        other: String,
    },
    /// The weights file is missing or does not hold the network.
    #[error("cannot read XFeat weights {path}: {source}")]
    Weights {
        /// The file.
        path: String,
        /// Why.
        source: candle_core::Error,
    },
    /// The network or the sampling failed.
    #[error("xfeat: {0}")]
    Model(#[from] candle_core::Error),
}

/// One image's keypoints: pixel coordinates in the image as given (not the resized one),
/// scores, and one unit descriptor per keypoint, best score first.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct LocalFeatures {
    /// (x, y) in pixels of the image as given.
    pub keypoints: Vec<[f32; 2]>,
    /// Heatmap value times reliability, in (0, 1].
    pub scores: Vec<f32>,
    /// `keypoints.len()` x [`XFeat::DIM`] values, row-major, each row of unit length.
    pub descriptors: Vec<f32>,
    /// The image's size (width, height), as given.
    pub image_size: (u32, u32),
}

impl LocalFeatures {
    /// Number of keypoints.
    pub fn len(&self) -> usize {
        self.keypoints.len()
    }

    /// True when no keypoint was found.
    pub fn is_empty(&self) -> bool {
        self.keypoints.is_empty()
    }

    /// The descriptor of keypoint `i`.
    pub fn descriptor(&self, i: usize) -> &[f32] {
        &self.descriptors[i * XFeat::DIM..(i + 1) * XFeat::DIM]
    }
}

/// Where one extraction's time went.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct ExtractTimings {
    /// The network (with the input's conversion and resize).
    pub network: std::time::Duration,
    /// Heatmap, suppression, top-k and descriptor sampling of every image.
    pub detection: std::time::Duration,
}

/// XFeat and its detection settings: images in, [`LocalFeatures`] out.
#[derive(Debug, Clone)]
pub struct Extractor {
    net: XFeat,
    /// Detection settings.
    pub options: DetectOptions,
}

impl Extractor {
    /// The network from a safetensors file (the original names; `posegnn-weights fetch xfeat`).
    pub fn load(path: &Path, options: DetectOptions) -> Result<Self, LocalError> {
        let weights_err = |source| LocalError::Weights {
            path: path.display().to_string(),
            source,
        };
        if !path.is_file() {
            return Err(weights_err(candle_core::Error::Msg(
                "no such file (run `posegnn-weights fetch xfeat` to obtain it)".into(),
            )));
        }
        let bytes = std::fs::read(path).map_err(|e| weights_err(e.into()))?;
        let vb = candle_nn::VarBuilder::from_buffered_safetensors(bytes, DType::F32, &Device::Cpu)
            .map_err(weights_err)?;
        Ok(Self {
            net: XFeat::new(vb).map_err(weights_err)?,
            options,
        })
    }

    /// The network alone.
    pub fn net(&self) -> &XFeat {
        &self.net
    }

    /// Keypoints and descriptors of images of one size.
    pub fn extract(&self, images: &[RgbImage]) -> Result<Vec<LocalFeatures>, LocalError> {
        Ok(self.extract_timed(images)?.0)
    }

    /// [`Extractor::extract`], with the time of the network and of the detection after it.
    pub fn extract_timed(
        &self,
        images: &[RgbImage],
    ) -> Result<(Vec<LocalFeatures>, ExtractTimings), LocalError> {
        let start = std::time::Instant::now();
        let Some(first) = images.first() else {
            return Ok((Vec::new(), ExtractTimings::default()));
        };
        let (width, height) = first.dimensions();
        if let Some(other) = images.iter().find(|i| i.dimensions() != (width, height)) {
            return Err(LocalError::MixedSizes {
                first: format!("{width}x{height}"),
                other: format!("{}x{}", other.width(), other.height()),
            });
        }
        let (w, h) = (width as usize, height as usize);
        // The network's first step is the channels' mean: taken here from the bytes, in the
        // order and float arithmetic that step uses, so the network reads one plane instead
        // of three (the same values; the RGB copy alone cost a millisecond).
        let mut data = vec![0f32; images.len() * w * h];
        units::for_chunks_mut(
            &mut data,
            w,
            || (),
            |_, row, dst| {
                let (image, y) = (row / h, row % h);
                let src = &images[image].as_raw()[y * 3 * w..(y + 1) * 3 * w];
                for (d, px) in dst.iter_mut().zip(src.chunks_exact(3)) {
                    let [r, g, b] = [px[0], px[1], px[2]].map(|v| v as f32 / 255.0);
                    *d = (r + g + b) / 3.0;
                }
            },
        );
        let x = Tensor::from_vec(data, (images.len(), 1, h, w), &Device::Cpu)?;
        self.extract_tensor_timed(&x, start)
    }

    /// Keypoints and descriptors of an (N, C, H, W) f32 batch in [0, 1] (C = 3 or 1) of any
    /// size of at least 32 x 32: sides that are not multiples of 32 are resized (bilinear) to
    /// the multiples below, as the original does, and the keypoints scaled back.
    pub fn extract_tensor(&self, x: &Tensor) -> Result<Vec<LocalFeatures>, LocalError> {
        Ok(self.extract_tensor_timed(x, std::time::Instant::now())?.0)
    }

    /// `start`: when the caller began preparing `x`, which the network's time includes.
    fn extract_tensor_timed(
        &self,
        x: &Tensor,
        start: std::time::Instant,
    ) -> Result<(Vec<LocalFeatures>, ExtractTimings), LocalError> {
        let (n, _, h, w) = x.dims4()?;
        let align = XFeat::ALIGN;
        if h < align || w < align {
            return Err(LocalError::TooSmall {
                width: w as u32,
                height: h as u32,
                min: align as u32,
            });
        }
        let (h32, w32) = (h / align * align, w / align * align);
        let x = if (h32, w32) == (h, w) {
            x.clone()
        } else {
            resize::bilinear(x, h32, w32)?
        };
        let out = self.net.forward(&x)?;
        let network = start.elapsed();
        let scale = (w as f32 / w32 as f32, h as f32 / h32 as f32);
        let features = (0..n)
            .map(|i| {
                let mut f = detect(&out, i, (w32, h32), self.options, scale)?;
                f.image_size = (w as u32, h as u32);
                Ok(f)
            })
            .collect::<Result<_, LocalError>>()?;
        let timings = ExtractTimings {
            network,
            detection: start.elapsed().saturating_sub(network),
        };
        Ok((features, timings))
    }
}

/// Image `i`'s values of a contiguous (N, C, H, W) f32 tensor on the CPU, borrowed.
fn image_values<'a>(
    storage: &'a candle_core::Storage,
    layout: &candle_core::Layout,
    i: usize,
) -> Result<&'a [f32], LocalError> {
    let (candle_core::Storage::Cpu(candle_core::CpuStorage::F32(v)), Some((start, end))) =
        (storage, layout.contiguous_offsets())
    else {
        return Err(candle_core::Error::Msg("xfeat: outputs must be contiguous f32".into()).into());
    };
    let n = layout.dims().first().copied().unwrap_or(0);
    let per = (end - start).checked_div(n).unwrap_or(0);
    if i >= n {
        return Err(candle_core::Error::Msg(format!("xfeat: image {i} of {n}")).into());
    }
    Ok(&v[start + i * per..start + (i + 1) * per])
}

/// Candidates scored per unit of work (thousands per image, each two samples).
const SCORE_RUN: usize = 512;

/// Image `i` of the network's output: keypoints (scaled by `scale` into the given image's
/// pixels) and descriptors, for an input of `size` (width, height) pixels.
pub fn detect(
    out: &XFeatOutput,
    i: usize,
    (w, h): (usize, usize),
    options: DetectOptions,
    scale: (f32, f32),
) -> Result<LocalFeatures, LocalError> {
    let (_, dim, h8, w8) = out.feats.dims4()?;
    // Image i's values read where the network left them: copying the three maps out took a
    // fifth of a millisecond per image. (`contiguous` clones the handle of a contiguous map,
    // which the kernels leave.)
    let maps = [&out.keypoint_logits, &out.heatmap, &out.feats].map(|t| t.contiguous());
    let [logits, reliability, feats] = maps;
    let (logits, reliability, feats) = (logits?, reliability?, feats?);
    let (logits, reliability, feats) = (
        logits.storage_and_layout(),
        reliability.storage_and_layout(),
        feats.storage_and_layout(),
    );
    let logits = image_values(&logits.0, logits.1, i)?;
    let reliability = image_values(&reliability.0, reliability.1, i)?;
    let feats = image_values(&feats.0, feats.1, i)?;
    let heat = keypoints::keypoint_heatmap(logits, h8, w8);
    let heat = Map2 {
        data: &heat,
        h: 8 * h8,
        w: 8 * w8,
    };
    let reliability = Map2 {
        data: reliability,
        h: h8,
        w: w8,
    };
    let candidates =
        keypoints::non_maximum_suppression(heat, options.threshold, options.nms_window);
    let mut scores = vec![0f32; candidates.len()];
    units::for_chunks_mut(
        &mut scores,
        SCORE_RUN,
        || (),
        |_, run, out| {
            for (s, &p) in out.iter_mut().zip(&candidates[run * SCORE_RUN..]) {
                // The original marks its padding rows, (0, 0), with -1; a real keypoint there
                // goes too.
                *s = if p == [0, 0] {
                    -1.0
                } else {
                    keypoints::sample_nearest(heat, p, w, h)
                        * keypoints::sample_bilinear(reliability, p, w, h)
                };
            }
        },
    );
    let kept = keypoints::top_k(&scores, options.top_k);
    // The dense map channel-last, each pixel's descriptor normalised, then sampled and
    // normalised again.
    let plane = h8 * w8;
    let mut hwc = vec![0f32; plane * dim];
    units::for_chunks_mut(
        &mut hwc,
        w8 * dim,
        || (),
        |_, y, row| {
            for (x, px) in row.chunks_exact_mut(dim).enumerate() {
                for (c, v) in px.iter_mut().enumerate() {
                    *v = feats[c * plane + y * w8 + x];
                }
                keypoints::normalize(px);
            }
        },
    );
    let mut descriptors = vec![0f32; kept.len() * dim];
    units::for_chunks_mut(
        &mut descriptors,
        dim,
        || vec![0f32; dim],
        |row, k, d| {
            keypoints::sample_bicubic(&hwc, (h8, w8), candidates[kept[k]], (w, h), d, row);
            keypoints::normalize(d);
        },
    );
    Ok(LocalFeatures {
        keypoints: kept
            .iter()
            .map(|&c| {
                let p = candidates[c];
                [p[0] as f32 * scale.0, p[1] as f32 * scale.1]
            })
            .collect(),
        scores: kept.iter().map(|&c| scores[c]).collect(),
        descriptors,
        image_size: (w as u32, h as u32),
    })
}
