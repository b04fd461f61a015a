//! Two hosts on one machine: two network namespaces joined by a veth pair, and a way to run a
//! command on either host in a mount namespace of its own with a private `/dev/shm` and
//! `/tmp/iceoryx2` (where iceoryx2 keeps all its files), so that no shared memory joins the two
//! hosts and the only path between them is the network. `alsac bench hosts` and the end-to-end
//! tests of remote actors use it. The addresses (192.0.2.0/24, TEST-NET-1) exist only inside
//! the namespaces, which are removed when [`Hosts`] is dropped. It needs root and `ip`; where
//! either is missing, [`Hosts::create`] says so.
//!
//! A namespace's name carries the creating process's pid and a count within it
//! (`alsac-l<tag><pid>-<k>`), so two [`Hosts`] of one process (tests run as threads of one
//! binary) never share a namespace, and a process killed before its drop (a test stopped by a
//! timeout, an interrupted bench) leaves names that [`Hosts::create`] recognises and removes
//! the next time: those whose pid no longer runs.

use std::ffi::OsStr;
use std::path::Path;
use std::process::Command;
use std::sync::atomic::{AtomicU32, Ordering};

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

/// How many [`Hosts`] this process has created: the `<k>` of their names.
static CREATED: AtomicU32 = AtomicU32::new(0);

/// The pid in a namespace name of [`Hosts`] (`alsac-l<tag><pid>-<k>` or `alsac-a...`), if it
/// is one.
fn pid_of_namespace(name: &str) -> Option<u32> {
    let rest = name
        .strip_prefix("alsac-l")
        .or_else(|| name.strip_prefix("alsac-a"))?;
    let rest = rest.trim_start_matches(|c: char| c.is_ascii_lowercase());
    let (pid, k) = rest.split_once('-')?;
    let digits = |s: &str| !s.is_empty() && s.bytes().all(|b| b.is_ascii_digit());
    if !digits(pid) || !digits(k) {
        return None;
    }
    pid.parse().ok()
}

/// Removes the namespaces of [`Hosts`] whose creating process no longer runs, and returns
/// their names.
pub fn remove_stale() -> Vec<String> {
    let Ok(out) = Command::new("ip").args(["netns", "list"]).output() else {
        return Vec::new();
    };
    let mut removed = Vec::new();
    for line in String::from_utf8_lossy(&out.stdout).lines() {
        // `ip netns list` prints `NAME` or `NAME (id: N)`.
        let Some(name) = line.split_whitespace().next() else {
            continue;
        };
        let Some(pid) = pid_of_namespace(name) else {
            continue;
        };
        if !Path::new(&format!("/proc/{pid}")).exists() && ip(&["netns", "del", name]).is_ok() {
            removed.push(name.to_string());
        }
    }
    removed
}

impl Hosts {
    /// The two hosts, named after `tag` (a few lowercase letters), this process and a count within it, or why they
    /// cannot be made here. First removes what killed processes left ([`remove_stale`]).
    pub fn create(tag: &str) -> Result<Self, String> {
        remove_stale();
        let pid = std::process::id();
        let k = CREATED.fetch_add(1, Ordering::Relaxed);
        // The veth ends are made inside the namespaces, so their names need not be unique;
        // they must fit Linux's 15 bytes.
        let n = pid % 100_000;
        let (vl, va) = (format!("al{tag}{n}"), format!("aa{tag}{n}"));
        let hosts = Self {
            learner: format!("alsac-l{tag}{pid}-{k}"),
            actor: format!("alsac-a{tag}{pid}-{k}"),
            learner_dev: vl.clone(),
        };
        // A namespace of this name can only be left by a dead process that had this pid.
        let _ = ip(&["netns", "del", &hosts.learner]);
        let _ = ip(&["netns", "del", &hosts.actor]);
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

#[cfg(test)]
mod tests {
    use super::pid_of_namespace;

    #[test]
    fn only_the_names_hosts_gives_carry_a_pid() {
        assert_eq!(pid_of_namespace("alsac-ls4242-0"), Some(4242));
        assert_eq!(pid_of_namespace("alsac-ab17-12"), Some(17));
        for other in [
            "alsac-ls4242",
            "alsac-ls-0",
            "alsac-lsx4242-",
            "alsac-x4242-0",
            "blue-ls4242-0",
            "alsac-ls42a-0",
            "alsac-ls42-0b",
        ] {
            assert_eq!(pid_of_namespace(other), None, "{other}");
        }
    }
}
