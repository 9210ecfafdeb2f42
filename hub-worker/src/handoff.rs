//! The compute thread's side of the frame hand-off: wait for the next frame so that taking it
//! costs no thread wake-up when frames come at a steady rate.
//!
//! The receive thread puts each frame in a one-slot crossbeam channel. A compute thread parked on
//! that channel pays a futex wake and a context switch before it can start: 25 µs with both
//! threads on one core of a 2-core VM, 80 µs across its two cores, against 5 and 2.4 µs polled
//! (`cargo run --release -p hub-worker --example handoff_latency`). Frames from a camera come at
//! a steady period, so [`FrameWait`] learns it from their receive stamps, parks until a window
//! around the next expected arrival opens, and through the window polls the channel, yielding the
//! core between polls (the receive thread may share that core: a poll that spun without yielding
//! starves it, and the frame with it). While it polls it also looks at the frames' subscriber
//! itself (`direct`, when the receive thread is not taking a frame): a frame published inside
//! the window is then taken a few µs after its publish, with no hand-off at all. A timed park
//! wakes late (110–190 µs on that VM), so the park ends early by twice the lateness it has seen.
//! A frame that comes outside the window goes through the receive thread and the slot.
//!
//! Polling costs at most `2 × (half-window + lateness) / period` of one core: the half-window is
//! at most `hub.poll_window_us` (default 1000) and a 32nd of the period, the lateness at most
//! 1 ms; at 10 Hz on that VM about 2.6 % of a core.

use crossbeam_channel::{Receiver, RecvTimeoutError, TryRecvError};
use std::time::Duration;
use wam_runtime::clock::monotonic_ns;

/// The least half-width of the polling window: a timer-driven producer's wake-up jitter.
pub const MIN_HALF_WINDOW_NS: u64 = 100_000;
/// Arrivals seen before the period is trusted.
const WARM_ARRIVALS: u32 = 3;

/// A frame period learnt from arrival stamps: an exponential average of the gaps (weight 1/8),
/// with each gap held to half to twice the current estimate so that one skipped frame or one
/// stall moves it little, and the average absolute deviation of the gaps beside it.
#[derive(Debug, Clone, Default)]
pub struct ArrivalClock {
    last_ns: Option<u64>,
    period_ns: f64,
    jitter_ns: f64,
    gaps: u32,
}

impl ArrivalClock {
    /// Notes a frame received at `t_ns` (monotonic).
    pub fn observe(&mut self, t_ns: u64) {
        if let Some(last) = self.last_ns {
            let gap = t_ns.saturating_sub(last) as f64;
            if self.gaps == 0 {
                self.period_ns = gap;
            } else {
                let held = gap.clamp(self.period_ns / 2.0, self.period_ns * 2.0);
                self.jitter_ns += ((held - self.period_ns).abs() - self.jitter_ns) / 8.0;
                self.period_ns += (held - self.period_ns) / 8.0;
            }
            self.gaps = self.gaps.saturating_add(1);
        }
        self.last_ns = Some(t_ns);
    }

    /// The learnt period in ns, once enough frames came at a nonzero rate.
    pub fn period_ns(&self) -> Option<f64> {
        (self.gaps >= WARM_ARRIVALS && self.period_ns >= 1.0).then_some(self.period_ns)
    }

    /// The half-width of the polling window: four average deviations plus
    /// [`MIN_HALF_WINDOW_NS`], at most `max_ns` and a 32nd of the period.
    pub fn half_window_ns(&self, max_ns: u64) -> Option<u64> {
        let period = self.period_ns()?;
        let wanted = MIN_HALF_WINDOW_NS as f64 + 4.0 * self.jitter_ns;
        Some(wanted.min(max_ns as f64).min(period / 32.0) as u64)
    }

    /// The polling window `[open, close)` (monotonic ns) around the first expected arrival whose
    /// window has not closed by `now_ns`: arrivals are expected a whole number of periods after
    /// the last one, so a skipped frame moves the window to the next slot.
    pub fn window(&self, now_ns: u64, max_half_ns: u64) -> Option<(u64, u64)> {
        let (period, last) = (self.period_ns()?, self.last_ns?);
        let half = self.half_window_ns(max_half_ns)? as f64;
        let after_last = now_ns.saturating_sub(last) as f64 - half;
        let slots = (after_last / period).floor().max(0.0) + 1.0;
        let expected = last as f64 + slots * period;
        Some(((expected - half).max(0.0) as u64, (expected + half) as u64))
    }
}

