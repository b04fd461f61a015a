//! The two-host harness itself (`launch::netns`: names, leftovers of killed processes) and
//! `alsac bench hosts`, which makes its own pair of hosts.

use std::time::Duration;

use alsac_launch::netns::{ip, Hosts};
use alsac_tests::run::u;
use alsac_tests::{alsac, Proc};
use anyhow::Result;
use serde_json::Value;

use super::hosts::scratch;

#[test]
fn two_hosts_of_one_process_coexist_and_a_dead_process_s_namespaces_are_removed() -> Result<()> {
    // A pid that no longer runs: a child's, once reaped.
    let mut child = std::process::Command::new("true").spawn()?;
    child.wait()?;
    let dead = child.id();
    let stale = format!("alsac-lz{dead}-0");
    if let Err(why) = ip(&["netns", "add", &stale]) {
        eprintln!(
            "SKIPPED two_hosts_of_one_process...: cannot create network namespaces here: {why}"
        );
        return Ok(());
    }
    let listed = || -> Result<String> {
        let out = std::process::Command::new("ip")
            .args(["netns", "list"])
            .output()?;
        Ok(String::from_utf8_lossy(&out.stdout).into_owned())
    };
    let names = |s: &str| -> Vec<String> {
        s.lines()
            .filter_map(|l| l.split_whitespace().next())
            .map(str::to_string)
            .collect()
    };
    assert!(names(&listed()?).contains(&stale));
    // The same tag twice in one process (tests are threads of one binary).
    let first = Hosts::create("z").map_err(anyhow::Error::msg)?;
    let second = Hosts::create("z").map_err(anyhow::Error::msg)?;
    let now = names(&listed()?);
    assert!(
        !now.contains(&stale),
        "the dead pid's namespace is still there: {now:?}"
    );
    for ns in [&first.learner, &first.actor, &second.learner, &second.actor] {
        assert!(now.contains(ns), "{ns} missing from {now:?}");
    }
    assert_ne!(first.learner, second.learner);
    drop(second);
    let after = names(&listed()?);
    assert!(
        after.contains(&first.learner) && after.contains(&first.actor),
        "{after:?}"
    );
    drop(first);
    Ok(())
}

#[test]
fn bench_hosts_moves_every_transition_through_the_bridge_and_times_the_weights() -> Result<()> {
    // The bench makes its own namespaces; these only tell whether it can here.
    if let Err(why) = Hosts::create("p") {
        eprintln!("SKIPPED bench_hosts...: cannot create network namespaces here: {why}");
        return Ok(());
    }
    let root = scratch("bench");
    let json = root.join("hosts.json");
    let mut cmd = std::process::Command::new(alsac()?);
    cmd.args([
        "bench",
        "hosts",
        "--bridge-only",
        "--transitions",
        "20000",
        "--repeats",
        "1",
        "--versions",
        "3",
        "--json",
    ])
    .arg(&json);
    let mut bench = Proc::spawn(cmd)?;
    let code = bench.wait(Duration::from_secs(300))?;
    assert_eq!(code, Some(0), "alsac bench hosts failed");
    let v: Value = serde_json::from_str(&std::fs::read_to_string(&json)?)?;
    // The bench itself fails unless all 2 x 20,000 arrived in order; its report says so too.
    assert_eq!(u(&v, &["detail", "bridge_transitions"]), 40_000, "{v}");
    assert!(
        v["bridge_transitions_per_sec"].as_f64().unwrap_or(0.0) > 0.0,
        "{v}"
    );
    let latency = v["weights_latency_ms"].as_f64().unwrap_or(f64::NAN);
    assert!(latency.is_finite() && latency >= 0.0, "{v}");
    assert!(u(&v, &["detail", "weights_samples"]) >= 2, "{v}");
    // The AL-SAC actor's weights, not a token message.
    assert!(u(&v, &["detail", "weights_bytes"]) > 1_000_000, "{v}");
    let _ = std::fs::remove_dir_all(&root);
    Ok(())
}
