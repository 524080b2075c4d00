//! The f32 matrix product behind every dense convolution: weights packed once at load, one
//! micro-kernel written over [`simd`] (8 x 32 tiles on AVX-512, 6 x 16 on AVX2), and the bias,
//! activation and residual add applied as each tile is stored.
//!
//! A convolution is `out[image] = act(W · X[image] + bias (+ residual))` with W (C_out, K) and
//! X (K, H*W). The `gemm` crate behind candle's `matmul` repacks W on every call, writes the
//! product to a zeroed buffer that a second pass then reads again for the bias and activation,
//! and splits two threads poorly on the thin shapes of a network's last stages (measured:
//! 85-150 GFLOP/s on two cores where one core alone reaches 130-160). Here W is packed once
//! into panels of [`MR`] rows, X is packed per block into panels of [`NR`] columns, and the
//! work is split into one independent piece per thread (images first, then columns or rows),
//! each with its own packing buffer: no barrier inside a product.
//!
//! CPUs without a vector backend (and non-x86 builds) never reach the kernel:
//! [`PackedWeights::new`] returns `None` there and the caller keeps candle's matmul.

use super::base::{Act, OutPtr, grown, unwritten};
use super::dispatch;
use super::simd::{self, Body, Simd, Vector};
use super::units;

/// The micro-tile of a backend: (rows, columns) of the output it keeps in registers.
/// AVX-512: 8 output channels x 32 pixels (two 16-lane registers), 16 of the 32 registers
/// accumulating. AVX2: 6 x 16 (two 8-lane registers), 12 of the 16 (the shape BLIS and
/// OpenBLAS use on Haswell): per k two loads of X and six broadcasts of W feed 12 FMAs.
pub const fn tile_shape(v: Vector) -> (usize, usize) {
    match v {
        Vector::Avx512 => (8, 32),
        Vector::Avx2 => (6, 16),
    }
}

/// Columns of the AMX path's f32 panels (its pair rows are cut from them).
const NR: usize = 32;
/// Depth of one packed block: a KC x MR weight panel (6-8 KiB) stays in L1 while X streams.
const KC: usize = 256;
/// Output columns per packed X block (KC x NC = 512 KiB, in L2, swept once per weight panel).
const NC: usize = 512;

/// A (M, K) weight matrix packed for the kernel: cut into blocks of [`KC`] columns, each block
/// a run of panels of [`MR`] rows stored k-major (`MR` values per k), the last panel
/// zero-padded. Sweeping all rows of one K block is then one sequential read.
#[derive(Debug, Clone)]
pub struct PackedWeights {
    m: usize,
    k: usize,
    /// The backend the panels are cut for.
    vector: Vector,
    data: Vec<f32>,
    /// The weights as bf16 pairs for the bf16 kernels (then `data` is empty), see [`bf16`].
    bf16: Option<(Vec<u32>, bf16::Engine)>,
}

impl PackedWeights {
    /// Packs a row-major (m, k) matrix for the backend in use; `None` when this CPU has no
    /// vector backend (or `POSEGNN_KERNELS=stock`).
    pub fn new(w: &[f32], m: usize, k: usize) -> Option<Self> {
        Self::for_vector(dispatch::products()?, w, m, k)
    }

    /// Packs a row-major (m, k) matrix for `vector`'s micro-kernel (which the CPU must have
    /// when the product runs: [`dispatch::supported_vectors`]).
    pub fn for_vector(vector: Vector, w: &[f32], m: usize, k: usize) -> Option<Self> {
        if w.len() != m * k || m == 0 || k == 0 {
            return None;
        }
        let (mr, _) = tile_shape(vector);
        let m_pad = m.div_ceil(mr) * mr;
        let mut data = vec![0f32; m_pad * k];
        for pc in (0..k).step_by(KC) {
            let kc = KC.min(k - pc);
            let block = &mut data[pc * m_pad..(pc + kc) * m_pad];
            for (panel, dst) in block.chunks_exact_mut(mr * kc).enumerate() {
                for i in 0..mr.min(m - panel * mr) {
                    let row = &w[(panel * mr + i) * k + pc..(panel * mr + i) * k + pc + kc];
                    for (p, &v) in row.iter().enumerate() {
                        dst[p * mr + i] = v;
                    }
                }
            }
        }
        Some(Self {
            m,
            k,
            vector,
            data,
            bf16: None,
        })
    }

    /// Packs a row-major (m, k) matrix for the bf16 product on the best engine this CPU has
    /// ([`bf16::engines`]: AMX's tiles, else AVX512-BF16's dot products); `None` where it has
    /// neither.
    pub fn bf16(w: &[f32], m: usize, k: usize) -> Option<Self> {
        Self::bf16_on(*bf16::engines().first()?, w, m, k)
    }

    /// [`PackedWeights::bf16`] on a given engine, which the CPU must have ([`bf16::engines`]).
    pub fn bf16_on(engine: bf16::Engine, w: &[f32], m: usize, k: usize) -> Option<Self> {
        if !bf16::engines().contains(&engine) || w.len() != m * k || m == 0 || k == 0 {
            return None;
        }
        Some(Self {
            m,
            k,
            vector: Vector::Avx512,
            data: Vec::new(),
            bf16: Some((bf16::pack_weights(w, m, k), engine)),
        })
    }

    /// The bf16 engine the product runs on, if it runs in bf16.
    pub fn bf16_engine(&self) -> Option<bf16::Engine> {
        self.bf16.as_ref().map(|(_, e)| *e)
    }

    /// Whether the product runs in bf16.
    pub fn is_bf16(&self) -> bool {
        self.bf16.is_some()
    }

    /// The kc x mr micro-panel of rows `row..row + mr` for the K block starting at `pc`.
    fn panel(&self, row: usize, pc: usize, kc: usize) -> &[f32] {
        let (mr, _) = self.tile();
        let at = pc * self.m.div_ceil(mr) * mr + row * kc;
        &self.data[at..at + mr * kc]
    }

    /// The backend the weights are packed for.
    pub fn vector(&self) -> Vector {
        self.vector
    }

    /// (rows, columns) of the output one micro-tile covers: the backend's, or bf16's 32 x 32.
    fn tile(&self) -> (usize, usize) {
        if self.bf16.is_some() {
            (bf16::ROWS, bf16::ROWS)
        } else {
            tile_shape(self.vector)
        }
    }

    /// Output rows (channels).
    pub fn rows(&self) -> usize {
        self.m
    }
}

/// What happens to each output value as it is stored.
#[derive(Debug, Clone, Copy)]
pub struct Epilogue<'a> {
    /// One bias per output row.
    pub bias: &'a [f32],
    /// Added before the activation, laid out like the output (a residual connection).
    pub residual: Option<&'a [f32]>,
    /// Applied last.
    pub act: Act,
}

/// Why a product could not run: the operands do not fit together.
#[derive(Debug, thiserror::Error)]
#[error("sgemm: {0}")]
pub struct ShapeError(String);

/// How the product's right-hand side X (K, cols) is read from each image's input.
#[derive(Debug, Clone, Copy)]
pub enum Input {
    /// X is stored as it is, row-major (a 1x1 stride-1 convolution: its input).
    Matrix {
        /// Columns of X (pixels).
        cols: usize,
    },
    /// X is the im2col unfolding of a (C, H, W) image, read straight from the image while
    /// packing: no unfolded copy is ever written.
    Unfold(Unfold),
}

/// A dense convolution's geometry: X's row (c, ky, kx) and column (oy, ox) hold input pixel
/// (c, oy * stride + ky - pad_top, ox * stride + kx - pad_left), zero outside the image.
#[derive(Debug, Clone, Copy)]
pub struct Unfold {
    /// Input channels, height, width.
    pub c: usize,
    /// Input height.
    pub h: usize,
    /// Input width.
    pub w: usize,
    /// Kernel height.
    pub kh: usize,
    /// Kernel width.
    pub kw: usize,
    /// Stride (both axes).
    pub stride: usize,
    /// Zero rows above the image.
    pub pad_top: usize,
    /// Zero columns left of the image.
    pub pad_left: usize,
    /// Output height.
    pub oh: usize,
    /// Output width.
    pub ow: usize,
}

