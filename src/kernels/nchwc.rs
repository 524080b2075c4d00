//! NCHWc: activations blocked by 16 channels, (N, C/16, H, W, 16), and a direct convolution
//! on that layout, for ResNet50, written once over [`simd`] for AVX-512 and AVX2.
//!
//! In NCHW a convolution is a matrix product whose right-hand side must first be packed (or
//! unfolded) into panels; that packing, its memory traffic and the ragged tiles of the small
//! late-stage maps cost ResNet50 ~35 % of the micro-kernel's speed inside the network (see
//! BENCHMARKS.md, issue 5). Blocked by 16 channels, one pixel's 16 channels are one 64-byte
//! line: the kernel broadcasts input values straight from the activation, multiplies them by
//! pre-packed 16-channel weight vectors, and a tile of 4 x 16 output channels by 6 pixels lives
//! in 24 registers for the whole depth (no packing, no partial sums in memory, each output line
//! written once). A 3x3 tap is only an offset into the input, because every convolution reads an
//! input whose zero border is already its padding: the convolution before it wrote that border.
//!
//! Weights are packed per group of 4 output blocks (2 where a group would pass 640 KB, ResNet50's
//! last stage): a thread sweeps a group's rows with its weights in L2 while those rows prefetch
//! the next group's, since at batch 1 the 100 MB of weights come from memory on every pass.
//!
//! The 3-channel stem reads the planar (N, 3, H, W) image instead (one "block" per channel).
//!
//! The block stays 16 channels on every backend, so the layout, the packing, Winograd and the
//! tests are one; a block is one register on AVX-512 and two on AVX2, and the tile follows the
//! register file: 4 blocks x 6 pixels (24 of 32 registers) on AVX-512, 1 block x 6 pixels (12
//! of 16) on AVX2, a group of 4 blocks then run as 4 tiles over the same input.

use candle_core::{CpuStorage, CustomOp1, CustomOp2, Layout, Result, Shape, Tensor};

use super::base::Act;
use super::base::{OutPtr, unwritten};
use super::dispatch;
use super::simd::{self, Body, Simd, Vector};
use super::units;

mod bf16;

/// Channels per block: one 16-lane vector.
pub const LANES: usize = 16;
/// Output channel blocks per group (64 channels): the unit of work and of weight packing.
pub(super) const GROUP: usize = 4;
/// A group's weights above this are packed in groups of 2 blocks instead (ResNet50's last
/// stage, 1.2 MB per 3x3 group): two groups must fit in L2 at once, the one in use and the
/// next one being prefetched.
const GROUP_BYTES: usize = 640 << 10;
/// Output pixels per tile: 4 x 6 accumulators plus 4 weight vectors fit AVX-512's 32
/// registers (and AVX2's 16 hold 2 x 6 plus 2: one block of 16 channels).
const PX: usize = 6;
/// A group's weights up to this share of the core's L2 ([`dispatch::l2_bytes`]) are read
/// whole by every tile, its sums in registers throughout, streaming the weights from L2.
/// Deeper groups walk their input blocks in chunks of [`CHUNK_BYTES`] instead, each chunk
/// over every tile of a band, the partial sums kept in the output (the same sums in the same
/// order, so both ways give the same bits): a group that L2 cannot hold would stream from
/// L3 once per 6-pixel tile. On Zen 5 (1 MB L2) this took 2.5-5 % off ResNet50 against
/// chunking every group above 40 KB, at batch 1 and 8, on AVX-512 and AVX2, and 1-2.5 % off
/// XFeat (BENCHMARKS.md, 2026-12-24).
const WHOLE_L2_SHARE: usize = 2;
/// One chunk of a group's weights (see [`WHOLE_L2_SHARE`]): 128 channels of a 1x1 layer,
/// two thirds of a 48 KB L1, the rest for the tiles' inputs and partial sums.
const CHUNK_BYTES: usize = 32 << 10;
/// Output pixels per band when the depth is chunked or the map is flat: each chunk, loaded
/// into L1 once, serves this many pixels.
const BAND_PX: usize = 64;

/// 16 channels, aligned to a cache line so that a weight vector never splits across two.
#[repr(C, align(64))]
#[derive(Debug, Clone, Copy)]
struct Lanes([f32; LANES]);

/// The geometry of a [`DirectConv`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Geometry {
    /// Input channels.
    pub c_in: usize,
    /// Output channels (a multiple of 64).
    pub c_out: usize,
    /// Square kernel size.
    pub kernel: usize,
    /// Stride along both axes.
    pub stride: usize,
    /// Zero padding on every side; the input must carry exactly this border.
    pub pad: usize,
    /// The input is planar (N, C, H, W) rather than blocked (the stem).
    pub planar: bool,
    /// Zero border written around the output, for the next layer's padding.
    pub out_border: usize,
}

impl Geometry {
    /// Channels per input block: 16, or 1 for a planar input.
    fn lanes(&self) -> usize {
        if self.planar { 1 } else { LANES }
    }
}

/// A convolution with its batch norm folded in, weights packed for the blocked kernel.
#[derive(Debug, Clone)]
pub struct DirectConv {
    g: Geometry,
    /// [group][input block][ky][kx][input lane][block in group] vectors of 16 output
    /// channels.
    weights: Vec<Lanes>,
    /// Output blocks per group: GROUP, or 2 for large weights (see [`GROUP_BYTES`]).
    group: usize,
    /// Weight sets, one after the other in `weights`: a batch of `sets` equal runs of images,
    /// each run convolved with its own set ([`Winograd`]'s 16 products in one layer).
    sets: usize,
    /// One bias per output channel.
    bias: Vec<f32>,
    /// The backend the tiles run on.
    vector: Vector,
    /// `weights` holds bf16 pairs (`u32` bits: input lanes 2q and 2q + 1 of one output
    /// channel) in place of f32 values, one vector per pair of lanes, and the tiles run on
    /// AVX512-BF16 ([`bf16`]).
    pairs: bool,
    /// A group's weights up to this many bytes run whole in every tile, deeper ones in
    /// chunks ([`WHOLE_L2_SHARE`]).
    whole_bytes: usize,
}

/// (N, blocks, Hp, Wp) of a batch (blocks are channels for a planar one).
pub type Dims = (usize, usize, usize, usize);

/// Activation buffers kept from one pass to the next, for a network that runs its blocked
/// layers on plain vectors ([`DirectConv::run`]) rather than one candle tensor per layer.
///
/// A fresh buffer per layer is fresh memory: glibc returns large freed blocks to the kernel
/// (a worker thread's arena is deleted once empty) and every page of the next pass's outputs
/// faults again, ~22k faults per batch-8 ResNet50 pass (BENCHMARKS.md, issue 5). The pool
/// holds the few buffers one pass has live at once, sized for the largest batch seen.
#[derive(Debug, Default)]
pub struct Buffers(std::sync::Mutex<Vec<Vec<f32>>>);

/// More than a bottleneck block has live at once (input, two inner maps, shortcut, output).
const KEPT_BUFFERS: usize = 8;

impl Buffers {
    /// An empty buffer for `len` values: the one given back last among those that hold them
    /// (its lines are likeliest still in cache: ResNet50's 14x14 layers 11.2-11.3 -> 10.9-11.0
    /// ms at batch 1), else the largest kept one (it grows), else a new one.
    pub fn take(&self, len: usize) -> Vec<f32> {
        let mut kept = self
            .0
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        let recent = (0..kept.len()).rev().find(|&i| kept[i].capacity() >= len);
        let pick = recent.or_else(|| (0..kept.len()).max_by_key(|&i| kept[i].capacity()));
        pick.map_or_else(Vec::new, |i| kept.remove(i))
    }

    /// Keeps `buffer` for a later [`Buffers::take`] (dropping the smallest beyond a few).
    pub fn give(&self, mut buffer: Vec<f32>) {
        buffer.clear();
        let mut kept = self
            .0
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        kept.push(buffer);
        if kept.len() > KEPT_BUFFERS {
            // Oldest first, as given back: drop the smallest, keep the order.
            if let Some(i) = (0..kept.len()).min_by_key(|&i| kept[i].capacity()) {
                kept.remove(i);
            }
        }
    }
}

/// The backend a layer is built for: the one `dispatch` reports, or under test the one
/// [`tests::built_for`] asks.
fn build_vector() -> Option<Vector> {
    #[cfg(test)]
    if let Some(v) = tests::FORCED.get() {
        return Some(v);
    }
    dispatch::products()
}

/// The whole-depth limit a layer is built with ([`WHOLE_L2_SHARE`] of this core's L2), or
/// under test the one [`tests::built_whole`] asks.
fn build_whole_bytes() -> usize {
    #[cfg(test)]
    if let Some(b) = tests::WHOLE.get() {
        return b;
    }
    dispatch::l2_bytes() / WHOLE_L2_SHARE
}

/// Why a convolution cannot run on the blocked kernel.
#[derive(Debug, thiserror::Error)]
#[error("nchwc: {0}")]
pub struct Unsupported(pub(super) String);

impl DirectConv {
    /// Packs a folded (c_out, c_in, k, k) weight and its bias.
    pub fn new(
        g: Geometry,
        weight: &[f32],
        bias: Vec<f32>,
    ) -> std::result::Result<Self, Unsupported> {
        Self::with_sets(g, &[weight], bias)
    }

    /// [`DirectConv::new`] with the weights in bf16 and the tiles on AVX512-BF16, where the
    /// CPU has it and the layer reads a blocked input (not the planar stem); elsewhere the
    /// same as `new`, in f32. Its sums differ from the f32 layer's by the inputs' and weights'
    /// rounding to 8 significant bits (`POSEGNN_KERNELS=bf16` only).
    pub fn new_bf16(
        g: Geometry,
        weight: &[f32],
        bias: Vec<f32>,
    ) -> std::result::Result<Self, Unsupported> {
        Self::with_sets_bf16(g, &[weight], bias)
    }

    /// [`DirectConv::with_sets`] in bf16 as [`DirectConv::new_bf16`] (Winograd's products
    /// under `POSEGNN_KERNELS=bf16`).
    pub fn with_sets_bf16(
        g: Geometry,
        sets: &[&[f32]],
        bias: Vec<f32>,
    ) -> std::result::Result<Self, Unsupported> {
        Self::build(g, sets, bias, true)
    }

    /// Packs several (c_out, c_in, k, k) weights sharing one bias: the batch given to
    /// [`DirectConv::run`] is then `weights.len()` runs of images, one per weight set.
    pub fn with_sets(
        g: Geometry,
        sets: &[&[f32]],
        bias: Vec<f32>,
    ) -> std::result::Result<Self, Unsupported> {
        Self::build(g, sets, bias, false)
    }

