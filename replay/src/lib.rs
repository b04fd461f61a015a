//! The replay server: sequence-aware storage, samplers, rate limiter and snapshots, served
//! over shared memory. (Built by the replay issue; no code yet.)
#![warn(missing_docs)]
