//! The integrity pattern of the `synthetic` KV source, checked byte for byte by the `checksum`
//! head. Every f32 of a frame's KV payload is a hash of (frame sequence number, element index)
//! mapped into [-0.5, 0.5): finite values, so any head may read them, and a different pattern
//! for every frame, so a stale or torn sample is caught. A bf16 payload holds each value rounded
//! to bf16 ([`crate::dtype::to_bf16`]), and is checked against those bits.

/// The per-frame seed: a 64-bit mix of the sequence number.
#[inline]
pub fn seed_for(seq: u64) -> u32 {
    let mut z = seq.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    (z ^ (z >> 31)) as u32
}

/// The value of element `index` for a frame with seed `seed`.
#[inline]
pub fn value(seed: u32, index: usize) -> f32 {
    value_lo(seed ^ high_mix(index), index as u32)
}

/// Folds the high 32 bits of an index into the seed (0 for any payload under 16 GiB).
#[inline]
fn high_mix(index: usize) -> u32 {
    ((index as u64 >> 32) as u32).wrapping_mul(0x27D4_EB2F)
}

/// The hash of the low 32 index bits: 32-bit lanes only, so that fill and check vectorize.
#[inline]
fn value_lo(seed: u32, lo: u32) -> f32 {
    let mut x = lo ^ seed;
    x = x.wrapping_mul(0x9E37_79B1);
    x ^= x >> 15;
    x = x.wrapping_mul(0x85EB_CA77);
    x ^= x >> 13;
    // 23 random mantissa bits in [1, 2), shifted to [-0.5, 0.5) (exact in f32).
    f32::from_bits(0x3F80_0000 | (x >> 9)) - 1.5
}

/// Result of checking a payload against the pattern.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PatternCheck {
    /// Elements whose bits differ from the pattern.
    pub mismatches: u64,
    pub first_mismatch: Option<usize>,
}

/// The pattern of frame `seq` as a function of the element index, for payloads of up to
/// 2^32 elements (16 GiB): 32-bit lanes only, so a loop over it vectorizes.
pub fn frame_values(seq: u64) -> impl Fn(usize) -> f32 + Copy {
    let seed = seed_for(seq);
    move |i| value_lo(seed, i as u32)
}

/// Compares every element's bits with the pattern of frame `seq`.
pub fn check(seq: u64, data: &[f32]) -> PatternCheck {
    check_with(seq, data, |v, want| v.to_bits() == want.to_bits())
}

/// [`check`] for a bf16 payload: every element's bits against the pattern rounded to bf16.
pub fn check_bf16(seq: u64, data: &[u16]) -> PatternCheck {
    check_with(seq, data, |v, want| v == crate::dtype::to_bf16(want))
}

/// Counts the elements `v` for which `same(v, pattern value)` fails.
#[inline(always)]
fn check_with<T: Copy>(seq: u64, data: &[T], same: impl Fn(T, f32) -> bool) -> PatternCheck {
    const CHUNK: usize = 1 << 16;
    let seed = seed_for(seq);
    let mut mismatches = 0u64;
    for (c, chunk) in data.chunks(CHUNK).enumerate() {
        let base = c * CHUNK;
        let s = seed ^ high_mix(base);
        let lo = base as u32;
        // Branch-free count (vectorizes); the first mismatch is looked up only if there is one.
        let bad: u32 = chunk
            .iter()
            .zip(0u32..)
            .map(|(&v, j)| u32::from(!same(v, value_lo(s, lo.wrapping_add(j)))))
            .sum();
        mismatches += u64::from(bad);
    }
    let first_mismatch = (mismatches > 0)
        .then(|| {
            data.iter()
                .enumerate()
                .position(|(i, &v)| !same(v, value(seed, i)))
        })
        .flatten();
    PatternCheck {
        mismatches,
        first_mismatch,
    }
}

/// [`check`] or [`check_bf16`], as the values' dtype says.
pub fn check_values(seq: u64, data: crate::dtype::KvValues<'_>) -> PatternCheck {
    match data {
        crate::dtype::KvValues::F32(v) => check(seq, v),
        crate::dtype::KvValues::Bf16(v) => check_bf16(seq, v),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pattern_is_finite_distinct_and_checkable() {
        let seq = 7;
        let seed = seed_for(seq);
        let data: Vec<f32> = (0..10_000).map(|i| value(seed, i)).collect();
        assert!(data
            .iter()
            .all(|v| v.is_finite() && (-0.5..0.5).contains(v)));
        assert_eq!(
            check(seq, &data),
            PatternCheck {
                mismatches: 0,
                first_mismatch: None
            }
        );
        // Another frame's pattern differs almost everywhere.
        assert!(check(seq + 1, &data).mismatches > 9_900);
        let f = frame_values(seq);
        assert!((0..10_000).all(|i| f(i).to_bits() == data[i].to_bits()));
        let mut bad = data.clone();
        bad[1234] = f32::from_bits(bad[1234].to_bits() ^ 1);
        assert_eq!(
            check(seq, &bad),
            PatternCheck {
                mismatches: 1,
                first_mismatch: Some(1234)
            }
        );
        // The bf16 pattern: each value rounded; one flipped bit is found, another frame's
        // pattern differs almost everywhere (bf16 keeps 8 of the 23 random bits).
        let bits: Vec<u16> = data.iter().map(|&v| crate::dtype::to_bf16(v)).collect();
        assert_eq!(check_bf16(seq, &bits).mismatches, 0);
        assert!(check_bf16(seq + 1, &bits).mismatches > 9_000);
        let mut bad = bits.clone();
        bad[77] ^= 1;
        assert_eq!(
            check_bf16(seq, &bad),
            PatternCheck {
                mismatches: 1,
                first_mismatch: Some(77)
            }
        );
    }
}
