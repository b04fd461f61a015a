//! `alsac-bridge`: the cross-host bridge as its own binary (the launcher runs the same code as
//! `alsac child-bridge`).

use alsac_bridge::cli::{run, BridgeArgs};
use clap::Parser;

#[derive(Debug, Parser)]
#[command(
    name = "alsac-bridge",
    about = "alsac's cross-host bridge (zenoh <-> iceoryx2)"
)]
struct Cli {
    #[command(flatten)]
    args: BridgeArgs,
}

fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    let report = run(&cli.args)?;
    println!("{}", serde_json::to_string(&report)?);
    Ok(())
}
