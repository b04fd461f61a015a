//! PPO across hosts (issue 18): the actor host's actors collect rollout segments with the
//! learner host's newest policy, its bridge sends each segment as one envelope, and the learner
//! host's bridge checks it and publishes it into the local `rollouts` service as if from a
//! local actor. Same two network namespaces as `hosts` (private `/dev/shm` and
//! `/tmp/iceoryx2` each, the network the only path between them).

use std::time::Duration;

use alsac_launch::netns::LEARNER_ADDR;
use alsac_tests::run::{read, u};
use anyhow::{Context, Result};

use super::hosts::{finish, hosts_or_skip, scratch, HostsExt};

#[test]
fn remote_ppo_actors_feed_the_learner_and_every_published_segment_arrives() -> Result<()> {
    let Some(hosts) = hosts_or_skip("p", "remote_ppo_actors_feed_the_learner...") else {
        return Ok(());
    };
    let root = scratch("ppo");
    let (learner_dir, actor_dir) = (root.join("learner"), root.join("actor-host"));
    // The smoke config with PPO's segments cut to 40 steps: 2 remote actors x 2 envs give the
    // learner its 4 segments (160 env steps) an iteration.
    let config = root.join("ppo-smoke.toml");
    std::fs::write(
        &config,
        format!(
            "{}\n[ppo]\nsegment_steps = 40\nminibatch_size = 32\nepochs = 4\n",
            read(&alsac_tests::run::smoke_config())
        ),
    )?;
    let endpoint = format!("tcp/{LEARNER_ADDR}:7447");
    // No local actor on the learner host: every segment it learns from is remote.
    let mut learner =
        hosts.learner_host(&config, 40, &endpoint, &learner_dir, &["--algo", "ppo"])?;
    let mut actor_host =
        hosts.actor_host(&endpoint, "host-p", &actor_dir, &["--patience-secs", "60"])?;
    let run = finish(&mut learner, "the learner host", Duration::from_secs(300))
        .with_context(|| read(&learner_dir.join("logs/bridge.log")))?;
    let host = finish(&mut actor_host, "the actor host", Duration::from_secs(120))
        .with_context(|| read(&actor_dir.join("logs/bridge.log")))?;

    assert!(u(&run, &["episodes"]) >= 40, "{run}");
    assert!(run["replay"].is_null(), "PPO runs no replay server: {run}");
    let iterations = u(&run, &["learner", "updates"]);
    assert!(
        iterations > 0,
        "the learner trained on remote segments: {run}"
    );
    assert_eq!(host["stopped_by_learner"], true, "{host}");
    let sent = &host["bridge"];
    let got = &run["bridge"];
    assert_eq!(u(sent, &["rejected"]), 0, "{sent}");
    assert_eq!(u(got, &["rejected"]), 0, "{got}");
    assert_eq!(u(sent, &["unacknowledged_at_exit"]), 0, "{sent}");
    let segments = u(got, &["segments_stored"]);
    assert!(segments >= 4 * iterations, "{got}");
    assert_eq!(segments, u(sent, &["segments_sent"]), "{sent} {got}");
    // Published = received, per actor, in env steps of whole segments.
    for a in [0u32, 1] {
        let ledger = alsac_actor::ledger::read(&actor_dir.join(format!("ledger/actor-{a}.bin")))?;
        assert!(ledger.published > 0, "actor {a} published nothing");
        assert_eq!(ledger.published % 40, 0, "whole segments only");
        assert_eq!(
            u(got, &["transitions_stored", &a.to_string()]),
            ledger.published,
            "actor {a}: its steps on the actor host, stored on the learner host"
        );
    }
    let account = &host["transitions"];
    assert_eq!(u(account, &["lost_at_most"]), 0, "{account}");
    // The learner took every bridged segment, and each is used, stale or waiting.
    let log = read(&learner_dir.join("logs/learner.log"));
    let [received, used, stale, rejected, waiting] =
        alsac_tests::run::ppo_segment_counts(&log).context("the learner's segment counts")?;
    assert_eq!((received, rejected), (segments, 0), "{log}");
    assert_eq!(received, used + stale + waiting);
    assert_eq!(used, 4 * iterations, "4 segments an iteration");
    let _ = std::fs::remove_dir_all(&root);
    Ok(())
}
