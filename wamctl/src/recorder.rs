//! The recorder of `wamctl run --record DIR` (and of every `wamctl replay`): one more reader on
//! the frames, on every head's outputs and (with `record_kv`) on the KV cache, in the format of
//! `wam_runtime::recording`.
//!
//! Two threads: the receive thread wakes on the channels' events, copies each sample into a
//! buffer of its stream's fixed pool and hands it to the writer thread over a bounded crossbeam
//! channel; the writer appends it to disk and gives the buffer back. When the writer is behind (a
//! disk too slow), the receive thread finds no free buffer and lets the sample go, counted as the
//! stream's `dropped`: the pipeline never waits for the disk. In `lossless` delivery the recorder
//! is a reader like any other, so its receive thread (a copy per sample, never a file) is all a
//! publisher can wait for.

use anyhow::{anyhow, Context, Result};
use crossbeam_channel::{Receiver, Sender, TrySendError};
use iceoryx2::port::listener::Listener;
use iceoryx2::port::subscriber::Subscriber;
use shm_types::qos::{self, ChannelQos, Ipc};
use shm_types::{FrameHeader, HeadOutputHeader, KvHeader, ServiceNames};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::Duration;
use wam_runtime::recording::{
    head_stream, FrameMeta, KvMeta, Manifest, OutputMeta, StreamSummary, StreamWriter, FRAMES, KV,
};
use wam_runtime::{monotonic_ns, serve_loop, PipelineConfig, Step, StopFlag};

/// Buffers each stream may have on their way to disk: frames and outputs are small, a KV sample
/// is the whole cache (36 MB at the paper shape in bf16), so it gets few.
const FRAME_BUFFERS: usize = 32;
const OUTPUT_BUFFERS: usize = 64;
const KV_BUFFERS: usize = 4;

/// What to record.
#[derive(Debug, Clone)]
pub struct RecordSpec {
    pub dir: PathBuf,
    pub frames: bool,
    pub kv: bool,
}

enum Meta {
    Frame(FrameMeta),
    Output(OutputMeta),
    Kv(KvMeta),
}

struct Record {
    stream: usize,
    meta: Meta,
    payload: Vec<u8>,
    t_recorded_ns: u64,
}

/// One recorded stream on the receive side: its buffers and counters.
struct Lane {
    name: String,
    free: Receiver<Vec<u8>>,
    give_back: Sender<Vec<u8>>,
    allocated: usize,
    cap: usize,
    dropped: u64,
    received: Arc<AtomicU64>,
}

impl Lane {
    fn new(name: String, cap: usize) -> Self {
        let (give_back, free) = crossbeam_channel::bounded(cap);
        Self {
            name,
            free,
            give_back,
            allocated: 0,
            cap,
            dropped: 0,
            received: Arc::new(AtomicU64::new(0)),
        }
    }

    /// A free buffer, or `None` when every one is still on its way to disk.
    fn buffer(&mut self) -> Option<Vec<u8>> {
        if let Ok(b) = self.free.try_recv() {
            return Some(b);
        }
        (self.allocated < self.cap).then(|| {
            self.allocated += 1;
            Vec::new()
        })
    }
}

/// A running recorder.
pub struct Recorder {
    dir: PathBuf,
    manifest: Manifest,
    stop: StopFlag,
    receive: JoinHandle<Result<BTreeMap<String, u64>>>,
    writer: JoinHandle<Result<BTreeMap<String, StreamSummary>>>,
    /// Per head: outputs received so far.
    pub outputs_received: BTreeMap<String, Arc<AtomicU64>>,
}

/// A reader of one channel and the listener that wakes it.
type Port<T, H> = (Subscriber<Ipc, [T], H>, Listener<Ipc>);

struct Ports {
    frames: Option<Port<u8, FrameHeader>>,
    kv: Option<Port<f32, KvHeader>>,
    outputs: Vec<Port<f32, HeadOutputHeader>>,
}

