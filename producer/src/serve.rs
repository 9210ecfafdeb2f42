//! `producer serve`: its arguments, its errors, and the process from start to report: open the
//! frames and the heads' outputs, publish on the schedule ([`crate::publish`]) and receive
//! every head's output ([`crate::sink`]) until the last frame is answered or the drain times
//! out, then count what is missing and write the counters.

use crate::images::ImageSourceError;
use crate::plan::Plan;
use crate::publish::{FrameContent, FramePort, FrameRole, Publishing};
use crate::replay::{load_replay, Replay, ReplayError};
use crate::sink::{open_links, HeadLink, Heatmaps, Outputs};
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::NotifierNotifyError;
use iceoryx2::port::{LoanError, ReceiveError, SendError};
use shm_types::qos::{self, ChannelError, Ipc};
use std::path::PathBuf;
use wam_runtime::wait::LoopError;
use wam_runtime::worker::StartError;
use wam_runtime::{monotonic_ns, process, serve_loop, ServeArgs, Step, Telemetry};

/// `producer serve`'s arguments.
#[derive(Debug, Clone, clap::Args)]
pub struct ServeOptions {
    /// Frames to publish (default: [pipeline] frames or duration_s).
    #[arg(long)]
    pub frames: Option<u64>,
    /// Publish the frames of this recording (`wamctl run --record`) instead of our own.
    #[arg(long)]
    pub replay: Option<PathBuf>,
    /// With --replay: times the pipeline's rate.
    #[arg(long, default_value_t = 1.0)]
    pub speed: f64,
    /// With --replay: one frame right after the other (lossless delivery paces them).
    #[arg(long)]
    pub as_fast_as_possible: bool,
    #[command(flatten)]
    pub args: ServeArgs,
}

impl ServeOptions {
    /// `--replay` with its pace (`--speed`, or `--as-fast-as-possible`).
    pub fn replay(&self) -> Option<Replay> {
        self.replay.clone().map(|dir| Replay {
            dir,
            rate_scale: (!self.as_fast_as_possible).then_some(self.speed),
        })
    }
}

