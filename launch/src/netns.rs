//! Two hosts on one machine: two network namespaces joined by a veth pair, and a way to run a
//! command on either host in a mount namespace of its own with a private `/dev/shm` and
//! `/tmp/iceoryx2` (where iceoryx2 keeps all its files), so that no shared memory joins the two
//! hosts and the only path between them is the network. `alsac bench hosts` and the end-to-end
//! tests of remote actors use it. The addresses (192.0.2.0/24, TEST-NET-1) exist only inside
//! the namespaces, which are removed when [`Hosts`] is dropped. It needs root and `ip`; where
//! either is missing, [`Hosts::create`] says so.

use std::ffi::OsStr;
use std::process::Command;

use anyhow::{bail, Context, Result};

/// The learner host's address on the veth pair.
pub const LEARNER_ADDR: &str = "192.0.2.1";
/// The actor host's address.
pub const ACTOR_ADDR: &str = "192.0.2.2";

/// Two namespaces and the veth pair between them; removed when dropped.
#[derive(Debug)]
pub struct Hosts {
    /// The learner host's namespace.
    pub learner: String,
    /// The actor host's namespace.
    pub actor: String,
    /// The learner host's end of the veth pair.
    pub learner_dev: String,
}

/// Runs `ip ARGS`, failing with its stderr.
pub fn ip(args: &[&str]) -> Result<()> {
    let out = Command::new("ip")
        .args(args)
        .output()
        .context("running ip")?;
    if !out.status.success() {
        bail!(
            "ip {}: {}",
            args.join(" "),
            String::from_utf8_lossy(&out.stderr).trim()
        );
    }
    Ok(())
}

impl Hosts {
    /// The two hosts, named after `tag` and this process, or why they cannot be made here.
    pub fn create(tag: &str) -> Result<Self, String> {
        let n = std::process::id() % 100_000;
        let (vl, va) = (format!("al{tag}{n}"), format!("aa{tag}{n}"));
        let hosts = Self {
            learner: format!("alsac-l{tag}{n}"),
            actor: format!("alsac-a{tag}{n}"),
            learner_dev: vl.clone(),
        };
        let steps: Vec<Vec<&str>> = vec![
            vec!["netns", "add", &hosts.learner],
            vec!["netns", "add", &hosts.actor],
            vec![
                "link",
                "add",
                &vl,
                "netns",
                &hosts.learner,
                "type",
                "veth",
                "peer",
                "name",
                &va,
                "netns",
                &hosts.actor,
            ],
        ];
        for s in &steps {
            ip(s).map_err(|e| e.to_string())?;
        }
        let la = format!("{LEARNER_ADDR}/24");
        let aa = format!("{ACTOR_ADDR}/24");
        for (ns, dev, addr) in [(&hosts.learner, &vl, &la), (&hosts.actor, &va, &aa)] {
            for s in [
                vec!["-n", ns, "addr", "add", addr, "dev", dev],
                vec!["-n", ns, "link", "set", dev, "up"],
                vec!["-n", ns, "link", "set", "lo", "up"],
            ] {
                ip(&s).map_err(|e| e.to_string())?;
            }
        }
        Ok(hosts)
    }

    /// `program ARGS` on host `ns`, with a private /dev/shm and /tmp/iceoryx2. The command
    /// execs through `ip netns exec`, `unshare` and `sh`, so the child's pid is `program`'s.
    pub fn command(&self, ns: &str, program: impl AsRef<OsStr>) -> Command {
        let mut cmd = Command::new("ip");
        cmd.args([
            "netns",
            "exec",
            ns,
            "unshare",
            "--mount",
            "--propagation",
            "private",
        ])
        .args([
            "sh",
            "-c",
            "mkdir -p /tmp/iceoryx2 && mount -t tmpfs alsac-shm /dev/shm && mount -t tmpfs alsac-ipc /tmp/iceoryx2 && exec \"$@\"",
            "sh",
        ])
        .arg(program);
        cmd
    }
}

impl Drop for Hosts {
    fn drop(&mut self) {
        // Deleting a namespace removes its end of the veth pair, and so the pair.
        let _ = ip(&["netns", "del", &self.learner]);
        let _ = ip(&["netns", "del", &self.actor]);
    }
}
