//! Winograd F(2x2, 3x3) and F(4x4, 3x3) on the NCHWc layout: ResNet50's and XFeat's stride-1
//! 3x3 convolutions with 2.25x or 4x fewer multiplications than the direct kernel.
//!
//! Every (m + 2) x (m + 2) input tile d (tiles overlap by 2) becomes V = Bt d B and every 3x3
//! filter g, once at load, U = G g Gt; an m x m output tile is At (sum over input channels of
//! U * V) A. The sum over channels of each of the (m + 2)^2 element-wise products is a 1x1
//! convolution over the tiles, so they run as one [`DirectConv`] with a weight set per
//! transform point ([`DirectConv::products`]): the same blocked kernel, on each chunk's
//! (points, C/16, tiles) transformed values. Only the transforms are new code, one pair per
//! form.
//!
//! The direct kernel already runs these layers near the core's peak (BENCHMARKS.md, issue 5), so
//! fewer multiplications is what is left to gain; the price is the transformed maps (4x the
//! input's size for F(2x2), 2.25x for F(4x4), kept in L2 by doing one chunk of tiles at a time)
//! and weights 16/9 or 4x the size, which come from memory on a batch-1 pass (ResNet50's last
//! stage reads 2 x 16.8 MB of them in F(2x2)): F(4x4) only where they stay small
//! ([`F4_MAX_WEIGHT_BYTES`]).

use super::base::Act;
use super::base::OutPtr;
use super::nchwc::{
    Buffers, Dims, DirectConv, GROUP, Geometry, LANES, Residual, Unsupported, forward_op,
};
use super::simd::{self, Body, Simd};

/// Which Winograd form a layer runs: F(m x m, 3x3), an m x m output tile from an
/// (m + 2) x (m + 2) input tile.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Form {
    /// F(2x2, 3x3): 16 products per 4 outputs (2.25x fewer multiplications than direct),
    /// transformed weights 16/9 the direct ones.
    F2,
    /// F(4x4, 3x3): 36 products per 16 outputs (4x fewer), transformed weights 4x the direct
    /// ones and the transforms' constants up to 8 (a little more rounding; tested).
    F4,
}

impl Form {
    /// Output pixels per tile side.
    pub fn m(self) -> usize {
        match self {
            Form::F2 => 2,
            Form::F4 => 4,
        }
    }

    /// Points of a transformed tile: (m + 2)^2.
    pub fn points(self) -> usize {
        (self.m() + 2) * (self.m() + 2)
    }
}

/// A stride-1, padding-1 3x3 convolution with its batch norm folded in, as Winograd F(2x2, 3x3)
/// or F(4x4, 3x3).
#[derive(Debug, Clone)]
pub struct Winograd {
    g: Geometry,
    form: Form,
    /// U = G g Gt of every (c_out, c_in) filter: point p's matrix is weight set p of a 1x1
    /// convolution without bias.
    products: DirectConv,
    /// One bias per output channel, added after the output transform.
    bias: Vec<f32>,
}

/// The largest transformed weights of a layer on F(4x4, 3x3) (64 and 128 channels: 0.6 and
/// 2.4 MB), measured alone on two Zen 5 threads (`resnet50_layers_alone`,
/// `xfeat_layers_blocked`, three and two runs): ResNet50's 56x56 layer 190-209 us against
/// F(2x2)'s 274-321, 28x28 179-220 against 243-250, XFeat's 60x80 layer 257-287 against
/// 422-452; the 14x14 layer of 256 channels (9.4 MB) level, 238-253 against 236-244, and the 7x7
/// one (38 MB) behind, 304-344 against 292-299: past this the 4x larger weights, which come from
/// memory at batch 1, cost what the multiplications save.
const F4_MAX_WEIGHT_BYTES: usize = 4 << 20;

/// Each unit's transformed input and output together stay below this, to sit in its core's L2
/// (2 MB per core here) beside the weights streaming through: ResNet50's 14x14 layer at batch 1
/// is then one chunk per half of its output channels (1.2 MB), each thread reading half of its
/// weights (at 1 MB it was two chunks of each half, and layer3 took 9.7 rather than 9.2 ms).
const CHUNK_BYTES: usize = 5 << 18;
/// Transformed weights above this are split between threads by output channels rather than by
/// tiles (each thread then reads its share of them, not all): ResNet50's 14x14 layers, 4 MB.
const PART_BYTES: usize = 2 << 20;

impl Winograd {
    /// Whether `g` has a Winograd form here: a blocked 3x3 convolution of stride 1, padding 1.
    pub fn suits(g: &Geometry) -> bool {
        g.kernel == 3 && g.stride == 1 && g.pad == 1 && !g.planar
    }

    /// Transforms a folded (c_out, c_in, 3, 3) weight and keeps its bias, in the form
    /// [`Winograd::form_for`] picks.
    pub fn new(g: Geometry, weight: &[f32], bias: Vec<f32>) -> Result<Self, Unsupported> {
        Self::with_form(g, Self::form_for(&g), weight, bias)
    }

    /// The form a layer of `g` runs: F(4x4) where its transformed weights stay within
    /// [`F4_MAX_WEIGHT_BYTES`], else F(2x2).
    pub fn form_for(g: &Geometry) -> Form {
        if Form::F4.points() * g.c_in * g.c_out * size_of::<f32>() <= F4_MAX_WEIGHT_BYTES {
            Form::F4
        } else {
            Form::F2
        }
    }

    /// [`Winograd::new`] with its products on bf16 tiles where the CPU has them
    /// ([`DirectConv::with_sets_bf16`]; the transforms stay f32), always in F(2x2): F(4x4)'s
    /// transforms amplify the products' rounding, 6e-2 of the output's largest value against
    /// F(2x2)'s 4.6e-3 (`winograd_in_bf16_stays_within_bf16_rounding`).
    pub fn new_bf16(g: Geometry, weight: &[f32], bias: Vec<f32>) -> Result<Self, Unsupported> {
        Self::with_precision(g, Form::F2, weight, bias, true)
    }