impl Recorder {
    /// Opens (creating them, with room for this reader) the channels of `cfg` under `ns` and
    /// starts recording into `spec.dir`. Call before any process of the pipeline starts.
    pub fn start(
        cfg: &PipelineConfig,
        config_source: &Path,
        ns: &str,
        spec: &RecordSpec,
    ) -> Result<Self> {
        let dir = spec.dir.clone();
        std::fs::create_dir_all(&dir)
            .with_context(|| format!("cannot create the recording directory {}", dir.display()))?;
        let text = std::fs::read(config_source)
            .with_context(|| format!("cannot read {}", config_source.display()))?;
        std::fs::write(dir.join("config.toml"), text)
            .with_context(|| format!("cannot write into {}", dir.display()))?;
        let manifest = Manifest::new(config_source, cfg, ns, spec.kv);
        manifest.write(&dir)?;

        let names = ServiceNames::new(ns)?;
        let node = wam_runtime::process::create_node("wamctl-recorder")?;
        let delivery = cfg.pipeline.delivery;
        let mut lanes = Vec::new();
        let mut writers = Vec::new();
        let mut ports = Ports {
            frames: None,
            kv: None,
            outputs: Vec::new(),
        };
        // Stream 0 is always frames and 1 always kv (unused lanes stay empty).
        lanes.push(Lane::new(FRAMES.into(), FRAME_BUFFERS));
        writers.push(
            spec.frames
                .then(|| StreamWriter::create(&dir, FRAMES))
                .transpose()?,
        );
        if spec.frames {
            let q = ChannelQos::frames(delivery).plus_reader();
            let ch = qos::open_channel::<u8, FrameHeader>(&node, &names.frames(), &q)?;
            ports.frames = Some((
                qos::subscriber(&ch, &names.frames(), &q)?,
                qos::listener(&node, &names.frames())?,
            ));
        }
        lanes.push(Lane::new(KV.into(), KV_BUFFERS));
        writers.push(
            spec.kv
                .then(|| StreamWriter::create(&dir, KV))
                .transpose()?,
        );
        if spec.kv {
            let q = ChannelQos::new(delivery, cfg.heads.len()).plus_reader();
            let ch = qos::open_channel::<f32, KvHeader>(&node, &names.kv(), &q)?;
            ports.kv = Some((
                qos::subscriber(&ch, &names.kv(), &q)?,
                qos::listener(&node, &names.kv())?,
            ));
        }
        let mut outputs_received = BTreeMap::new();
        for h in &cfg.heads {
            let stream = head_stream(&h.name);
            let lane = Lane::new(stream.clone(), OUTPUT_BUFFERS);
            outputs_received.insert(h.name.clone(), Arc::clone(&lane.received));
            lanes.push(lane);
            writers.push(Some(StreamWriter::create(&dir, &stream)?));
            let service = names.head_out(&h.name);
            let q = ChannelQos::head_output(delivery).plus_reader();
            let ch = qos::open_channel::<f32, HeadOutputHeader>(&node, &service, &q)?;
            ports.outputs.push((
                qos::subscriber(&ch, &service, &q)?,
                qos::listener(&node, &service)?,
            ));
        }

        let (tx, rx) =
            crossbeam_channel::bounded::<Record>(FRAME_BUFFERS + KV_BUFFERS + OUTPUT_BUFFERS);
        let give_backs: Vec<Sender<Vec<u8>>> = lanes.iter().map(|l| l.give_back.clone()).collect();
        let names_of: Vec<String> = lanes.iter().map(|l| l.name.clone()).collect();
        let writer = std::thread::Builder::new()
            .name("recorder-writer".into())
            .spawn(move || write_records(rx, writers, give_backs, names_of))?;
        let stop = StopFlag::manual();
        let wakeup = cfg.pipeline.wakeup;
        let receive_stop = stop.clone();
        let receive = std::thread::Builder::new()
            .name("recorder-receive".into())
            .spawn(move || {
                let _node = node;
                receive_records(ports, lanes, tx, &receive_stop, wakeup)
            })?;
        Ok(Self {
            dir,
            manifest,
            stop,
            receive,
            writer,
            outputs_received,
        })
    }

