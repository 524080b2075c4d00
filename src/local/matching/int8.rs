//! Mutual nearest neighbours on int8 descriptors with integer dot products: what the service
//! runs against a map's stored int8 rows (`round(127 x)`, see `map::points`), the query's unit
//! descriptors quantized the same way once per query.
//!
//! A similarity is `dot_i32(a, b) as f32 * inv_norm(b) * inv_norm(a)`, in that order on every
//! backend: the integer dot is exact and the two roundings are the same instructions, so the
//! scalar, AVX2 and AVX-512 VNNI paths return the same matches bit for bit (a replica on another
//! CPU agrees). The sum of 64 products of at most 127^2 stays below 2^24, so its f32 is exact too.
//!
//! The similarity matrix is never stored: B is packed in groups of `LANES` rows (each group's 16
//! runs of 4 bytes, one register per run), a thread takes blocks of A's rows, four at a time
//! against one group, and keeps per row a best per lane and per column its own best, merged at
//! the end as in the f32 path.

use rayon::prelude::*;

use super::{Best, Match};
use crate::kernels::dispatch::{self, Isa};

/// The descriptor length this kernel is written for (XFeat's).
pub const DIM: usize = 64;
/// 4-byte runs per descriptor.
const RUNS: usize = DIM / 4;
/// Rows of B per packed group: 16 i32 lanes, one AVX-512 register (two AVX2 ones).
const LANES: usize = 16;
/// Rows of A one thread takes at a time.
const BLOCK: usize = 64;

/// One value of a unit descriptor as the map stores it: `127 x` rounded half away from zero,
/// clamped to +-127. Written as an add and a truncating cast rather than `f32::round`, which
/// the baseline x86-64 build calls out of line (a quarter of the matching's time at 4096
/// keypoints); it differs from `round` only where `127 x + 0.5` itself rounds, a few values
/// in 2^24, and the map's writer uses this same function.
#[inline]
pub fn quantize(x: f32) -> i8 {
    let v = (x * 127.0).clamp(-127.0, 127.0);
    (v + 0.5f32.copysign(v)) as i8
}

/// A set of int8 descriptors with the reciprocal of each row's length.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Int8Rows {
    values: Vec<i8>,
    inv_norm: Vec<f32>,
}

impl Int8Rows {
    /// F32 descriptors (`values.len()` a multiple of [`DIM`]), each row scaled so its largest
    /// magnitude is 127 and rounded: a cosine does not see a row's scale, and a unit 64-d
    /// descriptor's largest value is ~0.3-0.5, so the fixed `127 x` of the map's storage would
    /// leave most of the int8 range unused (a map's own rows stay as it stored them).
    pub fn quantize(values: &[f32]) -> Self {
        let mut q = Vec::with_capacity(values.len());
        for row in values.chunks_exact(DIM) {
            let max = row.iter().fold(0f32, |m, &x| m.max(x.abs()));
            let scale = if max > 0.0 { 1.0 / max } else { 0.0 };
            q.extend(row.iter().map(|&x| quantize(x * scale)));
        }
        Self::from_i8(q)
    }

    /// Stored int8 rows as they are. -128 never occurs in what `quantize` or a map writes; it is
    /// clamped to -127 here so the AVX2 path's `abs` cannot overflow.
    pub fn from_i8(mut values: Vec<i8>) -> Self {
        values.truncate(values.len() / DIM * DIM);
        for v in values.iter_mut() {
            *v = (*v).max(-127);
        }
        let inv_norm = values
            .chunks_exact(DIM)
            .map(|r| {
                let n2: i32 = r.iter().map(|&x| x as i32 * x as i32).sum();
                // A zero row has similarity 0 with everything, as its f32 twin.
                if n2 == 0 {
                    0.0
                } else {
                    1.0 / (n2 as f32).sqrt()
                }
            })
            .collect();
        Self { values, inv_norm }
    }

    /// Rows held.
    pub fn len(&self) -> usize {
        self.inv_norm.len()
    }

    /// Whether there are none.
    pub fn is_empty(&self) -> bool {
        self.inv_norm.is_empty()
    }
}

