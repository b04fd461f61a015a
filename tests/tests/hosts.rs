//! Actors on another host (issue 18), with real processes and a real network stack on one
//! machine: two network namespaces joined by a veth pair, each host in its own mount namespace
//! with a private `/dev/shm` and `/tmp`, so the only path between them is the network. The
//! addresses (192.0.2.0/24, TEST-NET-1) exist only inside the namespaces the test creates,
//! which are removed at the end. Where namespaces cannot be created (not root, no `ip`), the
//! test says so on stderr and does nothing else.

use std::path::PathBuf;
use std::process::Command;
use std::time::Duration;

use alsac_tests::run::{read, u};
use alsac_tests::{alsac, Proc};
use anyhow::{bail, Context, Result};
use serde_json::Value;

const LEARNER_ADDR: &str = "192.0.2.1";
const ACTOR_ADDR: &str = "192.0.2.2";

/// Two namespaces and the veth pair between them; removed when dropped.
struct Hosts {
    learner: String,
    actor: String,
}

fn ip(args: &[&str]) -> Result<()> {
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
    /// The two hosts, or why they cannot be made here.
    fn create(tag: &str) -> Result<Self, String> {
        let n = std::process::id() % 100_000;
        let hosts = Self {
            learner: format!("alsac-l{tag}{n}"),
            actor: format!("alsac-a{tag}{n}"),
        };
        let (vl, va) = (format!("al{tag}{n}"), format!("aa{tag}{n}"));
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

    /// `alsac ARGS` on host `ns`, with a private /dev/shm and /tmp.
    fn alsac(&self, ns: &str, args: &[&str]) -> Result<Proc> {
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
            "mount -t tmpfs alsac-shm /dev/shm && mount -t tmpfs alsac-tmp /tmp && exec \"$@\"",
            "sh",
        ])
        .arg(alsac()?)
        .args(args);
        Proc::spawn(cmd)
    }
}

impl Drop for Hosts {
    fn drop(&mut self) {
        // Deleting a namespace removes its end of the veth pair, and so the pair.
        let _ = ip(&["netns", "del", &self.learner]);
        let _ = ip(&["netns", "del", &self.actor]);
    }
}

/// A run directory outside /tmp (each host's /tmp is its own).
fn scratch(name: &str) -> PathBuf {
    let d = PathBuf::from(env!("CARGO_TARGET_TMPDIR"))
        .join(format!("hosts-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).expect("scratch dir");
    d
}

fn finish(p: &mut Proc, what: &str, timeout: Duration) -> Result<Value> {
    let v = p
        .json(timeout)
        .with_context(|| format!("{what}'s outcome line"))?;
    let code = p.wait(Duration::from_secs(60))?;
    if code != Some(0) {
        bail!("{what} exited with {code:?}");
    }
    Ok(v)
}

#[test]
fn remote_actors_feed_the_learner_and_every_published_transition_arrives() -> Result<()> {
    let hosts = match Hosts::create("s") {
        Ok(h) => h,
        Err(why) => {
            eprintln!("SKIPPED remote_actors_feed_the_learner...: cannot create network namespaces here: {why}");
            return Ok(());
        }
    };
    let root = scratch("smoke");
    let (learner_dir, actor_dir) = (root.join("learner"), root.join("actor-host"));
    let smoke = alsac_tests::run::smoke_config();
    let endpoint = format!("tcp/{LEARNER_ADDR}:7447");
    // The learner host runs no actor of its own: every transition it learns from is remote.
    let mut learner = hosts.alsac(
        &hosts.learner,
        &[
            "train",
            "--config",
            &smoke.to_string_lossy(),
            "--actors",
            "0",
            "--episodes",
            "60",
            "--listen",
            &endpoint,
            "--remote-actors",
            "2",
            "--run-dir",
            &learner_dir.to_string_lossy(),
        ],
    )?;
    let mut actor_host = hosts.alsac(
        &hosts.actor,
        &[
            "actors",
            "--connect",
            &endpoint,
            "--actors",
            "2",
            "--name",
            "host-b",
            "--run-dir",
            &actor_dir.to_string_lossy(),
            "--patience-secs",
            "60",
        ],
    )?;
    let run = finish(&mut learner, "the learner host", Duration::from_secs(300))
        .with_context(|| read(&learner_dir.join("logs/bridge.log")))?;
    let host = finish(&mut actor_host, "the actor host", Duration::from_secs(120))
        .with_context(|| read(&actor_dir.join("logs/bridge.log")))?;

    assert!(u(&run, &["episodes"]) >= 60, "{run}");
    assert!(
        u(&run, &["learner", "updates"]) > 0,
        "the learner trained on remote transitions: {run}"
    );
    assert_eq!(host["stopped_by_learner"], true, "{host}");
    assert_eq!(host["actor_ids"], serde_json::json!([0, 1]), "{host}");
    let sent = &host["bridge"];
    assert_eq!(u(sent, &["unacknowledged_at_exit"]), 0, "{sent}");
    assert_eq!(u(sent, &["rejected"]), 0, "{sent}");
    assert_eq!(sent["done_acknowledged"], true, "{sent}");
    let got = &run["bridge"];
    assert_eq!(u(got, &["rejected"]), 0, "{got}");
    // Published = received, per actor: each remote actor's ledger against what the learner
    // host's bridge stored for it.
    let mut total = 0;
    for a in [0u32, 1] {
        let ledger = alsac_actor::ledger::read(&actor_dir.join(format!("ledger/actor-{a}.bin")))?;
        let stored = u(got, &["transitions_stored", &a.to_string()]);
        assert!(ledger.published > 0, "actor {a} published nothing");
        assert_eq!(ledger.uncertain, 0);
        assert_eq!(
            stored, ledger.published,
            "actor {a}: published {} on the actor host, stored {stored} on the learner host",
            ledger.published
        );
        total += stored;
    }
    assert_eq!(total, u(sent, &["transitions_sent"]), "{sent}");
    let _ = std::fs::remove_dir_all(&root);
    Ok(())
}
