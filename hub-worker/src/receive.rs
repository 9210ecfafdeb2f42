//! The hub's two frame-taking threads over iceoryx2: the receive thread ([`receive_frames`]) and
//! the compute thread's side of it ([`HubFrames`], the [`FrameSource`] its
//! [`crate::handoff::FrameWait`] takes frames from).
//!
//! While the compute thread is busy, the receive thread takes each frame as it comes, stamps it
//! and puts it in the one-slot hand-off channel (in `latest` delivery replacing a frame still
//! waiting there). While the compute thread is idle it takes frames itself: polling through the
//! window around the next expected arrival, else parked on a listener of its own on the frames'
//! event. The receive thread then stands aside: the compute thread pulls it out of its wait on
//! the frames' event (through the hub's private event, `ServiceNames::hub_receive`) and it parks
//! until the next frame's window opens, when it takes frames again only if the hub still computes
//! ([`HubFrames::resume_receiving`]). So a frame that comes to an idle hub wakes one thread, as a
//! hub of one thread would: two woken on one core cost a second context switch (20–25 µs on a
//! 2-core VM, `cargo run --release -p hub-worker --example handoff_latency`), and a hub done
//! before its next frame wakes no thread for the hand-off. A frame that comes earlier than its
//! window while the hub computes is taken when the hub is done (its wait then counts in
//! `frame.transport`, not `hub.queue`).
//!
//! Frames stay in order: the compute thread takes one from the subscriber only under
//! [`Receiving`]'s lock, which the receive thread holds from its receive until the frame is in
//! the slot, and only with the slot empty.

use crate::handoff::{try_slot, FrameSource, Look};
use anyhow::Result;
use crossbeam_channel::{Receiver, RecvTimeoutError, SendTimeoutError, Sender};
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::FileDescriptorBased;
use shm_types::qos::Ipc;
use shm_types::{Delivery, FrameHeader};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Mutex, TryLockError};
use std::time::Duration;
use wam_runtime::{monotonic_ns, serve_loop, Step, StopFlag, Wakeup};

/// A frame as the subscriber lends it.
pub type Frame = iceoryx2::sample::Sample<Ipc, [u8], FrameHeader>;
/// A frame on its way to the compute thread, with the time it was taken from the subscriber.
pub type Handoff = (Frame, u64);
/// The frames' subscriber.
pub type FrameSubscriber = Subscriber<Ipc, [u8], FrameHeader>;

/// What the two threads share.
#[derive(Debug, Default)]
pub struct Receiving {
    /// Held by the receive thread from a receive until that frame is in the slot.
    lock: Mutex<()>,
    /// The compute thread waits for frames and takes them itself.
    compute_idle: AtomicBool,
    /// A frame was taken, by either thread: until then the receive thread looks at the
    /// subscriber every millisecond (see [`receive_frames`]) and never stands aside.
    connected: AtomicBool,
    /// When the receive thread is to look whether the hub still computes as the next frame is
    /// due (monotonic ns; 0: at once), and the frames' period.
    resume_at_ns: AtomicU64,
    period_ns: AtomicU64,
}

/// The compute thread's frames: the slot, the subscriber under [`Receiving`]'s lock, and a park
/// on a listener of its own on the frames' event.
pub struct HubFrames<'a> {
    slot: &'a Receiver<Handoff>,
    sub: &'a FrameSubscriber,
    shared: &'a Receiving,
    /// A listener on the frames' event, this thread's own.
    event: &'a Listener<Ipc>,
    /// The receive thread, and the notifier of the event that pulls it out of its wait; `None`
    /// where it never stands aside (`pipeline.wakeup = "spin"`: it never waits).
    pull: Option<(&'a Notifier<Ipc>, &'a std::thread::Thread)>,
    /// The compute thread has a frame and the receive thread is still to be told.
    resume_pending: bool,
}