    /// [`DirectConv::with_sets`], its weights packed as bf16 pairs when `bf16` and the CPU
    /// runs the bf16 tiles for `g`.
    fn build(
        g: Geometry,
        sets: &[&[f32]],
        bias: Vec<f32>,
        bf16: bool,
    ) -> std::result::Result<Self, Unsupported> {
        let (lanes, k) = (g.lanes(), g.kernel);
        let Some(vector) = build_vector() else {
            return Err(Unsupported("no vector backend on this CPU".into()));
        };
        if g.c_out == 0
            || !g.c_out.is_multiple_of(GROUP * LANES)
            || g.c_in == 0
            || !g.c_in.is_multiple_of(lanes)
        {
            return Err(Unsupported(format!("channels {} -> {}", g.c_in, g.c_out)));
        }
        if k == 0 || g.stride == 0 || g.pad >= k {
            return Err(Unsupported(format!(
                "kernel {k} stride {} pad {}",
                g.stride, g.pad
            )));
        }
        let per_set = g.c_out * g.c_in * k * k;
        if sets.is_empty() || sets.iter().any(|w| w.len() != per_set) || bias.len() != g.c_out {
            return Err(Unsupported(format!(
                "{:?} weights and {} biases for {g:?}",
                sets.iter().map(|w| w.len()).collect::<Vec<_>>(),
                bias.len()
            )));
        }
        let blocks = g.c_in / lanes;
        let per_group = g.c_in * k * k * GROUP * LANES * std::mem::size_of::<f32>();
        let gb = if per_group > GROUP_BYTES { 2 } else { GROUP };
        let pairs = bf16 && vector == Vector::Avx512 && Self::bf16_runs(&g);
        let weights = if pairs {
            sets.iter()
                .flat_map(|w| Self::pack_pairs(g, gb, w))
                .collect()
        } else {
            let vectors = g.c_out / LANES * blocks * k * k * lanes;
            let mut weights = vec![Lanes([0.0; LANES]); sets.len() * vectors];
            let part_major = vector == Vector::Avx2;
            for (set, weight) in sets.iter().enumerate() {
                let packed = &mut weights[set * vectors..(set + 1) * vectors];
                Self::pack(g, gb, part_major, weight, packed);
            }
            weights
        };
        Ok(Self {
            g,
            weights,
            group: gb,
            sets: sets.len(),
            bias,
            vector,
            pairs,
            whole_bytes: build_whole_bytes(),
        })
    }

    /// The backend the tiles run on.
    pub(super) fn vector(&self) -> Vector {
        self.vector
    }

    /// Whether a group's weights are stored block by block (AVX2, whose tile holds one output
    /// block: each tile then streams one contiguous run, not every fourth line of the group's)
    /// rather than with the group's blocks side by side for every input lane (AVX-512, whose
    /// tile holds the whole group). Measured on Zen 3, ResNet50 batch 1: 0.81x the time of the
    /// interleaved layout (median of 14 alternated pairs, 0.73-1.12), batch 8 level (0.89-1.25).
    fn part_major(&self) -> bool {
        self.vector == Vector::Avx2
    }

    /// Floats between one input lane's weight vectors and the next's, for one output block.
    fn lane_step(&self) -> usize {
        if self.part_major() {
            LANES
        } else {
            self.group * LANES
        }
    }

    /// Floats from a group's weights to those of its output block `f`.
    fn block_offset(&self, f: usize) -> usize {
        let g = &self.g;
        if self.part_major() {
            f * (g.c_in / g.lanes()) * g.kernel * g.kernel * g.lanes() * LANES
        } else {
            f * LANES
        }
    }

    /// One tile of this layer's products: f32 FMAs on `a.x`, or, for a pairs layer, `vdpbf16ps`
    /// on `x16` (the same input in bf16, value for value) with `a`'s weights read as pairs.
    ///
    /// # Safety
    /// That of [`run_tile`], or of [`bf16::run_tile`] with `x16` in place of `a.x`.
    #[inline(always)]
    unsafe fn tile(
        &self,
        (blocks, px, l): (usize, usize, usize),
        a: TileArgs<'_>,
        x16: *const u16,
    ) {
        // SAFETY: the caller's.
        unsafe {
            if self.pairs {
                let pairs = bf16::PairArgs {
                    t: a.t,
                    x: x16,
                    w: a.w.cast(),
                    bias: a.bias,
                    res: a.res,
                    out: a.out,
                    pf: a.pf.cast(),
                };
                bf16::run_tile(blocks, px, pairs)
            } else {
                run_tile(self.vector, (blocks, px, l), a)
            }
        }
    }

    /// One weight set in the kernel's order, `gb` output blocks per group: per group, per input
    /// block, tap and input lane the group's `gb` vectors side by side, or (`part_major`) per
    /// group and output block its run over input blocks, taps and lanes.
    fn pack(g: Geometry, gb: usize, part_major: bool, weight: &[f32], weights: &mut [Lanes]) {
        let (lanes, k) = (g.lanes(), g.kernel);
        let blocks = g.c_in / lanes;
        for co in 0..g.c_out {
            let (group, f, lane) = (co / (gb * LANES), co / LANES % gb, co % LANES);
            for ci in 0..g.c_in {
                let (b, i) = (ci / lanes, ci % lanes);
                for ky in 0..k {
                    for kx in 0..k {
                        let tap = ((b * k + ky) * k + kx) * lanes + i;
                        let at = if part_major {
                            (group * gb + f) * blocks * k * k * lanes + tap
                        } else {
                            (group * blocks * k * k * lanes + tap) * gb + f
                        };
                        weights[at].0[lane] = weight[((co * g.c_in + ci) * k + ky) * k + kx];
                    }
                }
            }
        }
    }

    /// Whether [`DirectConv::new_bf16`] gives a layer of `g` bf16 tiles on this CPU (a
    /// blocked input, AVX512-BF16, the AVX-512 backend). True on AMX CPUs as well, though
    /// `POSEGNN_KERNELS=bf16` does not take the blocked layout there ([`dispatch::nchwc_enabled`]).
    pub fn bf16_runs(g: &Geometry) -> bool {
        !g.planar && dispatch::avx512_bf16() && build_vector() == Some(Vector::Avx512)
    }

    /// A weight in [`DirectConv::pack`]'s interleaved order (AVX-512), each vector holding
    /// the bf16 pairs of two input lanes: per group, input block, tap and pair of lanes, the
    /// group's `gb` vectors side by side.
    fn pack_pairs(g: Geometry, gb: usize, weight: &[f32]) -> Vec<Lanes> {
        let k = g.kernel;
        let (blocks, half) = (g.c_in / LANES, LANES / 2);
        let mut words = vec![[0u32; LANES]; g.c_out / LANES * blocks * k * k * half];
        for co in 0..g.c_out {
            let (group, f, lane) = (co / (gb * LANES), co / LANES % gb, co % LANES);
            for ci in 0..g.c_in {
                let (b, i) = (ci / LANES, ci % LANES);
                for ky in 0..k {
                    for kx in 0..k {
                        let tap = ((b * k + ky) * k + kx) * half + i / 2;
                        let at = (group * blocks * k * k * half + tap) * gb + f;
                        let v =
                            super::base::bf16_bits(weight[((co * g.c_in + ci) * k + ky) * k + kx]);
                        words[at][lane] |= v << (16 * (i % 2));
                    }
                }
            }
        }
        words
            .into_iter()
            .map(|w| Lanes(w.map(f32::from_bits)))
            .collect()
    }

    /// Weight vectors per input block and tap: one per input lane, or per pair of them.
    fn lane_steps(&self) -> usize {
        if self.pairs {
            LANES / 2
        } else {
            self.g.lanes()
        }
    }

    /// Whether the tiles run on bf16 ([`DirectConv::new_bf16`] on a CPU that has it).
    pub fn is_bf16(&self) -> bool {
        self.pairs
    }

    /// Output height and width (without border) for a padded input of `hp` x `wp`.
    fn out_size(&self, hp: usize, wp: usize) -> (usize, usize) {
        let (k, s) = (self.g.kernel, self.g.stride);
        (hp.saturating_sub(k) / s + 1, wp.saturating_sub(k) / s + 1)
    }

    /// Values of the output, border included, for an input of `dims`.
    pub fn out_len(&self, (n, _, hp, wp): Dims) -> usize {
        let (oh, ow) = self.out_size(hp, wp);
        let ob = self.g.out_border;
        n * self.g.c_out * (oh + 2 * ob) * (ow + 2 * ob)
    }

    /// The layer's geometry.
    pub fn geometry(&self) -> Geometry {
        self.g
    }

