//! Camera frames from image files, and affordance heatmaps to PNG.
//!
//! `[producer] image_dir = "DIR"`: one subdirectory per camera (sorted by name: the first is the
//! left or top view, e.g. `0_agentview`, `1_wrist`), PNG or JPEG files in each, sorted by name;
//! frame k shows file k mod n of every camera. `camera_layout` composes them as the released
//! policies' evaluations do (docs/design.md §10, §13), every resize Pillow's bilinear bit for bit
//! ([`crate::pillow`]):
//! - `horizontal`: square views of the frame's height side by side, each image resized to cover
//!   its view and centre-cropped;
//! - `libero`: two cameras (agent view, wrist), each rotated 180°, then as `horizontal` (two
//!   224x224 views make 224x448);
//! - `robotwin`: the head camera stretched over the top two thirds, the two wrist cameras each
//!   over half of the bottom third (256x320 over 2 x 128x160 make 384x320).
//!
//! Every frame is decoded and composed once at start-up.

use crate::pillow::{cover_and_crop, resize_bilinear, rotate_180};
use image::RgbImage;
use std::path::{Path, PathBuf};
use wam_runtime::config::CameraLayout;

/// Reading or composing camera images failed.
#[derive(Debug, thiserror::Error)]
pub enum ImageSourceError {
    /// The directory (or a camera's subdirectory) cannot be listed, or holds the wrong cameras.
    #[error("cannot read the image directory {path}: {detail}")]
    Dir { path: PathBuf, detail: String },
    /// An image file cannot be decoded or written.
    #[error("{path}: {detail}")]
    Image { path: PathBuf, detail: String },
    /// The frame's size does not split into the layout's views.
    #[error("[producer] camera_layout = {layout:?} for a {h}x{w} frame: {detail}")]
    Layout {
        layout: &'static str,
        h: u32,
        w: u32,
        detail: String,
    },
}

/// One camera's place in the frame and how its image gets there.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct View {
    pub top: u32,
    pub left: u32,
    pub h: u32,
    pub w: u32,
    /// Rotated by 180° first (LIBERO's renders).
    pub rotate: bool,
    /// Resized to cover the view and centre-cropped (else stretched to it).
    pub cover: bool,
}

/// Where each camera's view goes in an `h x w` frame.
pub fn views(layout: CameraLayout, h: u32, w: u32) -> Result<Vec<View>, ImageSourceError> {
    let err = |detail: &str| ImageSourceError::Layout {
        layout: layout.name(),
        h,
        w,
        detail: detail.into(),
    };
    let square = |i: u32, rotate: bool| View {
        top: 0,
        left: i * h,
        h,
        w: h,
        rotate,
        cover: true,
    };
    match layout {
        CameraLayout::Horizontal => {
            if h == 0 || !w.is_multiple_of(h) {
                return Err(err(
                    "the width must be a whole number of square views (H x n·H)",
                ));
            }
            Ok((0..w / h).map(|i| square(i, false)).collect())
        }
        CameraLayout::Libero => {
            if w != 2 * h {
                return Err(err(
                    "two square views side by side: the frame must be H x 2H (224 x 448)",
                ));
            }
            Ok(vec![square(0, true), square(1, true)])
        }
        CameraLayout::Robotwin => {
            if h == 0 || !h.is_multiple_of(3) || !w.is_multiple_of(2) {
                return Err(err(
                    "the height must split 2:1 and the width in two halves (384 x 320)",
                ));
            }
            let top = h * 2 / 3;
            let stretch = |top, left, h, w| View {
                top,
                left,
                h,
                w,
                rotate: false,
                cover: false,
            };
            Ok(vec![
                stretch(0, 0, top, w),
                stretch(top, 0, h - top, w / 2),
                stretch(top, w / 2, h - top, w / 2),
            ])
        }
    }
}

/// One camera's image as its view shows it.
pub fn view_image(img: &RgbImage, view: &View) -> RgbImage {
    let rotated;
    let img = if view.rotate {
        rotated = rotate_180(img);
        &rotated
    } else {
        img
    };
    if view.cover {
        cover_and_crop(img, view.w, view.h)
    } else {
        resize_bilinear(img, view.w, view.h)
    }
}

