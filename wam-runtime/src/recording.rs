//! The recording format of `wamctl run --record DIR` and `wamctl replay DIR` (README, "Recording
//! and replaying a run"): one directory, a manifest, and per stream a payload file and an index.
//!
//! | file | what |
//! |---|---|
//! | `recording.json` | [`Manifest`]: format, version, ABI version, the config as run, heads, per-stream counts |
//! | `config.toml` | the pipeline file as run, byte for byte |
//! | `frames.bin`, `frames.jsonl` | every frame's payload, and one [`Indexed`]`<`[`FrameMeta`]`>` line per frame |
//! | `heads/NAME.bin`, `heads/NAME.jsonl` | head NAME's outputs (f32 little-endian), one [`Indexed`]`<`[`OutputMeta`]`>` line each |
//! | `kv.bin`, `kv.jsonl` | with `record_kv`: every KV sample's payload as published (storage words of its dtype), one [`Indexed`]`<`[`KvMeta`]`>` line each |
//!
//! A `.bin` file is the payloads back to back; its index line gives each one's `offset` and
//! `bytes`, the header fields it came with, and `t_recorded_ns` (the recorder's monotonic clock
//! when it took the sample). Index lines are in the order the samples were received. f32 fields
//! that may hold any bit pattern (a frame's proprio) are written as their bits (`*_bits`), so a
//! replayed frame is the recorded one bit for bit.

use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};
use shm_types::{FrameHeader, HeadOutputHeader, KvHeader, ABI_VERSION, MAX_PROPRIO};
use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufRead, BufReader, BufWriter, Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

/// `recording.json`'s `format`.
pub const FORMAT: &str = "wam-recording";
/// `recording.json`'s `version`: bumped whenever a file or a field changes meaning.
pub const VERSION: u32 = 1;
/// The manifest's file name.
pub const MANIFEST: &str = "recording.json";
/// The stream of frames.
pub const FRAMES: &str = "frames";
/// The stream of KV samples.
pub const KV: &str = "kv";

/// The stream of head `name`'s outputs.
pub fn head_stream(name: &str) -> String {
    format!("heads/{name}")
}

/// Reading or writing a recording failed.
#[derive(Debug, thiserror::Error)]
pub enum RecordingError {
    /// A file of the recording could not be read or written.
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    /// A manifest or index line does not parse.
    #[error("{path}, line {line}: {message}")]
    Parse {
        path: PathBuf,
        line: usize,
        message: String,
    },
    /// The directory holds another format or version.
    #[error("{path}: {message}")]
    Format { path: PathBuf, message: String },
    /// An index line points past the end of its payload file.
    #[error("{path}: record at offset {offset} of {bytes} bytes is past the file's end")]
    Truncated {
        path: PathBuf,
        offset: u64,
        bytes: u64,
    },
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> RecordingError + '_ {
    move |source| RecordingError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// What a recording holds (`recording.json`).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Manifest {
    pub format: String,
    pub version: u32,
    pub abi_version: u32,
    /// The pipeline file the run read (absolute): its relative paths (weights, stats) resolve
    /// against its directory. `config.toml` holds its text as run.
    pub config_source: PathBuf,
    pub namespace: String,
    pub delivery: String,
    pub kv_dtype: String,
    pub record_kv: bool,
    pub heads: Vec<String>,
    /// Per stream (`frames`, `kv`, `heads/NAME`): what was written and what was dropped.
    pub streams: BTreeMap<String, StreamSummary>,
}

impl Manifest {
    /// `record_kv`: whether this recording takes the KV caches (a replay's never does).
    pub fn new(
        config_source: &Path,
        cfg: &crate::PipelineConfig,
        namespace: &str,
        record_kv: bool,
    ) -> Self {
        Self {
            format: FORMAT.into(),
            version: VERSION,
            abi_version: ABI_VERSION,
            config_source: config_source.to_path_buf(),
            namespace: namespace.into(),
            delivery: cfg.pipeline.delivery.name().into(),
            kv_dtype: cfg.pipeline.kv_dtype.name().into(),
            record_kv,
            heads: cfg.heads.iter().map(|h| h.name.clone()).collect(),
            streams: BTreeMap::new(),
        }
    }

