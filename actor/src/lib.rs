//! The actor: the Panda tracking environment ([`sim`]) and, later, the actor process that steps
//! it with the latest policy and publishes transitions.
#![warn(missing_docs)]

pub mod sim;
