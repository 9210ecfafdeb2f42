//! Bad input at scale: every checker and loader that takes bytes from outside gets 10 000 random
//! and mutated inputs per run (seeded, so a failure reproduces): frame headers with their
//! payload lengths and values, KV headers with their sample sizes, safetensors files and shard
//! index files, and pipeline TOML (parsed, then every head table checked). Not one may panic;
//! each is refused with an error or accepted as valid. Each test prints its counts.

use checkpoint::weights::SplitMix64;
use std::panic::{catch_unwind, AssertUnwindSafe};
use wam_tests::Scratch;

const CASES: usize = 10_000;

/// Seeded mutations of valid inputs.
struct Mutator(SplitMix64);

impl Mutator {
    fn new(seed: u64) -> Self {
        Self(SplitMix64(seed))
    }

    fn below(&mut self, n: usize) -> usize {
        (self.0.next_u64() % n.max(1) as u64) as usize
    }

    /// A value that breaks size arithmetic more often than a uniform draw does.
    fn nasty_u64(&mut self) -> u64 {
        match self.below(8) {
            0 => 0,
            1 => 1,
            2 => u64::MAX,
            3 => u64::from(u32::MAX),
            4 => 1u64 << self.below(64),
            5 => (1u64 << self.below(64)).wrapping_sub(1),
            _ => self.0.next_u64(),
        }
    }

    /// `base` with 1 to 8 edits: bit flips, bytes overwritten with nasty values, ranges deleted,
    /// duplicated or inserted, or the whole cut short.
    fn mutate(&mut self, base: &[u8]) -> Vec<u8> {
        let mut v = base.to_vec();
        for _ in 0..1 + self.below(8) {
            let at = self.below(v.len() + 1);
            match self.below(7) {
                0 if !v.is_empty() => {
                    let i = at.min(v.len() - 1);
                    v[i] ^= 1 << self.below(8);
                }
                1 => {
                    let bytes = self.nasty_u64().to_le_bytes();
                    let n = [1, 2, 4, 8][self.below(4)];
                    for (k, b) in bytes[..n].iter().enumerate() {
                        if at + k < v.len() {
                            v[at + k] = *b;
                        }
                    }
                }
                2 => {
                    let end = (at + 1 + self.below(16)).min(v.len());
                    v.drain(at.min(end)..end);
                }
                3 => {
                    let end = (at + 1 + self.below(32)).min(v.len());
                    let piece = v[at.min(end)..end].to_vec();
                    v.splice(at..at, piece);
                }
                4 => {
                    let n = 1 + self.below(8);
                    let junk: Vec<u8> = (0..n).map(|_| self.0.next_u64() as u8).collect();
                    v.splice(at..at, junk);
                }
                5 => v.truncate(at),
                _ => {
                    // A printable ASCII character or a digit run: keeps text mostly text.
                    let c = b" \n=[]\"{}.,-0123456789abcxyz#"[self.below(28)];
                    if at < v.len() {
                        v[at] = c;
                    }
                }
            }
        }
        v
    }
}

/// Runs `case(i)` for every case, catching panics; fails naming every case that panicked.
fn every_case(what: &str, mut case: impl FnMut(usize) -> bool) {
    let (mut accepted, mut panicked) = (0, Vec::new());
    for i in 0..CASES {
        match catch_unwind(AssertUnwindSafe(|| case(i))) {
            Ok(true) => accepted += 1,
            Ok(false) => {}
            Err(_) => panicked.push(i),
        }
    }
    eprintln!(
        "{what}: {CASES} inputs tried, {accepted} accepted, {} refused, {} panicked",
        CASES - accepted - panicked.len(),
        panicked.len()
    );
    assert!(panicked.is_empty(), "{what}: cases {panicked:?} panicked");
}