/// B in the kernels' layout: per group of `LANES` rows, per 4-byte run, the `LANES` rows' bytes
/// of that run side by side, with each row's 1/|b| and 128 x its byte sum (for the kernels that
/// offset A's bytes to unsigned). Padding rows have a NaN reciprocal: their similarities are
/// NaN and never win a comparison.
struct Packed {
    groups: usize,
    bytes: Vec<i8>,
    inv_norm: Vec<f32>,
    offset: Vec<i32>,
    /// Per group: every adjacent pair of bytes (2p, 2p + 1) of its rows has |b0| + |b1| <=
    /// [`PAIR_LIMIT`], so AVX2's `vpmaddubsw` of A's bytes offset to unsigned cannot saturate.
    small: Vec<bool>,
    /// Per group: also the pair's bytes and those of the same pair in the next run (runs 2r
    /// and 2r + 1) together stay within [`PAIR_LIMIT`], so two runs' `vpmaddubsw` sums add in
    /// i16 without overflow before one `vpmaddwd` widens them (implies `small`).
    tiny: Vec<bool>,
}

/// The largest |b0| + |b1| of a pair for which `vpmaddubsw` of unsigned bytes (at most 255)
/// by B's signed pair stays within an i16: 255 x 128 = 32640. A map stores `round(127 x)` of
/// unit descriptors, whose values rarely pass 64, so nearly all its groups qualify; rows scaled
/// to a largest value of 127 (a query's) mostly do not.
const PAIR_LIMIT: i32 = 128;

fn pack(b: &Int8Rows) -> Packed {
    let m = b.len();
    let groups = m.div_ceil(LANES);
    let mut bytes = vec![0i8; groups * RUNS * LANES * 4];
    let mut inv_norm = vec![f32::NAN; groups * LANES];
    let mut offset = vec![0i32; groups * LANES];
    let mut small = vec![true; groups];
    let mut tiny = vec![true; groups];
    for j in 0..m {
        let (g, r) = (j / LANES, j % LANES);
        let row = &b.values[j * DIM..(j + 1) * DIM];
        for k in 0..RUNS {
            let at = ((g * RUNS + k) * LANES + r) * 4;
            bytes[at..at + 4].copy_from_slice(&row[4 * k..4 * k + 4]);
        }
        inv_norm[j] = b.inv_norm[j];
        offset[j] = 128 * row.iter().map(|&x| x as i32).sum::<i32>();
        let abs = |k: usize| (row[k] as i32).abs();
        small[g] &= (0..DIM / 2).all(|p| abs(2 * p) + abs(2 * p + 1) <= PAIR_LIMIT);
        // Byte 2p + q of run 2r is byte 8r + 2p + q of the row; the next run's is 4 further.
        tiny[g] &= (0..RUNS / 2).all(|r| {
            (0..2).all(|p| {
                let at = 8 * r + 2 * p;
                abs(at) + abs(at + 1) + abs(at + 4) + abs(at + 5) <= PAIR_LIMIT
            })
        });
    }
    Packed {
        groups,
        bytes,
        inv_norm,
        offset,
        small,
        tiny,
    }
}

/// Which code computes the dot products.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Backend {
    /// Plain Rust.
    Scalar,
    /// AVX2: `vpmaddubsw` + `vpmaddwd`, on the query's bytes offset to unsigned where B's
    /// group allows it, else with `vpsignb` first.
    Avx2,
    /// AVX-512 VNNI: `vpdpbusd` on the query's bytes offset to unsigned.
    Avx512Vnni,
}

impl Backend {
    /// The best backend the dispatch level and the CPU allow.
    pub fn detect() -> Self {
        let isa = dispatch::isa();
        #[cfg(target_arch = "x86_64")]
        {
            use std::arch::is_x86_feature_detected as has;
            if isa >= Isa::Avx512 && has!("avx512vnni") && has!("avx512bw") {
                return Backend::Avx512Vnni;
            }
            if isa >= Isa::Avx2 {
                return Backend::Avx2;
            }
        }
        let _ = isa;
        Backend::Scalar
    }

    /// Every backend this CPU can run, at or below the dispatch level (what the tests compare).
    pub fn supported() -> Vec<Self> {
        let best = Self::detect();
        [Backend::Scalar, Backend::Avx2, Backend::Avx512Vnni]
            .into_iter()
            .filter(|b| match best {
                Backend::Scalar => *b == Backend::Scalar,
                Backend::Avx2 => *b != Backend::Avx512Vnni,
                Backend::Avx512Vnni => true,
            })
            .collect()
    }