impl<'a> HubFrames<'a> {
    pub fn new(
        slot: &'a Receiver<Handoff>,
        sub: &'a FrameSubscriber,
        shared: &'a Receiving,
        event: &'a Listener<Ipc>,
        pull: Option<(&'a Notifier<Ipc>, &'a std::thread::Thread)>,
    ) -> Self {
        Self {
            slot,
            sub,
            shared,
            event,
            pull,
            resume_pending: false,
        }
    }

    /// Tells the receive thread, once the compute thread has a frame, when to take the next
    /// ones should the hub still compute then: at `next_wake` (the next frame's window opening
    /// and the period, [`crate::handoff::FrameWait::next_wake`]) it looks by itself, so that a
    /// hub done before its next frame wakes no thread for it; with nothing known of the frames'
    /// clock it is woken now. Called after the frame's start is stamped: a wake-up on a shared
    /// core runs the receive thread first (about 0.1 ms of `hub.compute` on a 2-core VM).
    pub fn resume_receiving(&mut self, next_wake: Option<(u64, u64)>) {
        if !std::mem::take(&mut self.resume_pending) {
            return;
        }
        let Some((_, receive_thread)) = self.pull else {
            return;
        };
        let (at, period) = next_wake.unwrap_or((0, 0));
        self.shared.period_ns.store(period, Ordering::SeqCst);
        let before = self.shared.resume_at_ns.swap(at, Ordering::SeqCst);
        // With no clock it waits to be woken; else it sleeps until the time it last read: wake
        // it if that is now too late.
        if at == 0 || at < before {
            receive_thread.unpark();
        }
    }
}

impl FrameSource<Handoff> for HubFrames<'_> {
    fn slot(&mut self) -> Option<Result<Handoff, RecvTimeoutError>> {
        try_slot(self.slot)
    }

    fn look(&mut self) -> Look<Handoff> {
        let _held = match self.shared.lock.try_lock() {
            Ok(held) => held,
            Err(TryLockError::WouldBlock) => return Look::Busy,
            // The receive thread panicked holding it: the slot's end reports that.
            Err(TryLockError::Poisoned(held)) => held.into_inner(),
        };
        if !self.slot.is_empty() {
            return Look::Busy; // the slot's frame is older: taken first
        }
        // A receive error is met and reported by the receive thread too, on its next receive.
        match self.sub.receive() {
            Ok(Some(frame)) => {
                self.shared.connected.store(true, Ordering::Relaxed);
                Look::Frame((frame, monotonic_ns()))
            }
            Ok(None) | Err(_) => Look::Empty,
        }
    }

    fn park(&mut self, d: Duration) {
        // ppoll's timeout is exact to the timer's slack; the listener's own timed wait is a
        // socket timeout, counted in scheduler ticks (up to 4 ms late).
        // SAFETY: the descriptor belongs to `self.event`, which outlives the borrow (this call)
        // and does not close it meanwhile; the raw value is not kept beyond it, and nothing here
        // closes it.
        let fd = unsafe {
            std::os::fd::BorrowedFd::borrow_raw(self.event.file_descriptor().native_handle())
        };
        let mut fds = [nix::poll::PollFd::new(fd, nix::poll::PollFlags::POLLIN)];
        let timeout = nix::sys::time::TimeSpec::from_duration(d);
        if let Err(e) = nix::poll::ppoll(&mut fds, Some(timeout), None) {
            if e != nix::errno::Errno::EINTR {
                // Not expected of an open listener; the wait stays a wait.
                std::thread::sleep(d.min(Duration::from_millis(1)));
            }
        }
        // The event's notifications are spent; the slot and the subscriber are looked at next.
        let _ = self.event.try_wait(|_| {});
    }

    fn idle(&mut self, idle: bool) {
        self.shared.compute_idle.store(idle, Ordering::SeqCst);
        match (idle, self.pull) {
            // Its wait ends and it stands aside; should the notification fail, it stands aside
            // at its next wake-up instead.
            (true, Some((pull, _))) => drop(pull.notify()),
            (false, _) => self.resume_pending = true,
            (true, None) => {}
        }
    }
}

