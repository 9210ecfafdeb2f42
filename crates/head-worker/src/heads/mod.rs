//! One file per head kind.

pub mod checksum;
