//! Image decoding with limits, the resize policy, normalisation and the batch tensor.
//!
//! Everything a request or a dataset file can put in front of the backbone passes through here,
//! so every malformed input ends as an [`ImageError`], never a panic, and nothing is allocated for
//! an image before its header has shown it is within [`DecodeLimits`].

use std::io::Cursor;

use ::image::{ImageFormat, ImageReader, RgbImage};
use candle_core::{Device, Tensor};
use fast_image_resize as fr;
use serde::{Deserialize, Serialize};

/// Why an image could not be turned into a backbone input.
#[derive(Debug, thiserror::Error)]
pub enum ImageError {
    /// Zero bytes were given.
    #[error("the image is empty (0 bytes)")]
    Empty,
    /// The bytes are neither JPEG nor PNG.
    #[error("unsupported image format: only JPEG and PNG are accepted")]
    UnsupportedFormat,
    /// The header or the pixel data could not be decoded (corrupt or truncated).
    #[error("cannot decode the {format} image: {reason}")]
    Decode {
        /// JPEG or PNG.
        format: &'static str,
        /// The decoder's message.
        reason: String,
    },
    /// The image declares more pixels than allowed (a decompression bomb, or simply too big).
    #[error("image of {width}x{height} has {pixels} pixels, over the limit of {max_pixels}")]
    TooLarge {
        /// Declared width.
        width: u32,
        /// Declared height.
        height: u32,
        /// width * height.
        pixels: u64,
        /// The configured limit.
        max_pixels: u64,
    },
    /// Width or height is zero.
    #[error("image has a zero dimension ({width}x{height})")]
    ZeroSize {
        /// Width.
        width: u32,
        /// Height.
        height: u32,
    },
    /// Raw RGB8 data whose length does not match width * height * 3.
    #[error("raw RGB8 image of {width}x{height} needs {expected} bytes, got {actual}")]
    BadRawLength {
        /// Width.
        width: u32,
        /// Height.
        height: u32,
        /// width * height * 3.
        expected: u64,
        /// Bytes received.
        actual: usize,
    },
    /// The resizer failed (should not happen for valid sizes).
    #[error("resize failed: {0}")]
    Resize(String),
    /// Building the tensor failed.
    #[error("tensor construction failed: {0}")]
    Tensor(#[from] candle_core::Error),
}

/// Limits applied before any pixel buffer is allocated.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DecodeLimits {
    /// Largest accepted width * height.
    pub max_pixels: u64,
}

impl Default for DecodeLimits {
    /// 40 megapixels: far above any camera a robot streams, far below what exhausts memory.
    fn default() -> Self {
        Self {
            max_pixels: 40_000_000,
        }
    }
}

impl DecodeLimits {
    fn check(&self, width: u32, height: u32) -> Result<(), ImageError> {
        if width == 0 || height == 0 {
            return Err(ImageError::ZeroSize { width, height });
        }
        let pixels = u64::from(width) * u64::from(height);
        if pixels > self.max_pixels {
            return Err(ImageError::TooLarge {
                width,
                height,
                pixels,
                max_pixels: self.max_pixels,
            });
        }
        Ok(())
    }
}

/// Decodes JPEG or PNG bytes (8-bit or 16-bit grey, grey+alpha, RGB, RGBA) into RGB8.
///
/// The format is taken from the magic bytes, not from a file name. Alpha is dropped.
pub fn decode(bytes: &[u8], limits: DecodeLimits) -> Result<RgbImage, ImageError> {
    if bytes.is_empty() {
        return Err(ImageError::Empty);
    }
    let format = match ::image::guess_format(bytes) {
        Ok(ImageFormat::Jpeg) => ImageFormat::Jpeg,
        Ok(ImageFormat::Png) => ImageFormat::Png,
        _ => return Err(ImageError::UnsupportedFormat),
    };
    let format_name = if format == ImageFormat::Jpeg {
        "JPEG"
    } else {
        "PNG"
    };
    let decode_err = |e: ::image::ImageError| ImageError::Decode {
        format: format_name,
        reason: e.to_string(),
    };
    // The JPEG decoder fills a truncated scan with grey and reports success; a half-sent frame
    // must be an error, not a guess. The end-of-image marker must follow the last scan (inside
    // entropy-coded data 0xFF is always stuffed, so neither marker can appear by accident).
    if format == ImageFormat::Jpeg {
        let last = |marker: u8| bytes.windows(2).rposition(|w| w == [0xFF, marker]);
        if last(0xD9) < last(0xDA) || last(0xD9).is_none() {
            return Err(ImageError::Decode {
                format: format_name,
                reason: "truncated: no end-of-image marker after the last scan".into(),
            });
        }
    }
    // The header alone gives the dimensions: refuse a bomb before its buffer exists.
    let (width, height) = ImageReader::with_format(Cursor::new(bytes), format)
        .into_dimensions()
        .map_err(decode_err)?;
    limits.check(width, height)?;
    let mut reader = ImageReader::with_format(Cursor::new(bytes), format);
    // Defence in depth: the decoder itself also refuses to allocate past the pixel budget
    // (16-bit RGBA is the widest layout: 8 bytes per pixel).
    let mut decoder_limits = ::image::Limits::default();
    decoder_limits.max_image_width = Some(width);
    decoder_limits.max_image_height = Some(height);
    decoder_limits.max_alloc = Some(limits.max_pixels.saturating_mul(8).saturating_add(1 << 20));
    reader.limits(decoder_limits);
    let img = reader.decode().map_err(decode_err)?;
    Ok(img.into_rgb8())
}

