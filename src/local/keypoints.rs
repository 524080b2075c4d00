//! From XFeat's raw maps to keypoints: the full-resolution keypoint heatmap, 5x5 non-maximum
//! suppression, scores, the `top_k` best, and descriptors sampled at them, with the arithmetic
//! of the original code (`xfeat.py`'s `detectAndCompute` and PyTorch's `grid_sample`) so that
//! the keypoints and descriptors agree with it.
//!
//! One quirk is kept on purpose: the original normalises keypoint coordinates by (W - 1, H - 1)
//! but samples with `align_corners=False`, so the sampled position is `x * W / (W - 1) - 0.5`,
//! not `x`. Nearer the right and bottom edges the score reads the heatmap one pixel over. The
//! network was trained and evaluated that way; doing it "right" would change which keypoints
//! are kept.

use crate::kernels::units;

/// How keypoints are detected.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DetectOptions {
    /// Keypoints kept per image, best first.
    pub top_k: usize,
    /// A heatmap value must exceed this to be a keypoint.
    pub threshold: f32,
    /// Side of the non-maximum-suppression window (odd).
    pub nms_window: usize,
}

impl Default for DetectOptions {
    /// The original's defaults: 4096 keypoints, threshold 0.05, a 5x5 window.
    fn default() -> Self {
        Self {
            top_k: 4096,
            threshold: 0.05,
            nms_window: 5,
        }
    }
}

/// A (H, W) f32 map, row-major.
#[derive(Debug, Clone, Copy)]
pub struct Map2<'a> {
    /// The values.
    pub data: &'a [f32],
    /// Rows.
    pub h: usize,
    /// Columns.
    pub w: usize,
}

impl Map2<'_> {
    /// The value at (x, y), or 0 outside the map (`grid_sample`'s zero padding).
    #[inline]
    fn at(&self, x: i64, y: i64) -> f32 {
        if x < 0 || y < 0 || x >= self.w as i64 || y >= self.h as i64 {
            0.0
        } else {
            self.data[y as usize * self.w + x as usize]
        }
    }
}

/// The keypoint heatmap at full resolution (8h x 8w) from (65, h, w) logits: a softmax over
/// each cell's 65 logits, the 64 position scores laid back into the cell (channel ky*8+kx is
/// pixel (8*cy + ky, 8*cx + kx)), the 65th ("no keypoint") dropped. Rows of cells run on the
/// kernels' threads, each a channel at a time across the row so that the exponentials
/// ([`exp_nonpositive`]) run side by side.
pub fn keypoint_heatmap(logits: &[f32], h: usize, w: usize) -> Vec<f32> {
    let plane = h * w;
    assert_eq!(
        logits.len(),
        65 * plane,
        "keypoint logits of (65, {h}, {w})"
    );
    let fw = 8 * w;
    let mut out = vec![0f32; 64 * plane];
    units::for_chunks_mut(
        &mut out,
        8 * fw,
        || (vec![0f32; 65 * w], vec![0f32; w], vec![0f32; w]),
        |(cells, max, sum), cy, rows| {
            max.fill(f32::NEG_INFINITY);
            for (c, run) in cells.chunks_exact_mut(w).enumerate() {
                run.copy_from_slice(&logits[c * plane + cy * w..c * plane + (cy + 1) * w]);
                for (m, &v) in max.iter_mut().zip(run.iter()) {
                    *m = m.max(v);
                }
            }
            sum.fill(0.0);
            for run in cells.chunks_exact_mut(w) {
                for ((v, &m), s) in run.iter_mut().zip(max.iter()).zip(sum.iter_mut()) {
                    *v = exp_nonpositive(*v - m);
                    *s += *v;
                }
            }
            for (k, run) in cells.chunks_exact(w).take(64).enumerate() {
                let row = &mut rows[(k / 8) * fw..(k / 8 + 1) * fw];
                for (cx, (&v, &s)) in run.iter().zip(sum.iter()).enumerate() {
                    row[cx * 8 + k % 8] = v / s;
                }
            }
        },
    );
    out
}