/// Reads a `repr(C)` header of plain integer and float fields from `bytes` (zero-padded).
fn header_from<H: Copy + Default>(bytes: &[u8]) -> H {
    let mut h = H::default();
    let n = bytes.len().min(std::mem::size_of::<H>());
    // SAFETY: H is one of the ABI headers: `repr(C)`, its fields integers, floats and byte
    // arrays, for which every bit pattern is valid; at most size_of::<H>() bytes are copied.
    unsafe { std::ptr::copy_nonoverlapping(bytes.as_ptr(), (&mut h as *mut H).cast::<u8>(), n) };
    h
}

fn header_bytes<H>(h: &H) -> Vec<u8> {
    // SAFETY: viewing a `repr(C)` header without padding (its layout test pins that) as bytes.
    unsafe { std::slice::from_raw_parts((h as *const H).cast::<u8>(), std::mem::size_of::<H>()) }
        .to_vec()
}

#[test]
fn frame_headers_and_payloads() {
    use hub_worker::frame::FrameSpec;
    use shm_types::FrameHeader;
    let specs = [
        FrameSpec {
            latent: [4, 1, 4, 4],
            proprio_dim: 3,
            image: None,
        },
        FrameSpec {
            latent: [48, 1, 14, 28],
            proprio_dim: 8,
            image: Some([224, 448]),
        },
    ];
    let mut valid = FrameHeader {
        shape: [4, 1, 4, 4],
        ndim: 4,
        proprio_len: 3,
        payload_bytes: 256,
        ..Default::default()
    };
    valid.set_prompt("pick up the bowl");
    let base = header_bytes(&valid);
    let mut m = Mutator::new(1);
    every_case("frame headers", |i| {
        let h: FrameHeader = header_from(&m.mutate(&base));
        let spec = specs[i % 2];
        let len = match m.below(3) {
            0 => h.payload_bytes.min(1 << 20) as usize,
            1 => 256,
            _ => m.below(1 << 12),
        };
        let _ = (
            h.prompt_text(),
            h.prompt_sha256_hex(),
            h.dims(),
            h.proprio(),
        );
        if spec.check(&h, len).is_err() {
            return false;
        }
        let latent: Vec<f32> = (0..len / 4)
            .map(|_| f32::from_bits(m.0.next_u64() as u32))
            .collect();
        spec.check_values(&h, &latent).is_ok()
    });
}

#[test]
fn kv_headers_and_samples() {
    use shm_types::{pattern, KvCacheView, KvDtype, KvHeader, KvShape};
    let shape = KvShape::wan(2, [1, 2, 2], (2, 12), (4, 16)).unwrap();
    let layout = shape.layout();
    let words = vec![0.5f32; layout.total_len() + 8];
    let mut m = Mutator::new(2);
    let bases = KvDtype::ALL.map(|d| {
        let mut h = KvHeader::default();
        h.write_shape(&shape, d);
        header_bytes(&h)
    });
    every_case("KV headers", |i| {
        let h: KvHeader = header_from(&m.mutate(&bases[i % 2]));
        let n = match m.below(3) {
            0 => layout.total_len(),
            1 => layout.total_len().div_ceil(2),
            _ => m.below(words.len() + 1),
        };
        let _ = h.shape().to_string();
        if h.check_dock(&shape, n).is_err() {
            return false;
        }
        let Some(view) = KvCacheView::from_words(&h, layout, &words[..n]) else {
            return false;
        };
        let _ = (view.k(1).get(0), view.context().to_f32_vec());
        let _ = pattern::check_values(h.seq, view.payload());
        true
    });
}

