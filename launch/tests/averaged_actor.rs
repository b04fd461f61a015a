//! `learner.actor_average` as a user meets it: `alsac eval` evaluates a checkpoint's averaged
//! actor where it holds one (`--online-actor` the online one), and `alsac ship-policy` ships
//! the average (`--online-actor` the online one). The checkpoint here holds an untrained actor
//! as its online one and the shipped SAC-Lagrangian policy as its average, so which one ran
//! shows in whether the arm tracks.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::process::Command;

use alsac_common::config::RunConfig;
use alsac_common::nets::candle::{safetensors, Device};

fn alsac(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_alsac"))
        .args(args)
        .output()
        .expect("alsac runs")
}

/// A run folder with one checkpoint: a fresh learner's state, plus the shipped policy's actor
/// as its `actor_average` group.
fn run_with_an_averaged_actor(root: &Path) -> PathBuf {
    let shipped =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../assets/policies/sac-lagrangian-env1");
    let config = RunConfig::from_toml_file(&shipped.join("config.toml")).expect("shipped config");
    let learner = alsac_learner::build(&config.learner, &config.nets, 7).expect("learner");
    let mut state = learner.state().expect("state");
    let trained: HashMap<_, _> = safetensors::load(shipped.join("actor.safetensors"), &Device::Cpu)
        .expect("shipped actor")
        .into_iter()
        .collect();
    assert_eq!(
        trained.len(),
        state.groups["actor"].len(),
        "the shipped actor has the fresh actor's tensors"
    );
    state
        .groups
        .insert(alsac_learner::average::GROUP.to_string(), trained);
    let run = root.join("run");
    std::fs::create_dir_all(&run).expect("run dir");
    std::fs::copy(shipped.join("config.toml"), run.join("config.toml")).expect("config");
    alsac_learner::checkpoint::save(
        &run.join("checkpoints"),
        &state,
        alsac_common::nets::config_hash(&config.nets),
        &BTreeMap::new(),
        1,
    )
    .expect("checkpoint")
}

fn eval(args: &[&str], json: &Path) -> serde_json::Value {
    let mut all = vec!["eval"];
    all.extend_from_slice(args);
    let json_arg = json.to_str().expect("utf-8 path");
    all.extend_from_slice(&[
        "--episodes",
        "6",
        "--seed",
        "900001",
        "--threads",
        "2",
        "--json",
        json_arg,
    ]);
    let out = alsac(&all);
    assert!(
        out.status.success(),
        "alsac {all:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_str(&std::fs::read_to_string(json).expect("eval json")).expect("json")
}

/// `alsac ship-policy` of run `run` into `out`, with `extra` arguments; it must succeed.
fn ship_policy(run: &Path, out: &Path, extra: &[&str]) {
    let mut args = vec![
        "ship-policy",
        "--run",
        run.to_str().expect("utf-8 path"),
        "--out",
        out.to_str().expect("utf-8 path"),
        "--algo",
        "sac",
        "--trained-by",
        "the averaged-actor test",
    ];
    args.extend_from_slice(extra);
    let done = alsac(&args);
    assert!(
        done.status.success(),
        "alsac {args:?}: {}",
        String::from_utf8_lossy(&done.stderr)
    );
}

/// Ships run `run` into `out` with `extra` arguments, and checks that the folder holds the
/// actor `expected` (a checkpoint's eval) came from: its manifest, its `averaged_actor` and its
/// success on the same scenes.
fn ship_and_check(
    run: &Path,
    out: &Path,
    extra: &[&str],
    expected: &serde_json::Value,
    json: &Path,
) {
    ship_policy(run, out, extra);
    let averaged = expected["averaged_actor"]
        .as_bool()
        .expect("averaged_actor");
    let manifest = std::fs::read_to_string(out.join("policy.toml")).expect("manifest");
    assert!(
        manifest.contains(&format!("averaged = {averaged}")),
        "{manifest}"
    );
    let from_dir = eval(&["--policy-dir", out.to_str().expect("utf-8 path")], json);
    assert_eq!(from_dir["averaged_actor"], averaged, "{from_dir}");
    assert_eq!(
        from_dir["success"], expected["success"],
        "the folder shipped with {extra:?} holds the checkpoint's actor that {expected} evaluated"
    );
}

#[test]
fn eval_and_ship_policy_take_the_averaged_actor_and_online_actor_the_online_one() {
    let root = std::env::temp_dir().join(format!("alsac-averaged-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    let ckpt = run_with_an_averaged_actor(&root);
    let ckpt_arg = ckpt.to_str().expect("utf-8 path");
    let json = root.join("eval.json");

    let averaged = eval(&["--checkpoint", ckpt_arg], &json);
    assert_eq!(averaged["averaged_actor"], true, "{averaged}");
    let tracked = averaged["success"].as_f64().expect("success");
    assert!(
        tracked > 0.6,
        "the averaged (trained) actor does not track: {averaged}"
    );

    let online = eval(&["--checkpoint", ckpt_arg, "--online-actor"], &json);
    assert_eq!(online["averaged_actor"], false, "{online}");
    let untrained = online["success"].as_f64().expect("success");
    assert!(
        untrained < tracked - 0.3,
        "the online (untrained) actor tracks like the trained one: {untrained} vs {tracked}"
    );

    let run = root.join("run");
    ship_and_check(&run, &root.join("shipped"), &[], &averaged, &json);
    ship_and_check(
        &run,
        &root.join("shipped-online"),
        &["--online-actor"],
        &online,
        &json,
    );
    let _ = std::fs::remove_dir_all(&root);
}