impl Input {
    /// (rows of X, columns of X, input values per image).
    fn dims(&self, k: usize) -> (usize, usize, usize) {
        match *self {
            Input::Matrix { cols } => (k, cols, k * cols),
            Input::Unfold(u) => (u.c * u.kh * u.kw, u.oh * u.ow, u.c * u.h * u.w),
        }
    }
}

/// `out[i] = act(W · X[i] + bias (+ residual[i]))` for `images` inputs stored one after
/// another in `x`, X read as `input` says; returns the (images, M, cols) result.
pub fn conv_product(
    w: &PackedWeights,
    x: &[f32],
    images: usize,
    input: Input,
    epi: Epilogue,
) -> Result<Vec<f32>, ShapeError> {
    let (rows, cols, per_image) = input.dims(w.k);
    if rows != w.k {
        return Err(ShapeError(format!(
            "the input unfolds into {rows} rows, the weights have {}",
            w.k
        )));
    }
    if let Input::Unfold(u) = input
        && (u.stride == 0 || u.kh == 0 || u.kw == 0)
    {
        return Err(ShapeError(format!("degenerate convolution {u:?}")));
    }
    let m = w.m;
    if x.len() != images * per_image {
        return Err(ShapeError(format!(
            "input of {} values is not {images} x {per_image}",
            x.len()
        )));
    }
    if epi.bias.len() != m {
        return Err(ShapeError(format!(
            "{} biases for {m} rows",
            epi.bias.len()
        )));
    }
    if let Some(r) = epi.residual
        && r.len() != images * m * cols
    {
        return Err(ShapeError(format!(
            "residual of {} values is not {images} x {m} x {cols}",
            r.len()
        )));
    }
    let len = images * m * cols;
    if len == 0 {
        return Ok(Vec::new());
    }
    // Not zeroed first: this thread would then own every line of the buffer, and the other
    // core would fetch each of its lines across before overwriting it (measured on ResNet50's
    // K = 64 layers alone: 655 -> 217-254 us with two threads; one thread took 250).
    let mut out: Vec<f32> = Vec::new();
    let all = OutPtr::over(unwritten(&mut out, len));
    let (mr, nr) = w.tile();
    let pieces = split(images, m, cols, rayon::current_num_threads(), mr, nr);
    // Pieces cover disjoint rectangles of their image's output (see `split`), and each writes
    // only inside its own, so they may run side by side on one buffer.
    units::for_each(pieces.len(), |i| {
        let p = pieces[i];
        let image = p.image;
        let xi = &x[image * per_image..(image + 1) * per_image];
        let ri = epi
            .residual
            .map(|r| &r[image * m * cols..(image + 1) * m * cols]);
        let dst = all.image(image, m * cols);
        match &w.bf16 {
            Some((a, engine)) => bf16::run_piece(a, *engine, w.m, w.k, xi, input, epi, ri, p, dst),
            None => run_piece(w, xi, input, epi, ri, p, dst),
        }
    });
    // SAFETY: every element is written by now. `split` covers each image's M x cols with
    // pieces; `run_piece` stores every element of its piece in the first K block (its tiles
    // of `rows` x `cols` tile the piece, stored whole when `first`), and `bf16::run_piece`
    // stores each 32 x 32 tile of its piece once. A panic in a piece never gets here.
    unsafe { out.set_len(len) };
    Ok(out)
}

/// One layer of [`pointwise_chain`]: a 1x1 stride-1 convolution's packed weights, its bias and
/// its activation.
#[derive(Debug, Clone, Copy)]
pub struct Pointwise<'a> {
    /// (M, K): K input channels to M output channels.
    pub weights: &'a PackedWeights,
    /// One per output channel.
    pub bias: &'a [f32],
    /// Applied as each value is stored.
    pub act: Act,
}

/// Pixels a unit of [`pointwise_chain`] carries through every layer: two scratch maps of 64
/// channels by this many stay in the core's L2.
const CHAIN_COLS: usize = 128;

thread_local! {
    /// The two maps a unit of [`pointwise_chain`] passes between its layers.
    static CHAIN: std::cell::RefCell<(Vec<f32>, Vec<f32>)> =
        const { std::cell::RefCell::new((Vec::new(), Vec::new())) };
}

/// 1x1 convolutions one after another over `images` (K, `pixels`) maps stored one after another
/// in `x`, a band of [`CHAIN_COLS`] pixels at a time through all of them: each layer's output
/// stays in the thread's cache for the next instead of a whole map written to memory and read
/// back. Each output value is the same product, in the same order, as [`conv_product`]'s layer
/// by layer (the same micro-kernel over the same K block), so the result is the same bits.
/// Returns the (images, M of the last layer, pixels) result. Not for bf16 weights.
pub fn pointwise_chain(
    layers: &[Pointwise],
    x: &[f32],
    images: usize,
    pixels: usize,
) -> Result<Vec<f32>, ShapeError> {
    let (Some(first), Some(last)) = (layers.first(), layers.last()) else {
        return Err(ShapeError("a chain of no layers".into()));
    };
    if x.len() != images * first.weights.k * pixels {
        return Err(ShapeError(format!(
            "input of {} values is not {images} x {} x {pixels}",
            x.len(),
            first.weights.k
        )));
    }
    for (i, l) in layers.iter().enumerate() {
        if l.weights.bf16.is_some() {
            return Err(ShapeError("the chain runs f32 weights only".into()));
        }
        if l.bias.len() != l.weights.m {
            return Err(ShapeError(format!(
                "layer {i}: {} biases for {} rows",
                l.bias.len(),
                l.weights.m
            )));
        }
        if let Some(next) = layers.get(i + 1)
            && next.weights.k != l.weights.m
        {
            return Err(ShapeError(format!(
                "layer {i} gives {} channels, layer {} takes {}",
                l.weights.m,
                i + 1,
                next.weights.k
            )));
        }
    }
    let m = last.weights.m;
    let len = images * m * pixels;
    if len == 0 {
        return Ok(Vec::new());
    }
    let widest = layers
        .iter()
        .map(|l| l.weights.m)
        .chain([first.weights.k])
        .max()
        .unwrap_or(0);
    let mut out: Vec<f32> = Vec::new();
    let all = OutPtr::over(unwritten(&mut out, len));
    let bands = pixels.div_ceil(CHAIN_COLS);
    let k0 = first.weights.k;
    units::for_each(images * bands, |u| {
        let (image, c0) = (u / bands, (u % bands) * CHAIN_COLS);
        let cols = CHAIN_COLS.min(pixels - c0);
        CHAIN.with_borrow_mut(|(a, b)| {
            let (mut src, mut dst) = (grown(a, widest * cols), grown(b, widest * cols));
            for c in 0..k0 {
                let from = (image * k0 + c) * pixels + c0;
                src[c * cols..(c + 1) * cols].copy_from_slice(&x[from..from + cols]);
            }
            for l in layers {
                let rows = l.weights.m;
                let piece = Piece {
                    image: 0,
                    r0: 0,
                    r1: rows,
                    c0: 0,
                    c1: cols,
                };
                let epi = Epilogue {
                    bias: l.bias,
                    residual: None,
                    act: l.act,
                };
                let to = OutPtr {
                    ptr: dst.as_mut_ptr(),
                    len: rows * cols,
                };
                run_piece(
                    l.weights,
                    &src[..l.weights.k * cols],
                    Input::Matrix { cols },
                    epi,
                    None,
                    piece,
                    to,
                );
                std::mem::swap(&mut src, &mut dst);
            }
            let dst = all.image(image, m * pixels);
            for r in 0..m {
                let at = r * pixels + c0;
                assert!(
                    at + cols <= dst.len,
                    "pointwise chain: row outside the output"
                );
                // SAFETY: inside the image's output (asserted); unit u alone writes columns
                // c0..c0 + cols of its image's rows, and `out` stays borrowed for the loop.
                unsafe {
                    std::ptr::copy_nonoverlapping(src.as_ptr().add(r * cols), dst.ptr.add(at), cols)
                };
            }
        });
    });
    // SAFETY: the units cover every image's band of columns once, and each stores all `m`
    // rows of its band (the last layer's piece covers its rows x cols, stored whole).
    unsafe { out.set_len(len) };
    Ok(out)
}