    /// [`Winograd::new`] in a given form.
    pub fn with_form(
        g: Geometry,
        form: Form,
        weight: &[f32],
        bias: Vec<f32>,
    ) -> Result<Self, Unsupported> {
        Self::with_precision(g, form, weight, bias, false)
    }

    /// [`Winograd::with_form`], its products in bf16 when `bf16`.
    pub fn with_precision(
        g: Geometry,
        form: Form,
        weight: &[f32],
        bias: Vec<f32>,
        bf16: bool,
    ) -> Result<Self, Unsupported> {
        if bf16 && form == Form::F4 {
            return Err(Unsupported(
                "winograd: F(4x4) rounds too much for bf16 products".into(),
            ));
        }
        if !Self::suits(&g) {
            return Err(Unsupported(format!(
                "winograd: no F(2x2, 3x3) form for {g:?}"
            )));
        }
        if weight.len() != g.c_out * g.c_in * 9 || bias.len() != g.c_out {
            return Err(Unsupported(format!(
                "winograd: {} weights and {} biases for {g:?}",
                weight.len(),
                bias.len()
            )));
        }
        let mut sets = vec![vec![0f32; g.c_out * g.c_in]; form.points()];
        for (at, filter) in weight.chunks_exact(9).enumerate() {
            let u = match form {
                Form::F2 => transform_filter(filter).to_vec(),
                Form::F4 => transform_filter_f4(filter).to_vec(),
            };
            for (set, &v) in sets.iter_mut().zip(&u) {
                set[at] = v;
            }
        }
        let sets: Vec<&[f32]> = sets.iter().map(Vec::as_slice).collect();
        let product = Geometry {
            kernel: 1,
            pad: 0,
            out_border: 0,
            ..g
        };
        let products = if bf16 {
            DirectConv::with_sets_bf16(product, &sets, vec![0.0; g.c_out])?
        } else {
            DirectConv::with_sets(product, &sets, vec![0.0; g.c_out])?
        };
        if !products.has_full_groups() {
            return Err(Unsupported(format!(
                "winograd: {g:?} has too many channels"
            )));
        }
        Ok(Self {
            g,
            form,
            products,
            bias,
        })
    }

    /// The layer's form.
    pub fn form(&self) -> Form {
        self.form
    }

    /// Whether its products run on bf16 tiles.
    pub fn is_bf16(&self) -> bool {
        self.products.is_bf16()
    }

    /// The layer's geometry.
    pub fn geometry(&self) -> Geometry {
        self.g
    }

