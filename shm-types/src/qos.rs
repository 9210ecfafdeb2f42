//! Delivery modes and the one place that turns them into iceoryx2 settings (docs/design.md §2).
//!
//! Every process opens every channel through [`open_channel`], so the creator and the openers of
//! a service always ask for the same settings (iceoryx2 refuses an opener whose overflow mode
//! differs from the creator's, which turns a delivery-mode mix-up into a clear error).
//!
//! Sample pool: a publisher pre-allocates `max_subscribers × (buffer + borrowed) + history +
//! max_loaned` samples of its maximum size. With iceoryx2's defaults a 72 MB KV sample would
//! become gigabytes of /dev/shm, so the pool is sized from the configured number of readers:
//! `(readers + 1 spare) × (buffer + 1) + 1`. For two heads in `latest` mode that is 7 samples.

use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::port::{BackpressureAction, BackpressureInfo};
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::{event, publish_subscribe};
use serde::{Deserialize, Serialize};
use std::fmt::Debug;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

/// The iceoryx2 service flavour every process uses: inter-process, with thread-safe ports, so
/// that a sample can be handed from the thread that received it to the one that computes on it
/// (the hub's receive thread) and a port can live on any thread. It shares its shared-memory
/// layout with `ipc::Service` (the Python client's).
pub type Ipc = ipc_threadsafe::Service;

/// Readers a channel accepts beyond the configured ones: room for a restarted reader whose dead
/// predecessor has not been cleaned up yet, or for a profiling tool.
pub const SPARE_READERS: usize = 1;
/// Publishers per channel: the configured one plus a restarted one.
pub const MAX_PUBLISHERS: usize = 2;

/// What happens when a reader falls behind.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum Delivery {
    /// Reader buffer 1 with safe overflow: the newest sample wins, every skipped sequence
    /// number is a counted drop. For control.
    #[default]
    Latest,
    /// Backpressure: the publisher waits for the slowest reader, nothing is skipped. For
    /// evaluation and tests; one slow reader throttles the whole pipeline.
    Lossless,
}

impl Delivery {
    pub fn name(self) -> &'static str {
        match self {
            Self::Latest => "latest",
            Self::Lossless => "lossless",
        }
    }
}

/// The settings of one channel.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ChannelQos {
    pub delivery: Delivery,
    /// Readers the pipeline configures for this channel.
    pub readers: usize,
    /// Samples each reader may have queued.
    pub buffer: usize,
    /// Samples each reader may hold at once (received and not yet dropped).
    pub borrowed: usize,
    /// Publishers the channel accepts ([`MAX_PUBLISHERS`], one more where a link publishes).
    pub publishers: usize,
}

impl ChannelQos {
    /// `latest`: buffer 1; `lossless`: buffer 2, so the publisher can run one sample ahead.
    pub fn new(delivery: Delivery, readers: usize) -> Self {
        let buffer = match delivery {
            Delivery::Latest => 1,
            Delivery::Lossless => 2,
        };
        Self {
            delivery,
            readers,
            buffer,
            borrowed: 1,
            publishers: MAX_PUBLISHERS,
        }
    }

    /// The frames channel. Its reader (the hub) holds three frames at once: the one its compute
    /// thread works on, the next in the hand-off slot, and the one its receive thread took last
    /// (in `latest`, a moment before it replaces the one in the slot). In `lossless` mode the
    /// buffer is 8 deep, so that the frames a fast producer publishes before the hub's
    /// subscriber has attached its side of the connection (it does so when it next looks) queue
    /// up instead of finding a full queue with nobody attached, which iceoryx2 drops as
    /// undeliverable.
    pub fn frames(delivery: Delivery) -> Self {
        let buffer = match delivery {
            Delivery::Latest => 1,
            Delivery::Lossless => 8,
        };
        Self {
            buffer,
            borrowed: 3,
            ..Self::new(delivery, 1)
        }
    }

    /// A head's output channel. In `lossless` mode its reader (the producer) may be blocked in
    /// its own frame `send()` while outputs pile up: a buffer deeper than the frames a pipeline
    /// can hold in flight (frames buffer 8 + hub 3 + KV buffer 2 + head 1, plus one) keeps the
    /// producer → hub → head → producer cycle from ever deadlocking.
    pub fn head_output(delivery: Delivery) -> Self {
        let buffer = match delivery {
            Delivery::Latest => 1,
            Delivery::Lossless => 16,
        };
        Self {
            delivery,
            readers: 1,
            buffer,
            borrowed: 1,
            publishers: MAX_PUBLISHERS,
        }
    }

    /// A head's docked view (`<ns>/heads/NAME/docked`, `dock_at = "hub"`): one reader, the head.
    pub fn docked(delivery: Delivery) -> Self {
        Self::new(delivery, 1)
    }

