//! The synthetic observation source: a latent frame with a smooth moving pattern, proprio values
//! on slow sinusoids, and the configured prompt. Deterministic in (seed, sequence number).

/// Fills latent `[C, F, H, W]` of frame `seq`: a plane wave drifting across the frame, with a
/// per-channel phase, in [-0.8, 0.8].
pub fn latent_value(shape: [u32; 4], seed: u64, seq: u64, index: usize) -> f32 {
    let [_, f, h, w] = shape.map(|d| d as usize);
    let x = index % w;
    let y = (index / w) % h;
    let c = index / (w * h * f);
    let t = seq as f32 * 0.15 + (seed % 1000) as f32 * 0.01;
    let tau = std::f32::consts::TAU;
    0.8 * (tau * x as f32 / w as f32 + t + 0.4 * c as f32).sin()
        * (tau * y as f32 / h as f32 - 0.5 * t + 0.25 * c as f32).cos()
}

/// The RGB8 frames `[h, w, 3]`: the cameras side by side (one view per `h` columns, as LIBERO's
/// two 224x224 views make 224x448), each a soft colour gradient with a disc that circles the view,
/// a different colour and phase per camera. Each frame's disc centres are computed once
/// ([`RgbScene::set_frame`]), so a byte costs no trigonometry (a 224x448 frame in about 1 ms).
#[derive(Debug, Clone)]
pub struct RgbScene {
    h: usize,
    w: usize,
    seed: u64,
    view_w: usize,
    /// The disc's centre in each view, for the current frame.
    centres: Vec<(f32, f32)>,
}

impl RgbScene {
    pub fn new(h: usize, w: usize, seed: u64) -> Self {
        let view_w = h.min(w).max(1);
        let mut scene = Self {
            h,
            w,
            seed,
            view_w,
            centres: vec![(0.0, 0.0); w.div_ceil(view_w).max(1)],
        };
        scene.set_frame(0);
        scene
    }

    /// Moves the discs to frame `seq`.
    pub fn set_frame(&mut self, seq: u64) {
        for (view, centre) in self.centres.iter_mut().enumerate() {
            let t = seq as f32 * 0.12 + view as f32 * 1.7 + (self.seed % 1000) as f32 * 0.01;
            *centre = (0.5 + 0.3 * t.cos(), 0.5 + 0.3 * t.sin());
        }
    }

    /// The current frame's pixel at column `x`, row `y`.
    fn pixel(&self, x: usize, y: usize) -> [u8; 3] {
        let view = x / self.view_w;
        let vx = (x % self.view_w) as f32 / self.view_w as f32;
        let vy = y as f32 / self.h.max(1) as f32;
        let (cx, cy) = self.centres[view];
        if (vx - cx).powi(2) + (vy - cy).powi(2) < 0.02 {
            [230.0, 70.0 + 60.0 * view as f32, 40.0].map(|v| v as u8)
        } else {
            [
                60.0 + 120.0 * vx,
                60.0 + 120.0 * vy,
                90.0 + 40.0 * view as f32,
            ]
            .map(|v| v as u8)
        }
    }

    /// Writes the current frame into `out`, row by row (at most the frame's `h × w × 3` bytes;
    /// returns how many it wrote).
    pub fn fill(&self, out: &mut [std::mem::MaybeUninit<u8>]) -> usize {
        let mut written = 0;
        let rows = out.chunks_mut(3 * self.w.max(1)).take(self.h);
        for (y, row) in rows.enumerate() {
            for (x, px) in row.chunks_mut(3).enumerate() {
                for (byte, v) in px.iter_mut().zip(self.pixel(x, y)) {
                    byte.write(v);
                    written += 1;
                }
            }
        }
        written
    }
}

/// Proprio value `i` of frame `seq`.
pub fn proprio_value(seed: u64, seq: u64, i: usize) -> f32 {
    0.5 * (seq as f32 * 0.1 + i as f32 * 0.7 + (seed % 1000) as f32 * 0.01).sin()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pattern_is_smooth_bounded_and_moves() {
        let shape = [2, 1, 4, 8];
        let n = 2 * 4 * 8;
        let a: Vec<f32> = (0..n).map(|i| latent_value(shape, 0, 0, i)).collect();
        let b: Vec<f32> = (0..n).map(|i| latent_value(shape, 0, 1, i)).collect();
        assert!(a.iter().all(|v| v.abs() <= 0.8));
        assert_ne!(a, b);
        // Neighbouring pixels differ by little (smooth).
        for i in 0..7 {
            assert!((a[i + 1] - a[i]).abs() < 0.8 * std::f32::consts::TAU / 8.0 + 1e-6);
        }
        assert_eq!(latent_value(shape, 0, 3, 5), latent_value(shape, 0, 3, 5));
    }

    /// The scene against the formula written out per byte (f64 would round differently: the
    /// frames are defined by these f32 steps).
    #[test]
    fn the_scene_matches_its_formula_byte_for_byte() {
        fn literal(h: usize, w: usize, seed: u64, seq: u64, index: usize) -> u8 {
            let c = index % 3;
            let x = (index / 3) % w;
            let y = index / (3 * w);
            let view_w = h.min(w).max(1);
            let view = x / view_w;
            let vx = (x % view_w) as f32 / view_w as f32;
            let vy = y as f32 / h.max(1) as f32;
            let t = seq as f32 * 0.12 + view as f32 * 1.7 + (seed % 1000) as f32 * 0.01;
            let (cx, cy) = (0.5 + 0.3 * t.cos(), 0.5 + 0.3 * t.sin());
            let inside = (vx - cx).powi(2) + (vy - cy).powi(2) < 0.02;
            let base = match c {
                0 => 60.0 + 120.0 * vx,
                1 => 60.0 + 120.0 * vy,
                _ => 90.0 + 40.0 * view as f32,
            };
            let disc = [230.0, 70.0 + 60.0 * view as f32, 40.0][c];
            (if inside { disc } else { base }) as u8
        }
        for (h, w) in [(16, 32), (16, 40), (20, 16), (1, 1)] {
            let mut scene = RgbScene::new(h, w, 7);
            let filled = |scene: &RgbScene| {
                let mut out = vec![std::mem::MaybeUninit::new(0u8); h * w * 3];
                assert_eq!(scene.fill(&mut out), h * w * 3);
                // SAFETY: every element was made initialised (`MaybeUninit::new`).
                out.iter()
                    .map(|b| unsafe { b.assume_init() })
                    .collect::<Vec<u8>>()
            };
            for seq in [0, 1, 13] {
                scene.set_frame(seq);
                let want: Vec<u8> = (0..h * w * 3).map(|i| literal(h, w, 7, seq, i)).collect();
                assert_eq!(filled(&scene), want, "{h}x{w}, frame {seq}");
            }
            // The disc moves.
            let a: Vec<u8> = (0..h * w * 3).map(|i| literal(h, w, 7, 0, i)).collect();
            scene.set_frame(5);
            assert!(h * w < 4 || a != filled(&scene), "{h}x{w}");
        }
    }
}
