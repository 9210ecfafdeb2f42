//! The reader loop every process runs: block in an iceoryx2 WaitSet on its listeners (default)
//! or busy-poll (`wakeup = "spin"`), then let the process drain its subscribers.

use iceoryx2::port::listener::Listener;
use iceoryx2::prelude::*;
use serde::{Deserialize, Serialize};
use shm_types::qos::Ipc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

/// How a reader learns that a sample arrived.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum Wakeup {
    /// Block in a WaitSet on the `/ready` event services: no CPU while idle.
    #[default]
    Waitset,
    /// Busy-poll `receive()`: the lowest latency, one core at 100 % per reader.
    Spin,
}

/// Set by SIGINT/SIGTERM; every loop checks it and stops cleanly (flushing histograms).
#[derive(Debug, Clone)]
pub struct StopFlag(Arc<AtomicBool>);

impl StopFlag {
    /// Installs SIGINT and SIGTERM handlers that set the flag.
    pub fn install() -> std::io::Result<Self> {
        let flag = Arc::new(AtomicBool::new(false));
        for sig in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
            signal_hook::flag::register(sig, Arc::clone(&flag))?;
        }
        Ok(Self(flag))
    }

    /// A flag no signal sets (tests, one-shot tools).
    pub fn manual() -> Self {
        Self(Arc::new(AtomicBool::new(false)))
    }

    pub fn is_set(&self) -> bool {
        self.0.load(Ordering::Relaxed)
    }

    pub fn set(&self) {
        self.0.store(true, Ordering::Relaxed)
    }
}

/// What the loop does after a step.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Step {
    /// Wait for the next wake-up, at most this long.
    Wait(Duration),
    /// Leave the loop.
    Stop,
}

/// Setting up or running the WaitSet failed.
#[derive(Debug, thiserror::Error)]
pub enum LoopError<E> {
    #[error("cannot set up the WaitSet: {0}")]
    WaitSet(String),
    #[error(transparent)]
    Step(E),
}

/// Runs `step` after every wake-up (an event on any listener, or the timeout it asked for) until
/// it returns [`Step::Stop`] or `stop` is set. `step` drains its subscribers without blocking.
pub fn serve_loop<E>(
    listeners: &[&Listener<Ipc>],
    wakeup: Wakeup,
    stop: &StopFlag,
    mut step: impl FnMut() -> Result<Step, E>,
) -> Result<(), LoopError<E>> {
    match wakeup {
        Wakeup::Spin => {
            while !stop.is_set() {
                for l in listeners {
                    // Events are not needed while spinning, but must not pile up.
                    let _ = l.try_wait(|_| {});
                }
                if step().map_err(LoopError::Step)? == Step::Stop {
                    break;
                }
                std::hint::spin_loop();
            }
            Ok(())
        }
        Wakeup::Waitset => {
            let waitset = WaitSetBuilder::new()
                .signal_handling_mode(SignalHandlingMode::Disabled)
                .create::<Ipc>()
                .map_err(|e| LoopError::WaitSet(format!("{e:?}")))?;
            let _guards = listeners
                .iter()
                .map(|l| waitset.attach_notification(*l))
                .collect::<Result<Vec<_>, _>>()
                .map_err(|e| LoopError::WaitSet(format!("{e:?}")))?;
            let mut timeout = Duration::ZERO;
            while !stop.is_set() {
                if !timeout.is_zero() {
                    // A signal interrupts the wait (Interrupt); the flag is checked right after.
                    waitset
                        .wait_and_process_once_with_timeout(
                            |_| CallbackProgression::Continue,
                            timeout,
                        )
                        .map_err(|e| LoopError::WaitSet(format!("{e:?}")))?;
                }
                for l in listeners {
                    let _ = l.try_wait(|_| {});
                }
                match step().map_err(LoopError::Step)? {
                    Step::Stop => break,
                    Step::Wait(t) => timeout = t,
                }
            }
            Ok(())
        }
    }
}

impl StopFlag {
    /// The shared flag, for callbacks that must see a stop request (lossless backpressure).
    pub fn shared(&self) -> Arc<AtomicBool> {
        Arc::clone(&self.0)
    }
}
