//! Pillow's RGB8 image operations as the released policies' evaluations call them, bit for bit:
//! `Image.resize(size, resample=Image.BILINEAR)` (Pillow's `libImaging/Resample.c`: separable
//! triangle-filter coefficients widened by the downscale factor, rounded to 22-bit fixed point,
//! a horizontal pass over the rows the vertical pass needs, rounded to u8, then the vertical
//! pass), `Image.crop` (zeros outside the image) and `Image.transpose(ROTATE_180)`. Python's
//! frames (`wam_client.embodiments`) and the producer's then agree to the byte.

use image::RgbImage;

/// Fixed-point bits of a coefficient: 32 − 8 (a u8 sample) − 2 (headroom for the sum).
const PRECISION_BITS: u32 = 32 - 8 - 2;

/// One pass's coefficients: for output index i, the `len` inputs from `first` with weights
/// `weights[i·ksize..][..len]`.
struct Pass {
    ksize: usize,
    bounds: Vec<(usize, usize)>,
    weights: Vec<i32>,
}

/// The triangle (bilinear) filter of support 1.
fn triangle(x: f64) -> f64 {
    let x = x.abs();
    if x < 1.0 {
        1.0 - x
    } else {
        0.0
    }
}

impl Pass {
    /// Resampling `in_size` samples to `out_size` over the whole input (Pillow's default box).
    fn new(in_size: usize, out_size: usize) -> Self {
        let scale = in_size as f64 / out_size as f64;
        let filterscale = scale.max(1.0);
        let support = filterscale;
        let ksize = support.ceil() as usize * 2 + 1;
        let mut weights = vec![0i32; out_size * ksize];
        let mut bounds = Vec::with_capacity(out_size);
        let mut k = vec![0.0f64; ksize];
        for (xx, row) in weights.chunks_exact_mut(ksize).enumerate() {
            let center = (xx as f64 + 0.5) * scale;
            let ss = 1.0 / filterscale;
            // C's (int) cast truncates toward zero, as `as` does.
            let xmin = ((center - support + 0.5) as i64).max(0) as usize;
            let xmax = ((center + support + 0.5) as i64).min(in_size as i64) as usize;
            let len = xmax.saturating_sub(xmin);
            let mut sum = 0.0;
            for (x, w) in k[..len].iter_mut().enumerate() {
                *w = triangle(((x + xmin) as f64 - center + 0.5) * ss);
                sum += *w;
            }
            for (w, fixed) in k[..len].iter_mut().zip(row.iter_mut()) {
                if sum != 0.0 {
                    *w /= sum;
                }
                let scaled = *w * f64::from(1u32 << PRECISION_BITS);
                *fixed = if *w < 0.0 {
                    (-0.5 + scaled) as i32
                } else {
                    (0.5 + scaled) as i32
                };
            }
            bounds.push((xmin, len));
        }
        Self {
            ksize,
            bounds,
            weights,
        }
    }

    /// Sample `i` of the output from `at(j)`, the input's sample `j` (for one channel).
    fn sample(&self, i: usize, at: impl Fn(usize) -> u8) -> u8 {
        let (first, len) = self.bounds[i];
        let k = &self.weights[i * self.ksize..][..len];
        let mut sum: i32 = 1 << (PRECISION_BITS - 1);
        for (j, &w) in k.iter().enumerate() {
            sum += i32::from(at(first + j)) * w;
        }
        clip8(sum)
    }
}

fn clip8(sum: i32) -> u8 {
    if sum >= (1 << PRECISION_BITS << 8) {
        255
    } else if sum <= 0 {
        0
    } else {
        (sum >> PRECISION_BITS) as u8
    }
}

/// `Image.resize((w, h), resample=Image.BILINEAR)` of an RGB8 image.
pub fn resize_bilinear(img: &RgbImage, w: u32, h: u32) -> RgbImage {
    let (iw, ih) = img.dimensions();
    if (iw, ih) == (w, h) {
        return img.clone();
    }
    let (w, h) = (w as usize, h as usize);
    let vertical = Pass::new(ih as usize, h);
    // The rows the vertical pass reads: the horizontal pass computes only these.
    let first = vertical.bounds[0].0;
    let last = vertical.bounds[h - 1].0 + vertical.bounds[h - 1].1;
    let src = img.as_raw();
    let iw = iw as usize;
    let (rows, row_len) = if w != iw {
        let horizontal = Pass::new(iw, w);
        let mut rows = vec![0u8; (last - first) * w * 3];
        for (y, row) in rows.chunks_exact_mut(w * 3).enumerate() {
            let line = &src[(first + y) * iw * 3..][..iw * 3];
            for (x, px) in row.chunks_exact_mut(3).enumerate() {
                for (c, v) in px.iter_mut().enumerate() {
                    *v = horizontal.sample(x, |j| line[j * 3 + c]);
                }
            }
        }
        (std::borrow::Cow::Owned(rows), w * 3)
    } else {
        (
            std::borrow::Cow::Borrowed(&src[first * iw * 3..last * iw * 3]),
            iw * 3,
        )
    };
    if h == ih as usize {
        let buf = rows.into_owned();
        return RgbImage::from_raw(w as u32, h as u32, buf).unwrap_or_default();
    }
    let mut out = vec![0u8; h * w * 3];
    for (y, row) in out.chunks_exact_mut(w * 3).enumerate() {
        for (i, v) in row.iter_mut().enumerate() {
            *v = vertical.sample(y, |j| rows[(j - first) * row_len + i]);
        }
    }
    RgbImage::from_raw(w as u32, h as u32, out).unwrap_or_default()
}