/// One thread's share: rows r0..r1 (multiples of MR but the end) and columns c0..c1 of one image.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Piece {
    image: usize,
    r0: usize,
    r1: usize,
    c0: usize,
    c1: usize,
}

/// Splits the product into at least `threads` pieces where that helps: whole images when there
/// are enough of them, else each image into column bands (wide outputs) or row bands (thin ones).
fn split(
    images: usize,
    m: usize,
    cols: usize,
    threads: usize,
    row_unit: usize,
    col_unit: usize,
) -> Vec<Piece> {
    let parts = if images >= threads {
        1
    } else {
        threads.div_ceil(images)
    };
    let mut pieces = Vec::new();
    for image in 0..images {
        let col_panels = cols.div_ceil(col_unit);
        let row_panels = m.div_ceil(row_unit);
        if parts > 1 && col_panels >= 4 * parts {
            for i in 0..parts {
                let (a, b) = (col_panels * i / parts, col_panels * (i + 1) / parts);
                pieces.push(Piece {
                    image,
                    r0: 0,
                    r1: m,
                    c0: a * col_unit,
                    c1: (b * col_unit).min(cols),
                });
            }
        } else if parts > 1 && row_panels >= parts {
            for i in 0..parts {
                let (a, b) = (row_panels * i / parts, row_panels * (i + 1) / parts);
                pieces.push(Piece {
                    image,
                    r0: a * row_unit,
                    r1: (b * row_unit).min(m),
                    c0: 0,
                    c1: cols,
                });
            }
        } else {
            pieces.push(Piece {
                image,
                r0: 0,
                r1: m,
                c0: 0,
                c1: cols,
            });
        }
    }
    pieces
}

thread_local! {
    /// Each thread's packing buffer for X blocks, reused across calls.
    static PACK: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
}

/// One piece, single-threaded: the blocked loops around the micro-kernel.
fn run_piece(
    w: &PackedWeights,
    x: &[f32],
    input: Input,
    epi: Epilogue,
    residual: Option<&[f32]>,
    piece: Piece,
    out: OutPtr,
) {
    let (k, (mr, nr)) = (w.k, w.tile());
    let (_, cols, _) = input.dims(k);
    PACK.with_borrow_mut(|pack| {
        for jc in (piece.c0..piece.c1).step_by(NC) {
            let nc = NC.min(piece.c1 - jc);
            let col_panels = nc.div_ceil(nr);
            for pc in (0..k).step_by(KC) {
                let kc = KC.min(k - pc);
                match input {
                    Input::Matrix { cols } => pack_x(x, cols, pc, kc, jc, nc, nr, pack),
                    Input::Unfold(u) => pack_unfold(x, &u, pc, kc, jc, nc, nr, pack),
                }
                let tile = |row: usize, jr: usize| {
                    let col = jc + jr * nr;
                    let t = Tile {
                        row,
                        col,
                        rows: mr.min(w.m - row),
                        cols: nr.min(jc + nc - col),
                        ld: cols,
                        first: pc == 0,
                        last: pc + kc == k,
                    };
                    let b = &pack[jr * kc * nr..(jr + 1) * kc * nr];
                    micro_kernel(w, kc, w.panel(row, pc, kc), b, out, residual, epi, t);
                };
                // One weight panel stays in L1 while the row of tiles sweeps the packed X
                // block in L2: the tiles' stores then run along eight output rows at a time.
                // Sweeping a column of tiles instead (one X panel in L1, the weights streaming)
                // scatters each sweep's stores over every output row, up to 192 streams, and
                // measured half as fast on ResNet50's wide 1x1 layers (K = 64: 59 -> 112
                // GFLOP/s).
                for row in (piece.r0..piece.r1).step_by(mr) {
                    for jr in 0..col_panels {
                        tile(row, jr);
                    }
                }
            }
        }
    });
}

/// Packs rows pc..pc+kc, columns jc..jc+nc of the row-major (K, cols) `x` into panels of `nr`
/// columns (k-major inside a panel), zero-padding the last panel.
#[allow(clippy::too_many_arguments)]
pub(crate) fn pack_x(
    x: &[f32],
    cols: usize,
    pc: usize,
    kc: usize,
    jc: usize,
    nc: usize,
    nr: usize,
    pack: &mut Vec<f32>,
) {
    // Every value is overwritten below (the padding explicitly).
    let pack = grown(pack, nc.div_ceil(nr) * kc * nr);
    // Row by row of X: each source row is read once, front to back, into all its panels.
    for p in 0..kc {
        let src = &x[(pc + p) * cols + jc..(pc + p) * cols + jc + nc];
        for (jr, chunk) in src.chunks(nr).enumerate() {
            let d = &mut pack[jr * kc * nr + p * nr..jr * kc * nr + (p + 1) * nr];
            // Whole panels as fixed-size copies (a call to memcpy per 64-128 bytes otherwise).
            if !copy_whole::<16>(d, chunk) && !copy_whole::<32>(d, chunk) {
                d[..chunk.len()].copy_from_slice(chunk);
                d[chunk.len()..].fill(0.0);
            }
        }
    }
}

/// Copies `src` into `dst` when both hold exactly `N` values; false otherwise.
#[inline(always)]
fn copy_whole<const N: usize>(dst: &mut [f32], src: &[f32]) -> bool {
    match (<&mut [f32; N]>::try_from(dst), <&[f32; N]>::try_from(src)) {
        (Ok(d), Ok(s)) => {
            *d = *s;
            true
        }
        _ => false,
    }
}

/// Packs rows pc..pc+kc, columns jc..jc+nc of the im2col unfolding of the (C, H, W) image `x`
/// like [`pack_x`], reading the image directly.
#[allow(clippy::too_many_arguments)]
pub(crate) fn pack_unfold(
    x: &[f32],
    u: &Unfold,
    pc: usize,
    kc: usize,
    jc: usize,
    nc: usize,
    nr: usize,
    pack: &mut Vec<f32>,
) {
    // The block sits in L2; zeroing it first leaves only the pixels inside the image to write.
    let pack = grown(pack, nc.div_ceil(nr) * kc * nr);
    pack.fill(0.0);
    let (taps, s) = (u.kh * u.kw, u.stride);
    let (first_row, last_row) = (jc / u.ow, (jc + nc - 1) / u.ow);
    for p in 0..kc {
        let q = pc + p;
        let (ch, ky, kx) = (q / taps, q % taps / u.kw, q % u.kw);
        let plane = &x[ch * u.h * u.w..(ch + 1) * u.h * u.w];
        // Output columns whose input column is inside the image.
        let lo = u.pad_left.saturating_sub(kx).div_ceil(s);
        let hi = (u.w + u.pad_left).saturating_sub(kx).div_ceil(s).min(u.ow);
        for oy in first_row..=last_row {
            let iy = oy * s + ky;
            if iy < u.pad_top || iy - u.pad_top >= u.h || lo >= hi {
                continue;
            }
            let src_row = &plane[(iy - u.pad_top) * u.w..(iy - u.pad_top + 1) * u.w];
            let row_start = oy * u.ow;
            let (mut j, end) = ((row_start + lo).max(jc), (row_start + hi).min(jc + nc));
            // Runs of outputs that stay inside one panel are contiguous in the pack.
            while j < end {
                let d = j - jc;
                let (panel, lane) = (d / nr, d % nr);
                let run = (end - j).min(nr - lane);
                let at = panel * kc * nr + p * nr + lane;
                let dst = &mut pack[at..at + run];
                let ix = (j - row_start) * s + kx - u.pad_left;
                if s == 1 {
                    dst.copy_from_slice(&src_row[ix..ix + run]);
                } else {
                    for (d, &v) in dst.iter_mut().zip(src_row[ix..].iter().step_by(s)) {
                        *d = v;
                    }
                }
                j += run;
            }
        }
    }
}

