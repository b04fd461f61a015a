//! The learner process: samples batches from the replay server, trains AL-SAC, SAC or TD3 on
//! the networks of `alsac_common::nets`, checkpoints and broadcasts weights. (The networks
//! exist; the algorithms and the process are issue 5's remaining work.)
#![warn(missing_docs)]
