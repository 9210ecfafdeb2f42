//! Math shared by the hub and the docked heads (DESIGN §4): linear layers via faer, norms,
//! RoPE 1D/3D, attention, modulation, the timestep embedding, the safetensors weight store and
//! the seeded init.
//!
//! Not built yet: the model arrives with issue 3 (the Wan2.2 hub). Until then the hub's only KV
//! source is `synthetic`, and asking for `source = "model"` fails with an error that says so.