/// The bf16 product behind `POSEGNN_KERNELS=bf16`: operands rounded to bf16 (nearest even),
/// products accumulated in f32, on one of two engines ([`Engine`]): the AMX tile unit
/// (`tdpbf16ps`: a 16 x 16 f32 tile += 16 x 32 by 32 x 16 bf16 in one instruction) where the
/// CPU has it, else AVX512-BF16's `vdpbf16ps` (16 f32 lanes += 16 bf16 pairs by 16 pairs).
///
/// Weights: per panel of 16 rows, per block of 32 k, 16 rows x 16 u32 (bf16 pairs of k 2q,
/// 2q + 1), one tile load. X: packed in f32 by [`pack_x`] / [`pack_unfold`], then rewritten as
/// per panel of 16 columns, per block of 32 k, 16 pair rows x 16 columns. A micro-tile is
/// 32 x 32 (four accumulator tiles) over the whole depth, stored once through a 4 KiB buffer
/// where bias, residual and activation are applied. Both engines read the same packed operands
/// and fill the same buffer, so everything but the inner product is shared.
pub mod bf16 {
    use super::{Epilogue, Input, KC, NR, OutPtr, Piece, Unfold, dispatch, grown, pack_unfold};
    use crate::kernels::base::Act;

    /// Rows (and columns) of a micro-tile.
    pub const ROWS: usize = 32;
    /// k values per tile block.
    const KB: usize = 32;
    /// Columns packed per block of X.
    const NCA: usize = 256;

    /// Which instructions multiply the bf16 operands.
    #[derive(Debug, Clone, Copy, PartialEq, Eq)]
    pub enum Engine {
        /// AMX's `tdpbf16ps` on eight tile registers (Sapphire Rapids and later).
        Tiles,
        /// AVX512-BF16's `vdpbf16ps` on the vector registers (Zen 4, Zen 5, Cooper Lake and
        /// every AMX CPU).
        Dots,
    }

