//! The producer: frame sources, the fixed-rate schedule, and the `producer serve` process.
//!
//! - [`source`], [`images`]: the synthetic observations, and camera frames from image files;
//! - [`pillow`]: Pillow's bilinear resize, crop and rotation, bit for bit;
//! - [`schedule`]: when each frame is intended, and the lead it is written ahead by;
//! - [`replay`]: the frames of a recording (`--replay`);
//! - [`plan`]: one run's numbers (frame count, size, header, rate, injected faults);
//! - [`publish`]: the frames channel, writing and sending each frame on the schedule;
//! - [`sink`]: every head's outputs, timed and counted;
//! - [`serve`]: the process from start to report, with its arguments and errors.

pub mod images;
pub mod pillow;
pub mod plan;
pub mod publish;
pub mod replay;
pub mod schedule;
pub mod serve;
pub mod sink;
pub mod source;