    /// Name for logs and benchmarks.
    pub fn name(self) -> &'static str {
        match self {
            Backend::Scalar => "scalar",
            Backend::Avx2 => "avx2",
            Backend::Avx512Vnni => "avx512-vnni",
        }
    }
}

/// Mutual nearest neighbours between `a` and `b` by cosine similarity of their int8 rows, ordered
/// by `a`'s index; ties go to the lower index, as in the f32 path. With `min_similarity`, only
/// matches above it are kept.
pub fn mutual_nearest_i8(a: &Int8Rows, b: &Int8Rows, min_similarity: Option<f32>) -> Vec<Match> {
    mutual_nearest_with(Backend::detect(), a, b, min_similarity)
}

/// [`mutual_nearest_i8`] on a chosen backend (the tests and the benchmark compare them). A
/// backend the CPU lacks falls back to the best one it has.
pub fn mutual_nearest_with(
    backend: Backend,
    a: &Int8Rows,
    b: &Int8Rows,
    min_similarity: Option<f32>,
) -> Vec<Match> {
    let backend = if Backend::supported().contains(&backend) {
        backend
    } else {
        Backend::detect()
    };
    let (n, m) = (a.len(), b.len());
    if n == 0 || m == 0 {
        return Vec::new();
    }
    let packed = pack(b);
    let width = packed.groups * LANES;
    let mut row_best = vec![Best::NONE; n];
    let (_, col_i) = row_best
        .par_chunks_mut(BLOCK)
        .enumerate()
        .fold(
            || (vec![f32::NEG_INFINITY; width], vec![u32::MAX; width]),
            |mut cols, (block, rows)| {
                sweep(backend, a, block * BLOCK, rows, &packed, &mut cols);
                cols
            },
        )
        .reduce(
            || (vec![f32::NEG_INFINITY; width], vec![u32::MAX; width]),
            |mut x, y| {
                for j in 0..width {
                    let mut p = Best {
                        value: x.0[j],
                        index: x.1[j],
                    };
                    p.offer(y.0[j], y.1[j]);
                    (x.0[j], x.1[j]) = (p.value, p.index);
                }
                x
            },
        );
    row_best
        .iter()
        .enumerate()
        .filter_map(|(i, best)| {
            let j = best.index as usize;
            let mutual = j < m && col_i[j] as usize == i;
            let similar = min_similarity.is_none_or(|t| best.value > t);
            (mutual && similar).then_some(Match {
                a: i as u32,
                b: best.index,
                similarity: best.value,
            })
        })
        .collect()
}

/// What one quad of A's rows keeps while it sweeps B: per row, the best per lane so far.
#[derive(Clone, Copy)]
struct Lanes {
    value: [[f32; LANES]; 4],
    index: [[u32; LANES]; 4],
}

/// Rows `r0..r0 + rows.len()` of A against every group of B: each row's best into `rows`,
/// each column's best over these rows offered to `cols` (values, indices).
fn sweep(
    backend: Backend,
    a: &Int8Rows,
    r0: usize,
    rows: &mut [Best],
    b: &Packed,
    cols: &mut (Vec<f32>, Vec<u32>),
) {
    // Four rows of A at a time; the last quad's missing rows are zero and never offered.
    for q0 in (0..rows.len()).step_by(4) {
        let count = (rows.len() - q0).min(4);
        let mut quad = Quad {
            rows: [[0i8; DIM]; 4],
            inv_norm: [0.0; 4],
            first: (r0 + q0) as u32,
            count,
        };
        for t in 0..count {
            let i = r0 + q0 + t;
            quad.rows[t].copy_from_slice(&a.values[i * DIM..(i + 1) * DIM]);
            quad.inv_norm[t] = a.inv_norm[i];
        }
        let mut lanes = Lanes {
            value: [[f32::NEG_INFINITY; LANES]; 4],
            index: [[u32::MAX; LANES]; 4],
        };
        let (col_v, col_i) = (&mut cols.0[..], &mut cols.1[..]);
        match backend {
            #[cfg(target_arch = "x86_64")]
            Backend::Avx2 => {
                // SAFETY: `Backend::supported` admits AVX2 only where dispatch saw the CPU run
                // it; the kernel reads and writes within the packed groups and `cols`, both
                // `b.groups * LANES` long.
                unsafe { x86::sweep_avx2(&quad, b, &mut lanes, col_v, col_i) }
            }
            #[cfg(target_arch = "x86_64")]
            Backend::Avx512Vnni => {
                // SAFETY: as above, for AVX-512 F, BW and VNNI.
                unsafe { x86::sweep_vnni(&quad, b, &mut lanes, col_v, col_i) }
            }
            _ => sweep_scalar(&quad, b, &mut lanes, col_v, col_i),
        }
        for t in 0..count {
            for l in 0..LANES {
                rows[q0 + t].offer(lanes.value[t][l], lanes.index[t][l]);
            }
        }
    }
}