    /// The engines this CPU (and its kernel's AMX permission) can run, the faster first; none
    /// below AVX-512 (`POSEGNN_ISA=avx2` rules both out).
    pub fn engines() -> &'static [Engine] {
        match (dispatch::amx(), dispatch::avx512_bf16()) {
            (true, true) => &[Engine::Tiles, Engine::Dots],
            (true, false) => &[Engine::Tiles],
            (false, true) => &[Engine::Dots],
            (false, false) => &[],
        }
    }

    // The rounding every bf16 kernel shares (also `nchwc`'s tiles).
    pub(super) use crate::kernels::base::bf16_bits as bits;

    /// Weights in tile order (see the module docs); rows padded to 32, depth to 32.
    pub(super) fn pack_weights(w: &[f32], m: usize, k: usize) -> Vec<u32> {
        let (panels, blocks) = (m.div_ceil(ROWS) * 2, k.div_ceil(KB));
        let mut out = vec![0u32; panels * blocks * 256];
        for r in 0..m {
            let (panel, i) = (r / 16, r % 16);
            for q in 0..k.div_ceil(2) {
                let lo = bits(w[r * k + 2 * q]);
                let hi = if 2 * q + 1 < k {
                    bits(w[r * k + 2 * q + 1])
                } else {
                    0
                };
                let (b, qq) = (q / 16, q % 16);
                out[((panel * blocks + b) * 16 + i) * 16 + qq] = lo | hi << 16;
            }
        }
        out
    }

    thread_local! {
        static F32: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
        static TILES: std::cell::RefCell<Vec<u32>> = const { std::cell::RefCell::new(Vec::new()) };
    }

    /// One piece on `engine` (rows r0..r1 start at a multiple of 32).
    #[allow(clippy::too_many_arguments)]
    pub(super) fn run_piece(
        a: &[u32],
        engine: Engine,
        m: usize,
        k: usize,
        x: &[f32],
        input: Input,
        epi: Epilogue,
        residual: Option<&[f32]>,
        piece: Piece,
        out: OutPtr,
    ) {
        let (_, cols, _) = input.dims(k);
        let blocks = k.div_ceil(KB);
        F32.with_borrow_mut(|pack| {
            TILES.with_borrow_mut(|tiles| {
                for jc in (piece.c0..piece.c1).step_by(NCA) {
                    let nc = NCA.min(piece.c1 - jc);
                    let groups = nc.div_ceil(ROWS);
                    let tiles = grown(tiles, groups * 2 * blocks * 256);
                    // Every pair row below k / 2 is written below; those past it, in the last
                    // block, must read as zero.
                    let pairs = k.div_ceil(2);
                    for panel in 0..groups * 2 {
                        let last = &mut tiles[((panel * blocks + blocks - 1) * 16) * 16..][..256];
                        last[(pairs - (blocks - 1) * 16) * 16..].fill(0);
                    }
                    match input {
                        Input::Matrix { cols } => {
                            pair_matrix(x, cols, jc, nc, blocks, pairs, tiles);
                        }
                        Input::Unfold(u) => pair_unfold(x, &u, k, jc, nc, blocks, pack, tiles),
                    }
                    let mut c = [0f32; ROWS * ROWS];
                    let tiles_on = engine == Engine::Tiles;
                    if tiles_on {
                        // SAFETY: AMX was permitted when these weights were packed (`engines`).
                        unsafe { tile_config() };
                    }
                    for row in (piece.r0..piece.r1).step_by(ROWS) {
                        let pa = row / 16;
                        let a0 = &a[pa * blocks * 256..(pa + 1) * blocks * 256];
                        let a1 = &a[(pa + 1) * blocks * 256..(pa + 2) * blocks * 256];
                        for g in 0..groups {
                            let b0 = &tiles[g * 2 * blocks * 256..(g * 2 + 1) * blocks * 256];
                            let b1 = &tiles[(g * 2 + 1) * blocks * 256..(g * 2 + 2) * blocks * 256];
                            // SAFETY: on the tiles, `tile_config` ran above on this thread.
                            unsafe { product(engine, a0, a1, b0, b1, blocks, &mut c) };
                            let col = jc + g * ROWS;
                            store(
                                &c,
                                row,
                                ROWS.min(m - row),
                                col,
                                ROWS.min(jc + nc - col),
                                cols,
                                epi,
                                residual,
                                out,
                            );
                        }
                    }
                    if tiles_on {
                        // SAFETY: as for `tile_config`; no tile is used after this.
                        unsafe { tile_release() };
                    }
                }
            })
        });
    }

    /// Tiles of X for a 1x1 convolution, whose input is X itself: its rows pair up directly.
    fn pair_matrix(
        x: &[f32],
        cols: usize,
        jc: usize,
        nc: usize,
        blocks: usize,
        pairs: usize,
        tiles: &mut [u32],
    ) {
        let groups = nc.div_ceil(ROWS);
        for q in 0..pairs {
            let (b, qq) = (q / 16, q % 16);
            let lo_row = &x[2 * q * cols..(2 * q + 1) * cols];
            let hi_row = x.get((2 * q + 1) * cols..(2 * q + 2) * cols);
            for panel in 0..groups * 2 {
                let c0 = jc + panel * 16;
                let at = ((panel * blocks + b) * 16 + qq) * 16;
                let width = 16.min((jc + nc).saturating_sub(c0));
                if width == 16 {
                    let hi = hi_row.map(|h| &h[c0..c0 + 16]);
                    pair_row(&lo_row[c0..c0 + 16], hi, &mut tiles[at..at + 16]);
                } else {
                    // Past the last column: zero-padded copies.
                    let (mut lo_pad, mut hi_pad) = ([0f32; 16], [0f32; 16]);
                    if width > 0 {
                        lo_pad[..width].copy_from_slice(&lo_row[c0..c0 + width]);
                        if let Some(h) = hi_row {
                            hi_pad[..width].copy_from_slice(&h[c0..c0 + width]);
                        }
                    }
                    let hi = hi_row.map(|_| &hi_pad[..]);
                    pair_row(&lo_pad, hi, &mut tiles[at..at + 16]);
                }
            }
        }
    }

    /// Tiles of X unfolded from the image: packed in f32 per K block, then paired up.
    #[allow(clippy::too_many_arguments)]
    fn pair_unfold(
        x: &[f32],
        u: &Unfold,
        k: usize,
        jc: usize,
        nc: usize,
        blocks: usize,
        pack: &mut Vec<f32>,
        tiles: &mut [u32],
    ) {
        let groups = nc.div_ceil(ROWS);
        for pc in (0..k).step_by(KC) {
            let kc = KC.min(k - pc);
            pack_unfold(x, u, pc, kc, jc, nc, NR, pack);
            // f32 panels of NR = 32 columns, kc deep -> pair rows of 16 columns.
            for g in 0..groups {
                let src = &pack[g * kc * NR..(g + 1) * kc * NR];
                for q in 0..kc.div_ceil(2) {
                    let (b, qq) = ((pc / 2 + q) / 16, (pc / 2 + q) % 16);
                    let lo = &src[2 * q * NR..(2 * q + 1) * NR];
                    let hi = src.get((2 * q + 1) * NR..(2 * q + 2) * NR);
                    for half in 0..2 {
                        let at = (((g * 2 + half) * blocks + b) * 16 + qq) * 16;
                        let h = hi.map(|h| &h[half * 16..half * 16 + 16]);
                        pair_row(&lo[half * 16..half * 16 + 16], h, &mut tiles[at..at + 16]);
                    }
                }
            }
        }
    }

    /// Configures this thread's tiles: palette 1, all eight 16 rows of 64 bytes.
    ///
    /// # Safety
    /// AMX is permitted for this process.
    #[cfg(target_arch = "x86_64")]
    unsafe fn tile_config() {
        let mut cfg = [0u8; 64];
        cfg[0] = 1;
        for t in 0..8 {
            cfg[16 + 2 * t] = 64;
            cfg[48 + t] = 16;
        }
        // SAFETY: reads the 64-byte configuration; the caller guarantees AMX is permitted.
        unsafe {
            std::arch::asm!("ldtilecfg [{cfg}]", cfg = in(reg) cfg.as_ptr(), options(nostack))
        };
    }

    /// Returns this thread's tiles to their initial state (no AMX state is saved at switches).
    ///
    /// # Safety
    /// AMX is permitted for this process.
    #[cfg(target_arch = "x86_64")]
    unsafe fn tile_release() {
        // SAFETY: the caller guarantees AMX is permitted.
        unsafe { std::arch::asm!("tilerelease", options(nostack, nomem)) };
    }

    /// Four 16 x 16 accumulators over `blocks` tile blocks: c = [a0; a1] x [b0, b1].
    ///
    /// # Safety
    /// AMX is permitted for this process and [`tile_config`] ran on this thread since the last
    /// [`tile_release`]; a0, a1, b0, b1 hold `blocks` * 256 values.
    #[cfg(target_arch = "x86_64")]
    unsafe fn tile_product(
        a0: &[u32],
        a1: &[u32],
        b0: &[u32],
        b1: &[u32],
        blocks: usize,
        c: &mut [f32; ROWS * ROWS],
    ) {
        let cp = c.as_mut_ptr();
        // SAFETY: the caller guarantees AMX, the configuration and the operand sizes; the four
        // stores write the 32 x 32 f32 `c` (row stride 128 bytes).
        unsafe {
            std::arch::asm!(
                "tilezero tmm0",
                "tilezero tmm1",
                "tilezero tmm2",
                "tilezero tmm3",
                "2:",
                "tileloadd tmm4, [{a0} + {s64}]",
                "tileloadd tmm5, [{a1} + {s64}]",
                "tileloadd tmm6, [{b0} + {s64}]",
                "tileloadd tmm7, [{b1} + {s64}]",
                "tdpbf16ps tmm0, tmm4, tmm6",
                "tdpbf16ps tmm1, tmm4, tmm7",
                "tdpbf16ps tmm2, tmm5, tmm6",
                "tdpbf16ps tmm3, tmm5, tmm7",
                "add {a0}, 1024",
                "add {a1}, 1024",
                "add {b0}, 1024",
                "add {b1}, 1024",
                "dec {n}",
                "jnz 2b",
                "tilestored [{c0} + {s128}], tmm0",
                "tilestored [{c1} + {s128}], tmm1",
                "tilestored [{c2} + {s128}], tmm2",
                "tilestored [{c3} + {s128}], tmm3",
                a0 = inout(reg) a0.as_ptr() => _,
                a1 = inout(reg) a1.as_ptr() => _,
                b0 = inout(reg) b0.as_ptr() => _,
                b1 = inout(reg) b1.as_ptr() => _,
                n = inout(reg) blocks => _,
                s64 = in(reg) 64usize,
                s128 = in(reg) 128usize,
                c0 = in(reg) cp,
                c1 = in(reg) cp.add(16),
                c2 = in(reg) cp.add(16 * ROWS),
                c3 = in(reg) cp.add(16 * ROWS + 16),
                options(nostack),
            );
        }
    }

    /// c = [a0; a1] x [b0, b1] on `engine`: the operands' sizes checked once for both.
    ///
    /// # Safety
    /// `engine` is one of [`engines`]; for [`Engine::Tiles`], [`tile_config`] ran on this
    /// thread since the last [`tile_release`].
    pub(super) unsafe fn product(
        engine: Engine,
        a0: &[u32],
        a1: &[u32],
        b0: &[u32],
        b1: &[u32],
        blocks: usize,
        c: &mut [f32; ROWS * ROWS],
    ) {
        assert!(blocks > 0 && [a0, a1, b0, b1].iter().all(|t| t.len() == blocks * 256));
        match engine {
            // SAFETY: AMX is permitted (`engines` has the tiles only then) and configured (the
            // caller); every operand holds `blocks` tiles of 1 KiB (asserted), `c` the four
            // 1 KiB result tiles.
            Engine::Tiles => unsafe { tile_product(a0, a1, b0, b1, blocks, c) },
            #[cfg(target_arch = "x86_64")]
            // SAFETY: `engines` has the dot products only where the CPU has AVX-512F and
            // AVX512-BF16; the operand sizes were asserted.
            Engine::Dots => unsafe { dot_product_wide(a0, a1, b0, b1, blocks, c) },
            #[cfg(not(target_arch = "x86_64"))]
            Engine::Dots => unreachable!("AVX512-BF16 is x86-64 only"),
        }
    }

    /// The dot-product engine's [`product`]: a quarter of the tile (8 rows x 32 columns, 16 of
    /// the 32 registers) at a time over the whole depth; per pair row of a block two loads of
    /// X's pairs and eight broadcast weight pairs feed 16 `vdpbf16ps`, as the f32 kernel's
    /// 8 x 32 tile feeds 16 FMAs per k, each instruction here doing two k.
    ///
    /// # Safety
    /// AVX-512F and AVX512-BF16 are present; every operand holds `blocks` * 256 values.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f,avx512bf16")]
    unsafe fn dot_product_wide(
        a0: &[u32],
        a1: &[u32],
        b0: &[u32],
        b1: &[u32],
        blocks: usize,
        c: &mut [f32; ROWS * ROWS],
    ) {
        use std::arch::x86_64::*;
        for quarter in 0..4 {
            let a = if quarter < 2 { a0 } else { a1 };
            let r0 = (quarter % 2) * 8;
            let mut acc = [[_mm512_setzero_ps(); 2]; 8];
            for block in 0..blocks {
                let (pa, pb) = (block * 256 + r0 * 16, block * 256);
                for q in 0..16 {
                    // SAFETY: block < blocks and q < 16 index inside the 256 values of one
                    // block of each operand (sizes from the caller); r0 + r < 16 rows.
                    unsafe {
                        let x0: __m512bh = std::mem::transmute(_mm512_loadu_si512(
                            b0.as_ptr().add(pb + q * 16).cast(),
                        ));
                        let x1: __m512bh = std::mem::transmute(_mm512_loadu_si512(
                            b1.as_ptr().add(pb + q * 16).cast(),
                        ));
                        for (r, row) in acc.iter_mut().enumerate() {
                            let pair = *a.get_unchecked(pa + r * 16 + q) as i32;
                            let w: __m512bh = std::mem::transmute(_mm512_set1_epi32(pair));
                            row[0] = _mm512_dpbf16_ps(row[0], w, x0);
                            row[1] = _mm512_dpbf16_ps(row[1], w, x1);
                        }
                    }
                }
            }
            for (r, row) in acc.iter().enumerate() {
                let at = (quarter * 8 + r) * ROWS;
                // SAFETY: rows below 32 of the 32 x 32 `c`, 16 lanes at columns 0 and 16.
                unsafe {
                    _mm512_storeu_ps(c.as_mut_ptr().add(at), row[0]);
                    _mm512_storeu_ps(c.as_mut_ptr().add(at + 16), row[1]);
                }
            }
        }
    }

    /// 16 bf16 pairs: low halves from `lo`, high halves from `hi` (zero when absent).
    fn pair_row(lo: &[f32], hi: Option<&[f32]>, out: &mut [u32]) {
        #[cfg(target_arch = "x86_64")]
        if dispatch::avx512_bf16() {
            // SAFETY: the CPU has AVX-512F/BW/BF16 (checked just above).
            return unsafe { pair_row_wide(lo, hi, out) };
        }
        for (j, o) in out.iter_mut().enumerate() {
            *o = bits(lo[j]) | hi.map_or(0, |h| bits(h[j])) << 16;
        }
    }

    /// [`pair_row`] with `vcvtne2ps2bf16` (the same rounding, nearest even) and one permute.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f,avx512bw,avx512bf16")]
    fn pair_row_wide(lo: &[f32], hi: Option<&[f32]>, out: &mut [u32]) {
        use std::arch::x86_64::*;
        assert!(lo.len() == 16 && out.len() == 16 && hi.is_none_or(|h| h.len() == 16));
        // cvtne2ps_pbh(h, l) holds the 16 values of l, then those of h; the permute puts
        // l[j] and h[j] side by side.
        let idx = _mm512_set_epi16(
            31, 15, 30, 14, 29, 13, 28, 12, 27, 11, 26, 10, 25, 9, 24, 8, 23, 7, 22, 6, 21, 5, 20,
            4, 19, 3, 18, 2, 17, 1, 16, 0,
        );
        // SAFETY: all three slices hold exactly 16 values (asserted above).
        unsafe {
            let l = _mm512_loadu_ps(lo.as_ptr());
            let h = hi.map_or(_mm512_setzero_ps(), |h| _mm512_loadu_ps(h.as_ptr()));
            let b = std::mem::transmute::<__m512bh, __m512i>(_mm512_cvtne2ps_pbh(h, l));
            _mm512_storeu_si512(out.as_mut_ptr().cast(), _mm512_permutexvar_epi16(idx, b));
        }
    }

    /// The AVX-512 body of [`store`] (its bounds asserted by the caller).
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f")]
    #[allow(clippy::too_many_arguments)]
    fn store_wide(
        c: &[f32; ROWS * ROWS],
        row: usize,
        rows: usize,
        col: usize,
        ncols: usize,
        ld: usize,
        epi: Epilogue,
        residual: Option<&[f32]>,
        out: OutPtr,
    ) {
        use std::arch::x86_64::*;
        let (zero, six) = (_mm512_setzero_ps(), _mm512_set1_ps(6.0));
        let mask = |v: usize| ((1u32 << ncols.saturating_sub(16 * v).min(16)) - 1) as __mmask16;
        for i in 0..rows {
            let at = (row + i) * ld + col;
            for v in 0..2 {
                let m = mask(v);
                // SAFETY: AVX-512 is present (checked above); masked lanes are not touched
                // and the others lie inside `c`, `residual` and `out` (asserted above);
                // only this piece writes this tile.
                unsafe {
                    let mut x = _mm512_loadu_ps(c[i * ROWS + 16 * v..].as_ptr());
                    x = _mm512_add_ps(x, _mm512_set1_ps(epi.bias[row + i]));
                    if let Some(r) = residual {
                        let q = r.as_ptr().add(at + 16 * v);
                        x = _mm512_add_ps(x, _mm512_maskz_loadu_ps(m, q));
                    }
                    x = match epi.act {
                        Act::Identity => x,
                        Act::Relu => _mm512_max_ps(x, zero),
                        Act::Relu6 => _mm512_min_ps(_mm512_max_ps(x, zero), six),
                    };
                    _mm512_mask_storeu_ps(out.ptr.add(at + 16 * v), m, x);
                }
            }
        }
    }

    // Elsewhere `dispatch::amx()` is false, so none of these is ever reached; they exist so the
    // crate builds for every target.
    #[cfg(not(target_arch = "x86_64"))]
    unsafe fn tile_config() {
        unreachable!("AMX is x86-64 only")
    }
    #[cfg(not(target_arch = "x86_64"))]
    unsafe fn tile_release() {
        unreachable!("AMX is x86-64 only")
    }
    #[cfg(not(target_arch = "x86_64"))]
    unsafe fn tile_product(
        _: &[u32],
        _: &[u32],
        _: &[u32],
        _: &[u32],
        _: usize,
        _: &mut [f32; ROWS * ROWS],
    ) {
        unreachable!("AMX is x86-64 only")
    }

    /// Writes a finished 32 x 32 tile (rows x cols valid) with bias, residual and activation.
    #[allow(clippy::too_many_arguments)]
    fn store(
        c: &[f32; ROWS * ROWS],
        row: usize,
        rows: usize,
        col: usize,
        ncols: usize,
        ld: usize,
        epi: Epilogue,
        residual: Option<&[f32]>,
        out: OutPtr,
    ) {
        assert!((row + rows - 1) * ld + col + ncols <= out.len && col + ncols <= ld);
        assert!(residual.is_none_or(|r| r.len() >= (row + rows - 1) * ld + col + ncols));
        assert!(epi.bias.len() >= row + rows && ncols <= ROWS);
        #[cfg(target_arch = "x86_64")]
        if dispatch::avx512_bf16() {
            // SAFETY: AVX-512 is present (checked just above); the bounds were asserted.
            return unsafe { store_wide(c, row, rows, col, ncols, ld, epi, residual, out) };
        }
        for i in 0..rows {
            let bias = epi.bias[row + i];
            let at = (row + i) * ld + col;
            for j in 0..ncols {
                let mut v = c[i * ROWS + j] + bias;
                if let Some(r) = residual {
                    v += r[at + j];
                }
                v = match epi.act {
                    Act::Identity => v,
                    Act::Relu => v.max(0.0),
                    Act::Relu6 => v.clamp(0.0, 6.0),
                };
                // SAFETY: inside `out` (asserted above); only this piece writes this tile.
                unsafe { *out.ptr.add(at + j) = v };
            }
        }
    }
}

