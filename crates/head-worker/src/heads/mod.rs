//! One file per head kind.

pub mod action;
pub mod checksum;
