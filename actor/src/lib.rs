//! The actor: the Panda tracking environment ([`sim`]) and the actor process ([`process`]) that
//! steps it with the newest policy and publishes transitions.
#![warn(missing_docs)]

pub mod cli;
pub mod ledger;
pub mod onpolicy;
pub mod process;
pub mod sim;