/// Wraps raw interleaved RGB8 pixels, checking the length against the dimensions.
pub fn from_raw_rgb8(
    data: Vec<u8>,
    width: u32,
    height: u32,
    limits: DecodeLimits,
) -> Result<RgbImage, ImageError> {
    limits.check(width, height)?;
    let expected = u64::from(width) * u64::from(height) * 3;
    if data.len() as u64 != expected {
        return Err(ImageError::BadRawLength {
            width,
            height,
            expected,
            actual: data.len(),
        });
    }
    let actual = data.len();
    RgbImage::from_raw(width, height, data).ok_or(ImageError::BadRawLength {
        width,
        height,
        expected,
        actual,
    })
}

/// How a camera frame of any aspect ratio becomes the backbone's square input.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ResizePolicy {
    /// Resize the whole frame to the input size, changing the aspect ratio.
    ///
    /// The default: relocalization needs the whole field of view (a centre crop throws away a
    /// quarter of a 4:3 frame, often the part that tells two places apart), and the distortion is
    /// identical for training and query images, so the features stay comparable. It is also how
    /// the golden reference inputs were made.
    Stretch,
    /// Crop the centre to the input's aspect ratio, then resize (ImageNet-style evaluation).
    CenterCrop,
}

/// Everything that turns an RGB frame into a backbone input: size, resize policy, statistics.
///
/// It belongs to the backbone's configuration (and is written into every map), so training and
/// serving can never preprocess differently.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Preprocess {
    /// Input width in pixels.
    pub width: u32,
    /// Input height in pixels.
    pub height: u32,
    /// How the frame is fitted into width x height.
    pub resize: ResizePolicy,
    /// Per-channel mean subtracted from pixel values scaled to [0, 1].
    pub mean: [f32; 3],
    /// Per-channel standard deviation the centred values are divided by.
    pub std: [f32; 3],
}

/// ImageNet channel means, as torchvision uses them.
pub const IMAGENET_MEAN: [f32; 3] = [0.485, 0.456, 0.406];
/// ImageNet channel standard deviations, as torchvision uses them.
pub const IMAGENET_STD: [f32; 3] = [0.229, 0.224, 0.225];

impl Preprocess {
    /// torchvision's ImageNet normalisation at the given square size, whole frame stretched.
    pub fn imagenet(size: u32) -> Self {
        Self {
            width: size,
            height: size,
            resize: ResizePolicy::Stretch,
            mean: IMAGENET_MEAN,
            std: IMAGENET_STD,
        }
    }

    /// Resizes the frame to the input size with an antialiased bilinear filter.
    pub fn resize(&self, img: &RgbImage) -> Result<RgbImage, ImageError> {
        if img.width() == self.width && img.height() == self.height {
            return Ok(img.clone());
        }
        let src =
            fr::images::ImageRef::new(img.width(), img.height(), img.as_raw(), fr::PixelType::U8x3)
                .map_err(|e| ImageError::Resize(e.to_string()))?;
        let mut dst = fr::images::Image::new(self.width, self.height, fr::PixelType::U8x3);
        let mut options = fr::ResizeOptions::new()
            .resize_alg(fr::ResizeAlg::Convolution(fr::FilterType::Bilinear));
        if self.resize == ResizePolicy::CenterCrop {
            options = options.fit_into_destination(None);
        }
        fr::Resizer::new()
            .resize(&src, &mut dst, &options)
            .map_err(|e| ImageError::Resize(e.to_string()))?;
        RgbImage::from_raw(self.width, self.height, dst.into_vec())
            .ok_or_else(|| ImageError::Resize("resizer returned a short buffer".into()))
    }

    /// Resizes and normalises one frame into planar CHW f32 values, appended to `out`.
    pub fn to_chw(&self, img: &RgbImage, out: &mut Vec<f32>) -> Result<(), ImageError> {
        let resized = self.resize(img)?;
        let plane = (self.width * self.height) as usize;
        let start = out.len();
        out.resize(start + 3 * plane, 0.0);
        let dst = &mut out[start..];
        // Folding the 1/255 scale into the per-channel affine map keeps this one multiply-add.
        let scale: [f32; 3] = std::array::from_fn(|c| 1.0 / (255.0 * self.std[c]));
        let shift: [f32; 3] = std::array::from_fn(|c| -self.mean[c] / self.std[c]);
        for (i, px) in resized.as_raw().chunks_exact(3).enumerate() {
            for c in 0..3 {
                dst[c * plane + i] = f32::from(px[c]) * scale[c] + shift[c];
            }
        }
        Ok(())
    }

    /// Preprocesses frames into one (N, 3, H, W) f32 tensor on the CPU.
    pub fn batch(&self, images: &[RgbImage]) -> Result<Tensor, ImageError> {
        let plane = (self.width * self.height) as usize;
        let mut data = Vec::with_capacity(images.len() * 3 * plane);
        for img in images {
            self.to_chw(img, &mut data)?;
        }
        let shape = (images.len(), 3, self.height as usize, self.width as usize);
        Ok(Tensor::from_vec(data, shape, &Device::Cpu)?)
    }
}
