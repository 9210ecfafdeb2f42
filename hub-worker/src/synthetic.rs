//! The `synthetic` KV source: fills a cache of any configured shape (the paper's
//! 30 × 98 × 3072 included) in place with the integrity pattern of [`shm_types::pattern`],
//! derived from the frame sequence number. It stays as a profiling tool once the model exists:
//! it isolates transport and fan-out cost from compute, and the `checksum` head proves that
//! every byte arrived intact.

use shm_types::pattern;

/// The value of every element of frame `seq`'s KV payload (layers, then context), by index.
pub fn synthetic_kv(seq: u64) -> impl Fn(usize) -> f32 + Copy {
    pattern::frame_values(seq)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_checksum_accepts_what_the_source_writes() {
        let kv = synthetic_kv(3);
        let data: Vec<f32> = (0..4096).map(kv).collect();
        assert_eq!(pattern::check(3, &data).mismatches, 0);
        assert_eq!(pattern::check(4, &data).first_mismatch, Some(0));
    }
}
