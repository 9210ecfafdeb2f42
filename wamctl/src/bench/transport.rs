//! `wamctl bench transport`: one KV hop, publisher → a reader in another process, at 1, 8, 72
//! (the paper's cache) and 144 MB, over five transports measured side by side in one run:
//!
//! - `iceoryx2 zero-copy, WaitSet`: the runtime's hop. The publisher's payload is already in the
//!   loaned sample (the hub computes into it), so the hop is `send()` + event → the reader holds a
//!   `&[f32]` view of the sample and has checked its first and last value. The reader sleeps in
//!   its WaitSet between messages, so this hop includes the OS waking an idle core.
//! - `iceoryx2 zero-copy, busy-poll`: the same with a spinning reader (`wakeup = "spin"`).
//! - `iceoryx2 + copy`: the same hop, then the reader copies the payload into its own buffer
//!   (what a reader that does not trust shared memory to stay put would do).
//! - `Unix socket`: the payload written from the sender's buffer, read into the reader's buffer.
//! - `TCP + msgpack`: loopback TCP carrying one msgpack map per observation (length-prefixed), the
//!   way openpi-style policy servers move observations: pack, send, receive, unpack.
//!
//! Every hop is timed from just before the publisher hands the payload to the transport to the
//! moment the reader has checked the payload's first and last value (CLOCK_MONOTONIC, both
//! processes). The publisher waits for the reader's acknowledgement (one line on a pipe, outside
//! the timed span) before it sends again, so no hop queues behind another.
//!
//! The fan-out figure: what one frame's publish costs the hub at 72 MB (loan, its stores of the
//! whole cache into the sample, `send()`, notify) with 1 and with 4 docked readers, and its two
//! reader-dependent parts on their own: `send()` (one offset per reader queue) and the event
//! notification (one per reader).

use anyhow::{anyhow, bail, Context, Result};
use hdrhistogram::Histogram;
use shm_types::qos::{self, ChannelQos};
use shm_types::{Delivery, KvHeader};
use std::io::{BufRead, BufReader, Read, Write};
use std::net::{TcpListener, TcpStream};
use std::os::unix::net::{UnixListener, UnixStream};
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdout, Command, Stdio};
use std::time::Duration;
use wam_runtime::{monotonic_ns, serve_loop, Step, StopFlag, Wakeup};

const MB: usize = 1_000_000;
/// Sizes (docs/design.md §9): 1, 8, 72 (the paper cache, 72.2 MB) and 144 MB.
const SIZES_MB: [f64; 4] = [1.0, 8.0, 72.2, 144.0];

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Mode {
    ZeroCopyWaitset,
    ZeroCopySpin,
    ZeroCopyThenCopy,
    UnixSocket,
    TcpMsgpack,
}

impl Mode {
    fn label(self) -> &'static str {
        match self {
            Mode::ZeroCopyWaitset => "iceoryx2 zero-copy, WaitSet",
            Mode::ZeroCopySpin => "iceoryx2 zero-copy, busy-poll",
            Mode::ZeroCopyThenCopy => "iceoryx2 + copy into reader buffer",
            Mode::UnixSocket => "Unix domain socket",
            Mode::TcpMsgpack => "loopback TCP + msgpack",
        }
    }

    fn iceoryx(self) -> bool {
        matches!(
            self,
            Mode::ZeroCopyWaitset | Mode::ZeroCopySpin | Mode::ZeroCopyThenCopy
        )
    }
}

/// The arguments of the hidden `wamctl bench-reader` (the reader process).
#[derive(Debug, Clone, clap::Args)]
pub struct ReaderArgs {
    #[arg(long, value_enum)]
    pub mode: Mode,
    /// iceoryx2 service name, Unix socket path, or TCP address.
    #[arg(long)]
    pub endpoint: String,
    /// f32 values per message.
    #[arg(long)]
    pub len: usize,
    /// Readers of the iceoryx2 service (sizes its pool).
    #[arg(long, default_value_t = 1)]
    pub readers: usize,
    /// Core to pin the reader to.
    #[arg(long)]
    pub core: Option<usize>,
}

/// One observation on the socket baselines, as openpi-style servers pack it.
#[derive(serde::Serialize, serde::Deserialize)]
struct Observation<'a> {
    seq: u64,
    t_send_ns: u64,
    shape: [u32; 1],
    dtype: &'a str,
    #[serde(with = "serde_bytes")]
    data: &'a [u8],
}

#[derive(serde::Deserialize)]
struct ObservationOwned {
    seq: u64,
    t_send_ns: u64,
    #[allow(dead_code)]
    shape: [u32; 1],
    #[allow(dead_code)]
    dtype: String,
    #[serde(with = "serde_bytes")]
    data: Vec<u8>,
}