    /// Stops recording (after taking what is waiting), writes everything out and the manifest
    /// with its counts.
    pub fn finish(self) -> Result<BTreeMap<String, StreamSummary>> {
        self.stop.set();
        let dropped = self
            .receive
            .join()
            .map_err(|_| anyhow!("the recorder's receive thread panicked"))??;
        let mut streams = self
            .writer
            .join()
            .map_err(|_| anyhow!("the recorder's writer thread panicked"))??;
        for (name, d) in dropped {
            if let Some(s) = streams.get_mut(&name) {
                s.dropped += d;
            }
        }
        let mut manifest = self.manifest;
        manifest.streams = streams.clone();
        manifest.write(&self.dir)?;
        Ok(streams)
    }
}

fn receive_records(
    ports: Ports,
    mut lanes: Vec<Lane>,
    tx: Sender<Record>,
    stop: &StopFlag,
    wakeup: wam_runtime::Wakeup,
) -> Result<BTreeMap<String, u64>> {
    let mut listeners: Vec<&Listener<Ipc>> = Vec::new();
    listeners.extend(ports.frames.iter().map(|(_, l)| l));
    listeners.extend(ports.kv.iter().map(|(_, l)| l));
    listeners.extend(ports.outputs.iter().map(|(_, l)| l));
    let poll = |lanes: &mut [Lane]| -> Result<()> {
        if let Some((sub, _)) = &ports.frames {
            while let Some(s) = sub
                .receive()
                .map_err(|e| anyhow!("recording frames: {e:?}"))?
            {
                send(
                    &tx,
                    lanes,
                    0,
                    Meta::Frame(FrameMeta::of(s.user_header())),
                    s.payload(),
                );
            }
        }
        if let Some((sub, _)) = &ports.kv {
            while let Some(s) = sub
                .receive()
                .map_err(|e| anyhow!("recording the KV: {e:?}"))?
            {
                let bytes = shm_types::abi::f32_as_bytes(s.payload());
                send(&tx, lanes, 1, Meta::Kv(KvMeta::of(s.user_header())), bytes);
            }
        }
        for (i, (sub, _)) in ports.outputs.iter().enumerate() {
            while let Some(s) = sub
                .receive()
                .map_err(|e| anyhow!("recording {}: {e:?}", lanes[2 + i].name))?
            {
                let bytes = shm_types::abi::f32_as_bytes(s.payload());
                let meta = Meta::Output(OutputMeta::of(s.user_header()));
                send(&tx, lanes, 2 + i, meta, bytes);
            }
        }
        Ok(())
    };
    serve_loop(&listeners, wakeup, stop, || -> Result<Step> {
        poll(&mut lanes)?;
        Ok(Step::Wait(Duration::from_millis(50)))
    })
    .map_err(|e| anyhow!("{e}"))?;
    poll(&mut lanes)?;
    Ok(lanes.iter().map(|l| (l.name.clone(), l.dropped)).collect())
}

/// Hands one sample to the writer, or counts it dropped when no buffer is free.
fn send(tx: &Sender<Record>, lanes: &mut [Lane], stream: usize, meta: Meta, bytes: &[u8]) {
    let lane = &mut lanes[stream];
    lane.received.fetch_add(1, Ordering::Relaxed);
    let Some(mut buf) = lane.buffer() else {
        lane.dropped += 1;
        return;
    };
    buf.clear();
    buf.extend_from_slice(bytes);
    let rec = Record {
        stream,
        meta,
        payload: buf,
        t_recorded_ns: monotonic_ns(),
    };
    if let Err(TrySendError::Full(r) | TrySendError::Disconnected(r)) = tx.try_send(rec) {
        lane.dropped += 1;
        let _ = lane.give_back.try_send(r.payload);
    }
}

