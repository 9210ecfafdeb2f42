//! Frame sources and the fixed-rate schedule of the producer.

pub mod source;
pub mod schedule;