/// The composed `h x w` frame of one image per camera (in the layout's camera order).
pub fn compose(images: &[RgbImage], places: &[View], h: u32, w: u32) -> RgbImage {
    let mut frame = RgbImage::new(w, h);
    for (img, view) in images.iter().zip(places) {
        let shown = view_image(img, view);
        image::imageops::replace(
            &mut frame,
            &shown,
            i64::from(view.left),
            i64::from(view.top),
        );
    }
    frame
}

fn sorted_entries(dir: &Path, want_dirs: bool) -> Result<Vec<PathBuf>, ImageSourceError> {
    let rd = std::fs::read_dir(dir).map_err(|e| ImageSourceError::Dir {
        path: dir.to_path_buf(),
        detail: e.to_string(),
    })?;
    let mut v: Vec<PathBuf> = rd
        .flatten()
        .map(|e| e.path())
        .filter(|p| {
            if want_dirs {
                p.is_dir()
            } else {
                p.extension().and_then(|x| x.to_str()).is_some_and(|x| {
                    matches!(x.to_ascii_lowercase().as_str(), "png" | "jpg" | "jpeg")
                })
            }
        })
        .collect();
    v.sort();
    Ok(v)
}

/// Every composed frame of `dir` as `[h, w, 3]` bytes.
pub fn load_frames(
    dir: &Path,
    layout: CameraLayout,
    h: u32,
    w: u32,
) -> Result<Vec<Vec<u8>>, ImageSourceError> {
    let places = views(layout, h, w)?;
    let cameras = sorted_entries(dir, true)?;
    if cameras.len() != places.len() {
        return Err(ImageSourceError::Dir {
            path: dir.to_path_buf(),
            detail: format!(
                "{} camera subdirectories, the {} layout of a {h}x{w} frame has {} views",
                cameras.len(),
                layout.name(),
                places.len()
            ),
        });
    }
    let files: Vec<Vec<PathBuf>> = cameras
        .iter()
        .map(|c| sorted_entries(c, false))
        .collect::<Result<_, _>>()?;
    let n = files.iter().map(Vec::len).max().unwrap_or(0);
    if let Some((cam, _)) = cameras.iter().zip(&files).find(|(_, f)| f.is_empty()) {
        return Err(ImageSourceError::Dir {
            path: cam.clone(),
            detail: "no PNG or JPEG files".into(),
        });
    }
    let mut frames = Vec::with_capacity(n);
    for k in 0..n {
        let images: Vec<RgbImage> = files
            .iter()
            .map(|cam| {
                let path = &cam[k % cam.len()];
                image::open(path)
                    .map(|i| i.to_rgb8())
                    .map_err(|e| ImageSourceError::Image {
                        path: path.clone(),
                        detail: e.to_string(),
                    })
            })
            .collect::<Result<_, _>>()?;
        frames.push(compose(&images, &places, h, w).into_raw());
    }
    Ok(frames)
}

