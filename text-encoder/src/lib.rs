//! Instructions as text (docs/design.md §10): UMT5's tokenizer as Wan and Fast-WAM call it
//! ([`tokenizer`]) and a prompt's text context from it and `models::umt5`, written as
//! Fast-WAM's prompt-cache file ([`prompt`]), and the pipeline's text-encoder process that hands
//! it to the hub over shared memory ([`online`]).

pub mod online;
pub mod prompt;
pub mod tokenizer;
