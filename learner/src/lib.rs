//! The learner: the learning algorithms on the networks of `alsac_common::nets` (SAC today;
//! TD3, checkpoints and the learner process are issue 5's remaining work).
#![warn(missing_docs)]

pub mod sac;