    /// `act(conv(x) + bias (+ residual))` on a blocked (or, for the stem, planar) batch.
    pub fn forward(&self, x: &Tensor, act: Act, residual: Option<&Tensor>) -> Result<Tensor> {
        let run = |x: &[f32], dims: Dims, residual: Residual<'_>| {
            self.run(x, dims, act, residual, Vec::new())
        };
        forward_op(x, residual, self.g.planar, &run)
    }

    /// Runs the layer on contiguous input values of shape `dims` (N, blocks, Hp, Wp), into
    /// `out` (its values are replaced, its allocation reused, unless the residual is in
    /// place): the output and its dims.
    pub fn run(
        &self,
        x: &[f32],
        dims: Dims,
        act: Act,
        residual: Residual<'_>,
        mut out: Vec<f32>,
    ) -> Result<(Vec<f32>, Dims)> {
        let g = self.g;
        let lanes = g.lanes();
        let (n, blocks, hp, wp) = dims;
        let (k, s, ob) = (g.kernel, g.stride, g.out_border);
        if blocks * lanes != g.c_in
            || x.len() != n * blocks * hp * wp * lanes
            || !n.is_multiple_of(self.sets)
        {
            candle_core::bail!(
                "nchwc conv: input {dims:?} x {lanes} for {g:?} ({} weight sets)",
                self.sets
            );
        }
        // The border is the padding: an input smaller than it, or than one window, is refused.
        if hp < k.max(2 * g.pad + 1) || wp < k.max(2 * g.pad + 1) {
            candle_core::bail!(
                "nchwc conv: input {hp}x{wp} (border {}) for kernel {k}",
                g.pad
            );
        }
        let (oh, ow) = self.out_size(hp, wp);
        let (ohp, owp) = (oh + 2 * ob, ow + 2 * ob);
        let out_blocks = g.c_out / LANES;
        let len = n * out_blocks * ohp * owp * LANES;
        let in_place = matches!(residual, Residual::InPlace);
        if residual.held(&out).is_some_and(|held| held != len) {
            candle_core::bail!("nchwc conv: residual is not the output's shape");
        }
        let out_dims = (n, out_blocks, ohp, owp);
        if !in_place {
            out.clear();
        }
        if len == 0 {
            return Ok((out, out_dims));
        }
        // The bounds every raw access of the rows below relies on, checked once per layer:
        // the last input value the last tile of the last row reads, and the weights' extent.
        let last_read = (((n - 1) * blocks + blocks - 1) * hp + (oh - 1) * s + k - 1) * wp * lanes
            + ((ow - 1) * s + k - 1) * lanes
            + lanes
            - 1;
        assert!(
            last_read < x.len()
                && self.weights.len()
                    == self.sets * blocks * k * k * self.lane_steps() * out_blocks,
            "nchwc conv: operands out of bounds"
        );
        let (dst, residual) = if in_place {
            // Each tile reads its residual values just before it overwrites them, and no other
            // tile reads them: the shortcut's buffer becomes the output without a second
            // buffer's memory traffic.
            let dst = OutPtr {
                ptr: out.as_mut_ptr(),
                len,
            };
            (dst, Some(dst))
        } else {
            // Not zeroed first (the zeroing thread would own every line the other core then
            // writes, see `sgemm::conv_product`): every element is written by exactly one row
            // below.
            let dst = OutPtr::over(unwritten(&mut out, len));
            // Only ever read through (the `OutPtr` is the rows' shared pointer type).
            let from = match residual {
                Residual::From(r) => Some(OutPtr {
                    ptr: r.as_ptr().cast_mut(),
                    len,
                }),
                _ => None,
            };
            (dst, from)
        };
        let groups = g.c_out / (self.group * LANES);
        let per_block = k * k * self.lane_steps() * self.group * LANES * std::mem::size_of::<f32>();
        let chunk = if per_block * blocks <= self.whole_bytes {
            blocks
        } else {
            (CHUNK_BYTES / per_block).clamp(1, blocks)
        };
        // A stride-1 1x1 layer on a borderless input reads its pixels in the order it writes
        // them: its map is one run of pixels, cut into tiles of 6 that cross row ends (the
        // output's border skipped) rather than a 7- or 14-wide row's 7 + 7 or 4 + 5 + 5
        // (ResNet50's 7x7 1x1 layers: -15-20% at batch 8).
        let flat = k == 1 && s == 1 && g.pad == 0 && ow >= PX;
        let bands = if flat {
            (oh * ow).div_ceil(BAND_PX)
        } else if chunk == blocks {
            oh
        } else {
            oh.div_ceil(BAND_PX.div_ceil(ow).min(oh))
        };
        // bf16 tiles read a bf16 copy of the input, made once here (a few microseconds per
        // layer from cache: ResNet50's largest input is 0.8 MB at batch 1).
        let pairs = if self.pairs {
            bf16_copy(x, true)
        } else {
            Vec::new()
        };
        let rows = Rows {
            conv: self,
            x,
            x16: pairs.get(..x.len()).unwrap_or_default(),
            residual,
            act,
            hp,
            wp,
            oh,
            ow,
            ohp,
            owp,
            in_blocks: blocks,
            images_per_set: n / self.sets,
            chunk,
            bands,
            flat,
        };
        // Bands (of rows, or of pixels) in (image, group, band) order: a thread's contiguous
        // share keeps one group's weights hot in its L2 while it sweeps the bands; a thread
        // done early (the other vCPU slowed by its host) takes single bands from the far end
        // of the other's share.
        units::for_each(n * groups * bands, |unit| {
            let (band, group, image) =
                (unit % bands, unit / bands % groups, unit / (bands * groups));
            // SAFETY: `Rows::run` writes only the output of (image, group, band), disjoint
            // between units, inside the `len` elements bounded above.
            unsafe { rows.run(image, group, band, dst) };
        });
        if self.pairs {
            PAIRS.set(pairs);
        }
        // SAFETY: the units cover every (image, group, band); each writes its band's interior
        // and the left / right border of the rows it holds (a flat band: of those whose
        // first pixel it holds) in all blocks of the group, and the units of the first and
        // last rows also the top and bottom border rows: all `len` elements.
        // (In place, the buffer held `len` values already.)
        unsafe { out.set_len(len) };
        Ok((out, out_dims))
    }
}

impl DirectConv {
    /// Whether the weights are packed in groups of 4 blocks, as [`DirectConv::products`] needs.
    pub(super) fn has_full_groups(&self) -> bool {
        self.group == GROUP
    }

    /// The 1x1 products of every weight set for the output blocks of `groups` (groups of 4), on
    /// one thread: `x` holds each set's input blocks of `px` pixels (16 lanes each), sets
    /// `x_set` floats apart, `out` receives each set's products for those output blocks, sets
    /// `out_set` apart, without bias or activation. [`Winograd`]'s
    /// middle step, on a chunk of tiles that stays in this core's L2; while one group of
    /// weights runs, the next (of this set or the next) is prefetched, since at batch 1 each
    /// group serves only a few tiles.
    ///
    /// # Safety
    /// `x` is readable and `out` writable for those values (not necessarily between the
    /// sets); no other thread writes `out`.
    pub(super) unsafe fn products(
        &self,
        (x, x_set): (*const f32, usize),
        px: usize,
        (out, out_set): (*mut f32, usize),
        part: std::ops::Range<usize>,
    ) {
        let g = &self.g;
        let (ib, gb) = (g.c_in / LANES, self.group);
        let groups = g.c_out / LANES / gb;
        assert!(
            g.kernel == 1 && !g.planar && gb == GROUP && px > 0 && part.end <= groups,
            "nchwc: products of {g:?}, groups {part:?} of {gb}"
        );
        // Vectors of one group's weights (1x1, 16 lanes, or 8 pairs of them): 64-byte lines.
        let per_group = ib * self.lane_steps() * gb;
        assert!(self.weights.len() == self.sets * groups * per_group);
        let steps = self.sets * part.len();
        // Step i's weights: set i / (groups in the part), the part's group i % that.
        let at = |step: usize| step / part.len() * groups + part.start + step % part.len();
        let weights = self.weights.as_ptr().cast::<f32>();
        let tiles = px.div_ceil(PX);
        let geo = Tile {
            blocks: ib,
            block_stride: px * LANES,
            row_stride: px * LANES,
            px_stride: LANES,
            kernel: 1,
            w_step: self.lane_step(),
            prefetch_per_tap: per_group.div_ceil(tiles * ib),
            plane_out: px * LANES,
            act: Act::Identity,
            accumulate: false,
            wrap: usize::MAX,
            skip: 0,
        };
        let bias = self.bias.as_ptr();
        // A group is one tile of 4 blocks on AVX-512, four of one block on AVX2.
        let (tile_blocks, parts) = match self.vector {
            Vector::Avx512 => (GROUP, 1),
            Vector::Avx2 => (1, GROUP),
        };
        // bf16 products read the chunk's transformed tiles in bf16, converted here on this
        // thread (they are in its L2).
        let pairs = if self.pairs {
            let per_set = ib * px * LANES;
            let mut pairs = kept_pairs((self.sets - 1) * x_set + per_set);
            for set in 0..self.sets {
                // SAFETY: the caller's contract: each set's input blocks at `x_set` apart (the
                // gaps between them are not the caller's values and are not read).
                let src = unsafe { std::slice::from_raw_parts(x.add(set * x_set), per_set) };
                bf16::to_bf16(src, &mut pairs[set * x_set..][..per_set]);
            }
            pairs
        } else {
            Vec::new()
        };
        let x16 = pairs.as_ptr();
        for step in 0..steps {
            let (set, group) = (step / part.len(), step % part.len());
            // SAFETY (offsets): inside the weights (asserted), `x` and `out` (the caller's).
            let w = unsafe { weights.add(at(step) * per_group * LANES) };
            let next = weights.wrapping_add(at((step + 1) % steps) * per_group * LANES);
            let x = unsafe { x.add(set * x_set) };
            let x16 = x16.wrapping_add(set * x_set);
            let o = unsafe { out.add(set * out_set + group * gb * px * LANES) };
            let bias = bias.wrapping_add((part.start + group) * gb * LANES);
            let mut p0 = 0;
            for t in 0..tiles {
                let n = px * (t + 1) / tiles - px * t / tiles;
                let (x, o) = unsafe { (x.add(p0 * LANES), o.add(p0 * LANES)) };
                let x16 = x16.wrapping_add(p0 * LANES);
                // Prefetching never faults: past the weights' end it is only wasted.
                let pf = next.wrapping_add(t * ib * geo.prefetch_per_tap * LANES);
                let r = std::ptr::null();
                for part in 0..parts {
                    let (skip, pf) = (
                        part * tile_blocks * LANES,
                        if part == 0 { pf } else { std::ptr::null() },
                    );
                    let geo = Tile {
                        prefetch_per_tap: if part == 0 { geo.prefetch_per_tap } else { 0 },
                        ..geo
                    };
                    let o = o.wrapping_add(part * tile_blocks * geo.plane_out);
                    // SAFETY: the backend was checked when the weights were packed; a tile
                    // reads `ib` blocks of n pixels of this set (of `x16`, its bf16 copy,
                    // for pairs) and writes `tile_blocks` blocks of n pixels of `out`.
                    unsafe {
                        let w = w.wrapping_add(self.block_offset(part * tile_blocks));
                        let bias = bias.wrapping_add(skip);
                        let a = TileArgs {
                            t: &geo,
                            x,
                            w,
                            bias,
                            res: r,
                            out: o,
                            pf,
                        };
                        self.tile((tile_blocks, n, LANES), a, x16)
                    }
                }
                p0 += n;
            }
        }
        if self.pairs {
            PAIRS.set(pairs);
        }
    }
}

/// What a [`DirectConv`] adds before its activation.
#[derive(Debug, Clone, Copy)]
pub enum Residual<'a> {
    /// Nothing.
    None,
    /// Values of the output's shape from another buffer.
    From(&'a [f32]),
    /// The values the output buffer holds: the output replaces them.
    InPlace,
}

impl Residual<'_> {
    /// How many values the residual holds (`out`'s own for `InPlace`), to check against the
    /// output's length.
    pub(super) fn held(&self, out: &[f32]) -> Option<usize> {
        match self {
            Residual::None => None,
            Residual::From(r) => Some(r.len()),
            Residual::InPlace => Some(out.len()),
        }
    }
}

/// Values per unit of work when a layer converts its input to bf16 (a multiple of 16).
const CONVERT_CHUNK: usize = 16 << 10;

thread_local! {
    /// The bf16 copy of a layer's input, kept for the next layer on this thread (a fresh
    /// buffer per layer would fault its pages in again on every pass).
    static PAIRS: std::cell::Cell<Vec<u16>> = const { std::cell::Cell::new(Vec::new()) };
}

