//! The hand-off from the hub's receive thread to its compute thread, alone: a sender thread
//! woken by a timer at a steady rate stamps an item, puts it in a one-slot crossbeam channel,
//! signals it (as the frames' event does) and yields, as `receive_frames` does; the receiver
//! takes it through `FrameWait`, parked until the signal (`poll_window_us = 0`) or polling in its
//! window (1000), with both threads on one core or on two. Prints the time from stamp to take,
//! p50 / p90 / p99 in µs, and how many items came.
//!
//!     cargo run --release -p hub-worker --example handoff_latency [RATE_HZ] [ITEMS]
//!
//! (default 50 Hz, 300 items per case; the two-core cases need a second core).

use crossbeam_channel::{Receiver, RecvTimeoutError};
use hub_worker::handoff::{try_slot, FrameSource, FrameWait, Look};
use std::time::Duration;
use wam_runtime::clock::monotonic_ns;
use wam_runtime::process::{available_cores, pin_to_cores};

fn percentiles(mut v: Vec<u64>) -> String {
    if v.is_empty() {
        return "none taken".into();
    }
    v.sort_unstable();
    let at = |q: f64| v[((v.len() - 1) as f64 * q) as usize] as f64 / 1e3;
    format!("{:7.1} {:7.1} {:7.1}", at(0.5), at(0.9), at(0.99))
}

/// The slot, and a park that the sender's signal ends.
struct Slot {
    rx: Receiver<u64>,
    signal: Receiver<()>,
}

impl FrameSource<u64> for Slot {
    fn slot(&mut self) -> Option<Result<u64, RecvTimeoutError>> {
        try_slot(&self.rx)
    }
    fn look(&mut self) -> Look<u64> {
        Look::Empty
    }
    fn park(&mut self, d: Duration) {
        // Ends with the signal, a timeout or the sender gone (the slot then says so).
        let _ = self.signal.recv_timeout(d);
    }
}

fn case(sender_core: usize, receiver_core: usize, poll_window_us: u64, rate_hz: f64, n: usize) {
    let (tx, rx) = crossbeam_channel::bounded::<u64>(1);
    let (signal_tx, signal) = crossbeam_channel::bounded::<()>(16);
    let receiver = std::thread::spawn(move || {
        let _ = pin_to_cores(&[receiver_core]);
        let mut wait = FrameWait::new(|t: &u64| *t, poll_window_us, None);
        let mut source = Slot { rx, signal };
        let mut taken = Vec::with_capacity(n);
        while let Ok(t) = wait.recv(&mut source, Duration::from_secs(1)) {
            taken.push(monotonic_ns() - t);
        }
        taken
    });
    let _ = pin_to_cores(&[sender_core]);
    let period = Duration::from_secs_f64(1.0 / rate_hz);
    let start = std::time::Instant::now();
    for k in 1..=n as u32 {
        if let Some(left) = (start + period * k).checked_duration_since(std::time::Instant::now()) {
            std::thread::sleep(left);
        }
        if tx.send(monotonic_ns()).is_err() {
            break;
        }
        let _ = signal_tx.try_send(());
        std::thread::yield_now();
    }
    drop(tx);
    drop(signal_tx);
    let taken = receiver.join().unwrap_or_default();
    let place = if sender_core == receiver_core {
        "one core"
    } else {
        "two cores"
    };
    let how = if poll_window_us == 0 {
        "parked"
    } else {
        "polling"
    };
    println!(
        "{place:>9}, {how:>7}: {}   ({} of {n})",
        percentiles(taken.clone()),
        taken.len()
    );
}

fn main() {
    let mut args = std::env::args().skip(1);
    let rate_hz: f64 = args.next().and_then(|a| a.parse().ok()).unwrap_or(50.0);
    let n: usize = args.next().and_then(|a| a.parse().ok()).unwrap_or(300);
    let cores = available_cores();
    let first = cores.first().copied().unwrap_or(0);
    println!("hand-off latency at {rate_hz} Hz, µs:       p50     p90     p99");
    for window in [0, 1000] {
        case(first, first, window, rate_hz, n);
        if let Some(&second) = cores.get(1) {
            case(first, second, window, rate_hz, n);
        }
    }
}