/// Where a micro-tile sits in the output and which pass of the K blocks this is.
#[derive(Debug, Clone, Copy)]
struct Tile {
    row: usize,
    col: usize,
    rows: usize,
    cols: usize,
    ld: usize,
    first: bool,
    last: bool,
}

/// One output tile over one K block, on the backend the weights were packed for.
#[allow(clippy::too_many_arguments)]
fn micro_kernel(
    w: &PackedWeights,
    kc: usize,
    a: &[f32],
    b: &[f32],
    out: OutPtr,
    residual: Option<&[f32]>,
    epi: Epilogue,
    t: Tile,
) {
    let (mr, nr) = w.tile();
    // Every index the kernel touches, checked once here so the kernel can use raw loads.
    let end = (t.row + t.rows - 1) * t.ld + t.col + t.cols;
    assert!(
        a.len() == kc * mr
            && b.len() == kc * nr
            && t.rows <= mr
            && t.cols <= nr
            && t.rows > 0
            && t.cols > 0
            && t.col + t.cols <= t.ld
            && end <= out.len
            && residual.is_none_or(|r| r.len() >= end)
            && epi.bias.len() >= t.row + t.rows,
        "sgemm tile out of bounds"
    );
    let body = MicroTile {
        kc,
        a,
        b,
        out,
        residual,
        epi,
        t,
    };
    // SAFETY: `PackedWeights` for a backend is only used where the CPU has it
    // (`dispatch::products` / `supported_vectors`), and the assertion above bounds every load
    // and store the kernel makes.
    unsafe { simd::run(w.vector, body) }
}