/// `x` in bf16 at the start of this thread's kept buffer ([`PAIRS`]; hand it back with
/// `PAIRS.set` when done), converted on the pool (`on_pool`) or on this thread. The buffer
/// only grows and is never cleared: the conversion overwrites every value the tiles read.
fn bf16_copy(x: &[f32], on_pool: bool) -> Vec<u16> {
    let mut pairs = kept_pairs(x.len());
    let dst = &mut pairs[..x.len()];
    if on_pool {
        units::for_chunks_mut(
            dst,
            CONVERT_CHUNK,
            || (),
            |_, i, dst| {
                let at = i * CONVERT_CHUNK;
                bf16::to_bf16(&x[at..at + dst.len()], dst);
            },
        );
    } else {
        bf16::to_bf16(x, dst);
    }
    pairs
}

/// This thread's kept bf16 buffer ([`PAIRS`]), at least `len` values long; give it back with
/// `PAIRS.set` once done.
fn kept_pairs(len: usize) -> Vec<u16> {
    let mut pairs = PAIRS.take();
    if pairs.len() < len {
        pairs.resize(len, 0);
    }
    pairs
}

/// Everything one output row needs, validated by `DirectConv::run`.
struct Rows<'a> {
    conv: &'a DirectConv,
    x: &'a [f32],
    /// `x` in bf16, for a layer whose weights are pairs (empty otherwise).
    x16: &'a [u16],
    /// The residual's values, `len` of them like the output's (possibly the output itself).
    residual: Option<OutPtr>,
    act: Act,
    hp: usize,
    wp: usize,
    oh: usize,
    ow: usize,
    ohp: usize,
    owp: usize,
    in_blocks: usize,
    /// Consecutive images convolved with one weight set.
    images_per_set: usize,
    /// Input blocks per pass over a band (all of them unless the weights are deep).
    chunk: usize,
    /// Bands the output is cut into: of rows, or of pixels when `flat`.
    bands: usize,
    /// The map is one run of pixels (a stride-1 1x1 layer without input border).
    flat: bool,
}

/// Where one tile's pixels sit, in f32 offsets from its first block's plane.
struct Span {
    /// The first input pixel.
    x: usize,
    /// The first output pixel.
    out: usize,
    px: usize,
    /// The tile's pixel from which the output continues on the next row.
    wrap: usize,
}

impl Rows<'_> {
    /// The extent of `band`: its output rows, or its pixels when flat.
    fn band(&self, band: usize) -> (usize, usize) {
        let total = if self.flat {
            self.oh * self.ow
        } else {
            self.oh
        };
        (total * band / self.bands, total * (band + 1) / self.bands)
    }

    /// Tiles per output row (row bands) or per band (flat) at most `widest` wide, and the
    /// band's tiles in all.
    fn tiles(&self, (a, b): (usize, usize), widest: usize) -> (usize, usize) {
        if self.flat {
            let tiles = (b - a).div_ceil(widest);
            (tiles, tiles)
        } else {
            let tiles = self.ow.div_ceil(widest);
            (tiles, (b - a) * tiles)
        }
    }

    /// Tile `i` of the band's `tiles` per row (or in all, when flat).
    fn span(&self, (a, b): (usize, usize), tiles: usize, i: usize) -> Span {
        let (s, l, ob) = (
            self.conv.g.stride,
            self.conv.g.lanes(),
            self.conv.g.out_border,
        );
        if self.flat {
            let (t, len) = (i, b - a);
            let p = a + len * t / tiles;
            let px = a + len * (t + 1) / tiles - p;
            let (y, x) = (p / self.ow, p % self.ow);
            return Span {
                x: p * l,
                out: ((y + ob) * self.owp + ob + x) * LANES,
                px,
                wrap: px.min(self.ow - x),
            };
        }
        let (oy, t) = (a + i / tiles, i % tiles);
        let ox = self.ow * t / tiles;
        let px = self.ow * (t + 1) / tiles - ox;
        Span {
            x: (oy * s * self.wp + ox * s) * l,
            out: ((oy + ob) * self.owp + ob + ox) * LANES,
            px,
            wrap: px,
        }
    }

    /// Output `band` (rows or pixels) of the blocks of `group` in `image`, with its border.
    ///
    /// # Safety
    /// `out` holds the full output of the shape `DirectConv::run` computed, and no other
    /// thread writes this band.
    unsafe fn run(&self, image: usize, group: usize, band: usize, out: OutPtr) {
        let g = &self.conv.g;
        let (k, ob, l, gb) = (g.kernel, g.out_border, g.lanes(), self.conv.group);
        let plane_out = self.ohp * self.owp * LANES;
        let out_blocks = g.c_out / LANES;
        let groups = out_blocks / gb;
        let first_block = image * out_blocks + group * gb;
        let extent = self.band(band);
        let per_group = self.in_blocks * k * k * self.conv.lane_steps() * gb;
        let set = image / self.images_per_set;
        let weights = self.conv.weights[set * groups * per_group..]
            .as_ptr()
            .cast::<f32>();
        let w = self.conv.weights[(set * groups + group) * per_group..]
            .as_ptr()
            .cast::<f32>();
        let bias = self.conv.bias[group * gb * LANES..].as_ptr();
        // Tiles of near-equal width (56 = 6 x 6 + 4 x 5, not 9 x 6 + 2): a narrow tile does
        // little arithmetic per weight vector it streams from L2. A group of 4 on a row of at
        // most 8 columns runs as two tiles of 2 blocks x the whole row, for the same reason.
        // AVX2's registers hold one block of 6 pixels: a group runs as `gb` tiles.
        let (tile_blocks, parts, widest) = match (self.conv.vector, gb, self.flat || self.ow > 8) {
            (Vector::Avx2, _, _) => (1, gb, PX),
            (Vector::Avx512, GROUP, true) => (GROUP, 1, PX),
            (Vector::Avx512, GROUP, false) => (2, 2, 8),
            (Vector::Avx512, _, _) => (2, 1, 8),
        };
        let (tiles, spans) = self.tiles(extent, widest);
        // While this group's bands 1.. compute from cache, they prefetch the next group's
        // weights from memory in equal shares (a group in one band prefetches them whole):
        // otherwise each group's first band waits on memory with the arithmetic idle
        // (ResNet50 reads its 100 MB of weights once a pass).
        // One vector of `weights` is one 64-byte line.
        let lines = per_group;
        let share = match (groups > 1, self.bands) {
            (false, _) => 0,
            (true, 1) => lines,
            (true, bands) if band > 0 => lines.div_ceil(bands - 1),
            _ => 0,
        };
        let taps = self.in_blocks * k * k;
        let geo = Tile {
            blocks: self.chunk,
            block_stride: self.hp * self.wp * l,
            row_stride: self.wp * l,
            px_stride: g.stride * l,
            kernel: k,
            w_step: self.conv.lane_step(),
            prefetch_per_tap: share.div_ceil(spans * parts * taps),
            plane_out,
            act: self.act,
            accumulate: false,
            wrap: 0,
            skip: 2 * ob * LANES,
        };
        let mut pf = weights.wrapping_add(
            ((group + 1) % groups) * per_group * LANES
                + band.max(1).saturating_sub(1) * share * LANES,
        );
        // Chunk by chunk of input blocks, each over every tile of the band: the first starts
        // from the bias and the residual, the others from the partial sums in `out`, the
        // last applies the activation.
        for b0 in (0..self.in_blocks).step_by(self.chunk) {
            let cb = self.chunk.min(self.in_blocks - b0);
            let last = b0 + cb == self.in_blocks;
            let w = w.wrapping_add(b0 * k * k * self.conv.lane_steps() * self.conv.lane_step());
            let x_planes = (image * self.in_blocks + b0) * self.hp * self.wp * l;
            for i in 0..spans {
                let sp = self.span(extent, tiles, i);
                let geo = Tile {
                    blocks: cb,
                    act: if last { self.act } else { Act::Identity },
                    accumulate: b0 > 0,
                    wrap: sp.wrap,
                    ..geo
                };
                let x = self.x[x_planes + sp.x..].as_ptr();
                let x16 = self
                    .x16
                    .get(x_planes + sp.x..)
                    .map_or(std::ptr::null(), <[u16]>::as_ptr);
                for part in 0..parts {
                    let at = first_block * plane_out + sp.out + part * tile_blocks * plane_out;
                    // SAFETY (pointer offsets): inside `out` / `residual`, which have the
                    // output's shape; the tile's stores reach `tile_blocks` blocks x px pixels
                    // of one row, or of two with the border between them skipped.
                    let o = unsafe { out.ptr.add(at) };
                    // The residual joins the first chunk's sums (SAFETY, offset: the residual
                    // has the output's length).
                    let r = match self.residual {
                        Some(r) if b0 == 0 => unsafe { r.ptr.add(at) }.cast_const(),
                        _ => std::ptr::null(),
                    };
                    let w = w.wrapping_add(self.conv.block_offset(part * tile_blocks));
                    let bias = bias.wrapping_add(part * tile_blocks * LANES);
                    // SAFETY: the backend was checked when the weights were packed; the input
                    // reads stay below row (oh - 1) * s + k <= hp and column (ow - 1) * s + k <=
                    // wp of blocks b0..b0 + cb (`run` derived oh and ow so; a flat map reads
                    // pixels below oh * ow), the weights hold `per_group` vectors for this
                    // group from block b0 on and the bias gb * LANES values. Prefetching never
                    // faults: past the weights' end it is only wasted.
                    // A pairs layer's `x16` is the input in bf16, value for value, and its
                    // weights `lane_steps` vectors of pairs per tap (checked in `run`).
                    unsafe {
                        let a = TileArgs {
                            t: &geo,
                            x,
                            w,
                            bias,
                            res: r,
                            out: o,
                            pf,
                        };
                        self.conv.tile((tile_blocks, sp.px, l), a, x16)
                    }
                    pf = pf.wrapping_add(cb * k * k * geo.prefetch_per_tap * LANES);
                }
            }
        }
        if ob == 0 {
            return;
        }
        // The border: the left and right margins of the rows the band holds (a flat band:
        // those whose first pixel it holds), and the top / bottom margin rows when it holds
        // the first / last row.
        let (rows, top, bottom) = if self.flat {
            let (a, b) = extent;
            (
                a.div_ceil(self.ow)..b.div_ceil(self.ow),
                a == 0,
                b == self.oh * self.ow,
            )
        } else {
            (extent.0..extent.1, extent.0 == 0, extent.1 == self.oh)
        };
        for f in 0..gb {
            let plane = (first_block + f) * plane_out;
            let zero = |row: usize, c0: usize, c1: usize| {
                let at = plane + (row * self.owp + c0) * LANES;
                // SAFETY: inside block `first_block + f` of the output, row < ohp, c1 <= owp.
                unsafe { std::ptr::write_bytes(out.ptr.add(at), 0, (c1 - c0) * LANES) };
            };
            for oy in rows.clone() {
                zero(oy + ob, 0, ob);
                zero(oy + ob, ob + self.ow, self.owp);
            }
            if top {
                (0..ob).for_each(|row| zero(row, 0, self.owp));
            }
            if bottom {
                (ob + self.oh..self.ohp).for_each(|row| zero(row, 0, self.owp));
            }
        }
    }
}

