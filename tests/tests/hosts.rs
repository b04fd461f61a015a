//! Actors on another host (issue 18), with real processes and a real network stack on one
//! machine: two network namespaces joined by a veth pair, each host in its own mount namespace
//! with a private `/dev/shm` and `/tmp/iceoryx2` (where iceoryx2 keeps all its files), so no
//! shared memory or iceoryx2 file joins them and the only path between them is the network.
//! The rest of `/tmp` stays shared: the binary and the run folders may live there (a clone
//! under `/tmp`), and neither host reads the other's folder. The
//! addresses (192.0.2.0/24, TEST-NET-1) exist only inside the namespaces the test creates,
//! which are removed at the end. Where namespaces cannot be created (not root, no `ip`), the
//! test says so on stderr and does nothing else. The first test also kills the learner host's
//! bridge mid-run: its restarted process keeps the run's counts and de-duplication.

use std::path::{Path, PathBuf};
use std::time::Duration;

use alsac_tests::run::{pid_of, read, sigkill, u, wait_for};
use alsac_tests::{alsac, Proc};
use anyhow::{bail, Context, Result};
use serde_json::Value;

use alsac_launch::netns::{ip, Hosts, LEARNER_ADDR};

/// `alsac ARGS` on a host of [`Hosts`], and the two hosts' commands every test starts with.
pub(crate) trait HostsExt {
    fn alsac(&self, ns: &str, args: &[&str]) -> Result<Proc>;

    /// `alsac train --config CONFIG --actors 0 --episodes N --listen ENDPOINT --remote-actors 2
    /// --run-dir DIR EXTRA..` on the learner host: no actor of its own, so every transition it
    /// learns from is remote.
    fn learner_host(
        &self,
        config: &Path,
        episodes: u32,
        endpoint: &str,
        run_dir: &Path,
        extra: &[&str],
    ) -> Result<Proc>;

    /// `alsac actors --connect ENDPOINT --actors 2 --name NAME --run-dir DIR EXTRA..` on the
    /// actor host.
    fn actor_host(
        &self,
        endpoint: &str,
        name: &str,
        run_dir: &Path,
        extra: &[&str],
    ) -> Result<Proc>;
}

impl HostsExt for Hosts {
    fn alsac(&self, ns: &str, args: &[&str]) -> Result<Proc> {
        let mut cmd = self.command(ns, alsac()?);
        cmd.args(args);
        Proc::spawn(cmd)
    }

    fn learner_host(
        &self,
        config: &Path,
        episodes: u32,
        endpoint: &str,
        run_dir: &Path,
        extra: &[&str],
    ) -> Result<Proc> {
        let (config, episodes, run_dir) = (
            config.to_string_lossy(),
            episodes.to_string(),
            run_dir.to_string_lossy(),
        );
        let mut args = vec![
            "train",
            "--config",
            &config,
            "--actors",
            "0",
            "--episodes",
            &episodes,
            "--listen",
            endpoint,
            "--remote-actors",
            "2",
            "--run-dir",
            &run_dir,
        ];
        args.extend_from_slice(extra);
        self.alsac(&self.learner, &args)
    }

    fn actor_host(
        &self,
        endpoint: &str,
        name: &str,
        run_dir: &Path,
        extra: &[&str],
    ) -> Result<Proc> {
        let run_dir = run_dir.to_string_lossy();
        let mut args = vec![
            "actors",
            "--connect",
            endpoint,
            "--actors",
            "2",
            "--name",
            name,
            "--run-dir",
            &run_dir,
        ];
        args.extend_from_slice(extra);
        self.alsac(&self.actor, &args)
    }
}

/// The two hosts (tag `tag`), or `None` after saying on stderr why `test` is skipped.
pub(crate) fn hosts_or_skip(tag: &str, test: &str) -> Option<Hosts> {
    match Hosts::create(tag) {
        Ok(h) => Some(h),
        Err(why) => {
            eprintln!("SKIPPED {test}: cannot create network namespaces here: {why}");
            None
        }
    }
}

