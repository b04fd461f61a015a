//! End-to-end scenarios against the real binaries, one module per area.

mod await_weights;
mod experiment;
mod hosts;
mod hosts_harness;
mod hosts_ppo;
mod hosts_tls;
mod modules;
mod ppo;
mod replay;
mod soak;
mod system;
mod transport;
