//! One file per head kind.

pub mod action;
pub mod affordance;
pub mod checksum;
pub mod mot;
pub mod progress;
pub mod sampling;
pub mod small;
