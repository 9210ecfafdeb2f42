//! `kind = "checksum"`: the integrity head. Against the hub's `synthetic` source it verifies
//! every byte of every KV cache (all layers and the context section); against the model it checks
//! that every value is finite. It publishes `[ok, bad values, first bad index or -1]`, status
//! `mismatch` when any is bad. It reads the whole cache in place, so it is also the transport
//! profiling head.

use crate::head::{DockedHead, HeadBuildError, HeadError, HeadOutcome};
use shm_types::{pattern, KvCacheView, KvShape, KvValues, OutputStatus};
use wam_runtime::config::HeadEntry;

pub struct ChecksumHead {
    kv: KvShape,
    shape: [u32; 1],
}

impl ChecksumHead {
    /// The checksum head takes no keys of its own.
    pub fn load(entry: &HeadEntry, kv: KvShape) -> Result<Self, HeadBuildError> {
        if let Some(key) = entry.table.keys().next() {
            return Err(HeadBuildError::Config {
                name: entry.name.clone(),
                message: format!(
                    "unknown key {key:?}; a checksum head takes kind, cores and hub_preset"
                ),
            });
        }
        Ok(Self { kv, shape: [3] })
    }
}

/// Counts the values that are NaN or infinite (bf16: all exponent bits set, as in f32).
fn finite_check(data: KvValues<'_>) -> pattern::PatternCheck {
    match data {
        KvValues::F32(v) => count_bad(v, |x| !x.is_finite()),
        KvValues::Bf16(v) => count_bad(v, |&b| b & 0x7f80 == 0x7f80),
    }
}

fn count_bad<T>(data: &[T], bad: impl Fn(&T) -> bool) -> pattern::PatternCheck {
    let mismatches = data.iter().map(|v| u64::from(bad(v))).sum();
    pattern::PatternCheck {
        mismatches,
        first_mismatch: (mismatches > 0)
            .then(|| data.iter().position(bad))
            .flatten(),
    }
}

impl DockedHead for ChecksumHead {
    fn kind(&self) -> &'static str {
        "checksum"
    }

    fn expected_kv(&self) -> &KvShape {
        &self.kv
    }

    fn output_shape(&self) -> &[u32] {
        &self.shape
    }

    fn needs_model_kv(&self) -> bool {
        false
    }

    fn forward(&mut self, kv: &KvCacheView<'_>, out: &mut [f32]) -> Result<HeadOutcome, HeadError> {
        let check = match kv.header.kv_source {
            0 => pattern::check_values(kv.header.seq, kv.payload()),
            1 => finite_check(kv.payload()),
            other => return Err(HeadError::UnknownKvSource(other)),
        };
        out[0] = if check.mismatches == 0 { 1.0 } else { 0.0 };
        out[1] = check.mismatches as f32;
        out[2] = check.first_mismatch.map_or(-1.0, |i| i as f32);
        Ok(HeadOutcome {
            status: if check.mismatches == 0 {
                OutputStatus::Ok
            } else {
                OutputStatus::Mismatch
            },
            kv_bytes_read: kv.payload().bytes() as u64,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use shm_types::{KvBuffer, KvDtype, KvHeader};

    fn shape() -> KvShape {
        KvShape::wan(2, [1, 2, 2], (2, 12), (3, 16)).unwrap()
    }

    fn entry() -> HeadEntry {
        HeadEntry {
            name: "c".into(),
            kind: "checksum".into(),
            cores: None,
            hub_preset: None,
            table: toml::Table::new(),
            base_dir: ".".into(),
            ..HeadEntry::default()
        }
    }

    #[test]
    fn verifies_every_value_and_finds_a_flipped_bit() {
        for dtype in KvDtype::ALL {
            verify_in(dtype);
        }
    }

    /// The pattern in `dtype`: all of it accepted, one flipped bit and one NaN found.
    fn verify_in(dtype: KvDtype) {
        let s = shape();
        let layout = s.layout();
        let mut h = KvHeader::default();
        h.write_shape(&s, dtype);
        h.seq = 11;
        let seed = pattern::seed_for(11);
        let values: Vec<f32> = (0..layout.total_len())
            .map(|i| pattern::value(seed, i))
            .collect();
        let mut data = KvBuffer::from_f32(dtype, &values);
        let mut head = ChecksumHead::load(&entry(), s).unwrap();
        let mut out = [0.0; 3];
        let view = KvCacheView::new(&h, layout, data.values()).unwrap();
        let o = head.forward(&view, &mut out).unwrap();
        assert_eq!(o.status, OutputStatus::Ok, "{dtype}");
        assert_eq!(o.kv_bytes_read, layout.total_bytes(dtype) as u64);
        assert_eq!(out, [1.0, 0.0, -1.0], "{dtype}");
        // One flipped bit in the last context value.
        let last = layout.total_len() - 1;
        let set =
            |data: &mut KvBuffer, i: usize, f32_bits: fn(u32) -> u32, bf16_bits: fn(u16) -> u16| {
                match data {
                    KvBuffer::F32(v) => v[i] = f32::from_bits(f32_bits(v[i].to_bits())),
                    KvBuffer::Bf16(v) => v[i] = bf16_bits(v[i]),
                }
            };
        set(&mut data, last, |b| b ^ 0x10, |b| b ^ 0x10);
        let view = KvCacheView::new(&h, layout, data.values()).unwrap();
        let o = head.forward(&view, &mut out).unwrap();
        assert_eq!(o.status, OutputStatus::Mismatch, "{dtype}");
        assert_eq!(out, [0.0, 1.0, last as f32], "{dtype}");
        // Model KV: any finite values pass, a NaN does not.
        h.kv_source = 1;
        let view = KvCacheView::new(&h, layout, data.values()).unwrap();
        assert_eq!(
            head.forward(&view, &mut out).unwrap().status,
            OutputStatus::Ok
        );
        set(&mut data, 5, |_| f32::NAN.to_bits(), |_| 0x7fc0);
        let view = KvCacheView::new(&h, layout, data.values()).unwrap();
        assert_eq!(
            head.forward(&view, &mut out).unwrap().status,
            OutputStatus::Mismatch
        );
        assert_eq!(out, [0.0, 1.0, 5.0], "{dtype}");
    }

    #[test]
    fn unknown_keys_and_kinds_are_refused() {
        let mut e = entry();
        e.table.insert("depth".into(), toml::Value::Integer(3));
        let msg = crate::registry::build_head(&e, shape())
            .err()
            .unwrap()
            .to_string();
        assert!(msg.contains("depth"), "{msg}");
        let e = HeadEntry {
            kind: "telepathy".into(),
            ..entry()
        };
        let msg = crate::registry::build_head(&e, shape())
            .err()
            .unwrap()
            .to_string();
        assert!(
            msg.contains("telepathy") && msg.contains("checksum"),
            "{msg}"
        );
        // A model head without its keys names the missing one.
        let e = HeadEntry {
            kind: "mot".into(),
            ..entry()
        };
        let msg = crate::registry::build_head(&e, shape())
            .err()
            .unwrap()
            .to_string();
        assert!(
            msg.contains("heads.c") && msg.contains("missing field"),
            "{msg}"
        );
    }
}
