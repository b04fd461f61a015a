//! `alsac-replay`: the replay server process (started by `alsac train`); prints its report as
//! JSON.

use alsac_replay::cli::{run, ReplayArgs};
use anyhow::Result;
use clap::Parser;

#[derive(Debug, Parser)]
#[command(name = "alsac-replay", about = "The alsac replay server")]
struct Cmd {
    #[command(flatten)]
    args: ReplayArgs,
}

fn main() -> Result<()> {
    let report = run(&Cmd::parse().args)?;
    println!("{}", serde_json::to_string(&report)?);
    Ok(())
}
