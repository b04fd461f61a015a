//! `alsac-actor`: one actor process (started by `alsac train`); prints its report as JSON.

use alsac_actor::cli::{run, ActorArgs};
use anyhow::Result;
use clap::Parser;

#[derive(Debug, Parser)]
#[command(name = "alsac-actor", about = "An alsac actor")]
struct Cmd {
    #[command(flatten)]
    args: ActorArgs,
}

fn main() -> Result<()> {
    let report = run(&Cmd::parse().args)?;
    println!("{}", serde_json::to_string(&report)?);
    Ok(())
}