/// Strides of one tile's operands, in f32 elements.
struct Tile {
    /// Input blocks (channels / lanes).
    blocks: usize,
    block_stride: usize,
    row_stride: usize,
    /// Between neighbouring output pixels' inputs (stride x lanes).
    px_stride: usize,
    kernel: usize,
    /// Between one input lane's weight vectors and the next's (the group's width).
    w_step: usize,
    /// Lines of the next group's weights prefetched per (block, ky, kx).
    prefetch_per_tap: usize,
    /// Between output blocks.
    plane_out: usize,
    act: Act,
    /// Start from the partial sums in the output (a later chunk of the depth) rather than
    /// from the bias and the residual.
    accumulate: bool,
    /// The tile's pixel from which its output (and residual) continue on the next row...
    wrap: usize,
    /// ...`skip` values further on (the border between the rows).
    skip: usize,
}

/// The operands of one tile (see [`TileCall`]).
#[derive(Clone, Copy)]
struct TileArgs<'a> {
    t: &'a Tile,
    x: *const f32,
    w: *const f32,
    bias: *const f32,
    /// Null, or the residual added to the first chunk's sums.
    res: *const f32,
    out: *mut f32,
    pf: *const f32,
}

/// One tile of `blocks` output blocks by `px` pixels reading `l` input lanes per block (16,
/// or 1 for the planar stem), on `vector`.
///
/// # Safety
/// The CPU has `vector`; the operands satisfy [`TileCall::run`]'s contract.
unsafe fn run_tile(vector: Vector, (blocks, px, l): (usize, usize, usize), a: TileArgs<'_>) {
    macro_rules! by_px {
        ($l:expr, $v:expr) => {
            match px {
                8 => simd::run(vector, TileCall::<8, $l, $v>(a)),
                7 => simd::run(vector, TileCall::<7, $l, $v>(a)),
                6 => simd::run(vector, TileCall::<6, $l, $v>(a)),
                5 => simd::run(vector, TileCall::<5, $l, $v>(a)),
                4 => simd::run(vector, TileCall::<4, $l, $v>(a)),
                3 => simd::run(vector, TileCall::<3, $l, $v>(a)),
                2 => simd::run(vector, TileCall::<2, $l, $v>(a)),
                _ => simd::run(vector, TileCall::<1, $l, $v>(a)),
            }
        };
    }
    // Registers per pixel: 16 channels a block, `vector.lanes()` a register.
    let regs = blocks * LANES / vector.lanes();
    // SAFETY: the caller's.
    unsafe {
        match (regs, l == LANES) {
            (4, true) => by_px!(LANES, 4),
            (4, false) => by_px!(1, 4),
            (2, true) => by_px!(LANES, 2),
            (2, false) => by_px!(1, 2),
            (_, true) => by_px!(LANES, 1),
            (_, false) => by_px!(1, 1),
        }
    }
}

/// One tile: `V` registers of output channels (G = V * W / 16 blocks of 16) by `N` pixels,
/// over `blocks` input blocks, prefetching lines from `pf` on; it starts from `bias`
/// (+ `res`), or from `out` when accumulating.
///
/// # Safety (of `run`)
/// The CPU has `S`; `x` reads `blocks` blocks x `kernel` rows x (`(N - 1) * px_stride +
/// kernel * L`) values inside the input; `w` holds blocks * kernel^2 * L steps of `w_step`
/// values, of which each step reads the first G vectors of 16; `bias` G * 16 values; `out`
/// (and `res` unless null) G blocks x N pixels.
struct TileCall<'a, const N: usize, const L: usize, const V: usize>(TileArgs<'a>);

impl<const N: usize, const L: usize, const V: usize> Body for TileCall<'_, N, L, V> {
    type Out = ();

    #[inline(always)]
    unsafe fn run<S: Simd>(self) {
        // SAFETY: the contract above.
        unsafe { tile::<S, N, L, V>(self.0) }
    }
}

/// The body of [`TileCall`].
///
/// # Safety
/// As for [`TileCall`].
#[inline(always)]
// Indexing by pixel and register keeps the accumulators a fixed grid the compiler holds in
// registers once the constant-bound loops are unrolled.
#[allow(clippy::needless_range_loop)]
unsafe fn tile<S: Simd, const N: usize, const L: usize, const V: usize>(a: TileArgs<'_>) {
    let TileArgs {
        t,
        x,
        w,
        bias,
        res,
        out,
        pf,
    } = a;
    let per_block = LANES / S::W;
    // Output blocks of the tile.
    let g = V / per_block;
    let mut pf = pf;
    // SAFETY (all raw accesses and `S` calls below): within the bounds the caller guarantees,
    // on the CPU it guarantees.
    let mut acc = [[unsafe { S::zero() }; N]; V];
    // Register v holds lanes (v % per_block) * W.. of block v / per_block.
    let at = |v: usize, p: usize| {
        (v / per_block) * t.plane_out
            + p * LANES
            + (v % per_block) * S::W
            + if p >= t.wrap { t.skip } else { 0 }
    };
    for (v, a) in acc.iter_mut().enumerate() {
        for (p, r) in a.iter_mut().enumerate() {
            let at = at(v, p);
            *r = unsafe {
                if t.accumulate {
                    S::load(out.add(at))
                } else if res.is_null() {
                    S::load(bias.add(v * S::W))
                } else {
                    S::add(S::load(bias.add(v * S::W)), S::load(res.add(at)))
                }
            };
        }
    }
    let mut wp = w;
    // The input lines two blocks ahead: each block is another plane, where the hardware's
    // streams do not follow, and its lines often sit in the other core's cache (the thread
    // that wrote those channels).
    let span = (N - 1) * t.px_stride + t.kernel * L;
    for b in 0..t.blocks {
        if L == LANES && b + 2 < t.blocks {
            let ahead = x.wrapping_add((b + 2) * t.block_stride);
            for ky in 0..t.kernel {
                let row = ahead.wrapping_add(ky * t.row_stride);
                // One 64-byte line per 16 values.
                for at in (0..span).step_by(LANES) {
                    unsafe { S::prefetch_l1(row.wrapping_add(at)) };
                }
            }
        }
        let xb = unsafe { x.add(b * t.block_stride) };
        for ky in 0..t.kernel {
            let xr = unsafe { xb.add(ky * t.row_stride) };
            for kx in 0..t.kernel {
                let xk = unsafe { xr.add(kx * L) };
                for _ in 0..t.prefetch_per_tap {
                    unsafe { S::prefetch_l2(pf) };
                    pf = pf.wrapping_add(LANES);
                }
                // Two lanes per step: the loop's own instructions halve (the 4 x 6 tile with
                // its operands in L1, one thread: 158 -> 173 GFLOP/s, 92% of the FMA peak;
                // by 4 the weights in L2 lose it again). A wider grid would spill.
                let unroll = if L >= 2 && N * g <= 24 { 2 } else { 1 };
                for i0 in 0..L / unroll {
                    for j in 0..unroll {
                        let i = i0 * unroll + j;
                        let wv: [S::F; V] = std::array::from_fn(|v| unsafe {
                            S::load(wp.add(j * t.w_step + v * S::W))
                        });
                        for p in 0..N {
                            let x = unsafe { S::splat(*xk.add(p * t.px_stride + i)) };
                            for v in 0..V {
                                acc[v][p] = unsafe { S::fma(wv[v], x, acc[v][p]) };
                            }
                        }
                    }
                    wp = unsafe { wp.add(unroll * t.w_step) };
                }
            }
        }
    }
    for (v, a) in acc.iter().enumerate() {
        for (p, &r) in a.iter().enumerate() {
            unsafe { S::store(out.add(at(v, p)), simd::act::<S>(r, t.act)) };
        }
    }
}

/// How a blocked layer runs on an input's values and dims, with a residual or none.
pub type RunLayer<'a> = dyn Fn(&[f32], Dims, Residual<'_>) -> Result<(Vec<f32>, Dims)> + Sync + 'a;

/// Runs a blocked layer (`run`) as a candle op on `x` and an optional residual: the way the
/// tests and the unfused paths call the kernels on tensors. `planar` inputs are (N, C, H, W)
/// (the stem), the others (N, blocks, Hp, Wp, 16).
pub fn forward_op(
    x: &Tensor,
    residual: Option<&Tensor>,
    planar: bool,
    run: &RunLayer<'_>,
) -> Result<Tensor> {
    let op = ConvOp { planar, run };
    let x = x.contiguous()?;
    match residual {
        Some(r) => x.apply_op2_no_bwd(&r.contiguous()?, &op),
        None => x.apply_op1_no_bwd(&op),
    }
}

/// A blocked layer as a candle op: one input, or two with the residual.
struct ConvOp<'a> {
    planar: bool,
    run: &'a RunLayer<'a>,
}

impl ConvOp<'_> {
    /// The input's values and (N, blocks, Hp, Wp).
    fn input<'s>(&self, s: &'s CpuStorage, l: &Layout) -> Result<(&'s [f32], Dims)> {
        let dims = if self.planar {
            l.shape().dims4()?
        } else {
            let (n, b, h, w, lanes) = l.shape().dims5()?;
            if lanes != LANES {
                candle_core::bail!("nchwc: blocks of {lanes} channels, expected {LANES}");
            }
            (n, b, h, w)
        };
        let (CpuStorage::F32(x), Some((a, b))) = (s, l.contiguous_offsets()) else {
            candle_core::bail!("nchwc: inputs must be contiguous f32");
        };
        Ok((&x[a..b], dims))
    }
}

impl CustomOp1 for ConvOp<'_> {
    fn name(&self) -> &'static str {
        "nchwc-conv"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let (x, dims) = self.input(s, l)?;
        let (y, dims) = (self.run)(x, dims, Residual::None)?;
        Ok((CpuStorage::F32(y), blocked_shape(dims)))
    }
}