    /// The text encoder's channels, both ways (`<ns>/text/requests`, `<ns>/text/embeddings`):
    /// one reader, four queued, the oldest given up when full. Nobody ever waits on them: the
    /// hub sends what is still pending again once a second, and goes on with its previous
    /// prompt meanwhile.
    pub fn text() -> Self {
        Self {
            buffer: 4,
            ..Self::new(Delivery::Latest, 1)
        }
    }

    /// The same channel with one more reader: `wamctl run --record` creates every channel this
    /// way before any process starts, so its recorder takes no process's reader slot (an opener
    /// asking for fewer readers than the service has is accepted).
    pub fn plus_reader(self) -> Self {
        Self {
            readers: self.readers.max(1) + 1,
            ..self
        }
    }

    /// The same channel with room for a link (`wamctl link`): it reads the channel to carry
    /// its samples to other hosts and publishes what it receives from them, so it takes one
    /// reader slot and one publisher slot on every host the channel crosses to.
    pub fn plus_link(self) -> Self {
        Self {
            publishers: self.publishers + 1,
            ..self.plus_reader()
        }
    }

    pub fn max_subscribers(&self) -> usize {
        self.readers.max(1) + SPARE_READERS
    }

    /// Samples the publisher pre-allocates (each of the maximum payload size).
    pub fn pool_samples(&self) -> usize {
        // buffer + borrowed per subscriber, no history, 1 loaned.
        self.max_subscribers() * (self.buffer + self.borrowed) + 1
    }

    fn backpressure(&self) -> BackpressureStrategy {
        match self.delivery {
            Delivery::Latest => BackpressureStrategy::DiscardData,
            Delivery::Lossless => BackpressureStrategy::RetryUntilDelivered,
        }
    }
}

/// Opening a channel or one of its ports failed: one variant per operation, iceoryx2's own error
/// kept as the source.
#[derive(Debug, thiserror::Error)]
pub enum ChannelError {
    /// The name is not a valid iceoryx2 service name.
    #[error("invalid service name {name:?}: {source}")]
    Name {
        name: String,
        source: iceoryx2::service::service_name::ServiceNameError,
    },
    /// The publish-subscribe service could not be opened or created with these settings.
    #[error(
        "cannot open service {name:?}: {source}. If another pipeline uses this namespace with other \
         settings (delivery mode, readers), stop it or choose another namespace (--ns)"
    )]
    Open {
        name: String,
        source: iceoryx2::service::builder::publish_subscribe::PublishSubscribeOpenOrCreateError,
    },
    /// The event service that wakes the channel's readers could not be opened or created.
    #[error("cannot open event service {name:?}: {source}")]
    OpenEvent {
        name: String,
        source: iceoryx2::service::builder::event::EventOpenOrCreateError,
    },
    /// The publisher port could not be created (its data segment in /dev/shm, most often).
    #[error("cannot create a publisher port on {name:?}: {source}")]
    Publisher {
        name: String,
        source: iceoryx2::port::publisher::PublisherCreateError,
    },
    /// The subscriber port could not be created (every reader slot taken, most often).
    #[error("cannot create a subscriber port on {name:?}: {source}")]
    Subscriber {
        name: String,
        source: iceoryx2::port::subscriber::SubscriberCreateError,
    },
    /// The notifier port could not be created.
    #[error("cannot create a notifier port on {name:?}: {source}")]
    Notifier {
        name: String,
        source: iceoryx2::port::notifier::NotifierCreateError,
    },
    /// The listener port could not be created.
    #[error("cannot create a listener port on {name:?}: {source}")]
    Listener {
        name: String,
        source: iceoryx2::port::listener::ListenerCreateError,
    },
}

fn service_name(name: &str) -> Result<ServiceName, ChannelError> {
    ServiceName::new(name).map_err(|source| ChannelError::Name {
        name: name.to_string(),
        source,
    })
}

/// The swap service of one head (`ServiceNames::head_swap`): both processes of the head publish
/// and read it; the last message of each publisher stays in its history, so a process that
/// connects late still sees it.
pub fn swap_channel(
    node: &Node<Ipc>,
    name: &str,
) -> Result<publish_subscribe::PortFactory<Ipc, crate::SwapMessage, ()>, ChannelError> {
    node.service_builder(&service_name(name)?)
        .publish_subscribe::<crate::SwapMessage>()
        .enable_safe_overflow(true)
        .subscriber_max_buffer_size(4)
        .history_size(1)
        .max_subscribers(3)
        .max_publishers(3)
        .max_nodes(4)
        .open_or_create()
        .map_err(|source| ChannelError::Open {
            name: name.to_string(),
            source,
        })
}

/// A publish-subscribe channel of `H` + `[T]` under the settings of `qos`.
pub type Channel<T, H> = publish_subscribe::PortFactory<Ipc, [T], H>;