fn sentinel(seq: u64) -> f32 {
    (seq % 1_000_000) as f32 + 0.5
}

fn check(seq: u64, first: f32, last: f32) -> Result<()> {
    if first != sentinel(seq) || last != -sentinel(seq) {
        bail!("message {seq}: payload check failed ({first}, {last})");
    }
    Ok(())
}

fn f32_at(bytes: &[u8], i: usize) -> f32 {
    let mut b = [0u8; 4];
    b.copy_from_slice(&bytes[4 * i..4 * i + 4]);
    f32::from_le_bytes(b)
}

/// The reader: acknowledges every message on stdout with `ok <hop ns>`.
pub fn reader(args: ReaderArgs) -> Result<i32> {
    if let Some(c) = args.core {
        wam_runtime::process::pin_to_cores(&[c]).map_err(anyhow::Error::msg)?;
    }
    let stdout = std::io::stdout();
    let mut out = stdout.lock();
    let len = args.len;
    let mut own = vec![
        0.0f32;
        if args.mode == Mode::ZeroCopyThenCopy {
            len
        } else {
            0
        }
    ];
    match args.mode {
        Mode::ZeroCopyWaitset | Mode::ZeroCopySpin | Mode::ZeroCopyThenCopy => {
            let node = wam_runtime::process::create_node("bench-reader")?;
            let q = ChannelQos::new(Delivery::Latest, args.readers);
            let ch = qos::open_channel::<f32, KvHeader>(&node, &args.endpoint, &q)?;
            let sub = qos::subscriber(&ch, &args.endpoint, &q)?;
            let listener = qos::listener(&node, &args.endpoint)?;
            let wakeup = match args.mode {
                Mode::ZeroCopySpin => Wakeup::Spin,
                _ => Wakeup::Waitset,
            };
            writeln!(out, "ready")?;
            out.flush()?;
            let stop = StopFlag::install()?;
            serve_loop(&[&listener], wakeup, &stop, || -> Result<Step> {
                while let Some(s) = sub.receive().map_err(|e| anyhow!("receive: {e:?}"))? {
                    let h = s.user_header();
                    let p = s.payload();
                    if args.mode == Mode::ZeroCopyThenCopy {
                        own.copy_from_slice(p);
                        check(h.seq, own[0], own[len - 1])?;
                    } else {
                        check(h.seq, p[0], p[len - 1])?;
                    }
                    let hop = monotonic_ns().saturating_sub(h.t_kv_publish_ns);
                    writeln!(out, "ok {hop}")?;
                    out.flush()?;
                }
                Ok(Step::Wait(Duration::from_millis(100)))
            })
            .map_err(|e| anyhow!("{e}"))?;
        }
        Mode::UnixSocket => {
            let mut s = UnixStream::connect(&args.endpoint)
                .with_context(|| format!("cannot connect to {}", args.endpoint))?;
            writeln!(out, "ready")?;
            out.flush()?;
            let mut head = [0u8; 16];
            let mut bytes = vec![0u8; len * 4];
            while s.read_exact(&mut head).is_ok() {
                let seq = u64::from_le_bytes(head[..8].try_into()?);
                let t_send = u64::from_le_bytes(head[8..].try_into()?);
                s.read_exact(&mut bytes)?;
                check(seq, f32_at(&bytes, 0), f32_at(&bytes, len - 1))?;
                let hop = monotonic_ns().saturating_sub(t_send);
                writeln!(out, "ok {hop}")?;
                out.flush()?;
            }
        }
        Mode::TcpMsgpack => {
            let mut s = TcpStream::connect(&args.endpoint)
                .with_context(|| format!("cannot connect to {}", args.endpoint))?;
            s.set_nodelay(true)?;
            writeln!(out, "ready")?;
            out.flush()?;
            let mut n = [0u8; 4];
            let mut frame = Vec::new();
            while s.read_exact(&mut n).is_ok() {
                frame.resize(u32::from_le_bytes(n) as usize, 0);
                s.read_exact(&mut frame)?;
                let obs: ObservationOwned = rmp_serde::from_slice(&frame)?;
                check(obs.seq, f32_at(&obs.data, 0), f32_at(&obs.data, len - 1))?;
                let hop = monotonic_ns().saturating_sub(obs.t_send_ns);
                writeln!(out, "ok {hop}")?;
                out.flush()?;
            }
        }
    }
    drop(own);
    Ok(0)
}

/// Publisher on the first core, readers on the second (when there is one): the same placement for
/// every transport and size, so that no figure depends on where the scheduler put a process.
fn cores() -> (Option<usize>, Option<usize>) {
    let c = wam_runtime::process::available_cores();
    (c.first().copied(), c.get(1).copied())
}

