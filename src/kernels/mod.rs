//! The compute kernels the networks share: the global-descriptor backbones and XFeat both run
//! their convolutions through [`conv::ConvBn`], which picks a kernel for each layer.
//!
//! The files are layered; each depends only on those above it in this list:
//!
//! - [`base`]: the shared types (activation, padding, the multi-writer output pointer, bf16
//!   rounding);
//! - [`simd`]: the portable vector layer the kernels are written on (AVX2, AVX-512);
//! - [`dispatch`]: the CPU's instruction set and the `POSEGNN_KERNELS` choice, decided once;
//! - [`units`]: a layer's units of work shared out over the thread pool;
//! - [`depthwise`], [`sgemm`], [`nchwc`]: the kernels;
//! - [`winograd`] (on `nchwc`'s tile kernel), then [`blocked`] (a layer on either);
//! - [`conv`]: the layers ([`conv::ConvBn`]) and the ops around them.

pub mod base;
pub mod blocked;
pub mod conv;
pub mod depthwise;
pub mod dispatch;
pub mod nchwc;
pub mod planar;
pub mod resize;
pub mod sgemm;
pub mod simd;
pub mod units;
pub mod winograd;