/// `Image.crop((left, top, left + w, top + h))`: pixels outside the image are zero.
pub fn crop(img: &RgbImage, left: i64, top: i64, w: u32, h: u32) -> RgbImage {
    let (iw, ih) = (i64::from(img.width()), i64::from(img.height()));
    RgbImage::from_fn(w, h, |x, y| {
        let (sx, sy) = (left + i64::from(x), top + i64::from(y));
        if (0..iw).contains(&sx) && (0..ih).contains(&sy) {
            *img.get_pixel(sx as u32, sy as u32)
        } else {
            image::Rgb([0, 0, 0])
        }
    })
}

/// `Image.transpose(ROTATE_180)`: pixel (x, y) to (W − 1 − x, H − 1 − y).
pub fn rotate_180(img: &RgbImage) -> RgbImage {
    image::imageops::rotate180(img)
}

/// The evaluations' cover resize: scaled by `max(w / W, h / H)` to `(round(W·s), round(H·s))`
/// (Python's `round`, ties to even), bilinear, then the centre `w x h` cropped at
/// `(max((W' − w) div 2, 0), max((H' − h) div 2, 0))`.
pub fn cover_and_crop(img: &RgbImage, w: u32, h: u32) -> RgbImage {
    let (iw, ih) = img.dimensions();
    let scale = (f64::from(w) / f64::from(iw)).max(f64::from(h) / f64::from(ih));
    let rw = (f64::from(iw) * scale).round_ties_even() as u32;
    let rh = (f64::from(ih) * scale).round_ties_even() as u32;
    let resized = resize_bilinear(img, rw, rh);
    if (rw, rh) == (w, h) {
        return resized;
    }
    let left = (i64::from(rw) - i64::from(w)).div_euclid(2).max(0);
    let top = (i64::from(rh) - i64::from(h)).div_euclid(2).max(0);
    crop(&resized, left, top, w, h)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The resize written out in f64 from Pillow's definition (each output sample a normalized
    /// triangle-weighted sum over the input, widened by the downscale factor), without the
    /// fixed point: the fixed-point passes stay within one level of it.
    fn resize_f64(img: &RgbImage, w: u32, h: u32) -> Vec<f64> {
        let weights = |n_in: usize, n_out: usize| -> Vec<Vec<(usize, f64)>> {
            let scale = n_in as f64 / n_out as f64;
            let fs = scale.max(1.0);
            (0..n_out)
                .map(|i| {
                    let center = (i as f64 + 0.5) * scale;
                    let taps: Vec<(usize, f64)> = (0..n_in)
                        .map(|j| (j, triangle((j as f64 + 0.5 - center) / fs)))
                        .filter(|&(_, w)| w > 0.0)
                        .collect();
                    let sum: f64 = taps.iter().map(|t| t.1).sum();
                    taps.into_iter().map(|(j, w)| (j, w / sum)).collect()
                })
                .collect()
        };
        let (iw, ih) = img.dimensions();
        let (wx, wy) = (
            weights(iw as usize, w as usize),
            weights(ih as usize, h as usize),
        );
        let mut out = Vec::new();
        for row in &wy {
            for col in &wx {
                for c in 0..3 {
                    let mut v = 0.0;
                    for &(y, a) in row {
                        for &(x, b) in col {
                            v += a * b * f64::from(img.get_pixel(x as u32, y as u32)[c]);
                        }
                    }
                    out.push(v);
                }
            }
        }
        out
    }

    fn noise_image(w: u32, h: u32, seed: u32) -> RgbImage {
        let mut s = seed.wrapping_mul(2654435761).wrapping_add(1);
        RgbImage::from_fn(w, h, |_, _| {
            let mut px = [0u8; 3];
            for v in &mut px {
                s ^= s << 13;
                s ^= s >> 17;
                s ^= s << 5;
                *v = (s >> 24) as u8;
            }
            image::Rgb(px)
        })
    }

    #[test]
    fn the_fixed_point_resize_stays_within_two_levels_of_the_f64_one() {
        for (iw, ih, w, h) in [
            (256, 256, 224, 224),
            (640, 480, 320, 256),
            (37, 23, 160, 128),
            (300, 200, 300, 120),
            (200, 300, 90, 300),
        ] {
            let img = noise_image(iw, ih, iw + ih);
            let got = resize_bilinear(&img, w, h);
            assert_eq!(got.dimensions(), (w, h));
            let want = resize_f64(&img, w, h);
            for (i, (&g, &r)) in got.as_raw().iter().zip(&want).enumerate() {
                // Two roundings to u8 (after each pass) and 22-bit coefficients.
                assert!(
                    (f64::from(g) - r).abs() <= 2.0,
                    "{iw}x{ih} -> {w}x{h}: value {i} is {g}, the f64 resize {r}"
                );
            }
        }
    }

    #[test]
    fn cover_crop_keeps_the_centre_and_rotation_reverses_both_axes() {
        let img = RgbImage::from_fn(4, 2, |x, y| image::Rgb([x as u8, y as u8, 7]));
        let r = rotate_180(&img);
        assert_eq!(r.get_pixel(0, 0).0, [3, 1, 7]);
        assert_eq!(r.get_pixel(3, 1).0, [0, 0, 7]);
        // Already the right height: a 4x2 image covering 2x2 is cropped to its middle columns.
        let c = cover_and_crop(&img, 2, 2);
        assert_eq!(c.get_pixel(0, 0).0, [1, 0, 7]);
        assert_eq!(c.get_pixel(1, 1).0, [2, 1, 7]);
        // Outside the image a crop is zeros, as Pillow's.
        assert_eq!(crop(&img, 3, 0, 2, 1).get_pixel(1, 0).0, [0, 0, 0]);
    }
}