fn reader_core() -> Option<usize> {
    cores().1
}

struct Peer {
    child: Child,
    lines: BufReader<ChildStdout>,
}

impl Peer {
    fn spawn(mode: Mode, endpoint: &str, len: usize, readers: usize) -> Result<Self> {
        let exe = std::env::current_exe()?;
        let mut child = Command::new(exe)
            .args(["bench-reader", "--mode"])
            .arg(
                clap::ValueEnum::to_possible_value(&mode)
                    .map_or_else(String::new, |v| v.get_name().to_string()),
            )
            .args(["--endpoint", endpoint, "--len", &len.to_string()])
            .args(["--readers", &readers.to_string()])
            .args(reader_core().map(|c| format!("--core={c}")))
            .stdout(Stdio::piped())
            .stdin(Stdio::null())
            .spawn()
            .context("cannot start the bench reader (wamctl bench-reader)")?;
        let stdout = child.stdout.take().context("reader stdout")?;
        Ok(Self {
            child,
            lines: BufReader::new(stdout),
        })
    }

    fn line(&mut self) -> Result<String> {
        let mut l = String::new();
        if self.lines.read_line(&mut l)? == 0 {
            bail!("the bench reader ended early (its error is above)");
        }
        Ok(l.trim().to_string())
    }

    fn wait_ready(&mut self) -> Result<()> {
        let l = self.line()?;
        if l != "ready" {
            bail!("the bench reader said {l:?} instead of ready");
        }
        Ok(())
    }

    fn hop_ns(&mut self) -> Result<u64> {
        let l = self.line()?;
        l.strip_prefix("ok ")
            .and_then(|v| v.parse().ok())
            .ok_or_else(|| anyhow!("the bench reader said {l:?}"))
    }
}

impl Drop for Peer {
    fn drop(&mut self) {
        let _ = nix::sys::signal::kill(
            nix::unistd::Pid::from_raw(self.child.id() as i32),
            nix::sys::signal::Signal::SIGTERM,
        );
        let _ = self.child.wait();
    }
}

/// Latencies of one (transport, size) cell, in ns, plus the publisher-side send cost.
struct Cell {
    hops: Vec<u64>,
    /// Publisher side: handing the payload to the transport (`send()`, `write_all`).
    send: Vec<u64>,
    /// Publisher side: waking the readers (iceoryx2 event); empty for the sockets.
    notify: Vec<u64>,
    /// Publisher side, iceoryx2: loan → written → sent → readers woken.
    publish: Vec<u64>,
}

/// Pause between messages (outside the timed span), so that a WaitSet reader is asleep when the
/// next one comes, as it is between frames in deployment.
const GAP: Duration = Duration::from_millis(2);

fn iterations(mode: Mode, bytes: usize) -> (usize, usize) {
    let big = bytes >= 50 * MB;
    match (mode.iceoryx(), big) {
        // Zero-copy hops cost microseconds whatever the size: many, to beat the VM's wake-up noise.
        (true, _) if mode != Mode::ZeroCopyThenCopy => (10, 400),
        (true, false) => (10, 200),
        (true, true) => (8, 60),
        (false, false) => (3, 40),
        (false, true) => (2, 15),
    }
}

/// One iceoryx2 hop set up for repeated use: the service, its publisher and notifier, and the
/// reader processes.
struct IceoryxHop {
    len: usize,
    warmup: usize,
    publisher: iceoryx2::port::publisher::Publisher<shm_types::qos::Ipc, [f32], KvHeader>,
    notifier: iceoryx2::port::notifier::Notifier<shm_types::qos::Ipc>,
    peers: Vec<Peer>,
    // Dropped last: the ports above belong to it.
    _node: iceoryx2::node::Node<shm_types::qos::Ipc>,
}

/// What one message writes into its sample before the send.
#[derive(Clone, Copy)]
enum Fill<'a> {
    /// Only the two values the reader checks: a payload's contents do not matter to the
    /// transport, and writing 144 MB just before the send would charge its cache write-back to
    /// the hop (in the hub that cost belongs to the compute that fills it).
    Ends,
    /// The whole payload as `dtype` values, `layer` stored again and again (the hub writes one
    /// layer's K and V at a time).
    Layers {
        dtype: shm_types::KvDtype,
        layer: &'a [f32],
    },
}

/// One message's timings, ns.
struct Once {
    hop: u64,
    send: u64,
    notify: u64,
    publish: u64,
}

