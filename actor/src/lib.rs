//! The actor process: steps a vector of Panda environments with the latest policy and
//! publishes transitions and episode summaries. (Built by the environment and actor issues;
//! this crate holds no code yet.)
#![warn(missing_docs)]
