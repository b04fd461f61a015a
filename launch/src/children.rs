//! The launcher's children as hidden subcommands of `alsac` itself (`alsac child-replay`,
//! `child-learner`, `child-actor`), so that `cargo run -p alsac-launch -- train` needs no
//! other package's binary and a child can never be a stale build of another version. They
//! take the same arguments as `alsac-replay`, `alsac-learner` and `alsac-actor` (each
//! process's `cli::…Args`) and call the same `cli::run`; here they only name the process by
//! its role and print its report as JSON. The learner host's bridge command line is built
//! here once for the two launchers that start it.

use std::ffi::OsString;
use std::path::Path;

use alsac_actor::cli::ActorArgs;
use alsac_bridge::cli::BridgeArgs;
use alsac_learner::cli::LearnerArgs;
use alsac_replay::cli::ReplayArgs;
use anyhow::Result;

/// Names this process `name` in `/proc/self/comm` (what `top`, `ps -e` and `pgrep` show;
/// the kernel keeps 15 bytes), so that a child is found by its role.
pub fn name_process(name: &str) {
    let mut bytes: Vec<u8> = name.bytes().filter(|b| *b != 0).take(15).collect();
    bytes.push(0);
    // SAFETY: PR_SET_NAME reads a NUL-terminated string of at most 16 bytes, which `bytes` is.
    unsafe {
        libc::prctl(libc::PR_SET_NAME, bytes.as_ptr() as libc::c_ulong, 0, 0, 0);
    }
}

/// The replay server.
pub fn replay(args: &ReplayArgs) -> Result<()> {
    name_process("alsac-replay");
    let report = alsac_replay::cli::run(args)?;
    println!("{}", serde_json::to_string(&report)?);
    Ok(())
}

/// The learner.
pub fn learner(args: &LearnerArgs) -> Result<()> {
    name_process("alsac-learner");
    let report = alsac_learner::cli::run(args)?;
    println!("{}", serde_json::to_string(&report)?);
    Ok(())
}

/// One actor.
pub fn actor(args: &ActorArgs) -> Result<()> {
    name_process(&format!("alsac-actor-{}", args.actor));
    let report = alsac_actor::cli::run(args)?;
    println!("{}", serde_json::to_string(&report)?);
    Ok(())
}

/// The bridge to other hosts (either side).
pub fn bridge(args: &BridgeArgs) -> Result<()> {
    name_process("alsac-bridge");
    let report = alsac_bridge::cli::run(args)?;
    println!("{}", serde_json::to_string(&report)?);
    Ok(())
}

/// The command line of a learner host's bridge: `base` is `[alsac, "listen", the process
/// arguments...]` as the caller builds every child's, and becomes `alsac child-bridge listen
/// ... --endpoint E --hosts-file F` (`train` and `bench system` start it alike).
pub(crate) fn listen_bridge_command(
    mut base: Vec<OsString>,
    endpoint: &str,
    hosts_file: &Path,
) -> Vec<OsString> {
    base.insert(1, OsString::from("child-bridge"));
    base.extend([
        OsString::from("--endpoint"),
        OsString::from(endpoint),
        OsString::from("--hosts-file"),
        hosts_file.as_os_str().to_owned(),
    ]);
    base
}