impl IceoryxHop {
    /// `readers` reader processes on a service whose pool is sized for `pool_readers`.
    fn new(mode: Mode, len: usize, readers: usize, pool_readers: usize, tag: &str) -> Result<Self> {
        let name = format!("wam-bench-{}-{tag}/kv", std::process::id());
        let node = wam_runtime::process::create_node("bench-publisher")?;
        let q = ChannelQos::new(Delivery::Latest, pool_readers.max(readers));
        let ch = qos::open_channel::<f32, KvHeader>(&node, &name, &q)?;
        let stop = StopFlag::manual();
        let publisher = qos::publisher(&ch, &name, len, &q, stop.shared())?;
        let notifier = qos::notifier(&node, &name)?;
        let mut peers = (0..readers)
            .map(|_| Peer::spawn(mode, &name, len, pool_readers.max(readers)))
            .collect::<Result<Vec<_>>>()?;
        for p in &mut peers {
            p.wait_ready()?;
        }
        // Let the subscribers connect before the first sample (no history).
        std::thread::sleep(Duration::from_millis(100));
        Ok(Self {
            len,
            // Every pool sample's first use page-faults its pages in: warm up through the pool.
            warmup: q.pool_samples() + 2,
            publisher,
            notifier,
            peers,
            _node: node,
        })
    }

    /// One message, its payload written as `fill` says.
    fn once(&mut self, k: u64, fill: Fill<'_>) -> Result<Once> {
        let len = self.len;
        // Readers sleep between frames in deployment (10 Hz): let them fall asleep here too.
        std::thread::sleep(GAP);
        let t_loan = monotonic_ns();
        let sample = self
            .publisher
            .loan_slice_uninit(len)
            .map_err(|e| anyhow!("loan: {e:?}"))?;
        let mut sample = sample;
        let p = sample.payload_mut();
        p[0].write(0.0);
        p[len - 1].write(0.0);
        // SAFETY: the data segment is a shared-memory mapping that the OS zero-fills, and earlier
        // samples only ever stored f32 storage words in it, so every element already holds
        // initialized bytes, and any bit pattern is a valid f32.
        let mut sample = unsafe { sample.assume_init() };
        if let Fill::Layers { dtype, layer } = fill {
            // The fan-out figure: the hub's whole publish, its stores into the sample included,
            // made as the hub makes them on the machine's cores: one layer's K and V at a time
            // from a cache-warm f32 buffer, rounded by `store_bf16_par` for bf16 (as
            // `models::wan` does), copied in parallel for f32 (the products' stores).
            let values = len * 4 / dtype.size();
            let mut kv = shm_types::KvValuesMut::from_words(sample.payload_mut(), dtype, values)
                .ok_or_else(|| anyhow!("a sample of {len} words is not {values} {dtype} values"))?;
            let par = kernels::par(wam_runtime::process::available_cores().len());
            for at in (0..values).step_by(layer.len()) {
                let n = layer.len().min(values - at);
                match &mut kv {
                    shm_types::KvValuesMut::F32(v) => {
                        use rayon::prelude::*;
                        let piece = (1 << 15).min(n);
                        v[at..at + n]
                            .par_chunks_mut(piece)
                            .zip(layer[..n].par_chunks(piece))
                            .for_each(|(d, s)| d.copy_from_slice(s));
                    }
                    shm_types::KvValuesMut::Bf16(v) => {
                        kernels::bf16::store_bf16_par(&layer[..n], &mut v[at..at + n], par)
                    }
                }
            }
        }
        let p = sample.payload_mut();
        p[0] = sentinel(k);
        p[len - 1] = -sentinel(k);
        sample.user_header_mut().seq = k;
        let t0 = monotonic_ns();
        sample.user_header_mut().t_kv_publish_ns = t0;
        sample.send().map_err(|e| anyhow!("send: {e:?}"))?;
        let t_sent = monotonic_ns();
        self.notifier
            .notify()
            .map_err(|e| anyhow!("notify: {e:?}"))?;
        let t_notified = monotonic_ns();
        let mut worst = 0;
        for p in &mut self.peers {
            worst = worst.max(p.hop_ns()?);
        }
        Ok(Once {
            hop: worst,
            send: t_sent - t0,
            notify: t_notified - t_sent,
            publish: t_notified - t_loan,
        })
    }
}

impl Cell {
    fn push(&mut self, o: Once) {
        self.hops.push(o.hop);
        self.send.push(o.send);
        self.notify.push(o.notify);
        self.publish.push(o.publish);
    }

    fn new() -> Self {
        Self {
            hops: Vec::new(),
            send: Vec::new(),
            notify: Vec::new(),
            publish: Vec::new(),
        }
    }
}