    pub fn write(&self, dir: &Path) -> Result<(), RecordingError> {
        let path = dir.join(MANIFEST);
        let text = serde_json::to_string_pretty(self).map_err(|e| RecordingError::Parse {
            path: path.clone(),
            line: 0,
            message: e.to_string(),
        })?;
        std::fs::write(&path, text + "\n").map_err(io(&path))
    }

    pub fn read(dir: &Path) -> Result<Self, RecordingError> {
        let path = dir.join(MANIFEST);
        let text = std::fs::read_to_string(&path).map_err(io(&path))?;
        let m: Manifest = serde_json::from_str(&text).map_err(|e| RecordingError::Parse {
            path: path.clone(),
            line: e.line(),
            message: e.to_string(),
        })?;
        if m.format != FORMAT || m.version != VERSION {
            return Err(RecordingError::Format {
                path,
                message: format!(
                    "format {:?} version {}, this build reads {FORMAT:?} version {VERSION}",
                    m.format, m.version
                ),
            });
        }
        Ok(m)
    }
}

/// One stream's totals.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct StreamSummary {
    pub records: u64,
    pub bytes: u64,
    /// Samples the recorder let go because its writer was behind (a disk too slow): the
    /// pipeline never waits for the recorder.
    pub dropped: u64,
}

/// One index line: the header fields, where the payload is, and when it was recorded.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Indexed<M> {
    #[serde(flatten)]
    pub meta: M,
    pub offset: u64,
    pub bytes: u64,
    pub t_recorded_ns: u64,
}