/// Up to four consecutive rows of A, from row `first`.
struct Quad {
    rows: [[i8; DIM]; 4],
    inv_norm: [f32; 4],
    first: u32,
    count: usize,
}

/// The bytes of group `g` (RUNS x LANES x 4).
fn group(b: &Packed, g: usize) -> &[i8] {
    let run = RUNS * LANES * 4;
    &b.bytes[g * run..(g + 1) * run]
}

/// The scalar path, and the definition the vector paths follow step for step: the similarity
/// `dot as f32 * inv_b * inv_a`, strict comparisons (the first index keeps a tie).
fn sweep_scalar(quad: &Quad, b: &Packed, lanes: &mut Lanes, col_v: &mut [f32], col_i: &mut [u32]) {
    for g in 0..b.groups {
        let bytes = group(b, g);
        for t in 0..quad.count {
            let q = &quad.rows[t];
            for l in 0..LANES {
                let mut acc = 0i32;
                for k in 0..RUNS {
                    let at = (k * LANES + l) * 4;
                    for u in 0..4 {
                        acc += q[4 * k + u] as i32 * bytes[at + u] as i32;
                    }
                }
                let j = g * LANES + l;
                let s = acc as f32 * b.inv_norm[j] * quad.inv_norm[t];
                if s > lanes.value[t][l] {
                    lanes.value[t][l] = s;
                    lanes.index[t][l] = j as u32;
                }
                if s > col_v[j] {
                    col_v[j] = s;
                    col_i[j] = quad.first + t as u32;
                }
            }
        }
    }
}

// Register arrays indexed by row and run read clearer as index loops.
#[cfg(target_arch = "x86_64")]
#[allow(clippy::needless_range_loop)]
mod x86 {
    use std::arch::x86_64::*;

    use super::{DIM, LANES, Lanes, Packed, Quad, RUNS, group};

    /// The 4-byte run `k` of a row as one i32, for a broadcast.
    #[inline(always)]
    fn run(q: &[i8; DIM], k: usize) -> i32 {
        i32::from_le_bytes([
            q[4 * k] as u8,
            q[4 * k + 1] as u8,
            q[4 * k + 2] as u8,
            q[4 * k + 3] as u8,
        ])
    }