    /// `act(conv(x) + bias (+ residual))` on a blocked batch.
    pub fn forward(
        &self,
        x: &candle_core::Tensor,
        act: Act,
        residual: Option<&candle_core::Tensor>,
    ) -> candle_core::Result<candle_core::Tensor> {
        let buffers = Buffers::default();
        let run = |x: &[f32], dims: Dims, residual: Residual<'_>| {
            self.run(x, dims, act, residual, Vec::new(), &buffers)
        };
        forward_op(x, residual, false, &run)
    }

    /// Values of the output, border included, for an input of `dims`.
    pub fn out_len(&self, (n, _, hp, wp): Dims) -> usize {
        let ob = self.g.out_border;
        n * self.g.c_out * (hp.saturating_sub(2) + 2 * ob) * (wp.saturating_sub(2) + 2 * ob)
    }

    /// Runs the layer on blocked input values of shape `dims` (N, C/16, H + 2, W + 2), into
    /// `out` like [`DirectConv::run`]; the transformed tiles live in scratch from `buffers`.
    ///
    /// Each image's tiles are cut into chunks, and one thread takes a chunk through all three
    /// steps: its transformed input and products never leave that core's L2 (three passes over
    /// the layer, each split between the threads, cost more than the multiplications saved:
    /// ResNet50's 56x56 layer took 1.2-1.5 ms that way against the direct kernel's 0.9).
    pub fn run(
        &self,
        x: &[f32],
        dims: Dims,
        act: Act,
        residual: Residual<'_>,
        mut out: Vec<f32>,
        buffers: &Buffers,
    ) -> candle_core::Result<(Vec<f32>, Dims)> {
        let g = self.g;
        let (n, blocks, hp, wp) = dims;
        if blocks * LANES != g.c_in || x.len() != n * blocks * hp * wp * LANES || hp < 3 || wp < 3 {
            candle_core::bail!("winograd: input {dims:?} for {g:?}");
        }
        let (h, w) = (hp - 2, wp - 2);
        let (fm, points) = (self.form.m(), self.form.points());
        let (th, tw) = (h.div_ceil(fm), w.div_ceil(fm));
        let ob = g.out_border;
        let out_blocks = g.c_out / LANES;
        let len = self.out_len(dims);
        let in_place = matches!(residual, Residual::InPlace);
        if residual.held(&out).is_some_and(|held| held != len) {
            candle_core::bail!("winograd: residual is not the output's shape");
        }
        let out_dims = (n, out_blocks, h + 2 * ob, w + 2 * ob);
        if !in_place {
            out.clear();
            out.reserve(len);
        }
        // Units of equal size, enough of them to keep every thread busy: an image's output
        // blocks in `parts` (large weights), its tiles in `chunks`.
        let t = th * tw;
        let threads = rayon::current_num_threads().max(1);
        let groups = out_blocks / GROUP;
        let weight_bytes = points * g.c_in * g.c_out * size_of::<f32>();
        let parts = if weight_bytes > PART_BYTES {
            let want = threads.div_ceil(n);
            (1..=want.min(groups))
                .rev()
                .find(|p| groups.is_multiple_of(*p))
                .unwrap_or(1)
        } else {
            1
        };
        let part_blocks = out_blocks / parts;
        let per_tile = points * (blocks + part_blocks) * LANES * size_of::<f32>();
        let most = (CHUNK_BYTES / per_tile).max(1);
        let mut chunks = t.div_ceil(most);
        while !(n * chunks * parts).is_multiple_of(threads) && chunks < t {
            chunks += 1;
        }
        let tc = t.div_ceil(chunks);
        let (v_point, m_point) = (
            point_stride(blocks * tc * LANES),
            point_stride(part_blocks * tc * LANES),
        );
        let (v_unit, m_unit) = (points * v_point, points * m_point);
        let units = n * chunks * parts;
        // Scratch per share of the units (one per thread), not per unit: a share's units run
        // in turn on one thread, so its scratch stays in that thread's L2 (per unit, batch 8's
        // 56x56 layer took 51 MB of it: peak RSS of a batch-8 pass 254 -> 208 MB).
        let slots = threads.min(units);
        let next_slot = std::sync::atomic::AtomicUsize::new(0);
        let mut v = buffers.take(slots * v_unit);
        let mut m = buffers.take(slots * m_unit);
        v.reserve(slots * v_unit);
        m.reserve(slots * m_unit);
        let scratch = (
            OutPtr {
                ptr: v.spare_capacity_mut().as_mut_ptr().cast::<f32>(),
                len: slots * v_unit,
            },
            OutPtr {
                ptr: m.spare_capacity_mut().as_mut_ptr().cast::<f32>(),
                len: slots * m_unit,
            },
        );
        let dst = OutPtr {
            ptr: if in_place {
                out.as_mut_ptr()
            } else {
                out.spare_capacity_mut().as_mut_ptr().cast::<f32>()
            },
            len,
        };
        let residual = match residual {
            Residual::None => None,
            Residual::From(r) => Some(r.as_ptr()),
            Residual::InPlace => Some(dst.ptr.cast_const()),
        };
        let job = Job {
            conv: self,
            x,
            blocks,
            out_blocks,
            hp,
            wp,
            h,
            w,
            th,
            tw,
            ob,
            act,
            residual: residual.map(|ptr| OutPtr {
                ptr: ptr.cast_mut(),
                len,
            }),
        };
        // A share's scratch: slot i of the buffers (a function of the whole `OutPtr`s, which
        // are `Sync`, where a closure would capture their bare pointers), or, for a share
        // beyond the slots (never: `units` makes one share per thread, at most `slots`), its
        // own.
        let take_scratch = || {
            let i = next_slot.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
            let region = |all: &OutPtr, len: usize| OutPtr {
                ptr: all.ptr.wrapping_add(i * len),
                len,
            };
            if i < slots {
                return Scratch {
                    v: region(&scratch.0, v_unit),
                    m: region(&scratch.1, m_unit),
                    _own: (Vec::new(), Vec::new()),
                };
            }
            let mut own = (Vec::with_capacity(v_unit), Vec::with_capacity(m_unit));
            Scratch {
                v: OutPtr {
                    ptr: own.0.as_mut_ptr(),
                    len: v_unit,
                },
                m: OutPtr {
                    ptr: own.1.as_mut_ptr(),
                    len: m_unit,
                },
                _own: own,
            }
        };
        super::units::for_each_init(units, take_scratch, |scratch, u| {
            let (image, part, c) = (u / (chunks * parts), u / chunks % parts, u % chunks);
            let (t0, t1) = (t * c / chunks, t * (c + 1) / chunks);
            let groups = part * groups / parts..(part + 1) * groups / parts;
            // SAFETY: the unit alone uses its share's scratch (its share's units run one after
            // another; a slot inside the buffers as i < slots, or its own) and writes the output
            // pixels of tiles t0..t1 of its image, plus the border beside them; the chunks of an
            // image partition its tiles.
            unsafe { job.chunk(image, t0..t1, groups, scratch.v, scratch.m, dst) };
        });
        // SAFETY: the units' tiles cover every output pixel of every block and image, and the
        // border is written beside the first and last tile of each tile row and above / below
        // the first / last tile. (In place, the buffer held `len` values already.)
        unsafe { out.set_len(len) };
        buffers.give(v);
        buffers.give(m);
        Ok((out, out_dims))
    }
}

/// Floats from one transform point's values to the next in a chunk's scratch, for `len`
/// (a multiple of 16) per point: an odd number of 64-byte lines, one more than `len` when
/// that is even. A tile's 16 or 36 points are written (input transform) and read (output
/// transform) together, and at a multiple of 4 KB apart they all fall into one set of L1
/// (64 sets on the CPUs here, 8 or 12 ways), evicting each other: alone, ResNet50's 7x7
/// layers (32 KB per point) took 9 % longer, its 28x28 ones' 24-tile chunks (12 KB) 15 %
/// (26 % on AVX2; BENCHMARKS.md, 2026-12-24). An odd stride spreads any 64 points over the
/// 64 sets.
fn point_stride(len: usize) -> usize {
    if (len / LANES).is_multiple_of(2) {
        len + LANES
    } else {
        len
    }
}

/// U = G g Gt for one 3x3 filter (row-major), in f64 before rounding: point (i, j) at 4 i + j.
fn transform_filter(g: &[f32]) -> [f32; 16] {
    // G = [[1, 0, 0], [1/2, 1/2, 1/2], [1/2, -1/2, 1/2], [0, 0, 1]].
    let gm = |r: [f64; 3]| {
        [
            r[0],
            (r[0] + r[1] + r[2]) / 2.0,
            (r[0] - r[1] + r[2]) / 2.0,
            r[2],
        ]
    };
    let f = |i: usize| f64::from(g[i]);
    // G g: the columns of g through G, as 4 rows of 3.
    let cols: [[f64; 4]; 3] = std::array::from_fn(|c| gm([f(c), f(3 + c), f(6 + c)]));
    let mut u = [0f32; 16];
    for i in 0..4 {
        let row = gm([cols[0][i], cols[1][i], cols[2][i]]);
        for j in 0..4 {
            u[4 * i + j] = row[j] as f32;
        }
    }
    u
}

