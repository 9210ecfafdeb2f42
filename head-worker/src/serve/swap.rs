//! The swap service of one head, and what a standby process keeps while it waits to take over.

use super::{port_error, ServeError};
use shm_types::qos;
use shm_types::HeadOutputHeader;

/// The swap service of one head: how its serving process and a new one started by `wamctl head
/// swap` agree on the frame between which the new one takes over. The new one computes every
/// frame from its first (`s0`) on, keeping its outputs, and says so (ready); the serving one,
/// before its next frame `x`, fixes the takeover frame `S = max(x, s0)`, answers every frame
/// before it, then tells the new one (takeover: `S` and its next `out_seq`) and stops; the new
/// one publishes its kept outputs from `S` on and serves. In `lossless` delivery both read every
/// frame, so none is missed and none is answered twice.
pub(super) struct Swap {
    publisher: iceoryx2::port::publisher::Publisher<qos::Ipc, shm_types::SwapMessage, ()>,
    subscriber: iceoryx2::port::subscriber::Subscriber<qos::Ipc, shm_types::SwapMessage, ()>,
    pid: u32,
}

impl Swap {
    pub(super) fn open(
        node: &iceoryx2::prelude::Node<qos::Ipc>,
        service: &str,
    ) -> Result<Self, ServeError> {
        let channel = qos::swap_channel(node, service)?;
        let publisher = channel
            .publisher_builder()
            .create()
            .map_err(port_error(format!("cannot publish on {service}")))?;
        let subscriber = channel
            .subscriber_builder()
            .create()
            .map_err(port_error(format!("cannot subscribe to {service}")))?;
        Ok(Self {
            publisher,
            subscriber,
            pid: std::process::id(),
        })
    }

    pub(super) fn send(
        &self,
        kind: u32,
        to_pid: u32,
        seq: u64,
        out_seq: u64,
    ) -> Result<(), ServeError> {
        let msg = shm_types::SwapMessage {
            kind,
            from_pid: self.pid,
            to_pid,
            reserved: 0,
            seq,
            out_seq,
        };
        self.publisher
            .send_copy(msg)
            .map(|_| ())
            .map_err(port_error("cannot send a swap message"))
    }

    /// The newest message of `kind` from another process (for takeovers: addressed to us).
    pub(super) fn take(&self, kind: u32) -> Result<Option<shm_types::SwapMessage>, ServeError> {
        let mut found = None;
        while let Some(m) = self
            .subscriber
            .receive()
            .map_err(port_error("cannot read the swap service"))?
        {
            let m = *m.payload();
            let to_us = kind != shm_types::SWAP_TAKEOVER || m.to_pid == self.pid;
            if m.kind == kind && m.from_pid != self.pid && to_us {
                found = Some(m);
            }
        }
        Ok(found)
    }
}

/// An output a standby process computed, kept until it takes over.
pub(super) struct Kept {
    pub(super) header: HeadOutputHeader,
    pub(super) values: Vec<f32>,
}
