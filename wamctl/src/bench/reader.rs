//! The reader process of `wamctl bench transport` and of the publish measurements
//! ([`super::publish`]): the hidden `wamctl bench-reader` ([`ReaderArgs`], [`run`]), the
//! transports it reads over ([`Mode`]), the socket baselines' wire format, and
//! [`ReaderProcess`], the publisher's handle on one reader process it started.
//!
//! The reader pins itself to `--core` when given, says `ready` on stdout once it is connected, then checks
//! every message's first and last value against the sender's sentinels and answers `ok <hop ns>`
//! (now minus the send time the message carries, CLOCK_MONOTONIC).

use anyhow::{anyhow, bail, Context, Result};
use shm_types::qos::{self, ChannelQos};
use shm_types::{Delivery, KvHeader};
use std::io::{BufRead, BufReader, Read, Write};
use std::net::TcpStream;
use std::os::unix::net::UnixStream;
use std::process::{Child, ChildStdout, Command, Stdio};
use std::time::Duration;
use wam_runtime::{monotonic_ns, serve_loop, Step, StopFlag, Wakeup};

/// A transport the reader reads over (its `--mode`); `wamctl bench transport` measures each.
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
    pub(super) fn label(self) -> &'static str {
        match self {
            Mode::ZeroCopyWaitset => "iceoryx2 zero-copy, WaitSet",
            Mode::ZeroCopySpin => "iceoryx2 zero-copy, busy-poll",
            Mode::ZeroCopyThenCopy => "iceoryx2 + copy into reader buffer",
            Mode::UnixSocket => "Unix domain socket",
            Mode::TcpMsgpack => "loopback TCP + msgpack",
        }
    }

    pub(super) fn iceoryx(self) -> bool {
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
pub(super) struct Observation<'a> {
    pub(super) seq: u64,
    pub(super) t_send_ns: u64,
    pub(super) shape: [u32; 1],
    pub(super) dtype: &'a str,
    #[serde(with = "serde_bytes")]
    pub(super) data: &'a [u8],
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

pub(super) fn sentinel(seq: u64) -> f32 {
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
pub fn run(args: ReaderArgs) -> Result<i32> {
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
pub(super) fn cores() -> (Option<usize>, Option<usize>) {
    let c = wam_runtime::process::available_cores();
    (c.first().copied(), c.get(1).copied())
}

fn reader_core() -> Option<usize> {
    cores().1
}

/// A reader process this process started (`wamctl bench-reader`): its stdout, line by line;
/// dropping it ends the process.
pub(super) struct ReaderProcess {
    child: Child,
    lines: BufReader<ChildStdout>,
}

impl ReaderProcess {
    pub(super) fn spawn(mode: Mode, endpoint: &str, len: usize, readers: usize) -> Result<Self> {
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

    pub(super) fn wait_ready(&mut self) -> Result<()> {
        let l = self.line()?;
        if l != "ready" {
            bail!("the bench reader said {l:?} instead of ready");
        }
        Ok(())
    }

    pub(super) fn hop_ns(&mut self) -> Result<u64> {
        let l = self.line()?;
        l.strip_prefix("ok ")
            .and_then(|v| v.parse().ok())
            .ok_or_else(|| anyhow!("the bench reader said {l:?}"))
    }
}

impl Drop for ReaderProcess {
    fn drop(&mut self) {
        let _ = nix::sys::signal::kill(
            nix::unistd::Pid::from_raw(self.child.id() as i32),
            nix::sys::signal::Signal::SIGTERM,
        );
        let _ = self.child.wait();
    }
}