/// U = G g Gt of F(4x4, 3x3) for one 3x3 filter, in f64 before rounding: point (i, j) at
/// 6 i + j.
fn transform_filter_f4(g: &[f32]) -> [f32; 36] {
    // G = [[1/4, 0, 0], [-1/6, -1/6, -1/6], [-1/6, 1/6, -1/6], [1/24, 1/12, 1/6],
    //      [1/24, -1/12, 1/6], [0, 0, 1]].
    let gm = |r: [f64; 3]| {
        [
            r[0] / 4.0,
            -(r[0] + r[1] + r[2]) / 6.0,
            -(r[0] - r[1] + r[2]) / 6.0,
            r[0] / 24.0 + r[1] / 12.0 + r[2] / 6.0,
            r[0] / 24.0 - r[1] / 12.0 + r[2] / 6.0,
            r[2],
        ]
    };
    let f = |i: usize| f64::from(g[i]);
    let cols: [[f64; 6]; 3] = std::array::from_fn(|c| gm([f(c), f(3 + c), f(6 + c)]));
    let mut u = [0f32; 36];
    for i in 0..6 {
        let row = gm([cols[0][i], cols[1][i], cols[2][i]]);
        for j in 0..6 {
            u[6 * i + j] = row[j] as f32;
        }
    }
    u
}

/// One share's transformed tiles (`v`) and products (`m`), and the buffers behind them when
/// they are its own rather than a slot of the layer's.
struct Scratch {
    v: OutPtr,
    m: OutPtr,
    _own: (Vec<f32>, Vec<f32>),
}

/// One layer's operands and shape, validated by [`Winograd::run`].
struct Job<'a> {
    conv: &'a Winograd,
    x: &'a [f32],
    blocks: usize,
    out_blocks: usize,
    /// The input's rows and columns, border included.
    hp: usize,
    wp: usize,
    /// The output's, without border.
    h: usize,
    w: usize,
    th: usize,
    tw: usize,
    ob: usize,
    act: Act,
    /// The residual's values (possibly the output buffer itself), the output's length.
    residual: Option<OutPtr>,
}

impl Job<'_> {
    /// Tiles `tiles` of `image` for the output blocks of `groups` (of 4): input transform into
    /// `v`, products into `m`, output transform into `out`.
    ///
    /// # Safety
    /// `v` and `m` hold this chunk's points ([`point_stride`] apart) of blocks x tiles x 16
    /// values each (input and output blocks), `out` the whole output; no other thread touches
    /// them there.
    unsafe fn chunk(
        &self,
        image: usize,
        tiles: std::ops::Range<usize>,
        groups: std::ops::Range<usize>,
        v: OutPtr,
        m: OutPtr,
        out: OutPtr,
    ) {
        let (t0, t1, tc) = (tiles.start, tiles.end, tiles.len());
        let blocks_out = groups.start * GROUP..groups.end * GROUP;
        let part_blocks = blocks_out.len();
        let plane_in = self.hp * self.wp * LANES;
        let (owp, ohp) = (self.w + 2 * self.ob, self.h + 2 * self.ob);
        let plane_out = ohp * owp * LANES;
        let x = &self.x[image * self.blocks * plane_in..][..self.blocks * plane_in];
        let (v_point, m_point) = (
            point_stride(self.blocks * tc * LANES),
            point_stride(part_blocks * tc * LANES),
        );
        assert!(
            t1 <= self.th * self.tw
                && blocks_out.end <= self.out_blocks
                && self.conv.form.points() * v_point <= v.len
                && self.conv.form.points() * m_point <= m.len
                && (image + 1) * self.out_blocks * plane_out <= out.len,
            "winograd: chunk out of bounds"
        );
        let tiles = Tiles {
            t0,
            tc,
            tw: self.tw,
            hp: self.hp,
            wp: self.wp,
            h: self.h,
            w: self.w,
        };
        let vector = self.conv.products.vector();
        // SAFETY: the backend was checked when the products were packed; each step reads and
        // writes inside the regions asserted above (the transforms skip rows and columns past
        // the maps).
        unsafe {
            for b in 0..self.blocks {
                let body = InputTiles {
                    form: self.conv.form,
                    g: &tiles,
                    src: x.as_ptr().add(b * plane_in),
                    out: v.ptr.add(b * tc * LANES),
                    point_stride: v_point,
                };
                simd::run(vector, body);
            }
            self.conv
                .products
                .products((v.ptr, v_point), tc, (m.ptr, m_point), groups);
            let base = image * self.out_blocks * plane_out + (self.ob * owp + self.ob) * LANES;
            for (local, b) in blocks_out.clone().enumerate() {
                let at = base + b * plane_out;
                let body = OutputTiles {
                    form: self.conv.form,
                    g: &tiles,
                    m: m.ptr.add(local * tc * LANES),
                    point_stride: m_point,
                    bias: self.conv.bias.as_ptr().add(b * LANES),
                    res: self
                        .residual
                        .map_or(std::ptr::null(), |r| r.ptr.add(at).cast_const()),
                    act: self.act,
                    out: out.ptr.add(at),
                    row_stride: owp,
                };
                simd::run(vector, body);
            }
        }
        if self.ob > 0 {
            self.border(image, t0, t1, blocks_out, out);
        }
    }

    /// The zero border beside tiles `t0..t1` of `image`: the margins of tile rows that start or
    /// end in the chunk, the rows above the first tile and below the last.
    fn border(
        &self,
        image: usize,
        t0: usize,
        t1: usize,
        blocks: std::ops::Range<usize>,
        out: OutPtr,
    ) {
        let (owp, ohp) = (self.w + 2 * self.ob, self.h + 2 * self.ob);
        let plane_out = ohp * owp * LANES;
        let zero = |b: usize, row: usize, c0: usize, c1: usize| {
            let at = ((image * self.out_blocks + b) * plane_out) + (row * owp + c0) * LANES;
            // SAFETY: inside block b of this image's output (row < ohp, c1 <= owp), which the
            // chunk asserted is inside `out`; only this chunk writes these margins.
            unsafe { std::ptr::write_bytes(out.ptr.add(at), 0, (c1 - c0) * LANES) };
        };
        for b in blocks {
            for t in t0..t1 {
                let (ty, tx) = (t / self.tw, t % self.tw);
                let fm = self.conv.form.m();
                let rows = (fm * ty..(fm * ty + fm).min(self.h)).map(|y| y + self.ob);
                if tx == 0 {
                    rows.clone().for_each(|y| zero(b, y, 0, self.ob));
                }
                if tx + 1 == self.tw {
                    rows.for_each(|y| zero(b, y, self.ob + self.w, owp));
                }
            }
            if t0 == 0 {
                (0..self.ob).for_each(|row| zero(b, row, 0, owp));
            }
            if t1 == self.th * self.tw {
                (self.ob + self.h..ohp).for_each(|row| zero(b, row, 0, owp));
            }
        }
    }
}