/// Opens (or creates) the publish-subscribe service `name` with the settings of `qos`.
pub fn open_channel<T, H>(
    node: &Node<Ipc>,
    name: &str,
    qos: &ChannelQos,
) -> Result<Channel<T, H>, ChannelError>
where
    T: Debug + ZeroCopySend + 'static,
    H: Debug + ZeroCopySend + Default + 'static,
{
    let subscribers = qos.max_subscribers();
    node.service_builder(&service_name(name)?)
        .publish_subscribe::<[T]>()
        .user_header::<H>()
        // No `payload_alignment`: iceoryx2 0.10 pads every *element* of a slice payload to it
        // (`chunk_layout`: `align(size, alignment) * len`), so 64 made a KV sample of f32 16x
        // and a frame of bytes 64x its size in /dev/shm. Every header is a multiple of 8 bytes
        // long and 8-aligned, so payloads start 8-aligned: f32 views of byte payloads hold.
        .enable_safe_overflow(qos.delivery == Delivery::Latest)
        .subscriber_max_buffer_size(qos.buffer)
        .subscriber_max_borrowed_samples(qos.borrowed)
        .history_size(0)
        .max_subscribers(subscribers)
        .max_publishers(qos.publishers)
        .max_nodes(subscribers + qos.publishers + 2)
        .open_or_create()
        .map_err(|source| ChannelError::Open {
            name: name.to_string(),
            source,
        })
}

/// The channel's publisher: a fixed pool of samples of `max_len` elements each.
///
/// In `lossless` mode `send()` waits for a full reader; it sleeps 50 µs between retries once a
/// wait passes 100 µs (no core burnt on a slow reader), and gives up on that reader when `stop`
/// is set, so a process waiting on a dead reader still stops on SIGTERM.
pub fn publisher<T, H>(
    channel: &Channel<T, H>,
    name: &str,
    max_len: usize,
    qos: &ChannelQos,
    stop: Arc<AtomicBool>,
) -> Result<Publisher<Ipc, [T], H>, ChannelError>
where
    T: Debug + ZeroCopySend + 'static,
    H: Debug + ZeroCopySend + Default + 'static,
{
    let builder = channel
        .publisher_builder()
        .initial_max_slice_len(max_len.max(1))
        .allocation_strategy(AllocationStrategy::Static)
        .max_loaned_samples(1)
        .backpressure_strategy(qos.backpressure());
    let builder = match qos.delivery {
        Delivery::Latest => builder,
        Delivery::Lossless => builder.set_backpressure_handler(move |info: &BackpressureInfo| {
            if stop.load(Ordering::Relaxed) {
                return BackpressureAction::DiscardData;
            }
            if info.elapsed_time > std::time::Duration::from_micros(100) {
                std::thread::sleep(std::time::Duration::from_micros(50));
            }
            BackpressureAction::Retry
        }),
    };
    builder.create().map_err(|source| ChannelError::Publisher {
        name: name.to_string(),
        source,
    })
}

/// A reader of the channel.
pub fn subscriber<T, H>(
    channel: &Channel<T, H>,
    name: &str,
    qos: &ChannelQos,
) -> Result<Subscriber<Ipc, [T], H>, ChannelError>
where
    T: Debug + ZeroCopySend + 'static,
    H: Debug + ZeroCopySend + Default + 'static,
{
    channel
        .subscriber_builder()
        .buffer_size(qos.buffer)
        .create()
        .map_err(|source| ChannelError::Subscriber {
            name: name.to_string(),
            source,
        })
}

fn open_event(node: &Node<Ipc>, service: &str) -> Result<event::PortFactory<Ipc>, ChannelError> {
    let ready = crate::ServiceNames::ready(service);
    node.service_builder(&service_name(&ready)?)
        .event()
        .open_or_create()
        .map_err(|source| ChannelError::OpenEvent {
            name: ready,
            source,
        })
}

/// The notifier that wakes the readers of `service` (`<service>/ready`).
pub fn notifier(node: &Node<Ipc>, service: &str) -> Result<Notifier<Ipc>, ChannelError> {
    open_event(node, service)?
        .notifier_builder()
        .create()
        .map_err(|source| ChannelError::Notifier {
            name: crate::ServiceNames::ready(service),
            source,
        })
}