/// The arguments of one [`micro_kernel`] call.
struct MicroTile<'a> {
    kc: usize,
    a: &'a [f32],
    b: &'a [f32],
    out: OutPtr,
    residual: Option<&'a [f32]>,
    epi: Epilogue<'a>,
    t: Tile,
}

impl Body for MicroTile<'_> {
    type Out = ();

    #[inline(always)]
    unsafe fn run<S: Simd>(self) {
        // SAFETY: forwarded (the tile's shape is the backend's `tile_shape`).
        unsafe {
            match S::VECTOR {
                Vector::Avx512 => self.tile::<S, 8, 2>(),
                Vector::Avx2 => self.tile::<S, 6, 2>(),
            }
        }
    }
}

impl MicroTile<'_> {
    /// The MR x (NV * W) micro-kernel: MR * NV accumulators; per k, NV loads of X and MR
    /// broadcasts of W.
    ///
    /// # Safety
    /// The CPU has `S`; `a` holds kc*MR and `b` kc*NV*W values; the tile's rows and columns,
    /// and the residual's, lie inside `out` (checked by the caller), and no other thread
    /// writes this tile.
    #[inline(always)]
    unsafe fn tile<S: Simd, const MR: usize, const NV: usize>(self) {
        let MicroTile {
            kc,
            a,
            b,
            out,
            residual,
            epi,
            t,
        } = self;
        let (w, nr) = (S::W, NV * S::W);
        // Lanes of each vector of a row: all, the tile's last partial ones, or none.
        let lanes: [usize; NV] = std::array::from_fn(|v| t.cols.saturating_sub(v * w).min(w));
        let o = out.ptr;
        // SAFETY (all raw accesses and `S` calls below): inside `out` / `residual` / `a` / `b`
        // by the caller's bounds check; only the lanes below `lanes[v]` are accessed.
        let mut acc = [[unsafe { S::zero() }; NV]; MR];
        for (i, r) in acc.iter_mut().enumerate().take(t.rows) {
            if t.first {
                *r = [unsafe { S::splat(epi.bias[t.row + i]) }; NV];
            } else {
                let p = unsafe { o.add((t.row + i) * t.ld + t.col) };
                for (v, rv) in r.iter_mut().enumerate() {
                    *rv = unsafe { load_lanes::<S>(p.add(w * v), lanes[v]) };
                }
            }
        }
        let (ap, bp) = (a.as_ptr(), b.as_ptr());
        for p in 0..kc {
            // Both operands stream: fetch a line of each well ahead of use (past the end of
            // this panel that is the start of the next one, which the next call reads). A
            // prefetch never faults, so addresses past the buffers are harmless.
            unsafe {
                S::prefetch_l1(ap.wrapping_add(p * MR + 64 * MR));
                S::prefetch_l1(bp.wrapping_add(p * nr + 16 * nr));
            }
            let bv: [S::F; NV] =
                std::array::from_fn(|v| unsafe { S::load(bp.add(p * nr + w * v)) });
            for (i, r) in acc.iter_mut().enumerate() {
                let ai = unsafe { S::splat(*ap.add(p * MR + i)) };
                for (rv, x) in r.iter_mut().zip(bv) {
                    *rv = unsafe { S::fma(ai, x, *rv) };
                }
            }
        }
        for (i, r) in acc.iter_mut().enumerate().take(t.rows) {
            let at = (t.row + i) * t.ld + t.col;
            for (v, rv) in r.iter_mut().enumerate() {
                if t.last {
                    if let Some(res) = residual {
                        let q = unsafe { res.as_ptr().add(at + w * v) };
                        *rv = unsafe { S::add(*rv, load_lanes::<S>(q, lanes[v])) };
                    }
                    *rv = unsafe { simd::act::<S>(*rv, epi.act) };
                }
                unsafe { store_lanes::<S>(o.add(at + w * v), *rv, lanes[v]) };
            }
        }
    }
}

/// `n` lanes from `p`: a plain load when full, masked when partial, zero when empty.
///
/// # Safety
/// The CPU has `S`; `p` is readable for `n <= W` values.
#[inline(always)]
unsafe fn load_lanes<S: Simd>(p: *const f32, n: usize) -> S::F {
    // SAFETY: the caller's.
    unsafe {
        if n == S::W {
            S::load(p)
        } else if n == 0 {
            S::zero()
        } else {
            S::load_first(p, n)
        }
    }
}