/// A chunk of tiles `t0..t0 + tc` (row-major, `tw` per row) and the planes they lie in.
struct Tiles {
    t0: usize,
    tc: usize,
    tw: usize,
    /// The input plane's rows and columns, border included.
    hp: usize,
    wp: usize,
    /// The output's, without border.
    h: usize,
    w: usize,
}

/// V = Bt d B of the chunk's tiles of one input plane, 16 channels at once (one register or
/// two): point p of tile j stored at `out + p * point_stride + j * 16`. Rows and columns past
/// the plane read as zeros (an odd height or width).
///
/// # Safety (of `run`)
/// The CPU has the backend; `src` holds the plane (`hp` x `wp` x 16), `out` the points' values.
struct InputTiles<'a> {
    form: Form,
    g: &'a Tiles,
    src: *const f32,
    out: *mut f32,
    point_stride: usize,
}

impl Body for InputTiles<'_> {
    type Out = ();

    #[inline(always)]
    // Indexing the 4 x 4 tile by row and column keeps it a fixed grid of registers.
    #[allow(clippy::needless_range_loop)]
    unsafe fn run<S: Simd>(self) {
        if self.form == Form::F4 {
            // SAFETY: the same contract.
            return unsafe { input_f4::<S>(self) };
        }
        let InputTiles {
            g,
            src,
            out,
            point_stride,
            ..
        } = self;
        // SAFETY (all `S` calls and raw accesses below): the contract above.
        // Bt = [[1, 0, -1, 0], [0, 1, 1, 0], [0, -1, 1, 0], [0, 1, 0, -1]], on the rows then on
        // the columns: adds and subtracts only.
        let bt = |a: S::F, b: S::F, c: S::F, d: S::F| unsafe {
            [S::sub(a, c), S::add(b, c), S::sub(c, b), S::sub(b, d)]
        };
        for j in 0..g.tc {
            let (ty, tx) = ((g.t0 + j) / g.tw, (g.t0 + j) % g.tw);
            for lane in (0..LANES).step_by(S::W) {
                let mut d = [[unsafe { S::zero() }; 4]; 4];
                for (i, row) in d.iter_mut().enumerate() {
                    let r = 2 * ty + i;
                    if r >= g.hp {
                        break;
                    }
                    for (k, v) in row.iter_mut().enumerate() {
                        let c = 2 * tx + k;
                        if c < g.wp {
                            // r < hp, c < wp: inside the plane.
                            *v = unsafe { S::load(src.add((r * g.wp + c) * LANES + lane)) };
                        }
                    }
                }
                let cols: [[S::F; 4]; 4] =
                    std::array::from_fn(|k| bt(d[0][k], d[1][k], d[2][k], d[3][k]));
                for i in 0..4 {
                    let v = bt(cols[0][i], cols[1][i], cols[2][i], cols[3][i]);
                    for (k, v) in v.into_iter().enumerate() {
                        let at = (4 * i + k) * point_stride + j * LANES + lane;
                        unsafe { S::store(out.add(at), v) };
                    }
                }
            }
        }
    }
}

/// At M A + bias (+ residual), activated, of the chunk's tiles in one output block: point p of
/// tile j read at `m + p * point_stride + j * 16`, output pixel (y, x) (of `h` x `w`, rows
/// `row_stride` pixels apart) written at `out + (y * row_stride + x) * 16`.
///
/// # Safety (of `run`)
/// The CPU has the backend; `m` holds the points' values, `bias` 16 values, `out` (and `res`
/// unless null) the block's pixels.
struct OutputTiles<'a> {
    form: Form,
    g: &'a Tiles,
    m: *const f32,
    point_stride: usize,
    bias: *const f32,
    res: *const f32,
    act: Act,
    out: *mut f32,
    row_stride: usize,
}

impl Body for OutputTiles<'_> {
    type Out = ();

    #[inline(always)]
    #[allow(clippy::needless_range_loop)]
    unsafe fn run<S: Simd>(self) {
        if self.form == Form::F4 {
            // SAFETY: the same contract.
            return unsafe { output_f4::<S>(self) };
        }
        let OutputTiles {
            g,
            m,
            point_stride,
            bias,
            res,
            act,
            out,
            row_stride,
            ..
        } = self;
        // SAFETY (all `S` calls and raw accesses below): the contract above.
        // At = [[1, 1, 1, 0], [0, 1, -1, -1]].
        let at = |a: S::F, b: S::F, c: S::F, d: S::F| unsafe {
            [S::add(S::add(a, b), c), S::sub(S::sub(b, c), d)]
        };
        for j in 0..g.tc {
            let (ty, tx) = ((g.t0 + j) / g.tw, (g.t0 + j) % g.tw);
            for lane in (0..LANES).step_by(S::W) {
                let bias = unsafe { S::load(bias.add(lane)) };
                let p: [S::F; 16] = std::array::from_fn(|p| unsafe {
                    S::load(m.add(p * point_stride + j * LANES + lane))
                });
                // Rows first: s[k] holds column k of At M.
                let s: [[S::F; 2]; 4] =
                    std::array::from_fn(|k| at(p[k], p[4 + k], p[8 + k], p[12 + k]));
                for i in 0..2 {
                    let y = 2 * ty + i;
                    if y >= g.h {
                        break;
                    }
                    let v = at(s[0][i], s[1][i], s[2][i], s[3][i]);
                    for (k, v) in v.into_iter().enumerate() {
                        let x = 2 * tx + k;
                        if x >= g.w {
                            break;
                        }
                        let o = (y * row_stride + x) * LANES + lane;
                        unsafe { store_pixel::<S>(v, bias, res, act, out, o) };
                    }
                }
            }
        }
    }
}