/// A `#[repr(C)]` header's fields as a serde record, the copies both ways written once: `$meta`
/// has every field of `both` (copied as they are by `of` and by `copy_into`) and of `derived`
/// (`of` computes each from the header `h` with its expression; the caller writes it back).
macro_rules! header_meta {
    (
        $(#[$doc:meta])*
        $meta:ident of $header:ident {
            both { $($(#[$fdoc:meta])* $field:ident: $ty:ty),* $(,)? }
            derived |$h:ident| { $($(#[$ddoc:meta])* $dfield:ident: $dty:ty = $of:expr),* $(,)? }
        }
    ) => {
        $(#[$doc])*
        #[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
        pub struct $meta {
            $($(#[$fdoc])* pub $field: $ty,)*
            $($(#[$ddoc])* pub $dfield: $dty,)*
        }

        impl $meta {
            pub fn of($h: &$header) -> Self {
                Self {
                    $($field: $h.$field,)*
                    $($dfield: $of,)*
                }
            }

            /// Writes the fields of `both` into `h`.
            pub fn copy_into(&self, h: &mut $header) {
                $(h.$field = self.$field;)*
            }
        }
    };
}

header_meta! {
    /// A frame's header fields.
    FrameMeta of FrameHeader {
        both { seq: u64, frame_id: u64, encoding: u32, shape: [u32; 4], ndim: u32, payload_bytes: u64, prompt_truncated: u32 }
        derived |h| {
            proprio_bits: Vec<u32> = h.proprio().iter().map(|p| p.to_bits()).collect(),
            prompt_sha256: String = h.prompt_sha256_hex(),
            prompt_text: String = h.prompt_text().to_string(),
            /// Left to the publisher when the frame is published again.
            t_intended_ns: u64 = h.t_intended_ns,
            t_publish_ns: u64 = h.t_publish_ns,
        }
    }
}

impl FrameMeta {
    /// The header this frame was published with, its timestamps left to the publisher.
    pub fn header(&self) -> FrameHeader {
        let mut h = FrameHeader::default();
        self.copy_into(&mut h);
        let n = self.proprio_bits.len().min(MAX_PROPRIO);
        h.proprio_len = n as u32;
        for (p, &b) in h.proprio.iter_mut().zip(&self.proprio_bits[..n]) {
            *p = f32::from_bits(b);
        }
        let text = self.prompt_text.as_bytes();
        let n = text.len().min(h.prompt_text.len() - 1);
        h.prompt_text[..n].copy_from_slice(&text[..n]);
        h.prompt_len = n as u32;
        h.prompt_sha256 = from_hex(&self.prompt_sha256);
        h
    }
}

header_meta! {
    /// A head output's header fields.
    OutputMeta of HeadOutputHeader {
        both {
            seq: u64, out_seq: u64, frame_id: u64, status: u32, shape: [u32; 4], ndim: u32,
            payload_len: u64, hub_fingerprint: u64, kv_bytes_read: u64, t_intended_ns: u64,
            t_frame_publish_ns: u64, t_hub_receive_ns: u64, t_hub_start_ns: u64,
            t_kv_publish_ns: u64, t_head_receive_ns: u64, t_head_publish_ns: u64,
            /// The KV's flags and prompt number (recordings without them: 0).
            #[serde(default)]
            kv_flags: u32,
            #[serde(default)]
            prompt_seq: u64,
        }
        derived |h| {}
    }
}

header_meta! {
    /// A KV sample's header fields.
    KvMeta of KvHeader {
        both {
            seq: u64, kv_seq: u64, frame_id: u64, dtype: u32, fingerprint: u64, rope_theta: f64,
            num_layers: u32, num_tokens: u32, grid: [u32; 3], kv_dim: u32, num_heads: u32,
            head_dim: u32, rope_split: [u32; 3], context_rows: u32, text_dim: u32,
            kv_source: u32, frame_flags: u32,
            /// The payload's optional sections (`KvHeader::sections`; recordings without it: none).
            #[serde(default)]
            sections: u32,
            payload_len: u64, t_intended_ns: u64, t_frame_publish_ns: u64,
            t_hub_receive_ns: u64, t_hub_start_ns: u64, t_kv_publish_ns: u64,
            /// The hub's number of the prompt used (recordings without it: 0).
            #[serde(default)]
            prompt_seq: u64,
        }
        derived |h| {
            prompt_sha256: String = to_hex(&h.prompt_sha256),
        }
    }
}

impl KvMeta {
    /// The header this sample was published with (timestamps as recorded).
    pub fn header(&self) -> KvHeader {
        let mut h = KvHeader {
            abi_version: ABI_VERSION,
            prompt_sha256: from_hex(&self.prompt_sha256),
            ..KvHeader::default()
        };
        self.copy_into(&mut h);
        h
    }
}

fn to_hex(bytes: &[u8; 32]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// 32 bytes from 64 hex digits; anything else reads as zeros (no prompt).
fn from_hex(s: &str) -> [u8; 32] {
    let mut out = [0u8; 32];
    if s.len() == 64 {
        for (i, o) in out.iter_mut().enumerate() {
            match u8::from_str_radix(&s[2 * i..2 * i + 2], 16) {
                Ok(b) => *o = b,
                Err(_) => return [0; 32],
            }
        }
    }
    out
}

/// Appends one stream's records: payloads to `NAME.bin`, index lines to `NAME.jsonl`.
pub struct StreamWriter {
    bin: BufWriter<File>,
    index: BufWriter<File>,
    bin_path: PathBuf,
    index_path: PathBuf,
    pub summary: StreamSummary,
}

impl StreamWriter {
    pub fn create(dir: &Path, stream: &str) -> Result<Self, RecordingError> {
        let bin_path = dir.join(format!("{stream}.bin"));
        let index_path = dir.join(format!("{stream}.jsonl"));
        if let Some(parent) = bin_path.parent() {
            std::fs::create_dir_all(parent).map_err(io(parent))?;
        }
        Ok(Self {
            bin: BufWriter::with_capacity(1 << 20, File::create(&bin_path).map_err(io(&bin_path))?),
            index: BufWriter::new(File::create(&index_path).map_err(io(&index_path))?),
            bin_path,
            index_path,
            summary: StreamSummary::default(),
        })
    }

    pub fn append<M: Serialize>(
        &mut self,
        meta: M,
        payload: &[u8],
        t_recorded_ns: u64,
    ) -> Result<(), RecordingError> {
        let line = Indexed {
            meta,
            offset: self.summary.bytes,
            bytes: payload.len() as u64,
            t_recorded_ns,
        };
        self.bin.write_all(payload).map_err(io(&self.bin_path))?;
        serde_json::to_writer(&mut self.index, &line).map_err(|e| RecordingError::Io {
            path: self.index_path.clone(),
            source: e.into(),
        })?;
        self.index.write_all(b"\n").map_err(io(&self.index_path))?;
        self.summary.records += 1;
        self.summary.bytes += payload.len() as u64;
        Ok(())
    }

    pub fn flush(&mut self) -> Result<(), RecordingError> {
        self.bin.flush().map_err(io(&self.bin_path))?;
        self.index.flush().map_err(io(&self.index_path))
    }
}

/// A recording opened for reading.
pub struct Recording {
    pub dir: PathBuf,
    pub manifest: Manifest,
}

impl Recording {
    pub fn open(dir: &Path) -> Result<Self, RecordingError> {
        Ok(Self {
            dir: dir.to_path_buf(),
            manifest: Manifest::read(dir)?,
        })
    }

    /// Whether the recording has `stream`.
    pub fn has(&self, stream: &str) -> bool {
        self.dir.join(format!("{stream}.jsonl")).exists()
    }

    /// Every index line of `stream`, in the order recorded.
    pub fn index<M: DeserializeOwned>(
        &self,
        stream: &str,
    ) -> Result<Vec<Indexed<M>>, RecordingError> {
        let path = self.dir.join(format!("{stream}.jsonl"));
        let f = File::open(&path).map_err(io(&path))?;
        let mut out = Vec::new();
        for (i, line) in BufReader::new(f).lines().enumerate() {
            let line = line.map_err(io(&path))?;
            if line.trim().is_empty() {
                continue;
            }
            out.push(
                serde_json::from_str(&line).map_err(|e| RecordingError::Parse {
                    path: path.clone(),
                    line: i + 1,
                    message: e.to_string(),
                })?,
            );
        }
        Ok(out)
    }

    /// A reader of `stream`'s payloads.
    pub fn payloads(&self, stream: &str) -> Result<PayloadReader, RecordingError> {
        let path = self.dir.join(format!("{stream}.bin"));
        let file = File::open(&path).map_err(io(&path))?;
        let len = file.metadata().map_err(io(&path))?.len();
        Ok(PayloadReader { file, path, len })
    }
}

/// Reads payloads out of one `.bin` file by their index lines.
pub struct PayloadReader {
    file: File,
    path: PathBuf,
    len: u64,
}

impl PayloadReader {
    /// The payload of `line` into `out` (resized to it).
    pub fn read<M>(&mut self, line: &Indexed<M>, out: &mut Vec<u8>) -> Result<(), RecordingError> {
        if line
            .offset
            .checked_add(line.bytes)
            .is_none_or(|end| end > self.len)
        {
            return Err(RecordingError::Truncated {
                path: self.path.clone(),
                offset: line.offset,
                bytes: line.bytes,
            });
        }
        out.resize(line.bytes as usize, 0);
        self.file
            .seek(SeekFrom::Start(line.offset))
            .map_err(io(&self.path))?;
        self.file.read_exact(out).map_err(io(&self.path))
    }
}

/// f32 values from little-endian bytes.
pub fn f32s(bytes: &[u8]) -> Vec<f32> {
    bytes
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_frame_header_comes_back_bit_for_bit() {
        let mut h = FrameHeader {
            seq: 7,
            frame_id: 9,
            shape: [48, 1, 14, 28],
            ndim: 4,
            payload_bytes: 48 * 14 * 28 * 4,
            proprio_len: 3,
            ..FrameHeader::default()
        };
        h.proprio[..3].copy_from_slice(&[0.25, f32::NAN, -1e-30]);
        h.set_prompt("pick up the red block");
        let line = serde_json::to_string(&FrameMeta::of(&h)).unwrap();
        let back: FrameMeta = serde_json::from_str(&line).unwrap();
        let b = back.header();
        assert_eq!(b.seq, 7);
        assert_eq!(b.frame_id, 9);
        assert_eq!(b.shape, h.shape);
        assert_eq!(
            b.proprio().iter().map(|p| p.to_bits()).collect::<Vec<_>>(),
            h.proprio().iter().map(|p| p.to_bits()).collect::<Vec<_>>()
        );
        assert_eq!(b.prompt_sha256, h.prompt_sha256);
        assert_eq!(b.prompt_text(), "pick up the red block");
    }

    /// Every KV header field, each a value of its own, survives the record and comes back.
    #[test]
    fn a_kv_header_comes_back_field_for_field() {
        let mut h = KvHeader {
            abi_version: ABI_VERSION,
            dtype: 1,
            seq: 2,
            kv_seq: 3,
            frame_id: 4,
            t_intended_ns: 5,
            t_frame_publish_ns: 6,
            t_hub_receive_ns: 7,
            t_hub_start_ns: 8,
            t_kv_publish_ns: 9,
            fingerprint: 10,
            rope_theta: 11.5,
            num_layers: 12,
            num_tokens: 13,
            grid: [14, 15, 16],
            kv_dim: 17,
            num_heads: 18,
            head_dim: 19,
            rope_split: [20, 21, 22],
            context_rows: 23,
            text_dim: 24,
            kv_source: 25,
            frame_flags: 26,
            sections: 27,
            payload_len: 28,
            prompt_seq: 30,
            ..KvHeader::default()
        };
        h.prompt_sha256 = std::array::from_fn(|i| i as u8 + 29);
        let line = serde_json::to_string(&KvMeta::of(&h)).unwrap();
        let back = serde_json::from_str::<KvMeta>(&line).unwrap().header();
        assert_eq!(KvMeta::of(&back), KvMeta::of(&h), "{line}");
        assert_eq!(back.abi_version, ABI_VERSION);
        let o = HeadOutputHeader {
            seq: 1,
            out_seq: 2,
            t_head_publish_ns: 3,
            kv_flags: 4,
            prompt_seq: 5,
            ..HeadOutputHeader::default()
        };
        let mut copy = HeadOutputHeader::default();
        OutputMeta::of(&o).copy_into(&mut copy);
        assert_eq!(OutputMeta::of(&copy), OutputMeta::of(&o));
    }

    #[test]
    fn a_stream_reads_back_what_was_written_and_refuses_a_short_file() {
        let dir = std::env::temp_dir().join(format!("wam-recording-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let mut w = StreamWriter::create(&dir, "heads/a").unwrap();
        let h = HeadOutputHeader {
            seq: 3,
            payload_len: 2,
            ..HeadOutputHeader::default()
        };
        w.append(OutputMeta::of(&h), &[1, 2, 3, 4, 5, 6, 7, 8], 11)
            .unwrap();
        w.append(OutputMeta::of(&h), &[9; 4], 12).unwrap();
        w.flush().unwrap();
        drop(w);
        let m = Manifest {
            format: FORMAT.into(),
            version: VERSION,
            abi_version: ABI_VERSION,
            config_source: "x.toml".into(),
            namespace: "n".into(),
            delivery: "lossless".into(),
            kv_dtype: "bf16".into(),
            record_kv: false,
            heads: vec!["a".into()],
            streams: BTreeMap::new(),
        };
        m.write(&dir).unwrap();
        let r = Recording::open(&dir).unwrap();
        let index: Vec<Indexed<OutputMeta>> = r.index("heads/a").unwrap();
        assert_eq!(index.len(), 2);
        assert_eq!((index[1].offset, index[1].bytes), (8, 4));
        let mut p = r.payloads("heads/a").unwrap();
        let mut buf = Vec::new();
        p.read(&index[0], &mut buf).unwrap();
        assert_eq!(buf, [1, 2, 3, 4, 5, 6, 7, 8]);
        let past = Indexed {
            offset: 10,
            ..index[1].clone()
        };
        assert!(matches!(
            p.read(&past, &mut buf),
            Err(RecordingError::Truncated { .. })
        ));
        std::fs::write(dir.join(MANIFEST), "{\"format\": \"other\"}").unwrap();
        assert!(Recording::open(&dir).is_err());
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
