//! `[hub] external = true`: the hub is a process of the user's own (a PyTorch hub on a GPU
//! publishing through `wam_client.HubPublisher`). `wamctl run` starts none. It opens the frames
//! and KV channels itself, with the settings the Rust hub would give them, so that the external
//! hub only opens them, and it is ready once it reads the frames and publishes on the KV channel.

use iceoryx2::prelude::Node;
use iceoryx2::service::port_factory::PortFactory;
use shm_types::qos::{self, Channel, ChannelError, ChannelQos, Ipc};
use shm_types::{FrameHeader, KvHeader, ServiceNames};
use wam_runtime::{process, PipelineConfig};

/// The two channels an external hub opens, held open by `wamctl run`.
pub(super) struct ExternalHub {
    _node: Node<Ipc>,
    frames: Channel<u8, FrameHeader>,
    kv: Channel<f32, KvHeader>,
    /// When the stale resources of dead nodes were last removed: an external hub that was
    /// killed leaves its ports registered until someone does.
    cleaned: std::time::Instant,
}

impl ExternalHub {
    pub(super) fn open(cfg: &PipelineConfig, ns: &str) -> anyhow::Result<Self> {
        let node = process::create_node("wamctl-external-hub")?;
        let names = ServiceNames::new(ns)?;
        let delivery = cfg.pipeline.delivery;
        let open = || -> Result<_, ChannelError> {
            Ok((
                qos::open_channel::<u8, FrameHeader>(
                    &node,
                    &names.frames(),
                    &ChannelQos::frames(delivery),
                )?,
                qos::open_channel::<f32, KvHeader>(
                    &node,
                    &names.kv(),
                    &ChannelQos::new(delivery, cfg.heads.len()),
                )?,
            ))
        };
        let (frames, kv) = open()?;
        Ok(Self {
            _node: node,
            frames,
            kv,
            cleaned: std::time::Instant::now(),
        })
    }

    /// The external hub reads the frames and publishes the KV. Once a second, the ports of dead
    /// processes are removed first, so that a killed hub counts as gone.
    pub(super) fn ready(&mut self) -> bool {
        if self.cleaned.elapsed() >= std::time::Duration::from_secs(1) {
            process::cleanup_stale_nodes();
            self.cleaned = std::time::Instant::now();
        }
        self.frames.dynamic_config().number_of_subscribers() >= 1
            && self.kv.dynamic_config().number_of_publishers() >= 1
    }
}