impl CustomOp2 for ConvOp<'_> {
    fn name(&self) -> &'static str {
        "nchwc-conv-add"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (x, dims) = self.input(s1, l1)?;
        let (CpuStorage::F32(r), Some((a, b))) = (s2, l2.contiguous_offsets()) else {
            candle_core::bail!("nchwc: the residual must be contiguous f32");
        };
        let (y, dims) = (self.run)(x, dims, Residual::From(&r[a..b]))?;
        let shape = blocked_shape(dims);
        if l2.shape() != &shape {
            candle_core::bail!("nchwc: residual {:?} for output {shape:?}", l2.shape());
        }
        Ok((CpuStorage::F32(y), shape))
    }
}

/// Max pooling of a blocked, non-negative batch (after a ReLU) whose zero border is the
/// padding: a zero there never beats the window's real values, as -inf padding would not.
#[derive(Debug, Clone, Copy)]
struct MaxPool {
    k: usize,
    stride: usize,
}

impl CustomOp1 for MaxPool {
    fn name(&self) -> &'static str {
        "nchwc-max-pool"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let (n, blocks, hp, wp, lanes) = l.shape().dims5()?;
        let (CpuStorage::F32(x), Some((a, b))) = (s, l.contiguous_offsets()) else {
            candle_core::bail!("nchwc max pool: the input must be contiguous f32");
        };
        if lanes != LANES {
            candle_core::bail!("nchwc max pool: blocks of {lanes} channels");
        }
        let (out, dims) = self.run(&x[a..b], (n, blocks, hp, wp), Vec::new())?;
        Ok((CpuStorage::F32(out), blocked_shape(dims)))
    }
}

impl MaxPool {
    /// Output height and width for a padded input of `hp` x `wp`.
    fn out_size(&self, hp: usize, wp: usize) -> (usize, usize) {
        let (k, st) = (self.k, self.stride.max(1));
        (hp.saturating_sub(k) / st + 1, wp.saturating_sub(k) / st + 1)
    }

    /// The pool of a blocked batch of `dims` into `out` (values replaced, allocation reused).
    fn run(&self, x: &[f32], dims: Dims, mut out: Vec<f32>) -> Result<(Vec<f32>, Dims)> {
        let (n, blocks, hp, wp) = dims;
        let (k, st) = (self.k, self.stride);
        if hp < k || wp < k || st == 0 || x.len() != n * blocks * hp * wp * LANES {
            candle_core::bail!("nchwc max pool: window {k} stride {st} on {dims:?}");
        }
        let (oh, ow) = self.out_size(hp, wp);
        let len = n * blocks * oh * ow * LANES;
        out.clear();
        if len == 0 {
            return Ok((out, (n, blocks, oh, ow)));
        }
        // Not zeroed first: every element is written by exactly one unit (see `unwritten`).
        let dst = OutPtr::over(unwritten(&mut out, len));
        let bands = oh.div_ceil(POOL_BAND_ROWS);
        let vector = dispatch::vector();
        // Units in (image, band, block) order: each thread's contiguous share is the rows of
        // every block that the stem before it wrote on the same thread (its units are rows of
        // one group of all four blocks), not half the blocks over every row, half of which
        // the other core wrote.
        units::for_each(n * bands * blocks, |u| {
            let (block, band, image) = (u % blocks, u / blocks % bands, u / (blocks * bands));
            let i = image * blocks + block;
            let src = &x[i * hp * wp * LANES..(i + 1) * hp * wp * LANES];
            let (r0, r1) = (oh * band / bands, oh * (band + 1) / bands);
            let plane = Plane {
                ow,
                wp,
                k,
                st,
                row0: r0,
            };
            let plane_out = dst.image(i, oh * ow * LANES);
            // SAFETY: rows r0..r1 <= oh of plane i, which `image` checked lies inside `dst`;
            // no other unit writes them.
            let d = unsafe {
                std::slice::from_raw_parts_mut(
                    plane_out.ptr.add(r0 * ow * LANES),
                    (r1 - r0) * ow * LANES,
                )
            };
            match vector {
                // SAFETY: the CPU has the backend `dispatch` reports.
                Some(v) => unsafe {
                    simd::run(
                        v,
                        PoolPlane {
                            g: &plane,
                            src,
                            dst: d,
                        },
                    )
                },
                None => max_pool_plane(&plane, src, d),
            }
        });
        // SAFETY: the units cover every (image, block, band), each writing all of its rows.
        unsafe { out.set_len(len) };
        Ok((out, (n, blocks, oh, ow)))
    }
}

/// Output rows per unit of the blocked max pool.
const POOL_BAND_ROWS: usize = 4;

/// Rows of one block's plane of a max pool from `row0` on: output width, padded input
/// width, window, stride.
struct Plane {
    ow: usize,
    wp: usize,
    k: usize,
    st: usize,
    row0: usize,
}

/// Max of each window, 16 channels at a time.
fn max_pool_plane(g: &Plane, src: &[f32], dst: &mut [f32]) {
    for (o, d) in dst.chunks_exact_mut(LANES).enumerate() {
        let (oy, ox) = (g.row0 + o / g.ow, o % g.ow);
        let mut m = [f32::NEG_INFINITY; LANES];
        for ky in 0..g.k {
            for kx in 0..g.k {
                let at = ((oy * g.st + ky) * g.wp + ox * g.st + kx) * LANES;
                for (m, &v) in m.iter_mut().zip(&src[at..at + LANES]) {
                    *m = m.max(v);
                }
            }
        }
        d.copy_from_slice(&m);
    }
}

/// [`max_pool_plane`] on registers, one `max` per window tap and register (the crate's
/// baseline SSE2 build would take four per 16 values).
struct PoolPlane<'a> {
    g: &'a Plane,
    src: &'a [f32],
    dst: &'a mut [f32],
}

impl Body for PoolPlane<'_> {
    type Out = ();

    #[inline(always)]
    unsafe fn run<S: Simd>(self) {
        let PoolPlane { g, src, dst } = self;
        let rows = dst.len() / LANES / g.ow;
        let last = g.row0 + rows;
        // Every window read below lies inside the plane (the caller derived oh and ow from it).
        assert!(
            rows == 0
                || ((last - 1) * g.st + g.k - 1) * g.wp * LANES + ((g.ow - 1) * g.st + g.k) * LANES
                    <= src.len(),
            "max pool window out of bounds"
        );
        let (s, d) = (src.as_ptr(), dst.as_mut_ptr());
        for oy in g.row0..last {
            let out_row = (oy - g.row0) * g.ow;
            for ox in 0..g.ow {
                for v in (0..LANES).step_by(S::W) {
                    // SAFETY: inside `src` by the assertion above, inside `dst` as
                    // (oy - row0) * ow + ox < dst.len() / LANES; the CPU has `S` (`run`'s
                    // contract).
                    unsafe {
                        let mut m = S::splat(f32::NEG_INFINITY);
                        for ky in 0..g.k {
                            let row = (oy * g.st + ky) * g.wp + ox * g.st;
                            for kx in 0..g.k {
                                m = S::max(m, S::load(s.add((row + kx) * LANES + v)));
                            }
                        }
                        S::store(d.add((out_row + ox) * LANES + v), m);
                    }
                }
            }
        }
    }
}

/// `MaxPool2d(k, stride, pad)` on a blocked batch carrying a zero border of `pad`; its values
/// must be non-negative (the output of a ReLU).
pub fn max_pool(x: &Tensor, k: usize, stride: usize) -> Result<Tensor> {
    x.contiguous()?.apply_op1_no_bwd(&MaxPool { k, stride })
}

/// [`max_pool`] on a blocked batch of `dims` outside candle, into `out` (allocation reused).
pub fn max_pool_run(
    x: &[f32],
    dims: Dims,
    k: usize,
    stride: usize,
    out: Vec<f32>,
) -> Result<(Vec<f32>, Dims)> {
    MaxPool { k, stride }.run(x, dims, out)
}

/// Values of [`max_pool_run`]'s output for an input of `dims`.
pub fn max_pool_len((n, blocks, hp, wp): Dims, k: usize, stride: usize) -> usize {
    let (oh, ow) = MaxPool { k, stride }.out_size(hp, wp);
    n * blocks * oh * ow * LANES
}

/// Values of [`pad_planar_run`]'s output for an input of `dims`.
pub fn pad_planar_len((n, c, h, w): Dims, p: usize) -> usize {
    n * c * (h + 2 * p) * (w + 2 * p)
}

/// The (N, blocks, Hp, Wp, 16) shape of blocked `dims`.
pub(super) fn blocked_shape((n, blocks, h, w): Dims) -> Shape {
    Shape::from((n, blocks, h, w, LANES))
}

/// `f` on the values and dims of a contiguous f32 (N, C, H, W) tensor on the CPU: several
/// blocked layers run as one step on plain values.
pub fn on_planar<T>(x: &Tensor, f: impl FnOnce(&[f32], Dims) -> Result<T>) -> Result<T> {
    let x = x.contiguous()?;
    let dims = x.dims4()?;
    let (storage, layout) = x.storage_and_layout();
    let (candle_core::Storage::Cpu(CpuStorage::F32(values)), Some((a, b))) =
        (&*storage, layout.contiguous_offsets())
    else {
        candle_core::bail!("nchwc: the input must be contiguous f32 on the CPU");
    };
    f(&values[a..b], dims)
}

/// Zero padding of `p` around each plane of a planar (N, C, H, W) batch, in one pass (candle's
/// `pad_with_zeros` copies the whole batch once per axis): the stem's input.
pub fn pad_planar(x: &Tensor, p: usize) -> Result<Tensor> {
    x.contiguous()?.apply_op1_no_bwd(&PadPlanar(p))
}

/// [`pad_planar`] on values of `dims` outside candle, into `out` (allocation reused).
pub fn pad_planar_run(
    x: &[f32],
    dims: Dims,
    p: usize,
    mut out: Vec<f32>,
) -> Result<(Vec<f32>, Dims)> {
    let (n, c, h, w) = dims;
    if x.len() != n * c * h * w {
        candle_core::bail!("pad: {} values for {dims:?}", x.len());
    }
    let (hp, wp) = (h + 2 * p, w + 2 * p);
    out.clear();
    out.resize(pad_planar_len(dims, p), 0.0);
    if w > 0 {
        units::for_chunks_mut(
            &mut out,
            hp * wp,
            || (),
            |_, i, dst| {
                let src = &x[i * h * w..(i + 1) * h * w];
                for (y, row) in src.chunks_exact(w).enumerate() {
                    let at = (y + p) * wp + p;
                    dst[at..at + w].copy_from_slice(row);
                }
            },
        );
    }
    Ok((out, (n, c, hp, wp)))
}

struct PadPlanar(usize);