/// The zero-copy hop of `mode` at every size of [`SIZES_MB`], one message per size in turn.
fn run_interleaved(mode: Mode) -> Result<Vec<Cell>> {
    let (warmup, iters) = iterations(mode, MB);
    let mut hops = SIZES_MB
        .iter()
        .map(|&size| {
            let len = (size * MB as f64 / 4.0) as usize;
            IceoryxHop::new(mode, len, 1, 1, &format!("i{len}"))
        })
        .collect::<Result<Vec<_>>>()?;
    let warmup = hops.iter().map(|h| h.warmup).max().unwrap_or(0).max(warmup);
    let mut cells: Vec<Cell> = hops.iter().map(|_| Cell::new()).collect();
    for k in 0..(warmup + iters) as u64 {
        for (hop, cell) in hops.iter_mut().zip(cells.iter_mut()) {
            let o = hop.once(k, Fill::Ends)?;
            if k as usize >= warmup {
                cell.push(o);
            }
        }
    }
    Ok(cells)
}

/// Publishes `iters` messages of `len` f32 to one reader process over iceoryx2.
fn run_iceoryx(mode: Mode, len: usize, warmup: usize, iters: usize, tag: &str) -> Result<Cell> {
    let mut hop = IceoryxHop::new(mode, len, 1, 1, tag)?;
    let warmup = warmup.max(hop.warmup);
    let mut cell = Cell::new();
    for k in 0..(warmup + iters) as u64 {
        let o = hop.once(k, Fill::Ends)?;
        if k as usize >= warmup {
            cell.push(o);
        }
    }
    Ok(cell)
}

fn run_socket(mode: Mode, len: usize, warmup: usize, iters: usize) -> Result<Cell> {
    let mut payload = vec![0.25f32; len];
    let mut cell = Cell::new();
    let bytes_of = |p: &[f32]| -> Vec<u8> { p.iter().flat_map(|v| v.to_le_bytes()).collect() };
    match mode {
        Mode::UnixSocket => {
            let path = std::env::temp_dir().join(format!("wam-bench-{}.sock", std::process::id()));
            let _ = std::fs::remove_file(&path);
            let listener = UnixListener::bind(&path)?;
            let mut peer = Peer::spawn(mode, &path.display().to_string(), len, 1)?;
            let (mut s, _) = listener.accept()?;
            peer.wait_ready()?;
            let mut bytes = bytes_of(&payload);
            for k in 0..(warmup + iters) as u64 {
                std::thread::sleep(GAP);
                bytes[..4].copy_from_slice(&sentinel(k).to_le_bytes());
                let n = bytes.len();
                bytes[n - 4..].copy_from_slice(&(-sentinel(k)).to_le_bytes());
                let t0 = monotonic_ns();
                let mut head = [0u8; 16];
                head[..8].copy_from_slice(&k.to_le_bytes());
                head[8..].copy_from_slice(&t0.to_le_bytes());
                s.write_all(&head)?;
                s.write_all(&bytes)?;
                let t_sent = monotonic_ns();
                let hop = peer.hop_ns()?;
                if k as usize >= warmup {
                    cell.hops.push(hop);
                    cell.send.push(t_sent - t0);
                }
            }
            drop(s);
            let _ = std::fs::remove_file(&path);
        }
        Mode::TcpMsgpack => {
            let listener = TcpListener::bind("127.0.0.1:0")?;
            let addr = listener.local_addr()?.to_string();
            let mut peer = Peer::spawn(mode, &addr, len, 1)?;
            let (mut s, _) = listener.accept()?;
            s.set_nodelay(true)?;
            peer.wait_ready()?;
            for k in 0..(warmup + iters) as u64 {
                std::thread::sleep(GAP);
                payload[0] = sentinel(k);
                payload[len - 1] = -sentinel(k);
                // The observation starts as the sender's f32 array, as in a Python client.
                let raw = bytes_of(&payload);
                let t0 = monotonic_ns();
                let obs = Observation {
                    seq: k,
                    t_send_ns: t0,
                    shape: [len as u32],
                    dtype: "<f4",
                    data: &raw,
                };
                let packed = rmp_serde::to_vec_named(&obs)?;
                s.write_all(&(packed.len() as u32).to_le_bytes())?;
                s.write_all(&packed)?;
                let t_sent = monotonic_ns();
                let hop = peer.hop_ns()?;
                if k as usize >= warmup {
                    cell.hops.push(hop);
                    cell.send.push(t_sent - t0);
                }
            }
        }
        _ => unreachable!("iceoryx2 modes run in run_iceoryx"),
    }
    Ok(cell)
}

fn quantile(v: &[u64], q: f64) -> f64 {
    let mut s = v.to_vec();
    s.sort_unstable();
    s[((s.len() - 1) as f64 * q).round() as usize] as f64
}