/// The listener a reader of `service` blocks on (`<service>/ready`).
pub fn listener(node: &Node<Ipc>, service: &str) -> Result<Listener<Ipc>, ChannelError> {
    open_event(node, service)?
        .listener_builder()
        .create()
        .map_err(|source| ChannelError::Listener {
            name: crate::ServiceNames::ready(service),
            source,
        })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The `*.data` files of /dev/shm (iceoryx2's publisher data segments) and their sizes.
    fn data_segments() -> std::collections::HashMap<std::path::PathBuf, u64> {
        std::fs::read_dir("/dev/shm")
            .map(|d| {
                d.flatten()
                    .filter(|e| e.file_name().to_string_lossy().ends_with(".data"))
                    .filter_map(|e| Some((e.path(), e.metadata().ok()?.len())))
                    .collect()
            })
            .unwrap_or_default()
    }

    /// A publisher's data segment holds the pool and no more (within 10 % for iceoryx2's own
    /// chunk headers), for the f32 KV payload and the byte frame payload alike, and payloads
    /// start 8-aligned (f32 views of byte payloads hold).
    #[test]
    fn a_data_segment_is_the_pool_and_payloads_are_8_aligned() {
        fn check<T, H>(node: &Node<Ipc>, tag: &str, len: usize)
        where
            T: Debug + ZeroCopySend + Default + Copy + 'static,
            H: Debug + ZeroCopySend + Default + 'static,
        {
            let name = format!("shm-types-test-{}-{tag}/seg", std::process::id());
            let q = ChannelQos::new(Delivery::Latest, 2);
            let before = data_segments();
            let ch = open_channel::<T, H>(node, &name, &q).unwrap();
            let stop = Arc::new(AtomicBool::new(false));
            let publisher = publisher(&ch, &name, len, &q, stop).unwrap();
            let new: Vec<u64> = data_segments()
                .into_iter()
                .filter(|(p, _)| !before.contains_key(p))
                .map(|(_, size)| size)
                .collect();
            let pool = (q.pool_samples() * len * std::mem::size_of::<T>()) as f64;
            let size = new.iter().copied().max().unwrap_or(0) as f64;
            assert!(
                size >= pool && size <= 1.1 * pool,
                "{tag}: data segment of {size} bytes for a pool of {pool} ({new:?})"
            );
            let sample = publisher.loan_slice_uninit(len).unwrap();
            assert!(
                (sample.payload().as_ptr() as usize).is_multiple_of(8),
                "{tag}: payload not 8-aligned"
            );
        }
        let node = NodeBuilder::new().create::<Ipc>().unwrap();
        check::<f32, crate::KvHeader>(&node, "kv", 1 << 20);
        check::<u8, crate::FrameHeader>(&node, "frames", 3 << 20);
    }

    /// A port that cannot be made says which, on which service, and keeps iceoryx2's error as
    /// its source: here a second reader on a channel with room for one.
    #[test]
    fn a_port_error_names_the_service_and_keeps_its_source() {
        use std::error::Error;
        let node = NodeBuilder::new().create::<Ipc>().unwrap();
        let name = format!("shm-types-test-{}-full/kv", std::process::id());
        let q = ChannelQos::new(Delivery::Latest, 0);
        assert_eq!(q.max_subscribers(), 1 + SPARE_READERS);
        let ch = open_channel::<f32, crate::KvHeader>(&node, &name, &q).unwrap();
        let _held: Vec<_> = (0..q.max_subscribers())
            .map(|_| subscriber(&ch, &name, &q).unwrap())
            .collect();
        let err = subscriber(&ch, &name, &q).unwrap_err();
        assert!(matches!(err, ChannelError::Subscriber { .. }), "{err:?}");
        let msg = err.to_string();
        assert!(
            msg.contains("subscriber port") && msg.contains(&name),
            "{msg}"
        );
        assert!(
            err.source().is_some(),
            "iceoryx2's error is kept as the source"
        );
        let bad = open_channel::<f32, crate::KvHeader>(&node, "", &q).unwrap_err();
        assert!(matches!(bad, ChannelError::Name { .. }) && bad.source().is_some());
    }

    #[test]
    fn pool_is_sized_from_the_readers() {
        let q = ChannelQos::new(Delivery::Latest, 2);
        assert_eq!(q.buffer, 1);
        assert_eq!(q.max_subscribers(), 3);
        assert_eq!(q.pool_samples(), 7);
        let q = ChannelQos::new(Delivery::Lossless, 4);
        assert_eq!(q.buffer, 2);
        assert_eq!(q.pool_samples(), 5 * 3 + 1);
    }

    #[test]
    fn delivery_parses_from_config_names() {
        #[derive(serde::Deserialize)]
        struct T {
            d: Delivery,
        }
        let t: T = toml_like("latest");
        assert_eq!(t.d, Delivery::Latest);
        let t: T = toml_like("lossless");
        assert_eq!(t.d, Delivery::Lossless);
        fn toml_like<X: serde::de::DeserializeOwned>(v: &str) -> X {
            serde_json_like(v)
        }
        fn serde_json_like<X: serde::de::DeserializeOwned>(v: &str) -> X {
            use serde::de::value::{Error, MapDeserializer};
            let it = std::iter::once(("d", v));
            X::deserialize(MapDeserializer::<_, Error>::new(it)).unwrap()
        }
    }
}