impl CustomOp1 for PadPlanar {
    fn name(&self) -> &'static str {
        "pad-planar"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let (CpuStorage::F32(x), Some((a, b))) = (s, l.contiguous_offsets()) else {
            candle_core::bail!("pad: the input must be contiguous f32");
        };
        let (out, dims) = pad_planar_run(&x[a..b], l.shape().dims4()?, self.0, Vec::new())?;
        Ok((CpuStorage::F32(out), Shape::from(dims)))
    }
}

/// The (N, C) means over H and W and the (N, C, H, W) map of blocked values of `dims` without
/// border, in one pass over the planes split between the threads (a copy of the whole map
/// first, then two passes on one thread, took 2.1-2.3 ms of a batch-8 ResNet50 pass).
pub fn unblock(x: &[f32], (n, blocks, h, w): Dims) -> Result<(Tensor, Tensor)> {
    let plane = LANES * h * w;
    if plane == 0 || x.len() != n * blocks * plane {
        candle_core::bail!("nchwc: {} values for {:?}", x.len(), (n, blocks, h, w));
    }
    let (mut map, mut means) = (Vec::new(), Vec::new());
    let (to_map, to_means) = (
        OutPtr::over(unwritten(&mut map, x.len())),
        OutPtr::over(unwritten(&mut means, n * blocks * LANES)),
    );
    // On the kernels' units rather than rayon's iterators: ResNet50's last map (400 KB) took
    // 66-113 us on rayon's, 44-72 us on the units (timed in one process, a busy Zen 5).
    units::for_each(n * blocks, |i| {
        let (dst, mean) = (to_map.image(i, plane), to_means.image(i, LANES));
        let mut sums = [0f32; LANES];
        for (p, px) in x[i * plane..(i + 1) * plane]
            .chunks_exact(LANES)
            .enumerate()
        {
            for (l, &v) in px.iter().enumerate() {
                // SAFETY: l * h * w + p < plane, the length of `dst` (`image` checked it lies
                // inside the map); no other unit writes plane i.
                unsafe { *dst.ptr.add(l * h * w + p) = v };
                sums[l] += v;
            }
        }
        for (l, s) in sums.iter().enumerate() {
            // SAFETY: l < LANES, the length of `mean`, written by this unit alone.
            unsafe { *mean.ptr.add(l) = s / (h * w) as f32 };
        }
    });
    // SAFETY: the units wrote every plane of the map whole and every image's means.
    unsafe {
        map.set_len(x.len());
        means.set_len(n * blocks * LANES);
    }
    let cpu = &candle_core::Device::Cpu;
    Ok((
        Tensor::from_vec(means, (n, blocks * LANES), cpu)?,
        Tensor::from_vec(map, (n, blocks * LANES, h, w), cpu)?,
    ))
}

/// (N, C, H, W) -> (N, C/16, H + 2 border, W + 2 border, 16) with a zero border.
pub fn from_nchw(x: &Tensor, border: usize) -> Result<Tensor> {
    let (n, c, h, w) = x.dims4()?;
    if c % LANES != 0 {
        candle_core::bail!("nchwc: {c} channels are not a multiple of {LANES}");
    }
    x.reshape((n, c / LANES, LANES, h, w))?
        .permute((0, 1, 3, 4, 2))?
        .pad_with_zeros(2, border, border)?
        .pad_with_zeros(3, border, border)?
        .contiguous()
}

