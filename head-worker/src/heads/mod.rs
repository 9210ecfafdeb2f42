//! One file per head kind.

pub mod action;
pub mod affordance;
pub mod checksum;
pub mod flow;
pub mod mot;
pub mod progress;
pub mod small;
pub mod text_context;
pub mod torch_randn;