/// A run directory for one test.
pub(crate) fn scratch(name: &str) -> PathBuf {
    let d = PathBuf::from(env!("CARGO_TARGET_TMPDIR"))
        .join(format!("hosts-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).expect("scratch dir");
    d
}

/// Waits for `p`'s outcome line (JSON), then for its exit, which must be clean.
pub(crate) fn finish(p: &mut Proc, what: &str, timeout: Duration) -> Result<Value> {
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
    let Some(hosts) = hosts_or_skip("s", "remote_actors_feed_the_learner...") else {
        return Ok(());
    };
    let root = scratch("smoke");
    let (learner_dir, actor_dir) = (root.join("learner"), root.join("actor-host"));
    let smoke = alsac_tests::run::smoke_config();
    let endpoint = format!("tcp/{LEARNER_ADDR}:7447");
    // The learner host runs no actor of its own: every transition it learns from is remote.
    let mut learner = hosts.learner_host(&smoke, 60, &endpoint, &learner_dir, &[])?;
    let mut actor_host =
        hosts.actor_host(&endpoint, "host-b", &actor_dir, &["--patience-secs", "60"])?;
    // Once batches are stored, the learner host's bridge is killed; the launcher restarts it,
    // and the new process goes on with the run's counts and stored sequence numbers
    // (bridge-stored.json): the batches the actor host sends again are not stored twice, and
    // the report below counts the whole run.
    let stored_file = learner_dir.join("bridge-stored.json");
    let first = wait_for(
        "the learner host's bridge to store a batch",
        Duration::from_secs(120),
        || {
            let state: Value = serde_json::from_str(&read(&stored_file)).ok()?;
            let any = state["transitions"]
                .as_object()?
                .values()
                .any(|v| v.as_u64() > Some(0));
            any.then(|| pid_of(&learner_dir, "bridge")).flatten()
        },
    )?;
    sigkill(first);
    wait_for(
        "the launcher to restart the bridge",
        Duration::from_secs(60),
        || pid_of(&learner_dir, "bridge").filter(|p| *p != first && *p != 0),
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
    // The host's own account (its actors' ledgers and its bridge's) agrees: nothing lost.
    let account = &host["transitions"];
    assert_eq!(u(account, &["published"]), total, "{account}");
    assert_eq!(
        u(account, &["stored"]) + u(account, &["duplicates"]),
        total,
        "{account}"
    );
    assert_eq!(u(account, &["lost_at_most"]), 0, "{account}");
    assert_eq!(u(account, &["in_window"]), 0, "{account}");
    let _ = std::fs::remove_dir_all(&root);
    Ok(())
}

/// `alsac child-bridge probe` on host `ns`: bad input to the run, then weights for 3 s.
fn probe(
    hosts: &Hosts,
    ns: &str,
    endpoint: &str,
    run: &str,
    config: Option<&str>,
) -> Result<Value> {
    let mut args = vec![
        "child-bridge",
        "probe",
        "--endpoint",
        endpoint,
        "--remote-run",
        run,
    ];
    if let Some(c) = config {
        args.extend(["--config", c]);
    }
    let mut p = hosts.alsac(ns, &args)?;
    finish(&mut p, "the probe", Duration::from_secs(120))
}

#[test]
fn a_peer_without_the_credentials_gets_nothing_in_and_no_weights() -> Result<()> {
    let Some(hosts) = hosts_or_skip("c", "a_peer_without_the_credentials...") else {
        return Ok(());
    };
    let root = scratch("auth");
    let (learner_dir, actor_dir) = (root.join("learner"), root.join("actor-host"));
    // The learner host accepts one user; the actor host has its password, the stranger not.
    std::fs::write(root.join("credentials"), "actors:s3cret-pw\n")?;
    std::fs::write(root.join("password"), "s3cret-pw\n")?;
    let smoke = read(&alsac_tests::run::smoke_config());
    let learner_cfg = root.join("learner.toml");
    std::fs::write(
        &learner_cfg,
        format!(
            "{smoke}\n[remote]\ncredentials_file = {:?}\n",
            root.join("credentials")
        ),
    )?;
    let actor_cfg = root.join("actor.toml");
    std::fs::write(
        &actor_cfg,
        format!(
            "[remote]\nuser = \"actors\"\npassword_file = {:?}\n",
            root.join("password")
        ),
    )?;
    let endpoint = format!("tcp/{LEARNER_ADDR}:7447");
    let mut learner = hosts.learner_host(&learner_cfg, 1500, &endpoint, &learner_dir, &[])?;
    let mut actor_host = hosts.actor_host(
        &endpoint,
        "host-b",
        &actor_dir,
        &["--config", &actor_cfg.to_string_lossy()],
    )?;
    let run_id =
        alsac_tests::run::wait_for("the learner host's run id", Duration::from_secs(60), || {
            std::fs::read_to_string(learner_dir.join("run_id"))
                .ok()
                .map(|s| s.trim().to_string())
        })?;
    // Weights are flowing to the actor host before the strangers come.
    alsac_tests::run::wait_for(
        "episodes from the actor host",
        Duration::from_secs(120),
        || {
            read(&learner_dir.join("metrics/episodes.csv"))
                .lines()
                .nth(20)
                .map(|_| ())
        },
    )?;
    let stranger = probe(&hosts, &hosts.actor, &endpoint, &run_id, None)?;
    let insider = probe(
        &hosts,
        &hosts.actor,
        &endpoint,
        &run_id,
        Some(&actor_cfg.to_string_lossy()),
    )?;
    let run = finish(&mut learner, "the learner host", Duration::from_secs(600))?;
    let host = finish(&mut actor_host, "the actor host", Duration::from_secs(120))?;

    // Without the password: no answer to anything, and no weights.
    let answers = stranger["answers"].as_array().context("answers")?;
    assert_eq!(answers.len(), 6, "{stranger}");
    for a in answers {
        assert_eq!(a[1], "none", "a stranger got an answer: {stranger}");
    }
    assert_eq!(u(&stranger, &["weights_received"]), 0, "{stranger}");
    // With it, every bad input is refused by name, and weights arrive.
    for a in insider["answers"].as_array().context("answers")? {
        let text = a[1].as_str().unwrap_or_default();
        assert!(
            text.starts_with("rejected: "),
            "{a} was not rejected: {insider}"
        );
    }
    assert!(u(&insider, &["weights_received"]) > 0, "{insider}");
    // The learner host counted the refusals; nothing bad reached the replay, and what the
    // actor host's actors published is all there.
    let got = &run["bridge"];
    assert!(u(got, &["rejected"]) >= 6, "{got}");
    assert_eq!(u(&run, &["replay", "rejected_non_finite"]), 0, "{run}");
    assert_eq!(host["stopped_by_learner"], true, "{host}");
    let mut published = 0;
    for a in [0u32, 1] {
        let ledger = alsac_actor::ledger::read(&actor_dir.join(format!("ledger/actor-{a}.bin")))?;
        assert_eq!(
            u(got, &["transitions_stored", &a.to_string()]),
            ledger.published
        );
        published += ledger.published;
    }
    assert_eq!(u(&run, &["replay", "inserted"]), published, "{run}");
    let _ = std::fs::remove_dir_all(&root);
    Ok(())
}

fn episodes_in(dir: &std::path::Path) -> usize {
    read(&dir.join("metrics/episodes.csv"))
        .lines()
        .count()
        .saturating_sub(1)
}

#[test]
fn the_link_down_for_10_s_blocks_the_remote_actors_and_loses_nothing() -> Result<()> {
    let Some(hosts) = hosts_or_skip("d", "the_link_down...") else {
        return Ok(());
    };
    let root = scratch("link");
    let (learner_dir, actor_dir) = (root.join("learner"), root.join("actor-host"));
    let smoke = alsac_tests::run::smoke_config();
    let endpoint = format!("tcp/{LEARNER_ADDR}:7447");
    let mut learner = hosts.learner_host(&smoke, 600, &endpoint, &learner_dir, &[])?;
    let mut actor_host = hosts.actor_host(&endpoint, "host-b", &actor_dir, &[])?;
    alsac_tests::run::wait_for("60 episodes", Duration::from_secs(180), || {
        (episodes_in(&learner_dir) >= 60).then_some(())
    })?;
    let published_before = published(&actor_dir);
    ip(&[
        "-n",
        &hosts.learner,
        "link",
        "set",
        &hosts.learner_dev,
        "down",
    ])?;
    // What was on the way when the link went down settles within a few seconds; the
    // remaining six must see no episode cross.
    std::thread::sleep(Duration::from_secs(4));
    let episodes_at_cut = episodes_in(&learner_dir);
    std::thread::sleep(Duration::from_secs(6));
    assert_eq!(
        episodes_in(&learner_dir),
        episodes_at_cut,
        "episodes crossed a link that was down"
    );
    // The remote actors block once the bridge's window and the local queue are full: over
    // the 10 s they publish at most what those hold (how soon they fill depends on the load).
    // Each actor's connection to the bridge has its own queue of transitions_buffer (64)
    // batches (smoke.toml: actor.publish_batch_transitions = 16), each actor holds one in its
    // hand, and the bridge's window holds 16 envelopes of at most 512 transitions
    // (`alsac_bridge::connect::COALESCE_TRANSITIONS`).
    let smoke_batch = 16;
    let buffers = (2 * 64 + 2) * smoke_batch + 16 * 512;
    let grew = published(&actor_dir) - published_before;
    assert!(
        grew <= buffers,
        "the actors published {grew} transitions while the link was down (the buffers hold {buffers})"
    );
    ip(&[
        "-n",
        &hosts.learner,
        "link",
        "set",
        &hosts.learner_dev,
        "up",
    ])?;
    let run = finish(&mut learner, "the learner host", Duration::from_secs(600))
        .with_context(|| read(&learner_dir.join("logs/bridge.log")))?;
    let host = finish(&mut actor_host, "the actor host", Duration::from_secs(120))?;
    assert!(u(&run, &["episodes"]) >= 600, "the run went on: {run}");
    let (got, sent) = (&run["bridge"], &host["bridge"]);
    assert_eq!(u(got, &["rejected"]), 0, "{got}");
    assert_eq!(u(sent, &["unacknowledged_at_exit"]), 0, "{sent}");
    for a in [0u32, 1] {
        let ledger = alsac_actor::ledger::read(&actor_dir.join(format!("ledger/actor-{a}.bin")))?;
        assert_eq!(
            u(got, &["transitions_stored", &a.to_string()]),
            ledger.published,
            "actor {a}: lost or duplicated across the cut: {got} {sent}"
        );
    }
    eprintln!(
        "link down 10 s: resent {}, duplicates {}",
        u(sent, &["resent"]),
        u(sent, &["duplicates"])
    );
    let _ = std::fs::remove_dir_all(&root);
    Ok(())
}

/// Transitions the actor host's actors published so far (their ledgers).
fn published(actor_dir: &std::path::Path) -> u64 {
    [0u32, 1]
        .iter()
        .filter_map(|a| {
            alsac_actor::ledger::read(&actor_dir.join(format!("ledger/actor-{a}.bin"))).ok()
        })
        .map(|l| l.published)
        .sum()
}

#[test]
fn a_killed_actor_host_rejoins_with_its_ids_and_waits_for_a_resumed_learner_host() -> Result<()> {
    let Some(hosts) = hosts_or_skip("k", "a_killed_actor_host...") else {
        return Ok(());
    };
    let root = scratch("rejoin");
    let (learner_dir, actor_dir) = (root.join("learner"), root.join("actor-host"));
    let smoke = alsac_tests::run::smoke_config();
    let endpoint = format!("tcp/{LEARNER_ADDR}:7447");
    let learner_dir_s = learner_dir.to_string_lossy().into_owned();
    let mut learner = hosts.learner_host(&smoke, 500, &endpoint, &learner_dir, &[])?;
    let mut actor_host = hosts.actor_host(&endpoint, "host-b", &actor_dir, &[])?;
    alsac_tests::run::wait_for("40 episodes", Duration::from_secs(180), || {
        (episodes_in(&learner_dir) >= 40).then_some(())
    })?;
    // The actor host dies at once; a new one with the same name gets the same ids back.
    actor_host.kill()?;
    let mut actor_host = hosts.actor_host(&endpoint, "host-b", &actor_dir, &[])?;
    alsac_tests::run::wait_for(
        "episodes of the rejoined host",
        Duration::from_secs(120),
        || (episodes_in(&learner_dir) >= 120).then_some(()),
    )?;
    // The learner host stops on a signal (not at its budget): the actor host waits.
    alsac_tests::run::sigint(learner.pid() as i32);
    let stopped = finish(
        &mut learner,
        "the interrupted learner host",
        Duration::from_secs(120),
    )?;
    assert_eq!(stopped["interrupted"], true, "{stopped}");
    std::thread::sleep(Duration::from_secs(3));
    assert!(
        !actor_host.exited()?,
        "the actor host gave up on a learner host that is away"
    );
    let mut resumed = hosts.alsac(&hosts.learner, &["resume", &learner_dir_s])?;
    let run = finish(
        &mut resumed,
        "the resumed learner host",
        Duration::from_secs(600),
    )?;
    let host = finish(
        &mut actor_host,
        "the rejoined actor host",
        Duration::from_secs(120),
    )?;
    assert!(u(&run, &["episodes"]) >= 500, "{run}");
    assert_eq!(host["actor_ids"], serde_json::json!([0, 1]), "{host}");
    assert_eq!(host["stopped_by_learner"], true, "{host}");
    let sent = &host["bridge"];
    assert_eq!(u(sent, &["unacknowledged_at_exit"]), 0, "{sent}");
    assert_eq!(u(sent, &["rejected"]), 0, "{sent}");
    // The learner host stored remote transitions of both actors. Its count spans the whole
    // run: the resumed bridge went on from bridge-stored.json.
    let mut stored_by_learner = 0;
    for a in ["0", "1"] {
        let n = u(&run["bridge"], &["transitions_stored", a]);
        assert!(n > 0, "{run}");
        stored_by_learner += n;
    }
    // The host's account spans both of its sessions (its bridge's ledger outlived the
    // SIGKILL). Every batch it saw acknowledged as stored was stored. Beyond those the learner
    // host stored only batches whose acknowledgement was lost: sent again and answered as
    // duplicates (those in the window when the learner host was interrupted), or left in the
    // killed bridge's window (`unacknowledged`). Everything published is acknowledged or
    // counted as lost, and nothing is left in the window.
    let account = &host["transitions"];
    let (stored, duplicates) = (u(account, &["stored"]), u(account, &["duplicates"]));
    assert!(stored <= stored_by_learner, "{account} {run}");
    assert!(
        stored_by_learner <= stored + duplicates + u(account, &["unacknowledged"]),
        "{account} {run}"
    );
    assert_eq!(u(account, &["in_window"]), 0, "{account}");
    assert!(
        u(account, &["lost_at_least"]) <= u(account, &["lost_at_most"]),
        "{account}"
    );
    // The bridge's ledger never counts more acknowledged than the actors' ledgers published.
    assert!(
        stored + duplicates <= u(account, &["published"]) + u(account, &["uncertain"]),
        "{account}"
    );
    let _ = std::fs::remove_dir_all(&root);
    Ok(())
}