fn write_records(
    rx: Receiver<Record>,
    mut writers: Vec<Option<StreamWriter>>,
    give_backs: Vec<Sender<Vec<u8>>>,
    names: Vec<String>,
) -> Result<BTreeMap<String, StreamSummary>> {
    // After a failed write the rest is only drained (buffers given back), never written: the
    // recording is reported incomplete.
    let mut failed: Option<anyhow::Error> = None;
    for rec in rx {
        let stream = rec.stream;
        if let (None, Some(w)) = (&failed, writers[stream].as_mut()) {
            let r = match rec.meta {
                Meta::Frame(m) => w.append(m, &rec.payload, rec.t_recorded_ns),
                Meta::Output(m) => w.append(m, &rec.payload, rec.t_recorded_ns),
                Meta::Kv(m) => w.append(m, &rec.payload, rec.t_recorded_ns),
            };
            if let Err(e) = r {
                tracing::error!("recording stopped: {e}");
                failed = Some(e.into());
            }
        }
        let _ = give_backs[stream].try_send(rec.payload);
    }
    if let Some(e) = failed {
        return Err(e.context("the recording is incomplete"));
    }
    let mut out = BTreeMap::new();
    for (i, w) in writers.iter_mut().enumerate() {
        if let Some(w) = w {
            w.flush().context("the recording is incomplete")?;
            out.insert(names[i].clone(), w.summary.clone());
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn meta() -> Meta {
        Meta::Output(OutputMeta::of(&HeadOutputHeader::default()))
    }

    #[test]
    fn a_writer_that_falls_behind_drops_recording_never_blocks() {
        // A writer that takes nothing: the channel holds 1, the lane has 2 buffers.
        let (tx, rx) = crossbeam_channel::bounded::<Record>(1);
        let mut lane = Lane::new("heads/a".into(), 2);
        for _ in 0..5 {
            send(
                &tx,
                std::slice::from_mut(&mut lane),
                0,
                meta(),
                &[1, 2, 3, 4],
            );
        }
        // One queued, one buffer back in the pool after a full channel, the rest dropped.
        assert_eq!(rx.len(), 1);
        assert_eq!(lane.received.load(Ordering::Relaxed), 5);
        assert_eq!(lane.dropped, 4);
        // Once the writer gives its buffer back, recording goes on without a new allocation.
        let r = rx.try_recv().unwrap();
        assert_eq!(r.payload, [1, 2, 3, 4]);
        lane.give_back.send(r.payload).unwrap();
        send(&tx, std::slice::from_mut(&mut lane), 0, meta(), &[5, 6]);
        assert_eq!(rx.try_recv().unwrap().payload, [5, 6]);
        assert_eq!(lane.allocated, 2);
    }

    #[test]
    fn the_writer_writes_every_record_and_gives_every_buffer_back() {
        let dir = std::env::temp_dir().join(format!("wam-record-{}", std::process::id()));
        let (tx, rx) = crossbeam_channel::bounded::<Record>(8);
        let lane = Lane::new("heads/a".into(), 4);
        let writers = vec![Some(StreamWriter::create(&dir, "heads/a").unwrap())];
        for i in 0..3u8 {
            tx.send(Record {
                stream: 0,
                meta: meta(),
                payload: vec![i; 4],
                t_recorded_ns: u64::from(i),
            })
            .unwrap();
        }
        drop(tx);
        let out = write_records(
            rx,
            writers,
            vec![lane.give_back.clone()],
            vec!["heads/a".into()],
        )
        .unwrap();
        assert_eq!(out["heads/a"].records, 3);
        assert_eq!(out["heads/a"].bytes, 12);
        assert_eq!(
            std::fs::read(dir.join("heads/a.bin")).unwrap(),
            [0, 0, 0, 0, 1, 1, 1, 1, 2, 2, 2, 2]
        );
        // The buffers came back to the lane's pool.
        assert_eq!(lane.free.len(), 3);
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