#[derive(Debug, serde::Serialize)]
struct Row {
    transport: String,
    mode: Mode,
    size_mb: f64,
    iters: usize,
    median_us: f64,
    p99_us: f64,
    send_median_us: f64,
    /// This transport's median over the zero-copy WaitSet hop's median at the same size.
    vs_zero_copy: f64,
}

fn histogram(v: &[u64]) -> Histogram<u64> {
    let mut h = wam_runtime::hops::new_histogram();
    for &x in v {
        let _ = h.record(x.max(1));
    }
    h
}

pub fn run(out: &Path) -> Result<()> {
    println!("bench transport: one KV hop to a reader process (publish -> payload checked in place), median of many");
    if let (Some(p), Some(r)) = cores() {
        wam_runtime::process::pin_to_cores(&[p]).map_err(anyhow::Error::msg)?;
        println!("publisher on core {p}, readers on core {r}");
    }
    let modes = [
        Mode::ZeroCopyWaitset,
        Mode::ZeroCopySpin,
        Mode::ZeroCopyThenCopy,
        Mode::UnixSocket,
        Mode::TcpMsgpack,
    ];
    let mut rows: Vec<Row> = Vec::new();
    let mut plots: Vec<(String, Histogram<u64>)> = Vec::new();
    // The WaitSet hop costs tens of microseconds at every size, and this VM's wake-up latency
    // drifts between runs by as much: its four sizes are measured interleaved, one message each
    // in turn, so that every size sees the same machine and their ratio means something. (Not the
    // busy-poll readers: four spinning on one core would share it.)
    let mut zero_copy: Vec<(Mode, f64, Cell)> = Vec::new();
    for (size, cell) in SIZES_MB.iter().zip(run_interleaved(Mode::ZeroCopyWaitset)?) {
        zero_copy.push((Mode::ZeroCopyWaitset, *size, cell));
    }
    for &size in &SIZES_MB {
        let len = (size * MB as f64 / 4.0) as usize;
        let mut zero_copy_median = 0.0;
        for &mode in &modes {
            let (warmup, iters) = iterations(mode, len * 4);
            let cell = match zero_copy
                .iter()
                .position(|(m, sz, _)| *m == mode && *sz == size)
            {
                Some(i) => zero_copy.swap_remove(i).2,
                None if mode.iceoryx() => run_iceoryx(mode, len, warmup, iters, &format!("{len}"))?,
                None => run_socket(mode, len, warmup, iters)?,
            };
            let iters = cell.hops.len();
            let median = quantile(&cell.hops, 0.5) / 1e3;
            if mode == Mode::ZeroCopyWaitset {
                zero_copy_median = median;
            }
            let row = Row {
                transport: mode.label().into(),
                mode,
                size_mb: size,
                iters,
                median_us: median,
                p99_us: quantile(&cell.hops, 0.99) / 1e3,
                send_median_us: quantile(&cell.send, 0.5) / 1e3,
                vs_zero_copy: median / zero_copy_median,
            };
            println!(
                "  {:>6.1} MB  {:<36} median {:>10.1} us  p99 {:>10.1} us  ({:.1}x zero-copy)",
                size, row.transport, row.median_us, row.p99_us, row.vs_zero_copy
            );
            plots.push((
                format!("{}-{size}MB", mode_tag(mode)),
                histogram(&cell.hops),
            ));
            rows.push(row);
        }
    }
    let fanout = fan_out()?;

    println!();
    println!(
        "{:<36} {:>8} {:>6} {:>12} {:>12} {:>14} {:>12}",
        "transport", "MB", "iters", "median us", "p99 us", "send med us", "x zero-copy"
    );
    for r in &rows {
        println!(
            "{:<36} {:>8.1} {:>6} {:>12.1} {:>12.1} {:>14.1} {:>12.1}",
            r.transport,
            r.size_mb,
            r.iters,
            r.median_us,
            r.p99_us,
            r.send_median_us,
            r.vs_zero_copy
        );
    }
    let zc = |size: f64| {
        rows.iter()
            .find(|r| r.mode == Mode::ZeroCopyWaitset && r.size_mb == size)
            .map_or(f64::NAN, |r| r.median_us)
    };
    let flat = zc(144.0) / zc(1.0);
    let at72 = |m: Mode| {
        rows.iter()
            .find(|r| r.mode == m && r.size_mb == 72.2)
            .map_or(f64::NAN, |r| r.vs_zero_copy)
    };
    println!(
        "zero-copy hop 144 MB / 1 MB: {flat:.2}x (target <= 1.5x); at 72 MB the Unix socket is {:.0}x and TCP + msgpack {:.0}x the zero-copy hop (target >= 100x)",
        at72(Mode::UnixSocket),
        at72(Mode::TcpMsgpack)
    );
    println!(
        "fan-out of the paper cache (bf16), the hub's publish (loan, store every layer, send, notify): {}",
        fanout.summary()
    );
    let svg_path = out.with_extension("svg");
    std::fs::create_dir_all(out.parent().unwrap_or(Path::new(".")))?;
    std::fs::write(
        &svg_path,
        wam_runtime::report::percentile_svg(&plots, "KV hop latency by percentile"),
    )?;
    println!("plot: {}", svg_path.display());
    super::write_json(
        &PathBuf::from(out),
        serde_json::json!({
            "suite": "transport", "rows": rows, "zero_copy_144mb_over_1mb": flat,
            "unix_socket_vs_zero_copy_72mb": at72(Mode::UnixSocket),
            "tcp_msgpack_vs_zero_copy_72mb": at72(Mode::TcpMsgpack),
            "fan_out": fanout,
        }),
    )
}