/// One output value of a tile stored at `out + o`: `act(v + bias (+ res[o]))`, the last step
/// of both forms' output transform.
///
/// # Safety
/// The CPU has `S`'s instructions; `out + o` (and `res + o` unless `res` is null) hold `S::W`
/// values.
#[inline(always)]
unsafe fn store_pixel<S: Simd>(
    v: S::F,
    bias: S::F,
    res: *const f32,
    act: Act,
    out: *mut f32,
    o: usize,
) {
    // SAFETY: the caller's.
    unsafe {
        let mut v = S::add(v, bias);
        if !res.is_null() {
            v = S::add(v, S::load(res.add(o)));
        }
        S::store(out.add(o), simd::act::<S>(v, act));
    }
}

/// Bt d of F(4x4, 3x3) on one column (or row) of a tile: Bt = [[4, 0, -5, 0, 1, 0],
/// [0, -4, -4, 1, 1, 0], [0, 4, -4, -1, 1, 0], [0, -2, -1, 2, 1, 0], [0, 2, -1, -2, 1, 0],
/// [0, 4, 0, -5, 0, 1]], in 12 operations (8 of them fused) on shared terms. A function forced
/// inline rather than a closure, which the compiler left out of line, outside the caller's
/// instruction set (the transform took 2x the products' time).
///
/// # Safety
/// The CPU has `S`'s instructions.
#[inline(always)]
unsafe fn bt6<S: Simd>(d: [S::F; 6]) -> [S::F; 6] {
    // SAFETY: the caller's.
    unsafe {
        let (four, m4, m5) = (S::splat(4.0), S::splat(-4.0), S::splat(-5.0));
        let t0 = S::fma(m4, d[2], d[4]);
        let t1 = S::fma(m4, d[1], d[3]);
        let t2 = S::sub(d[4], d[2]);
        let t3 = S::sub(d[3], d[1]);
        let t3 = S::add(t3, t3);
        [
            S::fma(four, d[0], S::fma(m5, d[2], d[4])),
            S::add(t0, t1),
            S::sub(t0, t1),
            S::add(t2, t3),
            S::sub(t2, t3),
            S::fma(four, d[1], S::fma(m5, d[3], d[5])),
        ]
    }
}

/// At p of F(4x4, 3x3) on one column (or row) of products: At = [[1, 1, 1, 1, 1, 0],
/// [0, 1, -1, 2, -2, 0], [0, 1, 1, 4, 4, 0], [0, 1, -1, 8, -8, 1]].
///
/// # Safety
/// The CPU has `S`'s instructions.
#[inline(always)]
unsafe fn at6<S: Simd>(p: [S::F; 6]) -> [S::F; 4] {
    // SAFETY: the caller's.
    unsafe {
        let (a, b) = (S::add(p[1], p[2]), S::sub(p[1], p[2]));
        let (c, d) = (S::add(p[3], p[4]), S::sub(p[3], p[4]));
        [
            S::add(S::add(p[0], a), c),
            S::fma(S::splat(2.0), d, b),
            S::fma(S::splat(4.0), c, a),
            S::add(S::fma(S::splat(8.0), d, b), p[5]),
        ]
    }
}

/// [`InputTiles`] for F(4x4, 3x3): V = Bt d B of 6 x 6 tiles 4 apart, point (i, k) at 6 i + k.
///
/// # Safety
/// As [`InputTiles`]'s `run`.
#[inline(always)]
#[allow(clippy::needless_range_loop)]
unsafe fn input_f4<S: Simd>(t: InputTiles<'_>) {
    let InputTiles {
        g,
        src,
        out,
        point_stride,
        ..
    } = t;
    // SAFETY (all `S` calls and raw accesses below): the contract of `InputTiles`.
    for j in 0..g.tc {
        let (ty, tx) = ((g.t0 + j) / g.tw, (g.t0 + j) % g.tw);
        for lane in (0..LANES).step_by(S::W) {
            // Columns first: cols[k] is Bt times column k of the tile.
            let mut cols = [[unsafe { S::zero() }; 6]; 6];
            for (k, col) in cols.iter_mut().enumerate() {
                let c = 4 * tx + k;
                if c >= g.wp {
                    break;
                }
                let mut d = [unsafe { S::zero() }; 6];
                for (i, v) in d.iter_mut().enumerate() {
                    let r = 4 * ty + i;
                    if r >= g.hp {
                        break;
                    }
                    // r < hp, c < wp: inside the plane.
                    *v = unsafe { S::load(src.add((r * g.wp + c) * LANES + lane)) };
                }
                *col = unsafe { bt6::<S>(d) };
            }
            for i in 0..6 {
                let mut row = [unsafe { S::zero() }; 6];
                for (k, v) in row.iter_mut().enumerate() {
                    *v = cols[k][i];
                }
                let v = unsafe { bt6::<S>(row) };
                for (k, v) in v.into_iter().enumerate() {
                    let at = (6 * i + k) * point_stride + j * LANES + lane;
                    unsafe { S::store(out.add(at), v) };
                }
            }
        }
    }
}

