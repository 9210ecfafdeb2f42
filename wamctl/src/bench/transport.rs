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
//! The reader process is [`super::reader`]'s; the suite also prints the hub's publish fan-out
//! ([`super::publish::fan_out`]).

use super::harness::write_json;
use super::publish::{fan_out, quantile, Cell, Fill, IceoryxHop, GAP, MB};
use super::reader::{cores, sentinel, Mode, Observation, ReaderProcess};
use anyhow::Result;
use hdrhistogram::Histogram;
use std::io::Write;
use std::net::TcpListener;
use std::os::unix::net::UnixListener;
use std::path::{Path, PathBuf};
use wam_runtime::monotonic_ns;

/// Sizes (docs/design.md §9): 1, 8, 72 (the paper cache, 72.2 MB) and 144 MB.
const SIZES_MB: [f64; 4] = [1.0, 8.0, 72.2, 144.0];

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
            let mut reader = ReaderProcess::spawn(mode, &path.display().to_string(), len, 1)?;
            let (mut s, _) = listener.accept()?;
            reader.wait_ready()?;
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
                let hop = reader.hop_ns()?;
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
            let mut reader = ReaderProcess::spawn(mode, &addr, len, 1)?;
            let (mut s, _) = listener.accept()?;
            s.set_nodelay(true)?;
            reader.wait_ready()?;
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
                let hop = reader.hop_ns()?;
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
    write_json(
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
