//! Frame sources and the fixed-rate schedule of the producer.

pub mod images;
pub mod schedule;
pub mod source;
