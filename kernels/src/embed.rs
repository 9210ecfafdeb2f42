//! The sinusoidal timestep embedding (docs/design.md §4).

/// `sinusoidal(dim, p)`: `f_i = 10000^(−i/(dim/2))`, output `[cos(p·f_0..), sin(p·f_0..)]`.
pub fn sinusoidal(dim: usize, p: f64, out: &mut [f32]) {
    let half = dim / 2;
    for i in 0..half {
        let f = 10000f64.powf(-(i as f64) / half as f64);
        out[i] = (p * f).cos() as f32;
        out[half + i] = (p * f).sin() as f32;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn t0_is_ones_then_zeros() {
        let mut e = vec![9.0; 256];
        sinusoidal(256, 0.0, &mut e);
        assert!(e[..128].iter().all(|&v| v == 1.0));
        assert!(e[128..].iter().all(|&v| v == 0.0));
    }

    #[test]
    fn against_hand_values() {
        // dim 4: f = [1, 10000^-0.5 = 0.01]; p = 2 -> [cos 2, cos 0.02, sin 2, sin 0.02]
        let mut e = [0.0; 4];
        sinusoidal(4, 2.0, &mut e);
        let want = [-0.416_146_84, 0.9998, 0.909_297_4, 0.019_998_667];
        for (a, b) in e.iter().zip(want) {
            assert!((a - b).abs() < 1e-6, "{e:?}");
        }
        // dim 256, p = 1000: the last frequency is 10000^(-127/128).
        let mut e = vec![0.0; 256];
        sinusoidal(256, 1000.0, &mut e);
        let f = 10000f64.powf(-127.0 / 128.0);
        assert!((e[127] as f64 - (1000.0 * f).cos()).abs() < 1e-6);
        assert!((e[255] as f64 - (1000.0 * f).sin()).abs() < 1e-6);
    }
}