    /// AVX2 has no signed x signed byte product. Where B's group has only small pairs
    /// (`Packed::small`), A's bytes offset by 128 to unsigned times B's, less each B row's
    /// 128 x (sum of its bytes), as on VNNI; elsewhere |a| (unsigned) times b with a's sign
    /// (`vpsignb`), two of which (at most 2 x 127^2) fit an i16. Both give the exact dot
    /// product; the offset saves the `vpsignb` of every product (the criterion bench 4096 x
    /// 1536 on a map's rows, Zen 3: 4.40-4.47 -> 3.21-3.70 ms). Each group is two registers
    /// of 8 lanes; the updates are compare-and-blend.
    #[target_feature(enable = "avx2")]
    pub(super) unsafe fn sweep_avx2(
        quad: &Quad,
        b: &Packed,
        lanes: &mut Lanes,
        col_v: &mut [f32],
        col_i: &mut [u32],
    ) {
        assert!(col_v.len() >= b.groups * LANES && col_i.len() >= b.groups * LANES);
        let flip = _mm256_set1_epi8(-128);
        let mut qa = [[_mm256_setzero_si256(); RUNS]; 4];
        let mut qabs = [[_mm256_setzero_si256(); RUNS]; 4];
        let mut qu = [[_mm256_setzero_si256(); RUNS]; 4];
        for t in 0..4 {
            for k in 0..RUNS {
                qa[t][k] = _mm256_set1_epi32(run(&quad.rows[t], k));
                qabs[t][k] = _mm256_abs_epi8(qa[t][k]);
                qu[t][k] = _mm256_xor_si256(qa[t][k], flip);
            }
        }
        let inv_a: [__m256; 4] = std::array::from_fn(|t| _mm256_set1_ps(quad.inv_norm[t]));
        let row: [__m256i; 4] =
            std::array::from_fn(|t| _mm256_set1_epi32((quad.first + t as u32) as i32));
        // SAFETY (of every pointer access): the lane arrays hold 4 x 16 values; group g's bytes
        // are 2 x RUNS registers; its offsets and columns g * 16..g * 16 + 16 exist (`pack`
        // gives every group 16 of each; the columns asserted above).
        unsafe {
            let mut best_v: [[__m256; 2]; 4] = std::array::from_fn(|t| {
                [0, 1].map(|h| _mm256_loadu_ps(lanes.value[t].as_ptr().add(8 * h)))
            });
            let mut best_i: [[__m256i; 2]; 4] = std::array::from_fn(|t| {
                [0, 1].map(|h| {
                    _mm256_loadu_si256(lanes.index[t].as_ptr().add(8 * h) as *const __m256i)
                })
            });
            for g in 0..b.groups {
                let p = group(b, g).as_ptr() as *const __m256i;
                let start = || {
                    [0, 1].map(|h| {
                        let at = b.offset.as_ptr().add(g * LANES + 8 * h);
                        _mm256_sub_epi32(
                            _mm256_setzero_si256(),
                            _mm256_loadu_si256(at as *const __m256i),
                        )
                    })
                };
                let acc = if b.tiny[g] {
                    dots_avx2::<2>(p, [start(); 4], |t, k, bk| {
                        _mm256_maddubs_epi16(qu[t][k], bk)
                    })
                } else if b.small[g] {
                    dots_avx2::<1>(p, [start(); 4], |t, k, bk| {
                        _mm256_maddubs_epi16(qu[t][k], bk)
                    })
                } else {
                    dots_avx2::<1>(p, [[_mm256_setzero_si256(); 2]; 4], |t, k, bk| {
                        _mm256_maddubs_epi16(qabs[t][k], _mm256_sign_epi8(bk, qa[t][k]))
                    })
                };
                for h in 0..2 {
                    let j0 = g * LANES + 8 * h;
                    let inv_b = _mm256_loadu_ps(b.inv_norm.as_ptr().add(j0));
                    let j = _mm256_add_epi32(
                        _mm256_set1_epi32(j0 as i32),
                        _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7),
                    );
                    let mut cv = _mm256_loadu_ps(col_v.as_ptr().add(j0));
                    let mut ci = _mm256_loadu_si256(col_i.as_ptr().add(j0) as *const __m256i);
                    for t in 0..quad.count {
                        let s = _mm256_mul_ps(
                            _mm256_mul_ps(_mm256_cvtepi32_ps(acc[t][h]), inv_b),
                            inv_a[t],
                        );
                        let up = _mm256_cmp_ps::<_CMP_GT_OQ>(s, best_v[t][h]);
                        best_v[t][h] = _mm256_blendv_ps(best_v[t][h], s, up);
                        best_i[t][h] = _mm256_blendv_epi8(best_i[t][h], j, _mm256_castps_si256(up));
                        let upc = _mm256_cmp_ps::<_CMP_GT_OQ>(s, cv);
                        cv = _mm256_blendv_ps(cv, s, upc);
                        ci = _mm256_blendv_epi8(ci, row[t], _mm256_castps_si256(upc));
                    }
                    _mm256_storeu_ps(col_v.as_mut_ptr().add(j0), cv);
                    _mm256_storeu_si256(col_i.as_mut_ptr().add(j0) as *mut __m256i, ci);
                }
            }
            for t in 0..4 {
                for h in 0..2 {
                    _mm256_storeu_ps(lanes.value[t].as_mut_ptr().add(8 * h), best_v[t][h]);
                    _mm256_storeu_si256(
                        lanes.index[t].as_mut_ptr().add(8 * h) as *mut __m256i,
                        best_i[t][h],
                    );
                }
            }
        }
    }

    /// One group's dot products with a quad of A's rows, added to `acc` (per row, the group's
    /// lanes 0..8 and 8..16): `pairs(t, k, b)` is the i16 sums of byte pairs of row t's run k
    /// with B's register `b` of that run, `R` runs of them added in i16 before one
    /// `vpmaddwd` widens them to i32. `R = 2` where the group allows it (`Packed::tiny`): one
    /// widening per two runs, which took a quarter of the sweep's time on Zen 3; 93.8 % of the
    /// redkitchen map's groups qualify; 2048 x 1536 on one Zen 3 thread, best of 300 passes,
    /// six alternated runs: 3.12-4.87 -> 2.73-2.89 ms.
    ///
    /// # Safety
    /// The CPU has AVX2; `p` points at a group's 2 x RUNS registers; the sum
    /// of `R` of `pairs`' values does not overflow an i16.
    #[target_feature(enable = "avx2")]
    #[inline]
    unsafe fn dots_avx2<const R: usize>(
        p: *const __m256i,
        mut acc: [[__m256i; 2]; 4],
        pairs: impl Fn(usize, usize, __m256i) -> __m256i,
    ) -> [[__m256i; 2]; 4] {
        // The safety comment below leans on it; checked where the function is instantiated.
        const { assert!(R > 0 && RUNS.is_multiple_of(R)) };
        let ones = _mm256_set1_epi16(1);
        for k in (0..RUNS).step_by(R) {
            // SAFETY: registers 2k..2(k + R) are inside the group (R divides RUNS).
            let bk: [[__m256i; 2]; R] = std::array::from_fn(|r| {
                [0, 1].map(|h| unsafe { _mm256_loadu_si256(p.add(2 * (k + r) + h)) })
            });
            for t in 0..4 {
                for h in 0..2 {
                    let mut sum = pairs(t, k, bk[0][h]);
                    for (r, b) in bk.iter().enumerate().skip(1) {
                        sum = _mm256_add_epi16(sum, pairs(t, k + r, b[h]));
                    }
                    acc[t][h] = _mm256_add_epi32(acc[t][h], _mm256_madd_epi16(sum, ones));
                }
            }
        }
        acc
    }

    /// VNNI multiplies unsigned by signed bytes into i32 directly: A's bytes are offset by 128
    /// to unsigned (their top bit flipped), and each B row's 128 x (sum of its bytes)
    /// subtracted first, which leaves the exact dot product.
    #[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
    pub(super) unsafe fn sweep_vnni(
        quad: &Quad,
        b: &Packed,
        lanes: &mut Lanes,
        col_v: &mut [f32],
        col_i: &mut [u32],
    ) {
        assert!(col_v.len() >= b.groups * LANES && col_i.len() >= b.groups * LANES);
        let flip = _mm512_set1_epi8(-128);
        let mut qa = [[_mm512_setzero_si512(); RUNS]; 4];
        for t in 0..4 {
            for k in 0..RUNS {
                qa[t][k] = _mm512_xor_si512(_mm512_set1_epi32(run(&quad.rows[t], k)), flip);
            }
        }
        let inv_a: [__m512; 4] = std::array::from_fn(|t| _mm512_set1_ps(quad.inv_norm[t]));
        let row: [__m512i; 4] =
            std::array::from_fn(|t| _mm512_set1_epi32((quad.first + t as u32) as i32));
        let step = _mm512_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15);
        // SAFETY (of every pointer access): the lane arrays hold 4 x 16 values; group g's bytes
        // are RUNS registers; offsets, reciprocals and columns g * 16..g * 16 + 16 exist.
        unsafe {
            let mut best_v: [__m512; 4] =
                std::array::from_fn(|t| _mm512_loadu_ps(lanes.value[t].as_ptr()));
            let mut best_i: [__m512i; 4] = std::array::from_fn(|t| {
                _mm512_loadu_si512(lanes.index[t].as_ptr() as *const __m512i)
            });
            for g in 0..b.groups {
                let p = group(b, g).as_ptr() as *const __m512i;
                let j0 = g * LANES;
                let start = _mm512_sub_epi32(
                    _mm512_setzero_si512(),
                    _mm512_loadu_si512(b.offset.as_ptr().add(j0) as *const __m512i),
                );
                let mut acc = [start; 4];
                for k in 0..RUNS {
                    let bk = _mm512_loadu_si512(p.add(k));
                    for t in 0..4 {
                        acc[t] = _mm512_dpbusd_epi32(acc[t], qa[t][k], bk);
                    }
                }
                let inv_b = _mm512_loadu_ps(b.inv_norm.as_ptr().add(j0));
                let j = _mm512_add_epi32(_mm512_set1_epi32(j0 as i32), step);
                let mut cv = _mm512_loadu_ps(col_v.as_ptr().add(j0));
                let mut ci = _mm512_loadu_si512(col_i.as_ptr().add(j0) as *const __m512i);
                for t in 0..quad.count {
                    let s =
                        _mm512_mul_ps(_mm512_mul_ps(_mm512_cvtepi32_ps(acc[t]), inv_b), inv_a[t]);
                    let up = _mm512_cmp_ps_mask::<_CMP_GT_OQ>(s, best_v[t]);
                    best_v[t] = _mm512_mask_blend_ps(up, best_v[t], s);
                    best_i[t] = _mm512_mask_blend_epi32(up, best_i[t], j);
                    let upc = _mm512_cmp_ps_mask::<_CMP_GT_OQ>(s, cv);
                    cv = _mm512_mask_blend_ps(upc, cv, s);
                    ci = _mm512_mask_blend_epi32(upc, ci, row[t]);
                }
                _mm512_storeu_ps(col_v.as_mut_ptr().add(j0), cv);
                _mm512_storeu_si512(col_i.as_mut_ptr().add(j0) as *mut __m512i, ci);
            }
            for t in 0..4 {
                _mm512_storeu_ps(lanes.value[t].as_mut_ptr(), best_v[t]);
                _mm512_storeu_si512(lanes.index[t].as_mut_ptr() as *mut __m512i, best_i[t]);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn random_rows(n: usize, seed: u64) -> Vec<f32> {
        let mut state = seed;
        let mut next = || {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((state >> 40) as f32 / (1u64 << 24) as f32) - 0.5
        };
        let mut v: Vec<f32> = (0..n * DIM).map(|_| next()).collect();
        for r in v.chunks_exact_mut(DIM) {
            let len = r.iter().map(|x| x * x).sum::<f32>().sqrt();
            r.iter_mut().for_each(|x| *x /= len);
        }
        v
    }

    /// The definition, one pair at a time.
    fn brute(a: &Int8Rows, b: &Int8Rows) -> Vec<(u32, u32, f32)> {
        let sim = |i: usize, j: usize| -> f32 {
            let d: i32 = (0..DIM)
                .map(|k| a.values[i * DIM + k] as i32 * b.values[j * DIM + k] as i32)
                .sum();
            d as f32 * b.inv_norm[j] * a.inv_norm[i]
        };
        let argmax = |len: usize, f: &dyn Fn(usize) -> f32| {
            (0..len).fold((0, f32::NEG_INFINITY), |(bi, bv), k| {
                let v = f(k);
                if v > bv { (k, v) } else { (bi, bv) }
            })
        };
        (0..a.len())
            .filter_map(|i| {
                let (j, s) = argmax(b.len(), &|j| sim(i, j));
                let (back, _) = argmax(a.len(), &|k| sim(k, j));
                (back == i).then_some((i as u32, j as u32, s))
            })
            .collect()
    }

    #[test]
    fn every_backend_gives_the_definition_exactly() {
        // Sizes that are not multiples of a block, a quad or a group.
        for (n, m, seed) in [(1, 1, 1), (7, 3, 2), (131, 77, 3), (300, 517, 4)] {
            let a = Int8Rows::quantize(&random_rows(n, seed));
            let b = Int8Rows::quantize(&random_rows(m, seed + 100));
            let want = brute(&a, &b);
            assert!(!want.is_empty());
            for backend in Backend::supported() {
                let got: Vec<(u32, u32, f32)> = mutual_nearest_with(backend, &a, &b, None)
                    .iter()
                    .map(|m| (m.a, m.b, m.similarity))
                    .collect();
                assert_eq!(got, want, "{} at {n} x {m}", backend.name());
            }
        }
    }

    #[test]
    fn map_rows_take_the_offset_path_and_give_the_definition_exactly() {
        // B as a map stores it, round(127 x) of unit rows: small pairs, the AVX2 offset path
        // with two runs summed in i16. Rows 32..48 (group 2) get a pair of +-127, a group that
        // must take the vpsignb path; rows 80.. a pair summing to exactly the limit (64 + 64),
        // still the offset path, one run at a time.
        let map_rows = |n: usize, seed: u64| -> Int8Rows {
            let mut v: Vec<i8> = random_rows(n, seed).iter().map(|&x| quantize(x)).collect();
            for j in 32..48 {
                v[j * DIM + 6] = 127;
                v[j * DIM + 7] = if j % 2 == 0 { -127 } else { 127 };
            }
            for j in 80..n {
                v[j * DIM + 2] = -64;
                v[j * DIM + 3] = 64;
            }
            Int8Rows::from_i8(v)
        };
        for (n, m, seed) in [(131, 97, 5), (300, 517, 6)] {
            // The query side as the service quantizes it (largest value 127 per row), with
            // copies of some of B's rows so that the extremes of both sides meet.
            let mut a = Int8Rows::quantize(&random_rows(n, seed));
            let b = map_rows(m, seed + 100);
            for i in 0..30 {
                let j = (7 * i + 40) % m;
                a.values[i * DIM..(i + 1) * DIM].copy_from_slice(&b.values[j * DIM..(j + 1) * DIM]);
            }
            let a = Int8Rows::from_i8(a.values);
            let packed = pack(&b);
            assert!(!packed.small[2], "the group with a 127 + 127 pair");
            assert!(packed.small.iter().filter(|&&s| s).count() >= packed.groups - 1);
            // Groups of every path: two runs summed in i16 (most), one run at a time (rows
            // 80.., whose pair at the limit leaves no room for the next run's), vpsignb.
            assert!(packed.small[5] && !packed.tiny[5], "a pair at the limit");
            assert!(packed.tiny.iter().filter(|&&t| t).count() >= 2);
            assert!(
                packed
                    .tiny
                    .iter()
                    .zip(&packed.small)
                    .all(|(&t, &s)| s || !t)
            );
            let want = brute(&a, &b);
            assert!(want.len() >= 30);
            for backend in Backend::supported() {
                let got: Vec<(u32, u32, f32)> = mutual_nearest_with(backend, &a, &b, None)
                    .iter()
                    .map(|m| (m.a, m.b, m.similarity))
                    .collect();
                assert_eq!(got, want, "{} at {n} x {m}", backend.name());
            }
        }
    }

    #[test]
    fn ties_go_to_the_lower_index_and_extremes_do_not_overflow() {
        // Rows of +-127 only: the largest products; duplicates make exact ties.
        let row =
            |s: i8| -> Vec<i8> { (0..DIM).map(|k| if k % 3 == 0 { -s } else { s }).collect() };
        let a = Int8Rows::from_i8([row(127), row(127), row(-127)].concat());
        let b = Int8Rows::from_i8([row(-127), row(127), row(127), vec![-128; DIM]].concat());
        for backend in Backend::supported() {
            let got: Vec<(u32, u32)> = mutual_nearest_with(backend, &a, &b, None)
                .iter()
                .map(|m| (m.a, m.b))
                .collect();
            // a0 and a1 tie for b1, b1 and b2 tie for a0: a0-b1. a2 = -a0 is b0 exactly, and
            // b3 (clamped to -127) is -127 everywhere.
            assert_eq!(got, vec![(0, 1), (2, 0)], "{}", backend.name());
        }
    }

    #[test]
    fn close_to_the_f32_matches() {
        let (a, b) = (random_rows(400, 7), random_rows(600, 8));
        // Perturbed copies of b among a's rows, so there are real matches to keep.
        let mut a = a;
        a[..100 * DIM].copy_from_slice(&b[..100 * DIM]);
        let f32m = super::super::mutual_nearest(&a, &b, DIM, Some(0.9)).unwrap();
        let i8m = mutual_nearest_i8(&Int8Rows::quantize(&a), &Int8Rows::quantize(&b), Some(0.9));
        assert_eq!(f32m.len(), 100);
        let pairs = |m: &[Match]| m.iter().map(|m| (m.a, m.b)).collect::<Vec<_>>();
        assert_eq!(pairs(&f32m), pairs(&i8m));
        for (x, y) in f32m.iter().zip(&i8m) {
            assert!((x.similarity - y.similarity).abs() < 1e-3);
        }
    }

    #[test]
    fn empty_sets_have_no_matches() {
        let a = Int8Rows::quantize(&random_rows(3, 1));
        assert!(mutual_nearest_i8(&a, &Int8Rows::default(), None).is_empty());
        assert!(mutual_nearest_i8(&Int8Rows::default(), &a, None).is_empty());
    }
}
