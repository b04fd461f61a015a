//! The same remote-actors run as `hosts`' smoke test, over zenoh's TLS transport: an openssl
//! CA and a certificate for the learner host's address, made for the test; skipped, saying
//! why, where namespaces or openssl are missing.

use std::time::Duration;

use alsac_launch::netns::LEARNER_ADDR;
use alsac_tests::run::{read, u};
use anyhow::{Context, Result};

use super::hosts::{finish, hosts_or_skip, scratch, HostsExt};

/// A CA and a certificate for the learner host's address (openssl), in `dir`.
fn certificates(dir: &std::path::Path) -> Result<(), String> {
    let run = |args: &[&str]| -> Result<(), String> {
        let out = std::process::Command::new("openssl")
            .args(args)
            .current_dir(dir)
            .output()
            .map_err(|e| format!("openssl: {e}"))?;
        if out.status.success() {
            Ok(())
        } else {
            Err(format!(
                "openssl {}: {}",
                args.join(" "),
                String::from_utf8_lossy(&out.stderr)
            ))
        }
    };
    std::fs::write(
        dir.join("san.cnf"),
        format!("subjectAltName=IP:{LEARNER_ADDR}\nbasicConstraints=CA:FALSE\n"),
    )
    .map_err(|e| e.to_string())?;
    run(&[
        "req",
        "-x509",
        "-newkey",
        "rsa:2048",
        "-nodes",
        "-keyout",
        "ca.key",
        "-out",
        "ca.pem",
        "-days",
        "2",
        "-subj",
        "/CN=alsac-test-ca",
    ])?;
    run(&[
        "req",
        "-newkey",
        "rsa:2048",
        "-nodes",
        "-keyout",
        "learner.key",
        "-out",
        "learner.csr",
        "-subj",
        "/CN=learner",
    ])?;
    run(&[
        "x509",
        "-req",
        "-in",
        "learner.csr",
        "-CA",
        "ca.pem",
        "-CAkey",
        "ca.key",
        "-CAcreateserial",
        "-out",
        "learner.pem",
        "-days",
        "2",
        "-extfile",
        "san.cnf",
    ])
}

#[test]
fn the_same_run_goes_over_tls() -> Result<()> {
    let Some(hosts) = hosts_or_skip("t", "the_same_run_goes_over_tls") else {
        return Ok(());
    };
    let root = scratch("tls");
    if let Err(why) = certificates(&root) {
        eprintln!("SKIPPED the_same_run_goes_over_tls: cannot make certificates: {why}");
        return Ok(());
    }
    let (learner_dir, actor_dir) = (root.join("learner"), root.join("actor-host"));
    let smoke = read(&alsac_tests::run::smoke_config());
    let learner_cfg = root.join("learner.toml");
    std::fs::write(
        &learner_cfg,
        format!(
            "{smoke}\n[remote]\ntls_root_ca = {:?}\ntls_certificate = {:?}\ntls_private_key = {:?}\n",
            root.join("ca.pem"),
            root.join("learner.pem"),
            root.join("learner.key")
        ),
    )?;
    let actor_cfg = root.join("actor.toml");
    std::fs::write(
        &actor_cfg,
        format!("[remote]\ntls_root_ca = {:?}\n", root.join("ca.pem")),
    )?;
    let endpoint = format!("tls/{LEARNER_ADDR}:7447");
    let mut learner = hosts.learner_host(&learner_cfg, 60, &endpoint, &learner_dir, &[])?;
    let mut actor_host = hosts.actor_host(
        &endpoint,
        "host-b",
        &actor_dir,
        &["--config", &actor_cfg.to_string_lossy()],
    )?;
    let run = finish(&mut learner, "the learner host", Duration::from_secs(300))
        .with_context(|| read(&learner_dir.join("logs/bridge.log")))?;
    let host = finish(&mut actor_host, "the actor host", Duration::from_secs(120))
        .with_context(|| read(&actor_dir.join("logs/bridge.log")))?;
    assert_eq!(host["stopped_by_learner"], true, "{host}");
    for a in [0u32, 1] {
        let ledger = alsac_actor::ledger::read(&actor_dir.join(format!("ledger/actor-{a}.bin")))?;
        assert!(ledger.published > 0);
        assert_eq!(
            u(&run["bridge"], &["transitions_stored", &a.to_string()]),
            ledger.published
        );
    }
    let _ = std::fs::remove_dir_all(&root);
    Ok(())
}