/// (N, C/16, H, W, 16) without border -> (N, C, H, W).
pub fn to_nchw(x: &Tensor) -> Result<Tensor> {
    let (n, blocks, h, w, lanes) = x.dims5()?;
    if lanes != LANES {
        candle_core::bail!("nchwc: blocks of {lanes} channels, expected {LANES}");
    }
    let values = x.contiguous()?.flatten_all()?.to_vec1::<f32>()?;
    Ok(unblock(&values, (n, blocks, h, w))?.1)
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use candle_core::Device;

    thread_local! {
        /// The backend layers built on this thread are packed for (see [`built_for`]).
        pub(super) static FORCED: std::cell::Cell<Option<Vector>> =
            const { std::cell::Cell::new(None) };
        /// The whole-depth limit layers built on this thread get (see [`built_whole`]).
        pub(super) static WHOLE: std::cell::Cell<Option<usize>> =
            const { std::cell::Cell::new(None) };
    }

    /// `build()` with `key` set to `value` on this thread, as it was again after.
    fn built_with<V: Copy + 'static, T>(
        key: &'static std::thread::LocalKey<std::cell::Cell<Option<V>>>,
        value: V,
        build: impl FnOnce() -> T,
    ) -> T {
        let before = key.replace(Some(value));
        let made = build();
        key.set(before);
        made
    }

    /// `build()` with every layer it makes on this thread packed for `vector` (which the CPU
    /// must have): the tests run each backend's layout and tiles.
    pub(crate) fn built_for<T>(vector: Vector, build: impl FnOnce() -> T) -> T {
        built_with(&FORCED, vector, build)
    }

    /// `build()` with every layer it makes on this thread running groups of up to `bytes`
    /// of weights whole and deeper ones in chunks: the tests run both ways on any CPU.
    pub(crate) fn built_whole<T>(bytes: usize, build: impl FnOnce() -> T) -> T {
        built_with(&WHOLE, bytes, build)
    }

    /// The largest absolute difference, NaN counting as infinite.
    pub(crate) fn max_abs_diff(a: &Tensor, b: &Tensor) -> f32 {
        let d = (a - b).unwrap().abs().unwrap().flatten_all().unwrap();
        d.to_vec1::<f32>()
            .unwrap()
            .into_iter()
            .map(|v| if v.is_nan() { f32::INFINITY } else { v })
            .fold(0.0, f32::max)
    }

    /// relu(conv2d(x) + bias (+ a random residual)) by candle, and that residual.
    pub(crate) fn reference(
        x: &Tensor,
        weight: &Tensor,
        bias: &Tensor,
        (pad, stride): (usize, usize),
        with_residual: bool,
    ) -> (Tensor, Option<Tensor>) {
        let c_out = bias.dim(0).unwrap();
        let mut want = x
            .conv2d(weight, pad, stride, 1, 1)
            .unwrap()
            .broadcast_add(&bias.reshape((1, c_out, 1, 1)).unwrap())
            .unwrap();
        let residual =
            with_residual.then(|| Tensor::randn(0f32, 1., want.dims(), x.device()).unwrap());
        if let Some(r) = &residual {
            want = (want + r).unwrap();
        }
        (want.relu().unwrap(), residual)
    }

    /// Every geometry ResNet50 uses, on ragged sizes: the blocked convolution against candle's.
    #[test]
    fn direct_convolution_matches_candle_on_every_geometry() {
        let vectors = dispatch::supported_vectors();
        if vectors.is_empty() {
            eprintln!("SKIPPED: no vector backend on this CPU, the kernel is never used here");
            return;
        }
        for vector in vectors {
            every_geometry(vector, false);
            // The deep cases below in chunks, and every case whole, whatever this CPU's L2.
            built_whole(40 << 10, || every_geometry(vector, false));
            built_whole(usize::MAX, || every_geometry(vector, false));
        }
    }

    /// The same geometries on the bf16 tiles, against candle's convolution of the inputs and
    /// weights rounded to bf16 (the values the tiles multiply): what is left is f32 rounding.
    #[test]
    fn bf16_convolution_matches_candle_on_the_rounded_values() {
        if !dispatch::avx512_bf16() {
            eprintln!("SKIPPED: no AVX512-BF16 on this CPU, the bf16 tiles never run here");
            return;
        }
        every_geometry(Vector::Avx512, true);
        built_whole(40 << 10, || every_geometry(Vector::Avx512, true));
    }

    fn every_geometry(vector: Vector, bf16: bool) {
        let round = |t: Tensor| {
            if bf16 {
                t.to_dtype(candle_core::DType::BF16)
                    .unwrap()
                    .to_dtype(candle_core::DType::F32)
                    .unwrap()
            } else {
                t
            }
        };
        let dev = Device::Cpu;
        // (c_in, c_out, kernel, stride, pad, planar, out_border, h, w, residual)
        let cases = [
            (32, 64, 1, 1, 0, false, 0, 9, 13, false),
            (32, 128, 1, 1, 0, false, 1, 7, 8, false),
            (48, 64, 1, 2, 0, false, 0, 11, 14, false),
            (16, 64, 3, 1, 1, false, 0, 10, 17, true),
            (32, 64, 3, 2, 1, false, 0, 14, 15, false),
            (3, 64, 7, 2, 3, true, 1, 23, 30, false),
            (64, 192, 1, 1, 0, false, 0, 5, 7, true),
            (16, 64, 1, 1, 0, false, 2, 3, 2, true),
            (3, 64, 3, 1, 1, true, 0, 4, 6, false),
            // Weights packed in groups of 2 blocks, on a narrow and a wide map.
            (512, 64, 3, 1, 1, false, 1, 5, 6, true),
            (512, 128, 3, 2, 1, false, 0, 9, 20, false),
            // Deep weights (walked in chunks of blocks when the limit is 40 KB, ragged:
            // 6 + 6 + 4), over a band of pixels crossing row ends with a border, and over
            // bands of rows.
            (256, 64, 1, 1, 0, false, 1, 7, 9, true),
            (320, 64, 1, 2, 0, false, 0, 9, 11, true),
            (64, 64, 1, 1, 0, false, 1, 20, 9, false),
        ];
        for (i, (c_in, c_out, k, s, pad, planar, ob, h, w, with_res)) in
            cases.into_iter().enumerate()
        {
            let g = Geometry {
                c_in,
                c_out,
                kernel: k,
                stride: s,
                pad,
                planar,
                out_border: ob,
            };
            let weight = Tensor::randn(0f32, 0.2, (c_out, c_in, k, k), &dev).unwrap();
            let bias = Tensor::randn(0f32, 0.5, c_out, &dev).unwrap();
            let conv = built_for(vector, || {
                let w: Vec<f32> = weight.flatten_all().unwrap().to_vec1().unwrap();
                if bf16 {
                    DirectConv::new_bf16(g, &w, bias.to_vec1().unwrap())
                } else {
                    DirectConv::new(g, &w, bias.to_vec1().unwrap())
                }
            })
            .unwrap();
            // The planar stem has no bf16 tile: it stays f32.
            assert_eq!(conv.is_bf16(), bf16 && !planar, "case {i}");
            let weight = if conv.is_bf16() {
                round(weight)
            } else {
                weight
            };
            let x = Tensor::randn(0f32, 1., (2, c_in, h, w), &dev).unwrap();
            let x = if conv.is_bf16() { round(x) } else { x };
            let (want, residual) = reference(&x, &weight, &bias, (pad, s), with_res);
            let input = if planar {
                x.pad_with_zeros(2, pad, pad)
                    .unwrap()
                    .pad_with_zeros(3, pad, pad)
                    .unwrap()
            } else {
                from_nchw(&x, pad).unwrap()
            };
            let res = residual.map(|r| from_nchw(&r, ob).unwrap());
            let got = conv.forward(&input, Act::Relu, res.as_ref()).unwrap();
            if let Some(r) = &res {
                // The same sum written over the residual's own buffer.
                let (gd, rd) = (got.dims5().unwrap(), input.dims5().unwrap());
                let (in_place, dims) = conv
                    .run(
                        &input.flatten_all().unwrap().to_vec1().unwrap(),
                        (rd.0, rd.1, rd.2, rd.3),
                        Act::Relu,
                        Residual::InPlace,
                        r.flatten_all().unwrap().to_vec1().unwrap(),
                    )
                    .unwrap();
                assert_eq!(dims, (gd.0, gd.1, gd.2, gd.3), "case {i}");
                let separate: Vec<f32> = got.flatten_all().unwrap().to_vec1().unwrap();
                assert!(in_place == separate, "case {i}: in place differs");
            }
            let (_, _, gh, gw, _) = got.dims5().unwrap();
            let (_, _, oh, ow) = want.dims4().unwrap();
            assert_eq!((gh, gw), (oh + 2 * ob, ow + 2 * ob), "case {i}");
            // The border is zero; the interior is the convolution.
            let interior = got.narrow(2, ob, oh).unwrap().narrow(3, ob, ow).unwrap();
            let err = max_abs_diff(&to_nchw(&interior.contiguous().unwrap()).unwrap(), &want);
            // f32 rounding grows with the depth of the sum (~sqrt(K) ulps of its size).
            let tol = 2e-5 * ((c_in * k * k) as f32).sqrt();
            assert!(
                err < tol,
                "{vector:?} case {i} {g:?}: {err} (tolerance {tol})"
            );
            let abs_sum =
                |t: &Tensor| -> f32 { t.abs().unwrap().sum_all().unwrap().to_scalar().unwrap() };
            let (total, inner) = (abs_sum(&got), abs_sum(&interior));
            assert!(
                (total - inner).abs() < 1e-3 * total.max(1.0),
                "case {i}: border not zero"
            );
        }
    }

    /// A deep layer walked in chunks of its depth, the partial sums through the output, adds
    /// the same products in the same order as one whole-depth pass: the same bits, so
    /// replicas whose CPUs have different L2 sizes answer alike.
    #[test]
    fn chunked_and_whole_depth_give_the_same_bits() {
        let dev = Device::Cpu;
        for vector in dispatch::supported_vectors() {
            for (c_in, k, s, pad, ob) in [(256, 1, 1, 0, 1), (192, 3, 2, 1, 0)] {
                let g = Geometry {
                    c_in,
                    c_out: 64,
                    kernel: k,
                    stride: s,
                    pad,
                    planar: false,
                    out_border: ob,
                };
                let w: Vec<f32> = Tensor::randn(0f32, 0.2, (64, c_in, k, k), &dev)
                    .unwrap()
                    .flatten_all()
                    .unwrap()
                    .to_vec1()
                    .unwrap();
                let bias: Vec<f32> = Tensor::randn(0f32, 0.5, 64, &dev)
                    .unwrap()
                    .to_vec1()
                    .unwrap();
                let x = from_nchw(
                    &Tensor::randn(0f32, 1., (1, c_in, 9, 11), &dev).unwrap(),
                    pad,
                )
                .unwrap();
                let run = |limit: usize| {
                    let conv = built_whole(limit, || {
                        built_for(vector, || DirectConv::new(g, &w, bias.clone()))
                    })
                    .unwrap();
                    let y = conv.forward(&x, Act::Relu, None).unwrap();
                    y.flatten_all().unwrap().to_vec1::<f32>().unwrap()
                };
                let (chunked, whole) = (run(16 << 10), run(usize::MAX));
                assert_eq!(chunked.len(), whole.len());
                assert!(
                    chunked
                        .iter()
                        .zip(&whole)
                        .all(|(a, b)| a.to_bits() == b.to_bits()),
                    "{vector:?} {g:?}: chunked and whole differ"
                );
            }
        }
    }

    #[test]
    fn buffers_hand_out_the_last_that_fits_and_keep_a_few() {
        let buffers = Buffers::default();
        assert_eq!(
            buffers.take(10).capacity(),
            0,
            "an empty pool hands out a new buffer"
        );
        for size in 1..=10 {
            let mut b = Vec::with_capacity(size * 100);
            b.push(1.0);
            buffers.give(b);
        }
        // Ten given, eight kept: the two smallest (100 and 200) were dropped.
        let fits = buffers.take(250);
        assert!(
            fits.capacity() >= 1000 && fits.is_empty(),
            "the last one given fits"
        );
        buffers.give(Vec::with_capacity(300));
        assert!(
            buffers.take(250).capacity() < 400,
            "the one given back last, once it fits"
        );
        assert!(
            buffers.take(5000).capacity() >= 900,
            "none fits: the largest"
        );
        let mut kept = Vec::new();
        loop {
            let b = buffers.take(0);
            if b.capacity() == 0 {
                break;
            }
            assert!(b.is_empty());
            kept.push(b.capacity());
        }
        assert_eq!(kept.len(), KEPT_BUFFERS - 2);
        assert!(
            kept.iter().all(|&c| c >= 300),
            "the smallest were dropped: {kept:?}"
        );
    }

    #[test]
    fn blocked_max_pool_matches_the_planar_one_after_a_relu() {
        let dev = Device::Cpu;
        // Output rows 6 (two bands of 3), 12 (three of 4) and 3 (one band).
        for shape in [(2, 32, 11, 12), (1, 64, 23, 9), (3, 16, 5, 5)] {
            let x = Tensor::randn(0f32, 1., shape, &dev)
                .unwrap()
                .relu()
                .unwrap();
            let want = super::super::conv::max_pool2d(&x, 3, 2, 1).unwrap();
            let got = to_nchw(&max_pool(&from_nchw(&x, 1).unwrap(), 3, 2).unwrap()).unwrap();
            assert_eq!(got.dims(), want.dims(), "{shape:?}");
            assert_eq!(max_abs_diff(&got, &want), 0.0, "{shape:?}");
        }
    }

    #[test]
    fn padding_pooling_and_layout_changes_match_candle() {
        let dev = Device::Cpu;
        let x = Tensor::randn(0f32, 1., (2, 32, 5, 7), &dev).unwrap();
        let padded = x
            .pad_with_zeros(2, 3, 3)
            .unwrap()
            .pad_with_zeros(3, 3, 3)
            .unwrap();
        assert_eq!(max_abs_diff(&pad_planar(&x, 3).unwrap(), &padded), 0.0);
        let blocked = from_nchw(&x, 0).unwrap();
        assert_eq!(max_abs_diff(&to_nchw(&blocked).unwrap(), &x), 0.0);
        let mean = x.mean((2, 3)).unwrap();
        let values = blocked.flatten_all().unwrap().to_vec1().unwrap();
        let (means, map) = unblock(&values, (2, 2, 5, 7)).unwrap();
        assert!(max_abs_diff(&means, &mean) < 1e-6);
        assert_eq!(max_abs_diff(&map, &x), 0.0);
        assert!(unblock(&values[1..], (2, 2, 5, 7)).is_err());
    }

    #[test]
    fn unsupported_shapes_and_mismatched_inputs_are_refused() {
        if dispatch::products().is_none() {
            return;
        }
        let g = Geometry {
            c_in: 16,
            c_out: 48,
            kernel: 1,
            stride: 1,
            pad: 0,
            planar: false,
            out_border: 0,
        };
        assert!(DirectConv::new(g, &[0.0; 16 * 48], vec![0.0; 48]).is_err());
    }
}

#[cfg(test)]
mod speed {
    use super::*;

    /// One tile kernel on operands that sit in L1 (16 input blocks, a 1x1 kernel), on one
    /// thread: what the kernel reaches before memory has a say. A measurement, not a check:
    /// `cargo test --release --lib tile_alone -- --ignored --nocapture`.
    #[test]
    #[ignore]
    fn tile_alone() {
        for vector in dispatch::supported_vectors() {
            alone(vector);
        }
    }

    fn alone(vector: Vector) {
        // 16 blocks: weights 64 KB (L1 and L2); 64: 256 KB; 256: 1 MB (L2).
        for blocks in [16, 64, 256] {
            let x = vec![Lanes([0.01; LANES]); blocks * 16];
            let w = vec![Lanes([0.001; LANES]); blocks * LANES * GROUP];
            let bias = [0f32; GROUP * LANES];
            let mut out = vec![Lanes([0.0; LANES]); GROUP * 16];
            let t = Tile {
                blocks,
                block_stride: 16 * LANES,
                row_stride: 16 * LANES,
                px_stride: LANES,
                kernel: 1,
                w_step: GROUP * LANES,
                prefetch_per_tap: 0,
                plane_out: 16 * LANES,
                act: Act::Relu,
                accumulate: false,
                wrap: usize::MAX,
                skip: 0,
            };
            let args = TileArgs {
                t: &t,
                x: x.as_ptr().cast::<f32>(),
                w: w.as_ptr().cast::<f32>(),
                bias: bias.as_ptr(),
                res: std::ptr::null(),
                out: out.as_mut_ptr().cast::<f32>(),
                pf: x.as_ptr().cast::<f32>(),
            };
            let reps = 3_200_000 / blocks;
            let mut line = format!("{vector:?}, {blocks} input blocks:");
            let tiles: &[(&str, usize, usize)] = match vector {
                Vector::Avx512 => &[
                    ("4x16 by 6", 4, 6),
                    ("2x16 by 8", 2, 8),
                    ("2x16 by 7", 2, 7),
                ],
                Vector::Avx2 => &[
                    ("1x16 by 6", 1, 6),
                    ("1x16 by 4", 1, 4),
                    ("2x16 by 3", 2, 3),
                    ("2x16 by 2", 2, 2),
                ],
            };
            for &(name, blocks_out, px) in tiles {
                let macs = blocks_out * px;
                let mut best = f64::MAX;
                for _ in 0..5 {
                    let start = std::time::Instant::now();
                    for _ in 0..reps {
                        // SAFETY: the CPU has `vector`; the operands hold what the tile reads.
                        unsafe { run_tile(vector, (blocks_out, px, LANES), args) };
                    }
                    best = best.min(start.elapsed().as_secs_f64());
                }
                let flops = (reps * blocks * LANES * macs * LANES * 2) as f64;
                line += &format!(" {name} {:.0} GFLOP/s", flops / best / 1e9);
            }
            println!("{line}");
        }
    }
}