/// Waits on the hand-off channel as the module says; `stamp` reads an item's receive time.
#[derive(Debug)]
pub struct FrameWait<T, F: Fn(&T) -> u64> {
    clock: ArrivalClock,
    stamp: F,
    max_half_window_ns: u64,
    /// How late a timed park wakes, on average (weight 1/8), at most 1 ms.
    oversleep_ns: u64,
    _item: std::marker::PhantomData<fn(T)>,
}

impl<T, F: Fn(&T) -> u64> FrameWait<T, F> {
    /// `poll_window_us`: the most half-width of the polling window (`hub.poll_window_us`); 0
    /// parks on every wait.
    pub fn new(stamp: F, poll_window_us: u64) -> Self {
        Self {
            clock: ArrivalClock::default(),
            stamp,
            max_half_window_ns: poll_window_us.saturating_mul(1000),
            oversleep_ns: 0,
            _item: std::marker::PhantomData,
        }
    }

    /// The next frame, or `Timeout` once `idle` passed without one (`Disconnected` once the
    /// sending side is gone).
    ///
    /// While it polls, `direct` is asked too after an empty slot: a frame taken straight from
    /// the source when the receive thread is not taking one (`None`: none to take now).
    pub fn recv(
        &mut self,
        rx: &Receiver<T>,
        idle: Duration,
        direct: impl FnMut() -> Option<T>,
    ) -> Result<T, RecvTimeoutError> {
        let got = self
            .poll_window(rx, direct)
            .unwrap_or_else(|| rx.recv_timeout(idle));
        if let Ok(item) = &got {
            self.clock.observe((self.stamp)(item));
        }
        got
    }

    /// A frame waiting already, or one taken before or inside the window; `None` to park.
    fn poll_window(
        &mut self,
        rx: &Receiver<T>,
        mut direct: impl FnMut() -> Option<T>,
    ) -> Option<Result<T, RecvTimeoutError>> {
        if let Some(taken) = take(rx) {
            return Some(taken);
        }
        if self.max_half_window_ns == 0 {
            return None;
        }
        let (open, close) = self.clock.window(monotonic_ns(), self.max_half_window_ns)?;
        // A timed park wakes late (timer slack, the hypervisor): 110–190 µs on a 2-core VM. A
        // frame that comes in that lateness would be taken by the wake-up the window is there
        // to spare, so the park ends early by twice the lateness seen.
        let wake_at = open.saturating_sub(2 * self.oversleep_ns);
        let now = monotonic_ns();
        if now < wake_at {
            match rx.recv_timeout(Duration::from_nanos(wake_at - now)) {
                Err(RecvTimeoutError::Timeout) => {
                    let late = monotonic_ns().saturating_sub(wake_at) as i64;
                    let step = (late - self.oversleep_ns as i64) / 8;
                    self.oversleep_ns =
                        (self.oversleep_ns as i64 + step).clamp(0, 1_000_000) as u64;
                }
                done => return Some(done),
            }
        }
        while monotonic_ns() < close {
            if let Some(taken) = take(rx) {
                return Some(taken);
            }
            match direct() {
                Some(item) => return Some(Ok(item)),
                None => std::thread::yield_now(),
            }
        }
        None
    }
}