fn mode_tag(m: Mode) -> &'static str {
    match m {
        Mode::ZeroCopyWaitset => "zero-copy-waitset",
        Mode::ZeroCopySpin => "zero-copy-spin",
        Mode::ZeroCopyThenCopy => "iceoryx2+copy",
        Mode::UnixSocket => "unix-socket",
        Mode::TcpMsgpack => "tcp-msgpack",
    }
}

/// The hub's publish cost at the paper's cache size with 1 and with 4 docked readers.
#[derive(Debug, serde::Serialize)]
pub struct FanOut {
    /// Readers of the second set-up (4; 1 for the A/A control).
    pub readers: usize,
    pub size_mb: f64,
    pub iters: usize,
    /// Median publish with 1 and with 4 readers: loan, write the whole cache into the sample (the
    /// hub's stores), `send()`, notify; what one frame's publish costs the hub.
    pub one_us: f64,
    pub four_us: f64,
    /// Median over the message pairs of (publish with 4) / (publish with 1) − 1, in percent.
    pub change_pct: f64,
    /// The same from the two medians (moved by drift between the messages of a pair's run).
    pub change_of_medians_pct: f64,
    /// Its parts that depend on the readers: `send()` and the event notification.
    pub send_one_us: f64,
    pub send_four_us: f64,
    pub notify_one_us: f64,
    pub notify_four_us: f64,
    pub hop_one_us: f64,
    pub hop_four_worst_us: f64,
}

impl FanOut {
    /// One line: both medians, the change (paired and between the medians), and the parts.
    pub fn summary(&self) -> String {
        format!(
            "median {:.0} us with 1 docked head, {:.0} us with {}: {:+.1} % over the message pairs ({:+.1} % between the medians; target within 5 %); of it send {:.2} / {:.2} us, notify {:.1} / {:.1} us",
            self.one_us,
            self.four_us,
            self.readers,
            self.change_pct,
            self.change_of_medians_pct,
            self.send_one_us,
            self.send_four_us,
            self.notify_one_us,
            self.notify_four_us
        )
    }
}

/// The hub's publish at the paper shape (30 layers x 98 tokens x 3072 channels, K and V) in
/// both cache dtypes, messages alternating: loan, store every layer's K and V from a cache-warm
/// one-layer f32 buffer (copied for f32, rounded for bf16), send, notify; one reader each.
#[derive(Debug, serde::Serialize)]
pub struct PublishByDtype {
    pub values: usize,
    pub iters: usize,
    pub f32_mb: f64,
    pub bf16_mb: f64,
    pub f32_us: f64,
    pub bf16_us: f64,
    /// Median over the message pairs of bf16's publish over f32's (target at most 0.55).
    pub bf16_over_f32: f64,
}

impl PublishByDtype {
    pub fn summary(&self) -> String {
        format!(
            "hub publish at the paper shape (loan, store every layer, send, notify): f32 {:.1} MB median {:.0} us, bf16 {:.1} MB median {:.0} us: bf16 takes {:.2}x the f32 time over the message pairs (target <= 0.55x)",
            self.f32_mb, self.f32_us, self.bf16_mb, self.bf16_us, self.bf16_over_f32
        )
    }
}

/// Values of the paper cache's K and V (30 layers x 2 x 98 tokens x 3072 channels), and one
/// layer's K and V as the hub holds them in f32 before storing them.
fn paper_cache_and_layer() -> (usize, Vec<f32>) {
    let (layers, tokens, dim) = (30, 98, 3072);
    let layer = (0..2 * tokens * dim)
        .map(|i| ((i % 977) as f32 * 0.013).sin())
        .collect();
    (layers * 2 * tokens * dim, layer)
}