/// e^x for x <= 0 (a softmax's shifted logits), within 2 ulp of `f32::exp` where the result
/// is a normal number and 0 below e^-87. Plain multiplies and adds, so every CPU gets the same
/// bits and the compiler runs eight at once; `f32::exp` is a library call per value, and the
/// heatmap's 312 thousand of them were a third of the detection's time.
#[inline(always)]
fn exp_nonpositive(x: f32) -> f32 {
    // e^x = 2^n e^r, n = round(x / ln 2), |r| <= ln 2 / 2; ln 2 in two parts so r is exact.
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const LN2_HI: f32 = 0.693_359_4;
    const LN2_LO: f32 = -2.121_944_4e-4;
    // Adding 1.5 * 2^23 rounds to an integer (to even) for |v| < 2^22.
    const ROUND: f32 = 12_582_912.0;
    // Branch-free, so that a run of them vectorises: clamped here, zeroed at the end.
    let (low, x) = (x < -87.0, x.max(-87.0));
    let n = (x * LOG2E + ROUND) - ROUND;
    let r = (x - n * LN2_HI) - n * LN2_LO;
    // Cephes' expf polynomial for e^r - 1 - r over r^2.
    let p = ((((1.987_569_2e-4 * r + 1.398_199_9e-3) * r + 8.333_452e-3) * r + 4.166_579_6e-2) * r
        + 1.666_666_5e-1)
        * r
        + 0.5;
    let y = p * (r * r) + r + 1.0;
    // n in [-126, 0]: 2^n is a normal number.
    let e = y * f32::from_bits(((n as i32 + 127) << 23) as u32);
    if low { 0.0 } else { e }
}

/// Pixels that are the maximum of their `window` x `window` neighbourhood (ties included, the
/// outside counting as -inf) and above `threshold`, in row-major order, as (x, y).
pub fn non_maximum_suppression(map: Map2<'_>, threshold: f32, window: usize) -> Vec<[u32; 2]> {
    let Map2 { data, h, w } = map;
    let r = window / 2;
    // Separable: each row's maxima over the window, then those rows' maxima down the columns,
    // both as elementwise maxima of shifted runs, which the compiler vectorises; bands of rows
    // on the kernels' threads.
    let mut rows = vec![f32::NEG_INFINITY; h * w];
    units::for_chunks_mut(
        &mut rows,
        w,
        || vec![f32::NEG_INFINITY; w + 2 * r],
        |padded, y, out| {
            padded[r..r + w].copy_from_slice(&data[y * w..(y + 1) * w]);
            out.copy_from_slice(&padded[..w]);
            for d in 1..=2 * r {
                for (o, &v) in out.iter_mut().zip(&padded[d..d + w]) {
                    *o = o.max(v);
                }
            }
        },
    );
    const BAND: usize = 16;
    let mut bands: Vec<Vec<[u32; 2]>> = vec![Vec::new(); h.div_ceil(BAND)];
    units::for_chunks_mut(
        &mut bands,
        1,
        || vec![0f32; w],
        |local, b, found| {
            for y in b * BAND..((b + 1) * BAND).min(h) {
                let (a, e) = (y.saturating_sub(r), (y + r + 1).min(h));
                local.copy_from_slice(&rows[a * w..(a + 1) * w]);
                for yy in a + 1..e {
                    for (m, &v) in local.iter_mut().zip(&rows[yy * w..(yy + 1) * w]) {
                        *m = m.max(v);
                    }
                }
                let line = &data[y * w..(y + 1) * w];
                for (x, (&v, &m)) in line.iter().zip(local.iter()).enumerate() {
                    if v > threshold && v == m {
                        found[0].push([x as u32, y as u32]);
                    }
                }
            }
        },
    );
    bands.concat()
}

/// `grid_sample`'s source coordinate (align_corners=False) of pixel `p` of an image `full`
/// pixels wide, on a map `size` values wide: the original normalises by `full - 1`.
#[inline]
fn source(p: u32, full: usize, size: usize) -> f32 {
    let g = 2.0 * (p as f32 / (full - 1) as f32) - 1.0;
    ((g + 1.0) * size as f32 - 1.0) / 2.0
}

/// `grid_sample(mode="nearest")` of `map` at pixel (x, y) of a `full_w` x `full_h` image.
pub fn sample_nearest(map: Map2<'_>, p: [u32; 2], full_w: usize, full_h: usize) -> f32 {
    let ix = source(p[0], full_w, map.w).round_ties_even();
    let iy = source(p[1], full_h, map.h).round_ties_even();
    map.at(ix as i64, iy as i64)
}

/// `grid_sample(mode="bilinear")` of `map` at pixel (x, y) of a `full_w` x `full_h` image.
pub fn sample_bilinear(map: Map2<'_>, p: [u32; 2], full_w: usize, full_h: usize) -> f32 {
    let ix = source(p[0], full_w, map.w);
    let iy = source(p[1], full_h, map.h);
    let (x0, y0) = (ix.floor(), iy.floor());
    let (x1, y1) = (x0 + 1.0, y0 + 1.0);
    let (nw, ne) = ((x1 - ix) * (y1 - iy), (ix - x0) * (y1 - iy));
    let (sw, se) = ((x1 - ix) * (iy - y0), (ix - x0) * (iy - y0));
    let (x0, y0, x1, y1) = (x0 as i64, y0 as i64, x1 as i64, y1 as i64);
    map.at(x0, y0) * nw + map.at(x1, y0) * ne + map.at(x0, y1) * sw + map.at(x1, y1) * se
}

