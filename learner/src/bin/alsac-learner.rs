//! `alsac-learner`: the learner process (started by `alsac train`); prints its report as JSON.

use alsac_learner::cli::{run, LearnerArgs};
use anyhow::Result;
use clap::Parser;

#[derive(Debug, Parser)]
#[command(name = "alsac-learner", about = "The alsac learner")]
struct Cmd {
    #[command(flatten)]
    args: LearnerArgs,
}

fn main() -> Result<()> {
    let report = run(&Cmd::parse().args)?;
    println!("{}", serde_json::to_string(&report)?);
    Ok(())
}
