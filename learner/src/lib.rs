//! The learner process: samples batches from the replay server, trains AL-SAC, SAC or TD3,
//! checkpoints and broadcasts weights. (Built by the learner issue; no code yet.)
#![warn(missing_docs)]