pub fn publish_by_dtype() -> Result<PublishByDtype> {
    use shm_types::KvDtype;
    let (values, layer) = paper_cache_and_layer();
    let iters = 60;
    let dtypes = KvDtype::ALL;
    let mut set_ups = Vec::new();
    for dtype in dtypes {
        let tag = format!("pub-{dtype}");
        set_ups.push(IceoryxHop::new(
            Mode::ZeroCopyWaitset,
            dtype.words(values),
            1,
            4,
            &tag,
        )?);
    }
    let warmup = set_ups.iter().map(|h| h.warmup).max().unwrap_or(0);
    let mut cells = [Cell::new(), Cell::new()];
    for k in 0..(warmup + iters) as u64 {
        // Each dtype goes first in every other pair.
        let order = if k % 2 == 0 { [0, 1] } else { [1, 0] };
        for i in order {
            let fill = Fill::Layers {
                dtype: dtypes[i],
                layer: &layer,
            };
            let o = set_ups[i].once(k, fill)?;
            if k as usize >= warmup {
                cells[i].push(o);
            }
        }
    }
    let med = |v: &[u64]| quantile(v, 0.5) / 1e3;
    let mut pairs: Vec<f64> = cells[1]
        .publish
        .iter()
        .zip(&cells[0].publish)
        .map(|(&b, &a)| b as f64 / a.max(1) as f64)
        .collect();
    pairs.sort_by(f64::total_cmp);
    Ok(PublishByDtype {
        values,
        iters,
        f32_mb: (values * 4) as f64 / MB as f64,
        bf16_mb: (values * 2) as f64 / MB as f64,
        f32_us: med(&cells[0].publish),
        bf16_us: med(&cells[1].publish),
        bf16_over_f32: pairs[pairs.len() / 2],
    })
}

pub fn fan_out() -> Result<FanOut> {
    fan_out_between(4)
}

/// The same measurement with 1 reader on both sides: an A/A control, whose change is the noise
/// floor of [`fan_out`]'s (two services' pools lie in different physical memory, which moves a
/// 72 MB copy by a few percent either way).
pub fn fan_out_control() -> Result<FanOut> {
    fan_out_between(1)
}

/// Publish with 1 reader against publish with `readers` (on pools of the same size), messages
/// alternating, both written from one source buffer.
fn fan_out_between(readers: usize) -> Result<FanOut> {
    // The paper cache in the pipeline's default dtype (bf16: 36.1 MB), stored layer by layer as
    // the hub stores it.
    let dtype = shm_types::KvDtype::default();
    let (values, layer) = paper_cache_and_layer();
    let len = dtype.words(values);
    let iters = 100;
    // Both set-ups at once, messages alternating between them: drift in the machine's state
    // (memory bandwidth, the other tenants of the VM) lands on both alike.
    // The same pool for both (sized for 4 readers), so that only the number of readers differs.
    let mut one_hop = IceoryxHop::new(Mode::ZeroCopyWaitset, len, 1, 4, "fan1")?;
    let mut other_hop = IceoryxHop::new(Mode::ZeroCopyWaitset, len, readers, 4, "fan4")?;
    let full = Fill::Layers {
        dtype,
        layer: &layer,
    };
    let warmup = one_hop.warmup.max(other_hop.warmup);
    let (mut one, mut four) = (Cell::new(), Cell::new());
    for k in 0..(warmup + iters) as u64 {
        let (a, b) = if k % 2 == 0 {
            let a = one_hop.once(k, full)?;
            (a, other_hop.once(k, full)?)
        } else {
            let b = other_hop.once(k, full)?;
            (one_hop.once(k, full)?, b)
        };
        if k as usize >= warmup {
            one.push(a);
            four.push(b);
        }
    }
    let med = |v: &[u64]| quantile(v, 0.5) / 1e3;
    let (a, b) = (med(&one.publish), med(&four.publish));
    // Message k of each set-up ran back to back: their ratio sees one machine state, so the
    // median of the pairs' ratios is not moved by drift over the run (the VM's memory
    // bandwidth swings by 2x within minutes), where the ratio of the two medians is.
    let mut pairs: Vec<f64> = one
        .publish
        .iter()
        .zip(&four.publish)
        .map(|(&x, &y)| y as f64 / x.max(1) as f64)
        .collect();
    pairs.sort_by(f64::total_cmp);
    let paired = pairs[pairs.len() / 2];
    Ok(FanOut {
        readers,
        size_mb: (values * dtype.size()) as f64 / MB as f64,
        iters,
        one_us: a,
        four_us: b,
        change_pct: 100.0 * (paired - 1.0),
        change_of_medians_pct: 100.0 * (b - a) / a,
        send_one_us: med(&one.send),
        send_four_us: med(&four.send),
        notify_one_us: med(&one.notify),
        notify_four_us: med(&four.notify),
        hop_one_us: med(&one.hops),
        hop_four_worst_us: med(&four.hops),
    })
}