/// Parks while the compute thread takes frames itself: until the hub computes as the next frame
/// is due (or the stop). Awake once a period in steady state, at the next frame's window
/// opening, while the compute thread is idle.
fn stand_aside(shared: &Receiving, stop: &StopFlag) {
    const IDLE_PARK_NS: u64 = 200_000_000;
    while !stop.is_set() {
        let now = monotonic_ns();
        let at = shared.resume_at_ns.load(Ordering::SeqCst);
        if now < at {
            std::thread::park_timeout(Duration::from_nanos(at - now));
            continue;
        }
        if !shared.compute_idle.load(Ordering::SeqCst) {
            return; // the hub computes as the next frame is due: take it
        }
        // The compute thread takes the next frame and moves `at` on; look again a period after
        // this one (or unparked by it, with no clock, when it has a frame).
        let period = shared.period_ns.load(Ordering::SeqCst);
        let wait = if at > 0 && period > 0 {
            (at + period).saturating_sub(now).clamp(1, IDLE_PARK_NS)
        } else {
            IDLE_PARK_NS
        };
        std::thread::park_timeout(Duration::from_nanos(wait));
    }
}

/// The hub's receive thread: wakes on the frames' event, takes each frame, stamps it and puts
/// it in the one-slot hand-off channel `tx`. In `latest` delivery a newer frame replaces the
/// one still waiting there (taken back through `back`; the skipped one is counted by its
/// sequence gap), so this thread never waits on the compute thread; in `lossless` it waits for
/// the slot, which holds the channel's backpressure. At most three frames are held at once (the
/// frames channel's `borrowed`): the one computed on, the one in the slot and the one in hand.
///
/// With `pulled` (the hub's private event, `pipeline.wakeup = "waitset"`) it stands aside while
/// the compute thread is idle, as the module says.
#[allow(clippy::too_many_arguments)]
pub fn receive_frames(
    sub: &FrameSubscriber,
    frames: &Listener<Ipc>,
    pulled: Option<&Listener<Ipc>>,
    shared: &Receiving,
    wakeup: Wakeup,
    stop: &StopFlag,
    delivery: Delivery,
    tx: &Sender<Handoff>,
    back: &Receiver<Handoff>,
) -> Result<()> {
    let receive = || {
        sub.receive()
            .map_err(|e| anyhow::anyhow!("receiving a frame failed: {e:?}"))
    };
    let listeners: Vec<&Listener<Ipc>> = std::iter::once(frames).chain(pulled).collect();
    serve_loop(&listeners, wakeup, stop, || -> Result<Step> {
        loop {
            let held = shared.lock.lock().unwrap_or_else(|e| e.into_inner());
            let Some(frame) = receive()? else { break };
            shared.connected.store(true, Ordering::Relaxed);
            let mut handoff = (frame, monotonic_ns());
            if delivery == Delivery::Latest {
                // Superseded: its borrow goes back before this one waits in the slot.
                drop(back.try_recv());
            }
            loop {
                match tx.send_timeout(handoff, Duration::from_millis(1)) {
                    Ok(()) => break,
                    Err(SendTimeoutError::Timeout(again)) => {
                        if stop.is_set() {
                            return Ok(Step::Stop);
                        }
                        handoff = again;
                    }
                    Err(SendTimeoutError::Disconnected(_)) => return Ok(Step::Stop),
                }
            }
            drop(held);
            // Where this thread shares a core with the compute thread, let that one take the
            // frame now rather than after this one has gone back to waiting.
            std::thread::yield_now();
        }
        let connected = shared.connected.load(Ordering::Relaxed);
        if pulled.is_some() && connected {
            stand_aside(shared, stop);
        }
        // Until the first frame, look every millisecond: the subscriber attaches its side of a
        // new publisher's connection only when it looks (`receive`), and a lossless publisher
        // that finds the queue full before that drops the frame as undeliverable.
        let wait = if connected { 200 } else { 1 };
        Ok(Step::Wait(Duration::from_millis(wait)))
    })
    .map_err(|e| anyhow::anyhow!("{e}"))
}