/// Keys' cubic convolution weights of the four taps around a fraction `t` (A = -0.75, as
/// PyTorch's bicubic).
#[inline]
fn cubic_weights(t: f32) -> [f32; 4] {
    const A: f32 = -0.75;
    let near = |x: f32| ((A + 2.0) * x - (A + 3.0)) * x * x + 1.0;
    let far = |x: f32| ((A * x - 5.0 * A) * x + 8.0 * A) * x - 4.0 * A;
    [far(t + 1.0), near(t), near(1.0 - t), far(2.0 - t)]
}

/// `grid_sample(mode="bicubic")` of a (h, w, C) channel-last map at pixel (x, y) of a
/// `full_w` x `full_h` image, into `out` (C values). Per channel the same sums as PyTorch's:
/// each row of four taps along x, then the four rows along y; here all channels at once.
pub fn sample_bicubic(
    map: &[f32],
    (h, w): (usize, usize),
    p: [u32; 2],
    (full_w, full_h): (usize, usize),
    out: &mut [f32],
    row: &mut [f32],
) {
    let c = out.len();
    let ix = source(p[0], full_w, w);
    let iy = source(p[1], full_h, h);
    let (fx, fy) = (ix.floor(), iy.floor());
    let (wx, wy) = (cubic_weights(ix - fx), cubic_weights(iy - fy));
    let (x0, y0) = (fx as i64 - 1, fy as i64 - 1);
    out.fill(0.0);
    for (j, &wyj) in wy.iter().enumerate() {
        let y = y0 + j as i64;
        if y < 0 || y >= h as i64 {
            continue;
        }
        row.fill(0.0);
        for (i, &wxi) in wx.iter().enumerate() {
            let x = x0 + i as i64;
            if x < 0 || x >= w as i64 {
                continue;
            }
            let at = (y as usize * w + x as usize) * c;
            for (r, &v) in row.iter_mut().zip(&map[at..at + c]) {
                *r += v * wxi;
            }
        }
        for (o, &r) in out.iter_mut().zip(row.iter()) {
            *o += r * wyj;
        }
    }
}

/// Scales `v` to unit length (F.normalize: divided by max(|v|, 1e-12)).
pub fn normalize(v: &mut [f32]) {
    let norm = v.iter().map(|x| x * x).sum::<f32>().sqrt().max(1e-12);
    v.iter_mut().for_each(|x| *x /= norm);
}

/// Candidates' scores sorted best first: the stable order keeps equal scores in row-major
/// order. Returns the indices of the `top_k` best whose score is positive.
pub fn top_k(scores: &[f32], top_k: usize) -> Vec<usize> {
    let mut order: Vec<usize> = (0..scores.len()).collect();
    // Best first, equal scores by index: the order a stable sort gives, and a total one, so
    // the best `top_k` can be selected first and only they sorted.
    let better = |a: &usize, b: &usize| scores[*b].total_cmp(&scores[*a]).then(a.cmp(b));
    if top_k < order.len() {
        order.select_nth_unstable_by(top_k, better);
        order.truncate(top_k);
    }
    order.sort_unstable_by(better);
    order.retain(|&i| scores[i] > 0.0);
    order
}

#[cfg(test)]
mod tests {
    use super::*;