/// [`OutputTiles`] for F(4x4, 3x3): At M A + bias (+ residual), activated, 4 x 4 pixels a tile.
///
/// # Safety
/// As [`OutputTiles`]'s `run`.
#[inline(always)]
#[allow(clippy::needless_range_loop)]
unsafe fn output_f4<S: Simd>(t: OutputTiles<'_>) {
    let OutputTiles {
        g,
        m,
        point_stride,
        bias,
        res,
        act,
        out,
        row_stride,
        ..
    } = t;
    // SAFETY (all `S` calls and raw accesses below): the contract of `OutputTiles`.
    for j in 0..g.tc {
        let (ty, tx) = ((g.t0 + j) / g.tw, (g.t0 + j) % g.tw);
        for lane in (0..LANES).step_by(S::W) {
            let bias = unsafe { S::load(bias.add(lane)) };
            // Rows first: s[k] holds column k of At M.
            // Loops, not `array::from_fn`: its closure, left out of line, would run without
            // the caller's instruction set.
            let mut s = [[unsafe { S::zero() }; 4]; 6];
            for (k, col) in s.iter_mut().enumerate() {
                let mut p = [unsafe { S::zero() }; 6];
                for (i, v) in p.iter_mut().enumerate() {
                    *v = unsafe { S::load(m.add((6 * i + k) * point_stride + j * LANES + lane)) };
                }
                *col = unsafe { at6::<S>(p) };
            }
            for i in 0..4 {
                let y = 4 * ty + i;
                if y >= g.h {
                    break;
                }
                let mut row = [unsafe { S::zero() }; 6];
                for (k, v) in row.iter_mut().enumerate() {
                    *v = s[k][i];
                }
                let v = unsafe { at6::<S>(row) };
                for (k, v) in v.into_iter().enumerate() {
                    let x = 4 * tx + k;
                    if x >= g.w {
                        break;
                    }
                    let o = (y * row_stride + x) * LANES + lane;
                    unsafe { store_pixel::<S>(v, bias, res, act, out, o) };
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    fn available() -> bool {
        crate::kernels::dispatch::products().is_some()
    }
    use crate::kernels::nchwc::tests::{max_abs_diff, reference};
    use crate::kernels::nchwc::{from_nchw, to_nchw};
    use candle_core::{Device, Tensor};

    /// Winograd against candle's convolution and the direct kernel, on even and odd maps, with
    /// and without border and residual (also in place), on pools of 1-3 threads: one chunk or
    /// several per image, split by output channels or not.
    #[test]
    fn winograd_matches_candle_and_the_direct_kernel() {
        for vector in crate::kernels::dispatch::supported_vectors() {
            for form in [Form::F2, Form::F4] {
                against_candle(vector, form);
            }
        }
    }

    /// F(2x2) with bf16 products against candle's f32 convolution (F(4x4) is refused in bf16):
    /// the transformed tiles and weights are rounded to bf16, so the bound is bf16's, relative
    /// to the output's size.
    #[test]
    fn winograd_in_bf16_stays_within_bf16_rounding() {
        if !crate::kernels::dispatch::avx512_bf16() {
            eprintln!("SKIPPED: no AVX512-BF16 on this CPU, the bf16 tiles never run here");
            return;
        }
        let dev = Device::Cpu;
        assert!(
            Winograd::with_precision(
                Geometry {
                    c_in: 16,
                    c_out: 64,
                    kernel: 3,
                    stride: 1,
                    pad: 1,
                    planar: false,
                    out_border: 0,
                },
                Form::F4,
                &[0.0; 16 * 64 * 9],
                vec![0.0; 64],
                true,
            )
            .is_err(),
            "F(4x4) is refused in bf16"
        );
        for form in [Form::F2] {
            // (batch, c_in, c_out, h, w, out_border, residual)
            for (i, (batch, c_in, c_out, h, w, ob, with_res)) in [
                (2, 16, 64, 14, 14, 0, false),
                (2, 64, 128, 5, 6, 1, true),
                (1, 256, 256, 7, 5, 1, true),
                (1, 16, 64, 41, 39, 0, false),
            ]
            .into_iter()
            .enumerate()
            {
                let (g, weight, bias, values) = random_layer(c_in, c_out, ob, &dev);
                let wino = crate::kernels::nchwc::tests::built_for(
                    crate::kernels::simd::Vector::Avx512,
                    || Winograd::with_precision(g, form, &values, bias.to_vec1().unwrap(), true),
                )
                .unwrap();
                assert!(wino.is_bf16(), "case {i}");
                let x = Tensor::randn(0f32, 1., (batch, c_in, h, w), &dev).unwrap();
                let (want, residual) = reference(&x, &weight, &bias, (1, 1), with_res);
                let res = residual.map(|r| from_nchw(&r, ob).unwrap());
                let got = wino
                    .forward(&from_nchw(&x, 1).unwrap(), Act::Relu, res.as_ref())
                    .unwrap();
                let interior = got.narrow(2, ob, h).unwrap().narrow(3, ob, w).unwrap();
                let err = max_abs_diff(&to_nchw(&interior.contiguous().unwrap()).unwrap(), &want);
                let size = want.abs().unwrap().max_all().unwrap();
                let relative = err / size.to_scalar::<f32>().unwrap();
                println!("{form:?} bf16 case {i}: {relative:e} of the output's largest value");
                // Twice the largest measured (4.6e-3, AMD EPYC Zen 5); F(4x4) read 6.2e-2.
                assert!(relative < 1e-2, "{form:?} case {i} {g:?}: {relative}");
            }
        }
    }

    /// A stride-1 3x3 layer with random weights and bias: its geometry, the weights and bias as
    /// tensors (for candle's reference) and the weights' values (for the kernels).
    fn random_layer(
        c_in: usize,
        c_out: usize,
        out_border: usize,
        dev: &Device,
    ) -> (Geometry, Tensor, Tensor, Vec<f32>) {
        let g = Geometry {
            c_in,
            c_out,
            kernel: 3,
            stride: 1,
            pad: 1,
            planar: false,
            out_border,
        };
        let weight = Tensor::randn(0f32, 0.2, (c_out, c_in, 3, 3), dev).unwrap();
        let bias = Tensor::randn(0f32, 0.5, c_out, dev).unwrap();
        let values: Vec<f32> = weight.flatten_all().unwrap().to_vec1().unwrap();
        (g, weight, bias, values)
    }

    fn against_candle(vector: crate::kernels::simd::Vector, form: Form) {
        let dev = Device::Cpu;
        // (batch, c_in, c_out, h, w, out_border, residual)
        let cases = [
            (2, 16, 64, 14, 14, 0, false),
            (2, 32, 64, 7, 9, 1, true),
            (2, 64, 128, 5, 6, 0, true),
            // Weights above PART_BYTES: split by output channels at batch 1.
            (1, 256, 256, 14, 14, 0, false),
            (1, 256, 256, 7, 5, 1, true),
            (2, 16, 64, 1, 2, 2, true),
            // Several chunks per image, the last tile row and column half outside.
            (1, 16, 64, 41, 39, 1, true),
        ];
        for (i, (batch, c_in, c_out, h, w, ob, with_res)) in cases.into_iter().enumerate() {
            let (g, weight, bias, values) = random_layer(c_in, c_out, ob, &dev);
            assert!(Winograd::suits(&g), "case {i}");
            let wino = crate::kernels::nchwc::tests::built_for(vector, || {
                Winograd::with_form(g, form, &values, bias.to_vec1().unwrap())
            })
            .unwrap();
            let direct = crate::kernels::nchwc::tests::built_for(vector, || {
                DirectConv::new(g, &values, bias.to_vec1().unwrap())
            })
            .unwrap();
            let x = Tensor::randn(0f32, 1., (batch, c_in, h, w), &dev).unwrap();
            let (want, residual) = reference(&x, &weight, &bias, (1, 1), with_res);
            let input = from_nchw(&x, 1).unwrap();
            let res = residual.map(|r| from_nchw(&r, ob).unwrap());
            let by_direct = direct.forward(&input, Act::Relu, res.as_ref()).unwrap();
            let on = |threads: usize| {
                let pool = rayon::ThreadPoolBuilder::new()
                    .num_threads(threads)
                    .build()
                    .unwrap();
                pool.install(|| wino.forward(&input, Act::Relu, res.as_ref()).unwrap())
            };
            let got = on(2);
            assert_eq!(got.dims(), by_direct.dims(), "case {i}");
            for threads in [1, 3] {
                // The split changes which thread computes a tile, not its sums.
                assert_eq!(
                    max_abs_diff(&on(threads), &got),
                    0.0,
                    "case {i}, {threads} threads"
                );
            }
            if let Some(r) = &res {
                let rd = input.dims5().unwrap();
                let buffers = Buffers::default();
                let (in_place, _) = wino
                    .run(
                        &input.flatten_all().unwrap().to_vec1().unwrap(),
                        (rd.0, rd.1, rd.2, rd.3),
                        Act::Relu,
                        Residual::InPlace,
                        r.flatten_all().unwrap().to_vec1().unwrap(),
                        &buffers,
                    )
                    .unwrap();
                let separate: Vec<f32> = got.flatten_all().unwrap().to_vec1().unwrap();
                assert!(in_place == separate, "case {i}: in place differs");
            }
            let interior = got.narrow(2, ob, h).unwrap().narrow(3, ob, w).unwrap();
            let err = max_abs_diff(&to_nchw(&interior.contiguous().unwrap()).unwrap(), &want);
            // The direct kernel's tolerance (~sqrt(K) ulps of the sum's size): the transforms'
            // extra sums stay well inside it (3e-5 at K = 2304 against 1e-3).
            // F(4x4)'s transforms (constants up to 8, 1/24 in the filter's) round more: 10-15x
            // F(2x2)'s error on these cases (at K = 2304 4.5e-4 against 3e-5).
            let scale = match form {
                Form::F2 => 1.0,
                Form::F4 => 2.0,
            };
            let tol = scale * 2e-5 * ((c_in * 9) as f32).sqrt();
            let direct_err = max_abs_diff(&got, &by_direct);
            println!(
                "{vector:?} {form:?} case {i}: {err:e} from candle, {direct_err:e} from direct"
            );
            assert!(
                err < tol,
                "{vector:?} {form:?} case {i} {g:?}: {err} (tolerance {tol})"
            );
            assert!(
                direct_err < tol,
                "case {i}: {direct_err} from the direct kernel"
            );
        }
    }

    #[test]
    fn points_lie_an_odd_number_of_lines_apart() {
        for lines in 1..600 {
            let len = lines * LANES;
            let stride = point_stride(len);
            assert!(stride >= len && stride <= len + LANES, "{len}");
            assert!(
                stride.is_multiple_of(LANES) && (stride / LANES) % 2 == 1,
                "{len}"
            );
            // So the 36 points of an F(4x4) tile fall into 36 different sets of a 64-set L1.
            let sets: std::collections::HashSet<usize> =
                (0..36).map(|p| p * stride / LANES % 64).collect();
            assert_eq!(sets.len(), 36, "{len}");
        }
    }

    #[test]
    fn f4_only_where_its_weights_stay_small() {
        let g = |c: usize| Geometry {
            c_in: c,
            c_out: c,
            kernel: 3,
            stride: 1,
            pad: 1,
            planar: false,
            out_border: 0,
        };
        // 36 x c^2 x 4 bytes: 0.6 MB at 64 channels, 2.4 MB at 128, 9.4 MB at 256.
        assert_eq!(Winograd::form_for(&g(64)), Form::F4);
        assert_eq!(Winograd::form_for(&g(128)), Form::F4);
        assert_eq!(Winograd::form_for(&g(256)), Form::F2);
        assert_eq!(Winograd::form_for(&g(512)), Form::F2);
        assert_eq!((Form::F2.points(), Form::F4.points()), (16, 36));
    }

    #[test]
    fn shapes_without_a_winograd_form_are_refused_or_direct() {
        if !available() {
            return;
        }
        let g = Geometry {
            c_in: 16,
            c_out: 64,
            kernel: 3,
            stride: 2,
            pad: 1,
            planar: false,
            out_border: 0,
        };
        let w = vec![0.0; 16 * 64 * 9];
        assert!(Winograd::new(g, &w, vec![0.0; 64]).is_err());
        assert!(!Winograd::suits(&g), "stride 2 stays direct");
        let g = Geometry { stride: 1, ..g };
        assert!(Winograd::new(g, &w[1..], vec![0.0; 64]).is_err());
        let conv = Winograd::new(g, &w, vec![0.0; 64]).unwrap();
        let x = vec![0.0; 2 * LANES * 16];
        let buffers = Buffers::default();
        let run = |dims| conv.run(&x, dims, Act::Relu, Residual::None, Vec::new(), &buffers);
        assert!(run((1, 1, 4, 8)).is_ok());
        assert!(run((1, 1, 2, 16)).is_err(), "no room for the padding");
        assert!(run((1, 2, 4, 4)).is_err(), "wrong channels");
    }
}