/// Writes a heatmap `[h, w]` (values summing to 1) as a grayscale PNG, scaled so that its
/// largest value is white, each cell `scale` pixels wide.
pub fn save_heatmap(
    path: &Path,
    values: &[f32],
    h: usize,
    w: usize,
    scale: u32,
) -> Result<(), ImageSourceError> {
    let max = values
        .iter()
        .cloned()
        .fold(0.0f32, f32::max)
        .max(f32::MIN_POSITIVE);
    let img = image::GrayImage::from_fn(w as u32 * scale, h as u32 * scale, |x, y| {
        let v = values[(y / scale) as usize * w + (x / scale) as usize];
        image::Luma([((v / max).clamp(0.0, 1.0) * 255.0).round() as u8])
    });
    img.save(path).map_err(|e| ImageSourceError::Image {
        path: path.to_path_buf(),
        detail: e.to_string(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn layouts_place_the_views_of_design_section_10() {
        let places = |l, h, w| -> Vec<(u32, u32, u32, u32, bool, bool)> {
            views(l, h, w)
                .unwrap()
                .iter()
                .map(|v| (v.top, v.left, v.h, v.w, v.rotate, v.cover))
                .collect()
        };
        assert_eq!(
            places(CameraLayout::Horizontal, 224, 672),
            [
                (0, 0, 224, 224, false, true),
                (0, 224, 224, 224, false, true),
                (0, 448, 224, 224, false, true)
            ]
        );
        assert_eq!(
            places(CameraLayout::Libero, 224, 448),
            [(0, 0, 224, 224, true, true), (0, 224, 224, 224, true, true)]
        );
        assert_eq!(
            places(CameraLayout::Robotwin, 384, 320),
            [
                (0, 0, 256, 320, false, false),
                (256, 0, 128, 160, false, false),
                (256, 160, 128, 160, false, false)
            ]
        );
        assert!(views(CameraLayout::Horizontal, 224, 300).is_err());
        let e = views(CameraLayout::Libero, 224, 672)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("camera_layout = \"libero\"") && e.contains("224 x 448"),
            "{e}"
        );
    }

    #[test]
    fn frames_are_composed_from_each_cameras_files_in_order() {
        let dir = std::env::temp_dir().join(format!("wam-images-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        for (cam, colours) in [
            ("a_left", [[255, 0, 0], [0, 255, 0]]),
            ("b_right", [[0, 0, 255], [9, 9, 9]]),
        ] {
            std::fs::create_dir_all(dir.join(cam)).unwrap();
            for (i, c) in colours.iter().enumerate() {
                // Different sizes and aspects: each is resized to cover its view and cropped.
                RgbImage::from_pixel(30 + 10 * i as u32, 20, image::Rgb(*c))
                    .save(dir.join(cam).join(format!("{i:03}.png")))
                    .unwrap();
            }
        }
        std::fs::write(dir.join("a_left").join("notes.txt"), b"ignored").unwrap();
        let frames = load_frames(&dir, CameraLayout::Horizontal, 16, 32).unwrap();
        assert_eq!(frames.len(), 2);
        let px = |f: &Vec<u8>, y: usize, x: usize| {
            [
                f[(y * 32 + x) * 3],
                f[(y * 32 + x) * 3 + 1],
                f[(y * 32 + x) * 3 + 2],
            ]
        };
        assert_eq!(px(&frames[0], 8, 4), [255, 0, 0], "camera a on the left");
        assert_eq!(px(&frames[0], 8, 28), [0, 0, 255], "camera b on the right");
        assert_eq!(px(&frames[1], 8, 4), [0, 255, 0], "second file of camera a");
        assert_eq!(px(&frames[1], 2, 20), [9, 9, 9]);
        let e = load_frames(&dir, CameraLayout::Robotwin, 48, 32)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("2 camera subdirectories") && e.contains("3 views"),
            "{e}"
        );
        std::fs::write(dir.join("b_right").join("002.png"), b"not a png").unwrap();
        let e = load_frames(&dir, CameraLayout::Horizontal, 16, 32)
            .unwrap_err()
            .to_string();
        assert!(e.contains("002.png"), "a corrupt file is named: {e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn heatmaps_are_written_as_scaled_grayscale() {
        let path = std::env::temp_dir().join(format!("wam-heatmap-{}.png", std::process::id()));
        save_heatmap(&path, &[0.1, 0.2, 0.3, 0.4], 2, 2, 4).unwrap();
        let img = image::open(&path).unwrap().to_luma8();
        assert_eq!(img.dimensions(), (8, 8));
        assert_eq!(img.get_pixel(7, 7)[0], 255, "the largest cell is white");
        assert_eq!(img.get_pixel(0, 0)[0], 64);
        std::fs::remove_file(&path).unwrap();
    }

    #[test]
    fn cover_and_crop_keeps_the_center() {
        // 40x20 (w x h): a red left half, a blue right half, a green 8-px band in the middle.
        let img = RgbImage::from_fn(40, 20, |x, _| {
            if (16..24).contains(&x) {
                image::Rgb([0, 255, 0])
            } else if x < 20 {
                image::Rgb([255, 0, 0])
            } else {
                image::Rgb([0, 0, 255])
            }
        });
        let out = crate::pillow::cover_and_crop(&img, 10, 10);
        assert_eq!(out.dimensions(), (10, 10));
        // Scaled to 20x10 and cropped to the middle 10 columns: green in the centre.
        assert_eq!(out.get_pixel(5, 5)[1], 255);
        assert!(out.get_pixel(0, 5)[0] > 200, "left of centre is red");
        assert!(out.get_pixel(9, 5)[2] > 200, "right of centre is blue");
    }
}