/// The frame in the slot, or that the sending side is gone; `None` while the slot is empty.
fn take<T>(rx: &Receiver<T>) -> Option<Result<T, RecvTimeoutError>> {
    match rx.try_recv() {
        Ok(item) => Some(Ok(item)),
        Err(TryRecvError::Disconnected) => Some(Err(RecvTimeoutError::Disconnected)),
        Err(TryRecvError::Empty) => None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;

    fn clock_at(period: u64, n: u64) -> ArrivalClock {
        let mut c = ArrivalClock::default();
        for i in 0..n {
            c.observe(1_000 * MS + i * period);
        }
        c
    }

    #[test]
    fn the_period_is_learnt_after_a_few_arrivals() {
        assert_eq!(clock_at(100 * MS, 3).period_ns(), None);
        let c = clock_at(100 * MS, 4);
        assert_eq!(c.period_ns(), Some(100e6));
        // A steady rate has no jitter: the least window.
        assert_eq!(c.half_window_ns(1_000_000), Some(MIN_HALF_WINDOW_NS));
    }

    #[test]
    fn one_skipped_frame_or_stall_moves_the_period_little() {
        let mut c = clock_at(100 * MS, 20);
        let last = 1_000 * MS + 19 * 100 * MS;
        c.observe(last + 200 * MS); // one frame skipped
        let p = c.period_ns().unwrap();
        assert!((100e6..=113e6).contains(&p), "{p}");
        c.observe(last + 200 * MS + 60_000 * MS); // a minute's stall
        let p = c.period_ns().unwrap();
        assert!(p <= 130e6, "{p}");
    }

    #[test]
    fn a_new_rate_is_learnt() {
        let mut c = clock_at(100 * MS, 20);
        let mut t = 1_000 * MS + 19 * 100 * MS;
        for _ in 0..80 {
            t += 250 * MS;
            c.observe(t);
        }
        let p = c.period_ns().unwrap();
        assert!((p - 250e6).abs() < 1e6, "{p}");
    }

    #[test]
    fn jitter_widens_the_window_up_to_its_bounds() {
        let mut c = ArrivalClock::default();
        let mut t = 0;
        for i in 0..50u64 {
            t += 100 * MS + if i % 2 == 0 { 0 } else { 200_000 };
            c.observe(t);
        }
        let w = c.half_window_ns(1_000_000).unwrap();
        assert!(w > MIN_HALF_WINDOW_NS && w < 1_000_000, "{w}");
        let mut wild = ArrivalClock::default();
        let mut t = 0;
        for i in 0..50u64 {
            t += if i % 2 == 0 { 60 * MS } else { 100 * MS };
            wild.observe(t);
        }
        assert_eq!(wild.half_window_ns(1_000_000), Some(1_000_000));
        assert_eq!(wild.half_window_ns(300_000), Some(300_000));
        // Never more than a 32nd of a short period.
        assert_eq!(
            clock_at(1_600_000, 10).half_window_ns(1_000_000),
            Some(50_000)
        );
    }

    #[test]
    fn the_window_is_around_the_next_slot_not_yet_closed() {
        let c = clock_at(100 * MS, 10);
        let last = 1_000 * MS + 9 * 100 * MS;
        let half = MIN_HALF_WINDOW_NS;
        let next = last + 100 * MS;
        assert_eq!(c.window(last + MS, MS), Some((next - half, next + half)));
        // Inside the window: still that window.
        assert_eq!(c.window(next, MS), Some((next - half, next + half)));
        // After it closed (the frame was skipped): the one after.
        let after = next + 100 * MS;
        assert_eq!(
            c.window(next + half, MS),
            Some((after - half, after + half))
        );
        assert_eq!(clock_at(100 * MS, 3).window(last, MS), None);
    }

    #[test]
    fn while_polling_a_frame_is_taken_directly_and_the_slot_goes_first() {
        let (tx, rx) = crossbeam_channel::bounded::<u64>(1);
        let mut wait = FrameWait::new(|t: &u64| *t, 1000);
        // Learn a 2 ms period through the slot.
        for _ in 0..6 {
            std::thread::sleep(Duration::from_millis(2));
            tx.send(monotonic_ns()).expect("the receiver is alive");
            wait.recv(&rx, Duration::from_millis(500), || None)
                .expect("a frame in the slot");
        }
        assert!(wait.clock.period_ns().is_some());
        // The next frame comes only from the direct source: taken in the window.
        let mut asked = 0;
        let got = wait.recv(&rx, Duration::from_millis(50), || {
            asked += 1;
            Some(monotonic_ns())
        });
        assert!(got.is_ok() && asked == 1, "{got:?}, asked {asked}");
        // A frame in the slot is older: taken without asking the direct source.
        tx.send(7).expect("the receiver is alive");
        let got = wait.recv(&rx, Duration::from_millis(50), || -> Option<u64> {
            panic!("asked with a frame in the slot")
        });
        assert_eq!(got, Ok(7));
        // Parked (no window), the direct source is never asked.
        let mut parked = FrameWait::new(|t: &u64| *t, 0);
        let got = parked.recv(&rx, Duration::from_millis(5), || -> Option<u64> {
            panic!("asked while parked")
        });
        assert_eq!(got, Err(RecvTimeoutError::Timeout));
    }

    #[test]
    fn frames_pass_in_order_through_the_slot_and_the_end_is_seen() {
        for poll_window_us in [0, 1000] {
            let (tx, rx) = crossbeam_channel::bounded::<u64>(1);
            let sender = std::thread::spawn(move || {
                for _ in 0..20 {
                    std::thread::sleep(Duration::from_millis(2));
                    tx.send(monotonic_ns()).expect("the receiver is alive");
                }
            });
            let mut wait = FrameWait::new(|t: &u64| *t, poll_window_us);
            let mut got = Vec::new();
            loop {
                match wait.recv(&rx, Duration::from_millis(500), || None) {
                    Ok(t) => got.push(t),
                    Err(RecvTimeoutError::Timeout) => panic!("a frame was lost"),
                    Err(RecvTimeoutError::Disconnected) => break,
                }
            }
            sender.join().expect("the sender ends");
            assert_eq!(got.len(), 20);
            assert!(got.windows(2).all(|w| w[0] < w[1]));
            assert!(wait.clock.period_ns().is_some());
        }
    }
}
