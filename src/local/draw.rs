//! Two images side by side with lines between matched keypoints: what `posegnn-match` writes,
//! for people who would rather look at matches than count them.

use image::{Rgb, RgbImage};

/// A colour per match, around the hue circle by the first keypoint's height, so neighbouring
/// lines are told apart and crossings stand out.
fn hue(t: f32) -> Rgb<u8> {
    let h = (t.clamp(0.0, 1.0) * 6.0) % 6.0;
    let x = 1.0 - ((h % 2.0) - 1.0).abs();
    let (r, g, b) = match h as u32 {
        0 => (1.0, x, 0.0),
        1 => (x, 1.0, 0.0),
        2 => (0.0, 1.0, x),
        3 => (0.0, x, 1.0),
        4 => (x, 0.0, 1.0),
        _ => (1.0, 0.0, x),
    };
    Rgb([(r * 255.0) as u8, (g * 255.0) as u8, (b * 255.0) as u8])
}

/// Blends `c` into pixel (x, y) with weight `a` (0..1), ignoring pixels off the canvas.
fn blend(img: &mut RgbImage, x: i64, y: i64, c: Rgb<u8>, a: f32) {
    if x < 0 || y < 0 || x >= img.width() as i64 || y >= img.height() as i64 {
        return;
    }
    let p = img.get_pixel_mut(x as u32, y as u32);
    for (v, &n) in p.0.iter_mut().zip(&c.0) {
        *v = (*v as f32 * (1.0 - a) + n as f32 * a).round() as u8;
    }
}

/// A straight line from `a` to `b`, one blended pixel per step along its longer axis.
fn line(img: &mut RgbImage, a: [f32; 2], b: [f32; 2], c: Rgb<u8>, alpha: f32) {
    let steps = (b[0] - a[0]).abs().max((b[1] - a[1]).abs()).ceil().max(1.0) as usize;
    for s in 0..=steps {
        let t = s as f32 / steps as f32;
        let (x, y) = (a[0] + (b[0] - a[0]) * t, a[1] + (b[1] - a[1]) * t);
        blend(img, x.round() as i64, y.round() as i64, c, alpha);
    }
}

/// A small ring around a keypoint.
fn ring(img: &mut RgbImage, p: [f32; 2], c: Rgb<u8>) {
    for k in 0..16 {
        let t = k as f32 / 16.0 * std::f32::consts::TAU;
        let (x, y) = (p[0] + 3.0 * t.cos(), p[1] + 3.0 * t.sin());
        blend(img, x.round() as i64, y.round() as i64, c, 1.0);
    }
}

/// `a` and `b` side by side (a on the left, tops aligned), darkened a little so the lines show,
/// with a line and two rings for each pair of matched keypoints (`pairs` are (index into
/// `keypoints_a`, index into `keypoints_b`)).
pub fn side_by_side(
    a: &RgbImage,
    b: &RgbImage,
    keypoints_a: &[[f32; 2]],
    keypoints_b: &[[f32; 2]],
    pairs: &[(u32, u32)],
) -> RgbImage {
    let (wa, ha) = a.dimensions();
    let (wb, hb) = b.dimensions();
    let mut out = RgbImage::new(wa + wb, ha.max(hb));
    for (x, y, p) in a.enumerate_pixels() {
        out.put_pixel(x, y, Rgb(p.0.map(|v| (v as f32 * 0.7) as u8)));
    }
    for (x, y, p) in b.enumerate_pixels() {
        out.put_pixel(wa + x, y, Rgb(p.0.map(|v| (v as f32 * 0.7) as u8)));
    }
    let h = ha.max(1) as f32;
    for &(i, j) in pairs {
        let (Some(&p), Some(&q)) = (keypoints_a.get(i as usize), keypoints_b.get(j as usize))
        else {
            continue;
        };
        let q = [q[0] + wa as f32, q[1]];
        let c = hue(p[1] / h * 0.8);
        line(&mut out, p, q, c, 0.5);
        ring(&mut out, p, c);
        ring(&mut out, q, c);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_canvas_holds_both_images_and_the_lines_join_the_pairs() {
        let a = RgbImage::from_pixel(40, 30, Rgb([200, 200, 200]));
        let b = RgbImage::from_pixel(20, 50, Rgb([100, 100, 100]));
        let out = side_by_side(&a, &b, &[[10.0, 15.0]], &[[5.0, 25.0]], &[(0, 0), (3, 0)]);
        assert_eq!(out.dimensions(), (60, 50));
        // Darkened copies: 200 -> 140 on the left, 100 -> 70 on the right, black below a.
        assert_eq!(out.get_pixel(39, 0).0, [140; 3]);
        assert_eq!(out.get_pixel(59, 0).0, [70; 3]);
        assert_eq!(out.get_pixel(0, 49).0, [0; 3]);
        // The line's midpoint, between (10, 15) and (45, 25), is coloured; the pair with an
        // index out of range is skipped without a panic.
        let mid = out.get_pixel(28, 20).0;
        assert!(mid != [140; 3] && mid != [70; 3], "{mid:?}");
    }
}
