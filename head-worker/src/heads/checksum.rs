//! `kind = "checksum"`: the integrity head. Against the hub's `synthetic` source it verifies
//! every byte of every KV cache (all layers and the context section); against the model it checks
//! that every value is finite. It publishes `[ok, bad values, first bad index or -1]`, status
//! `mismatch` when any is bad. It reads the whole cache in place, so it is also the transport
//! profiling head.

use crate::head::{DockedHead, HeadBuildError, HeadError, HeadOutcome};
use shm_types::{pattern, KvCacheView, KvShape, OutputStatus};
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

/// Counts the values that are NaN or infinite.
fn finite_check(data: &[f32]) -> pattern::PatternCheck {
    let mismatches = data.iter().map(|v| u64::from(!v.is_finite())).sum();
    pattern::PatternCheck {
        mismatches,
        first_mismatch: (mismatches > 0)
            .then(|| data.iter().position(|v| !v.is_finite()))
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

    fn forward(&mut self, kv: &KvCacheView<'_>, out: &mut [f32]) -> Result<HeadOutcome, HeadError> {
        let check = match kv.header.kv_source {
            0 => pattern::check(kv.header.seq, kv.payload()),
            1 => finite_check(kv.payload()),
            other => {
                return Err(HeadError(format!(
                    "unknown KV source {other} in the KV header"
                )))
            }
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
            kv_bytes_read: std::mem::size_of_val(kv.payload()) as u64,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use shm_types::{rope3d_split, KvHeader};

    fn shape() -> KvShape {
        KvShape {
            num_layers: 2,
            grid: [1, 2, 2],
            num_heads: 2,
            head_dim: 12,
            rope_split: rope3d_split(12).unwrap(),
            rope_theta: 10000.0,
            context_rows: 3,
            text_dim: 16,
        }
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
        let s = shape();
        let layout = s.layout();
        let mut h = KvHeader::default();
        s.write_header(&mut h);
        h.seq = 11;
        let seed = pattern::seed_for(11);
        let mut data: Vec<f32> = (0..layout.total_len())
            .map(|i| pattern::value(seed, i))
            .collect();
        let mut head = ChecksumHead::load(&entry(), s).unwrap();
        let mut out = [0.0; 3];
        let view = KvCacheView::new(&h, layout, &data).unwrap();
        let o = head.forward(&view, &mut out).unwrap();
        assert_eq!(o.status, OutputStatus::Ok);
        assert_eq!(o.kv_bytes_read, layout.total_bytes() as u64);
        assert_eq!(out, [1.0, 0.0, -1.0]);
        // One flipped bit in the last context value.
        let last = data.len() - 1;
        data[last] = f32::from_bits(data[last].to_bits() ^ 0x10);
        let view = KvCacheView::new(&h, layout, &data).unwrap();
        let o = head.forward(&view, &mut out).unwrap();
        assert_eq!(o.status, OutputStatus::Mismatch);
        assert_eq!(out, [0.0, 1.0, last as f32]);
        // Model KV: any finite values pass, a NaN does not.
        h.kv_source = 1;
        let view = KvCacheView::new(&h, layout, &data).unwrap();
        assert_eq!(
            head.forward(&view, &mut out).unwrap().status,
            OutputStatus::Ok
        );
        data[5] = f32::NAN;
        let view = KvCacheView::new(&h, layout, &data).unwrap();
        assert_eq!(
            head.forward(&view, &mut out).unwrap().status,
            OutputStatus::Mismatch
        );
        assert_eq!(out, [0.0, 1.0, 5.0]);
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