#[test]
fn safetensors_files_and_shard_indexes() {
    use checkpoint::{Checkpoint, WeightSource};
    let s = Scratch::new("fuzz-st");
    let good = s.dir.join("good.safetensors");
    checkpoint::weights::save_safetensors_as(
        &good,
        &[
            ("a.weight".into(), vec![3, 4], vec![0.25; 12]),
            ("b".into(), vec![5], vec![1.0; 5]),
            ("c".into(), vec![2, 2, 2], vec![-2.0; 8]),
        ],
        |name| name == "b",
        Some([("grid".to_string(), "1,2,2".to_string())].into()),
    )
    .unwrap();
    let file_bytes = std::fs::read(&good).unwrap();
    let index = br#"{"metadata": {"total_size": 100}, "weight_map": {"a.weight": "good.safetensors", "b": "good.safetensors", "c": "other.safetensors"}}"#;
    let mut m = Mutator::new(3);
    let path = s.dir.join("case.safetensors");
    let index_path = s.dir.join("case.safetensors.index.json");
    every_case("safetensors files and indexes", |i| {
        let target = if i % 4 == 3 {
            std::fs::write(&index_path, m.mutate(index)).unwrap();
            &index_path
        } else {
            std::fs::write(&path, m.mutate(&file_bytes)).unwrap();
            &path
        };
        let Ok(mut f) = Checkpoint::open(target) else {
            return false;
        };
        let _ = f.metadata().get("grid");
        let names: Vec<String> = f.names().iter().map(|n| n.to_string()).collect();
        let mut all_ok = true;
        for n in names {
            let shape = f.shape(&n).map(<[usize]>::to_vec).unwrap_or_default();
            all_ok &= f.tensor_any_shape(&n).is_ok();
            all_ok &= f
                .tensor_bf16(&n, &shape, checkpoint::Init::Const(0.0))
                .is_ok();
            let _ = f.is_bf16(&n);
        }
        all_ok
    });
}

#[test]
fn pipeline_toml_and_head_tables() {
    let root = wam_tests::repo_root();
    let mut texts = Vec::new();
    for dir in ["configs", "configs/presets"] {
        for e in std::fs::read_dir(root.join(dir)).unwrap().flatten() {
            if e.path().extension().is_some_and(|x| x == "toml") {
                texts.push(std::fs::read(e.path()).unwrap());
            }
        }
    }
    assert!(texts.len() >= 8, "configs/ holds {} files", texts.len());
    let path = root.join("configs/fuzz-case.toml");
    let mut m = Mutator::new(4);
    every_case("pipeline TOML", |i| {
        let bytes = m.mutate(&texts[i % texts.len()]);
        let text = String::from_utf8_lossy(&bytes);
        let Ok(cfg) = wam_runtime::PipelineConfig::parse(&text, &path) else {
            return false;
        };
        let mut ok = true;
        for h in &cfg.heads {
            ok &= cfg
                .head_expected_kv_shape(h)
                .ok()
                .is_some_and(|kv| head_worker::registry::check_head(h, kv).is_ok());
        }
        let _ = cfg.hub_kv_shape().map(|s| s.layout().total_len());
        ok
    });
}

#[test]
fn torch_zip_archives_and_pickles() {
    // Two real `torch.save` files of the fixtures: a prompt-cache entry (a bf16 tensor and a bool
    // mask) and a Fast-WAM checkpoint's pickle (193 tensors in nested dicts).
    let dir = wam_tests::repo_root().join("tests/data/checkpoints");
    let small = std::fs::read(dir.join(
        "text_embeds/2376ca802337eaec665c246fd7b15bd5db47355d751bc7f021b13f8a4bb8ad5f.t5_len5.wan22ti2v5b.pt",
    ))
    .unwrap();
    let big = std::fs::read(dir.join("fastwam_tiny_bf16.pt")).unwrap();
    let entries = checkpoint::torch::zip::entries(&big).unwrap();
    let pkl = entries["fastwam_tiny_bf16/data.pkl"];
    let pickle = big[pkl.start..pkl.start + pkl.len].to_vec();
    assert!(
        checkpoint::torch::parse(&small).is_ok()
            && checkpoint::torch::pickle::load(&pickle).is_ok()
    );
    let mut m = Mutator::new(5);
    every_case("torch zip archives and pickles", |i| {
        if i % 2 == 0 {
            let bytes = m.mutate(&small);
            let Ok(f) = checkpoint::torch::parse(&bytes) else {
                return false;
            };
            for (_, t) in &f.tensors {
                let n: usize = t.shape.iter().product();
                assert_eq!(Some(t.bytes(&bytes).len()), t.dtype.size().map(|s| n * s));
            }
            true
        } else {
            checkpoint::torch::pickle::load(&m.mutate(&pickle)).is_ok()
        }
    });
}