/// The producer failed to start or to serve.
#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    /// Loading the pipeline, the signal handlers, pinning or the node failed.
    #[error(transparent)]
    Start(#[from] StartError),
    /// The recording of `--replay` could not be read.
    #[error(transparent)]
    Replay(#[from] ReplayError),
    /// `[producer] image_dir` could not be read or composed.
    #[error(transparent)]
    Images(#[from] ImageSourceError),
    /// `[producer] image_dir` is set, but without the hub's VAE frames carry latents.
    #[error("[producer] image_dir = {:?} needs a [hub.vae] table: without it frames carry latents", .dir.display())]
    ImageDirNeedsVae { dir: PathBuf },
    /// The `[producer] heatmaps` directory could not be created.
    #[error("cannot create the heatmap directory {}", .path.display())]
    HeatmapDir {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// The `[producer] outputs` file could not be created.
    #[error("cannot create the outputs file {}", .path.display())]
    OutputsFile {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// Writing to the outputs file failed.
    #[error("cannot write the outputs file")]
    WriteOutputs(#[source] std::io::Error),
    /// A channel or event service could not be opened.
    #[error(transparent)]
    Channel(#[from] ChannelError),
    /// The latency logs or the ready marker could not be written to the run directory.
    #[error(transparent)]
    RunDir(#[from] std::io::Error),
    /// The serve loop's WaitSet could not be set up or waited on.
    #[error("cannot set up the WaitSet: {0}")]
    WaitSet(String),
    /// No frame sample could be loaned from the publisher's pool.
    #[error("cannot loan a frame sample")]
    Loan(#[source] LoanError),
    /// A camera frame does not have the frame's size.
    #[error("camera frame {k}: {found} bytes, the frame is {expected}")]
    CameraFrame {
        k: u64,
        found: usize,
        expected: usize,
    },
    /// The synthetic scene did not write the whole frame.
    #[error("the synthetic scene wrote {written} of {expected} bytes")]
    Scene { written: usize, expected: usize },
    /// Sending a frame failed.
    #[error("publishing frame {seq} failed")]
    Publish {
        seq: u64,
        #[source]
        source: SendError,
    },
    /// The hub's wake-up could not be sent.
    #[error("cannot wake the hub")]
    Notify(#[source] NotifierNotifyError),
    /// Reading an external producer's frames failed.
    #[error("watching the external frames failed")]
    Watch(#[source] ReceiveError),
    /// Reading a head's outputs failed.
    #[error("receiving from head {head} failed")]
    ReceiveOutput {
        head: String,
        #[source]
        source: ReceiveError,
    },
}

impl From<LoopError<ServeError>> for ServeError {
    fn from(e: LoopError<ServeError>) -> Self {
        match e {
            LoopError::Step(e) => e,
            LoopError::WaitSet(w) => Self::WaitSet(w),
        }
    }
}

/// Publishes frames on `<ns>/frames` (or counts an external producer's) and collects every
/// head's output, then writes the counters and returns.
pub fn serve(opts: &ServeOptions) -> Result<(), ServeError> {
    let worker = opts
        .args
        .start("producer", |cfg| cfg.producer.cores.clone())?;
    let replay = opts.replay();
    let replayed = replay.as_ref().map(load_replay).transpose()?;
    let plan = Plan::new(
        &worker.cfg,
        opts.frames,
        replay.as_ref(),
        replayed.as_deref(),
    );
    let content = FrameContent::open(&worker.cfg, &plan, replayed)?;
    let heatmaps = Heatmaps::open(&worker.cfg, &worker.run_dir)?;
    let (port, frame_listener) = FramePort::open(&worker, &plan)?;
    let mut tm = Telemetry::new(Some(&worker.run_dir), "producer")?;
    let (links, listeners) = open_links(&worker, &mut tm.hops)?;
    let outputs = Outputs::open(&worker.cfg, &worker.run_dir, heatmaps)?;

    let (cfg, names) = (&worker.cfg, &worker.names);
    process::mark_ready(&worker.run_dir, "producer")?;
    let publishing = Publishing::start(&plan);
    tracing::info!(
        frames = plan.measured_frames(),
        warmup = plan.warmup,
        rate_hz = cfg.pipeline.rate_hz,
        heads = links.len(),
        namespace = names.namespace(),
        "producing"
    );
    // With an external producer, the sink's readiness is the pipeline's: every output reader is
    // subscribed once this service exists, and a client waits for it before its first frame.
    let external = port.is_external();
    let _external_ready = if external {
        Some(qos::notifier(&worker.node, &names.external_ready())?)
    } else {
        None
    };
    if external {
        tracing::info!(
            namespace = names.namespace(),
            "waiting for an external producer (e.g. the Python client) to publish {} frames",
            plan.total
        );
    }
    let mut listener_refs: Vec<&Listener<Ipc>> = listeners.iter().collect();
    listener_refs.extend(frame_listener.as_ref());
    let mut producer = Producer {
        plan,
        port,
        content,
        publishing,
        links,
        outputs,
        tm,
    };
    let result = serve_loop(&listener_refs, cfg.pipeline.wakeup, &worker.stop, || {
        producer.step()
    });
    producer.finish(result)
}

/// The serve loop's state.
struct Producer {
    plan: Plan,
    port: FramePort,
    content: FrameContent,
    publishing: Publishing,
    links: Vec<HeadLink>,
    outputs: Outputs,
    tm: Telemetry,
}

impl Producer {
    /// One pass after a wake-up: the frames (counted, or published when due), then every head's
    /// outputs.
    fn step(&mut self) -> Result<Step, ServeError> {
        let now = monotonic_ns();
        let plan = &self.plan;
        match &self.port.role {
            FrameRole::External(sub) => self.publishing.watch(sub, plan, &mut self.tm.stats)?,
            FrameRole::Own {
                publisher,
                notifier,
            } => self.publishing.publish_due(
                now,
                publisher,
                notifier,
                &mut self.content,
                plan,
                &mut self.tm.stats,
            )?,
        }
        for link in self.links.iter_mut() {
            let tm = &mut self.tm;
            link.drain(plan, &mut tm.hops, &mut tm.stats, &mut self.outputs)?;
        }
        self.tm.tick();
        let links = &self.links;
        let answered = || links.iter().all(|l| l.count.got_last);
        let external = self.port.is_external();
        Ok(self
            .publishing
            .next_step(plan, external, answered, monotonic_ns()))
    }

    /// After the loop: ends an outage under way, counts every head's missing outputs as
    /// `e2e[NAME]` drops, flushes the outputs file and writes the counters with the loop's error.
    fn finish(mut self, result: Result<(), LoopError<ServeError>>) -> Result<(), ServeError> {
        self.publishing.finish();
        let sent = self.publishing.sent;
        for l in &self.links {
            let missing = l.count.missing(sent, self.plan.warmup);
            self.tm
                .stats
                .drops
                .insert(format!("e2e[{}]", l.name), missing);
            if missing > 0 {
                tracing::warn!(
                    head = l.name,
                    missing,
                    "frames without an output from this head"
                );
            }
        }
        self.outputs.finish()?;
        let result = result.map_err(ServeError::from);
        let error = result.as_ref().err().map(|e| process::error_line(e));
        self.tm.finish(error);
        tracing::info!(sent, received = self.tm.stats.received, "producer done");
        result
    }
}