/// The first `n` lanes of `v` to `p`: a plain store when full, masked when partial.
///
/// # Safety
/// The CPU has `S`; `p` is writable for `n <= W` values.
#[inline(always)]
unsafe fn store_lanes<S: Simd>(p: *mut f32, v: S::F, n: usize) {
    // SAFETY: the caller's.
    unsafe {
        if n == S::W {
            S::store(p, v)
        } else if n > 0 {
            S::store_first(p, v, n)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn reference(w: &[f32], x: &[f32], m: usize, k: usize, cols: usize, epi: Epilogue) -> Vec<f32> {
        let images = x.len() / (k * cols);
        let mut out = vec![0f32; images * m * cols];
        for i in 0..images {
            for r in 0..m {
                for c in 0..cols {
                    let mut s = epi.bias[r] as f64;
                    for p in 0..k {
                        s += w[r * k + p] as f64 * x[i * k * cols + p * cols + c] as f64;
                    }
                    let at = i * m * cols + r * cols + c;
                    if let Some(res) = epi.residual {
                        s += res[at] as f64;
                    }
                    let s = s as f32;
                    out[at] = match epi.act {
                        Act::Identity => s,
                        Act::Relu => s.max(0.0),
                        Act::Relu6 => s.clamp(0.0, 6.0),
                    };
                }
            }
        }
        out
    }

    fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
        a.iter()
            .zip(b)
            .map(|(x, y)| (x - y).abs())
            // A NaN (an element no piece wrote, see `conv_product`) must not vanish in max.
            .fold(
                0f32,
                |m, d| if d.is_nan() { f32::INFINITY } else { m.max(d) },
            )
    }

    /// The product of depth `k` agrees with the reference to f32 summation error.
    fn assert_close(got: &[f32], want: &[f32], k: usize, what: &str) {
        let worst = max_abs_diff(got, want);
        assert!(
            worst < 1e-4 * (k as f32).sqrt(),
            "{what}: max error {worst}"
        );
    }

    fn values(n: usize, seed: u32) -> Vec<f32> {
        let mut s = seed.wrapping_mul(2654435761).wrapping_add(1);
        (0..n)
            .map(|_| {
                s ^= s << 13;
                s ^= s >> 17;
                s ^= s << 5;
                (s % 2001) as f32 / 1000.0 - 1.0
            })
            .collect()
    }

    /// Every backend this CPU runs; under CI an x86-64 CPU without one is a failure (the
    /// kernel's tests would all pass vacuously).
    fn backends() -> Vec<Vector> {
        let v = dispatch::supported_vectors();
        if v.is_empty() {
            eprintln!("SKIPPED: no vector backend on this CPU, the kernel is never used here");
        }
        v
    }

    #[test]
    fn matches_a_plain_triple_loop_on_ragged_shapes() {
        for vector in backends() {
            ragged_shapes(vector);
        }
    }

    fn ragged_shapes(vector: Vector) {
        // Rows not a multiple of MR, columns not of NR, depth over several KC blocks, one and
        // several images, wide outputs split by columns and thin ones by rows.
        for (images, m, k, cols) in [
            (1, 8, 1, 1),
            (1, 13, 7, 5),
            (1, 64, 300, 49),
            (2, 24, 600, 70),
            (1, 40, 27, 1100),
            (3, 200, 520, 33),
            (1, 16, 64, 3136),
        ] {
            let w = values(m * k, 1);
            let x = values(images * k * cols, 2);
            let bias = values(m, 3);
            let res = values(images * m * cols, 4);
            let packed = PackedWeights::for_vector(vector, &w, m, k).expect("valid shape");
            for (act, residual) in [
                (Act::Identity, None),
                (Act::Relu, Some(&res[..])),
                (Act::Relu6, None),
            ] {
                let epi = Epilogue {
                    bias: &bias,
                    residual,
                    act,
                };
                let got = conv_product(&packed, &x, images, Input::Matrix { cols }, epi).unwrap();
                let want = reference(&w, &x, m, k, cols, epi);
                let what = format!("{vector:?} {images}x{m}x{k}x{cols} {act:?}");
                assert_close(&got, &want, k, &what);
            }
        }
    }

    #[test]
    fn bf16_product_is_the_f32_one_to_bf16_precision() {
        let engines = bf16::engines();
        if engines.is_empty() {
            eprintln!(
                "SKIPPED: neither AMX nor AVX512-BF16 on this CPU (or at this POSEGNN_ISA), \
                 the bf16 kernels are never used"
            );
            return;
        }
        let bf = |v: f32| f32::from_bits(bf16::bits(v) << 16);
        // Odd depth, several K blocks, rows and columns not multiples of 32, several images,
        // a wide output split by columns, a thin one by rows.
        for (images, m, k, cols) in [
            (1, 8, 1, 1),
            (1, 13, 7, 5),
            (2, 24, 601, 70),
            (1, 64, 147, 1100),
            (1, 200, 520, 33),
        ] {
            let w = values(m * k, 5);
            let x = values(images * k * cols, 6);
            let bias = values(m, 7);
            let res = values(images * m * cols, 8);
            for (&engine, (act, residual)) in engines
                .iter()
                .flat_map(|e| [(e, (Act::Relu, Some(&res[..]))), (e, (Act::Relu6, None))])
            {
                let epi = Epilogue {
                    bias: &bias,
                    residual,
                    act,
                };
                let packed = PackedWeights::bf16_on(engine, &w, m, k).unwrap();
                let got = conv_product(&packed, &x, images, Input::Matrix { cols }, epi).unwrap();
                // Against the operands rounded the same way only the summation order differs.
                let round = |v: &[f32]| v.iter().map(|&a| bf(a)).collect::<Vec<_>>();
                let want = reference(&round(&w), &round(&x), m, k, cols, epi);
                let what = format!("{engine:?} {images}x{m}x{k}x{cols} {act:?}");
                assert_close(&got, &want, k, &what);
            }
        }
    }

    #[test]
    fn packing_from_the_image_equals_packing_its_unfolded_matrix() {
        let vectors = backends();
        if vectors.is_empty() {
            return;
        }
        // 3 x 9 x 11 image, 3x3 kernel, stride 2, one zero row / column of padding.
        let (c, h, w, kh, kw, stride, pad) = (3, 9, 11, 3, 3, 2, 1);
        let (oh, ow) = (
            (h + 2 * pad - kh) / stride + 1,
            (w + 2 * pad - kw) / stride + 1,
        );
        let image = values(c * h * w, 9);
        let k = c * kh * kw;
        let mut unfolded = vec![0f32; k * oh * ow];
        for ch in 0..c {
            for ky in 0..kh {
                for kx in 0..kw {
                    for oy in 0..oh {
                        for ox in 0..ow {
                            let (iy, ix) = (oy * stride + ky, ox * stride + kx);
                            if iy >= pad && ix >= pad && iy - pad < h && ix - pad < w {
                                unfolded[((ch * kh + ky) * kw + kx) * oh * ow + oy * ow + ox] =
                                    image[(ch * h + iy - pad) * w + ix - pad];
                            }
                        }
                    }
                }
            }
        }
        let unfold = Unfold {
            c,
            h,
            w,
            kh,
            kw,
            stride,
            pad_top: pad,
            pad_left: pad,
            oh,
            ow,
        };
        let (m, weights, bias) = (16, values(16 * k, 10), values(16, 11));
        let epi = Epilogue {
            bias: &bias,
            residual: None,
            act: Act::Identity,
        };
        let mut packings: Vec<_> = vectors
            .iter()
            .filter_map(|&v| PackedWeights::for_vector(v, &weights, m, k))
            .collect();
        packings.extend(
            bf16::engines()
                .iter()
                .filter_map(|&e| PackedWeights::bf16_on(e, &weights, m, k)),
        );
        for packed in &packings {
            let direct = conv_product(packed, &image, 1, Input::Unfold(unfold), epi).unwrap();
            let cols = Input::Matrix { cols: oh * ow };
            let via_matrix = conv_product(packed, &unfolded, 1, cols, epi).unwrap();
            let worst = max_abs_diff(&direct, &via_matrix);
            let what = (packed.vector(), packed.bf16_engine());
            assert!(worst < 1e-5, "{what:?}: {worst}");
        }
    }

    #[test]
    fn mismatched_operands_are_refused() {
        let Some(&vector) = backends().first() else {
            return;
        };
        let packed = PackedWeights::for_vector(vector, &[1.0; 16 * 4], 16, 4).unwrap();
        let bias = [0.0; 16];
        let epi = Epilogue {
            bias: &bias,
            residual: None,
            act: Act::Identity,
        };
        let cols = |cols| Input::Matrix { cols };
        assert!(conv_product(&packed, &[0.0; 4 * 10], 1, cols(9), epi).is_err());
        let short = [0.0; 3];
        let bad = Epilogue {
            bias: &short,
            ..epi
        };
        assert!(conv_product(&packed, &[0.0; 4 * 10], 1, cols(10), bad).is_err());
        assert!(PackedWeights::for_vector(vector, &[1.0; 10], 3, 4).is_none());
    }
}
#[cfg(test)]
mod kernel_speed {
    use super::*;

    /// The micro-kernel on operands that sit in L1, against `examples/fma_peak`: what the
    /// kernel reaches before memory has a say. A measurement, not a check:
    /// `cargo test --release --lib kernel_alone -- --ignored --nocapture`.
    #[test]
    #[ignore]
    fn kernel_alone() {
        for vector in dispatch::supported_vectors() {
            alone(vector);
        }
        if bf16::engines().contains(&bf16::Engine::Dots) {
            // The bf16 engine's 32 x 32 tile over 256 k (8 blocks, 8 KiB per operand).
            let blocks = 8;
            let v = vec![0x3C00_3C00u32; blocks * 256];
            let mut c = [0f32; bf16::ROWS * bf16::ROWS];
            let n = 100_000;
            let start = std::time::Instant::now();
            for _ in 0..n {
                // SAFETY: the dot products are one of this CPU's engines (checked above).
                unsafe { bf16::product(bf16::Engine::Dots, &v, &v, &v, &v, blocks, &mut c) };
                std::hint::black_box(&mut c);
            }
            let s = start.elapsed().as_secs_f64();
            let flops = (n * bf16::ROWS * bf16::ROWS * 2 * blocks * 32) as f64;
            println!(
                "kernel alone (bf16 dots, 32 x 32): {:.0} GFLOP/s",
                flops / s / 1e9
            );
        }
    }

    fn alone(vector: Vector) {
        let (mr, nr) = tile_shape(vector);
        let kc = 256;
        let w = PackedWeights::for_vector(vector, &vec![0.001f32; mr * kc], mr, kc).unwrap();
        let a = vec![0.001f32; kc * mr];
        let b = vec![0.002f32; kc * nr];
        let bias = vec![0f32; mr];
        let mut out = vec![0f32; mr * nr];
        let o = OutPtr {
            ptr: out.as_mut_ptr(),
            len: out.len(),
        };
        let epi = Epilogue {
            bias: &bias,
            residual: None,
            act: Act::Identity,
        };
        let t = Tile {
            row: 0,
            col: 0,
            rows: mr,
            cols: nr,
            ld: nr,
            first: false,
            last: false,
        };
        let n = 200_000;
        let start = std::time::Instant::now();
        for _ in 0..n {
            micro_kernel(&w, kc, &a, &b, o, None, epi, t);
        }
        let s = start.elapsed().as_secs_f64();
        println!(
            "kernel alone ({vector:?}, {mr} x {nr}): {:.0} GFLOP/s",
            (n * kc * mr * nr * 2) as f64 / s / 1e9
        );
    }
}