    fn map(data: &[f32], h: usize, w: usize) -> Map2<'_> {
        Map2 { data, h, w }
    }

    #[test]
    fn nms_keeps_strict_and_tied_maxima_above_the_threshold() {
        #[rustfmt::skip]
        let m = [
            0.9, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0,
            0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0,
            0.0, 0.0, 0.0, 0.5, 0.0, 0.0, 0.0,
            0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.3,
            0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0,
            0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0,
            0.04, 0.0, 0.0, 0.0, 0.0, 0.2, 0.2,
        ];
        let got = non_maximum_suppression(map(&m, 7, 7), 0.05, 5);
        // 0.9 at the corner (its window is cut by the border); 0.5 beats the 0.9 two rows and
        // three columns off (outside its window); 0.3 is within two of 0.5 in neither axis
        // but two rows, four columns: kept; the tied 0.2s both stay; 0.04 is below threshold.
        assert_eq!(got, vec![[0, 0], [3, 2], [6, 3], [5, 6], [6, 6]]);
        // A window of 7 puts 0.9 in 0.5's window, 0.5 in 0.3's and 0.3 in the 0.2s'.
        let wide = non_maximum_suppression(map(&m, 7, 7), 0.05, 7);
        assert_eq!(wide, vec![[0, 0]]);
        assert!(non_maximum_suppression(map(&m, 7, 7), 0.95, 5).is_empty());
    }

    #[test]
    fn nms_on_a_single_value_and_a_flat_map() {
        assert_eq!(
            non_maximum_suppression(map(&[0.7], 1, 1), 0.05, 5),
            vec![[0, 0]]
        );
        // Every pixel of a plateau is a (tied) maximum.
        let flat = [0.2f32; 6];
        assert_eq!(non_maximum_suppression(map(&flat, 2, 3), 0.05, 5).len(), 6);
    }

    #[test]
    fn top_k_is_best_first_stable_and_positive_only() {
        let s = [0.1, 0.5, -1.0, 0.5, 0.0, 0.3];
        assert_eq!(top_k(&s, 10), vec![1, 3, 5, 0]);
        assert_eq!(top_k(&s, 2), vec![1, 3]);
        assert_eq!(top_k(&s, 0), Vec::<usize>::new());
        // Fewer candidates than top_k: all the positive ones.
        assert_eq!(top_k(&[0.2], 4096), vec![0]);
    }

    #[test]
    fn exp_is_within_two_ulp_of_the_library() {
        let mut worst = 0f32;
        for i in 0..=870_000 {
            let x = -(i as f32) * 1e-4;
            let (ours, lib) = (exp_nonpositive(x), x.exp());
            worst = worst.max(((ours - lib) / lib).abs() / f32::EPSILON);
        }
        assert!(worst <= 2.0, "{worst} ulp");
        assert_eq!(exp_nonpositive(0.0), 1.0);
        assert_eq!(exp_nonpositive(-100.0), 0.0);
        assert_eq!(exp_nonpositive(f32::NEG_INFINITY), 0.0);
    }

    #[test]
    fn heatmap_unfolds_each_cell_into_its_pixels() {
        // One 1x2 map of cells: cell 0's logits favour position 9 (row 1, column 1), cell 1's
        // the "no keypoint" channel.
        let (h, w) = (1, 2);
        let mut logits = vec![0f32; 65 * h * w];
        logits[9 * 2] = 5.0;
        logits[64 * 2 + 1] = 8.0;
        let heat = keypoint_heatmap(&logits, h, w);
        assert_eq!(heat.len(), 8 * 16);
        let e = 5f32.exp();
        assert!((heat[16 + 1] - e / (e + 64.0)).abs() < 1e-6);
        assert!((heat[0] - 1.0 / (e + 64.0)).abs() < 1e-6);
        let e8 = 8f32.exp();
        assert!(
            (heat[8] - 1.0 / (e8 + 64.0)).abs() < 1e-6,
            "cell 1 starts at x = 8"
        );
        let total: f32 = heat[..8].iter().sum::<f32>();
        assert!(total > 0.0);
    }

    #[test]
    fn sampling_follows_grid_sample_at_the_corners_and_inside() {
        // A 2x2 map sampled from a 16x16 image: pixel (0, 0) -> source (-0.5, -0.5).
        let m = [1.0f32, 2.0, 3.0, 4.0];
        let m = map(&m, 2, 2);
        // Bilinear at (-0.5, -0.5): a quarter of the first value, the rest zero padding.
        assert!((sample_bilinear(m, [0, 0], 16, 16) - 0.25).abs() < 1e-6);
        // Nearest at -0.5 rounds to 0 (ties to even).
        assert_eq!(sample_nearest(m, [0, 0], 16, 16), 1.0);
        // The last pixel (15, 15) -> source 1.5: nearest rounds to 2, outside: 0.
        assert_eq!(sample_nearest(m, [15, 15], 16, 16), 0.0);
        // The middle, (7.5 is not a pixel) pixel 8 -> 2 * 8/15 - 0.5 = 0.5667: between.
        let v = sample_bilinear(m, [8, 8], 16, 16);
        assert!(v > 2.0 && v < 3.5, "{v}");
        // Bicubic of a constant plane is the constant where all taps are inside.
        let plane = vec![0.5f32; 8 * 8];
        let mut out = [0f32; 1];
        sample_bicubic(&plane, (8, 8), [32, 32], (64, 64), &mut out, &mut [0f32; 1]);
        assert!((out[0] - 0.5).abs() < 1e-6, "{}", out[0]);
        // Its weights sum to one for any fraction.
        for t in [0.0, 0.25, 0.5, 0.9] {
            let s: f32 = cubic_weights(t).iter().sum();
            assert!((s - 1.0).abs() < 1e-6);
        }
    }
}
