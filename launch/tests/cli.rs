//! The `alsac` command as a user meets it: config errors are clear and name the field.

use std::process::Command;

fn alsac(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_alsac"))
        .args(args)
        .output()
        .expect("alsac runs")
}

#[test]
fn config_show_prints_the_resolved_defaults() {
    let out = alsac(&["config", "show"]);
    assert!(out.status.success());
    let text = String::from_utf8_lossy(&out.stdout);
    let parsed =
        alsac_common::config::RunConfig::from_toml_str(&text, std::path::Path::new("show"))
            .expect("the printed config parses");
    assert_eq!(parsed, alsac_common::config::RunConfig::embedded());
}

#[test]
fn a_bad_config_stops_with_file_and_field() {
    let dir = std::env::temp_dir().join(format!("alsac-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("temp dir");
    let path = dir.join("bad.toml");
    std::fs::write(&path, "[learner]\nactor_lr = -1.0\n").expect("write");
    let out = alsac(&["train", "--config", path.to_str().expect("utf-8 path")]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("bad.toml") && err.contains("learner.actor_lr"),
        "{err}"
    );
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn train_checks_its_command_line_options_before_creating_anything() {
    let dir = std::env::temp_dir().join(format!("alsac-cli-actors-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let run_dir = dir.to_string_lossy().into_owned();
    let out = alsac(&["train", "--actors", "0", "--run-dir", &run_dir]);
    assert!(!out.status.success(), "zero actors must be refused");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("run.actors"), "{err}");
    let out = alsac(&["train", "--learner-threads", "0", "--run-dir", &run_dir]);
    assert!(
        !out.status.success(),
        "zero learner threads must be refused"
    );
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("learner.threads"), "{err}");
    assert!(
        !dir.exists(),
        "a run directory was created for a refused config"
    );
}

#[test]
fn a_report_of_an_experiment_that_never_ran_says_how_to_start_it() {
    let dir = std::env::temp_dir().join(format!("alsac-cli-report-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("temp dir");
    // The preset's name works as it does for a run.
    let out = Command::new(env!("CARGO_BIN_EXE_alsac"))
        .args(["experiment", "--report-only", "table2"])
        .current_dir(&dir)
        .env("RUST_BACKTRACE", "0")
        .output()
        .expect("alsac runs");
    assert!(!out.status.success(), "there is no report to write");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("experiments/table2")
            && err.contains("no run of this experiment yet")
            && err.contains("alsac experiment table2"),
        "{err}"
    );
    assert!(!dir.join("experiments").exists(), "nothing was created");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn bench_learner_says_what_precision_it_measured() {
    let out = alsac(&["bench", "learner", "--precision", "fp16"]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("--precision") && err.contains("bf16"), "{err}");
    let dir = std::env::temp_dir().join(format!("alsac-cli-bench-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("temp dir");
    let json = dir.join("learner.json");
    let json_arg = json.to_str().expect("utf-8 path");
    let run = |precision: &str| {
        let out = alsac(&[
            "bench",
            "learner",
            "--algo",
            "sac",
            "--seconds",
            "0.2",
            "--precision",
            precision,
            "--json",
            json_arg,
        ]);
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        let text = std::fs::read_to_string(&json).expect("the JSON was written");
        let v: serde_json::Value = serde_json::from_str(&text).expect("JSON");
        (
            v["precision"].as_str().expect("precision").to_owned(),
            String::from_utf8_lossy(&out.stderr).into_owned(),
        )
    };
    let (p, line) = run("fp32");
    assert_eq!(p, "fp32", "{line}");
    // bf16 where the CPU runs a bf16 kernel, else fp32 with a notice saying so.
    let (p, line) = run("bf16");
    if alsac_learner::fused::bf16_products(alsac_common::config::Precision::Bf16) {
        assert_eq!(p, "bf16", "{line}");
        assert!(line.contains("in bf16 on"), "{line}");
    } else {
        assert_eq!(p, "fp32", "{line}");
        assert!(line.contains("notice"), "{line}");
    }
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn robot_fk_prints_every_link_as_json() {
    let urdf = concat!(env!("CARGO_MANIFEST_DIR"), "/../assets/panda/panda.urdf");
    let out = alsac(&[
        "robot",
        "fk",
        "--urdf",
        urdf,
        "--q",
        "0,-0.785398,0,-2.356194,0,1.570796,0.785398",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let json: serde_json::Value = serde_json::from_slice(&out.stdout).expect("JSON");
    let links = json["links"].as_array().expect("links");
    let tcp = links
        .iter()
        .find(|l| l["name"] == "panda_hand_tcp")
        .expect("tcp frame");
    let p: Vec<f64> = tcp["position"]
        .as_array()
        .expect("position")
        .iter()
        .map(|v| v.as_f64().expect("number"))
        .collect();
    assert!(
        (p[0] - 0.3069).abs() < 2e-3 && p[1].abs() < 1e-6 && (p[2] - 0.4869).abs() < 2e-3,
        "{p:?}"
    );
    assert_eq!(
        tcp["quaternion_xyzw"].as_array().expect("quaternion").len(),
        4
    );
    let bad = alsac(&["robot", "fk", "--urdf", urdf, "--q", "0,1,2"]);
    assert!(!bad.status.success());
    assert!(String::from_utf8_lossy(&bad.stderr).contains("7 actuated joints"));
}

#[test]
fn env_rollout_is_deterministic_and_seeds_differ() {
    let dir = std::env::temp_dir().join(format!("alsac-rollout-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("dir");
    let run = |seed: &str, name: &str| {
        let path = dir.join(name);
        let out = alsac(&[
            "env",
            "rollout",
            "--seed",
            seed,
            "--episodes",
            "2",
            "--out",
            path.to_str().expect("utf-8"),
        ]);
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        assert!(String::from_utf8_lossy(&out.stdout).contains("mean"));
        std::fs::read(&path).expect("csv")
    };
    let a = run("5", "a.csv");
    let b = run("5", "b.csv");
    let c = run("6", "c.csv");
    assert_eq!(a, b, "same seed, same CSV byte for byte");
    assert_ne!(a, c);
    assert_eq!(
        String::from_utf8_lossy(&a).lines().count(),
        1 + 200,
        "a header and 2 x 100 steps"
    );
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn absurd_actor_counts_and_replay_sizes_are_refused_before_anything_starts() {
    let dir = std::env::temp_dir().join(format!("alsac-cli-sizes-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("temp dir");
    let run_dir = dir.join("run");
    let run = run_dir.to_string_lossy().into_owned();
    let out = alsac(&["train", "--actors", "100000", "--run-dir", &run]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("run.actors") && err.contains("per core"),
        "{err}"
    );
    let big = dir.join("big.toml");
    std::fs::write(&big, "[replay]\ncapacity = 100000000000000\n").expect("write");
    let out = alsac(&[
        "train",
        "--config",
        big.to_str().expect("path"),
        "--run-dir",
        &run,
    ]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("replay.capacity") && err.contains("bytes") && err.contains("available"),
        "{err}"
    );
    assert!(!run_dir.exists(), "a run directory was created");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn resume_refuses_a_run_whose_every_checkpoint_is_damaged() {
    let dir = std::env::temp_dir().join(format!("alsac-cli-damaged-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let smoke = concat!(env!("CARGO_MANIFEST_DIR"), "/../assets/configs/smoke.toml");
    let config = alsac_common::config::RunConfig::from_toml_file(std::path::Path::new(smoke))
        .expect("smoke config");
    std::fs::create_dir_all(dir.join("checkpoints")).expect("dirs");
    std::fs::write(
        dir.join("config.toml"),
        config.to_toml_string().expect("toml"),
    )
    .expect("write");
    std::fs::write(dir.join("run_id"), "damaged-run\n").expect("write");
    for n in [50, 100] {
        let c = dir.join(format!("checkpoints/ckpt-{n:012}"));
        std::fs::create_dir_all(&c).expect("dir");
        std::fs::write(c.join("manifest.json"), "{ not json").expect("write");
        std::fs::write(c.join("COMPLETE"), "").expect("write");
    }
    let out = alsac(&["resume", dir.to_str().expect("path")]);
    assert!(!out.status.success(), "resumed from nothing");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("no checkpoint can be resumed")
            && err.contains("ckpt-000000000050")
            && err.contains("ckpt-000000000100")
            && err.contains("--from-scratch"),
        "{err}"
    );
    std::fs::remove_dir_all(&dir).ok();
}

/// The shipped policy still tracks: a change to the observation, the networks or the policy
/// folder's format that breaks it fails here (random actions succeed on about 1% of steps).
#[test]
fn the_shipped_sac_policy_tracks_the_target_on_fresh_scenes() {
    shipped_policy_tracks("sac-env1", 0.6);
}

/// The shipped tracking PPO policy (unconstrained: a diagonal Gaussian with a value network
/// beside it) loads and tracks through the same `--policy-dir`.
#[test]
fn the_shipped_tracking_ppo_policy_tracks_the_target_on_fresh_scenes() {
    shipped_policy_tracks("ppo-tracking-env1", 0.6);
}

/// The shipped PPO policy (PPO-Lagrangian) tracks and keeps clear: on the same 6 scenes it
/// must be safer than the tracking PPO policy (67.5%) and steering at the target (44.7%) are,
/// and still track (measured: 72.8% / 86.0%).
#[test]
fn the_shipped_ppo_policy_tracks_and_keeps_clear() {
    shipped_policy_keeps_clear("ppo-env1", 0.6);
}

/// The shipped SAC-Lagrangian policy tracks and keeps clear on the same 6 scenes, where the
/// unconstrained SAC policy (`sac-env1`) has 47.3% safety (measured: 75.7% / 85.5%).
#[test]
fn the_shipped_sac_lagrangian_policy_tracks_and_keeps_clear() {
    shipped_policy_keeps_clear("sac-lagrangian-env1", 0.6);
}

/// The shipped LSTM-SAC policy (recurrent encoder over the last K states, a 15% cost limit)
/// is loaded with its encoder from the manifest's config, tracks and keeps clear on the same
/// 6 scenes (measured: 80.0% / 85.5%).
#[test]
fn the_shipped_lstm_sac_policy_tracks_and_keeps_clear() {
    let report = shipped_policy_keeps_clear("lstm-sac-env1", 0.6);
    assert_eq!(report["policy"], "sac-lstm", "{report}");
    assert_eq!(report["averaged_actor"], false, "{report}");
}

/// The shipped Env2 policy (SAC-Lagrangian, success within 5 cm) is evaluated in the env its
/// manifest names and keeps clear there. On the same 6 Env2 scenes it has 58.2% / 81.2%;
/// the Env1 policy `sac-lagrangian-env1` 42.2% / 82.5%, apf:2 51.3% / 78.7%, steering at the
/// target 95.8% / 44.7% and random actions 0% / 89.7%.
#[test]
fn the_shipped_env2_policy_tracks_within_5_cm_and_keeps_clear() {
    let report = shipped_policy_keeps_clear("sac-lagrangian-env2", 0.5);
    assert_eq!(report["env"], "env2", "{report}");
    assert_eq!(report["averaged_actor"], true, "{report}");
}

/// [`shipped_policy_tracks`], and more than 72% safety on its 6 scenes.
fn shipped_policy_keeps_clear(name: &str, min_success: f64) -> serde_json::Value {
    let report = shipped_policy_tracks(name, min_success);
    let safety = report["safety"].as_f64().expect("safety");
    assert!(
        safety > 0.72,
        "the shipped policy {name} no longer keeps clear: {report}"
    );
    report
}

/// [`shipped_policy_eval`], and more than `min_success` success on its 6 scenes.
fn shipped_policy_tracks(name: &str, min_success: f64) -> serde_json::Value {
    let report = shipped_policy_eval(name);
    let success = report["success"].as_f64().expect("success");
    assert!(
        success > min_success,
        "the shipped policy {name} no longer tracks: {report}"
    );
    report
}

/// `alsac eval --policy-dir assets/policies/<name>` on 6 scenes of seed 900001: its JSON.
fn shipped_policy_eval(name: &str) -> serde_json::Value {
    let dir = std::env::temp_dir().join(format!("alsac-shipped-{name}-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("temp dir");
    let json = dir.join("eval.json");
    let policy = format!("{}/../assets/policies/{name}", env!("CARGO_MANIFEST_DIR"));
    let out = alsac(&[
        "eval",
        "--policy-dir",
        &policy,
        "--episodes",
        "6",
        "--seed",
        "900001",
        "--threads",
        "2",
        "--json",
        json.to_str().expect("utf-8 path"),
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).expect("eval.json")).expect("json");
    assert_eq!(report["episodes"], 6, "{report}");
    let _ = std::fs::remove_dir_all(&dir);
    report
}

/// A baseline is a whole policy: evaluated with a config whose policies are residuals on the
/// potential field, `--policy apf:2` acts alone, as with the default config, not on top of it.
#[test]
fn a_baseline_ignores_the_configs_base_action() {
    let dir = std::env::temp_dir().join(format!("alsac-base-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("temp dir");
    let residual = dir.join("residual.toml");
    std::fs::write(&residual, "[env]\nbase_action = \"apf\"\n").expect("config");
    let run = |config: Option<&std::path::Path>, name: &str| -> serde_json::Value {
        let json = dir.join(name);
        let mut args = vec![
            "eval",
            "--policy",
            "apf:2",
            "--episodes",
            "2",
            "--seed",
            "900001",
            "--json",
            json.to_str().expect("utf-8 path"),
        ];
        if let Some(c) = config {
            args.extend(["--config", c.to_str().expect("utf-8 path")]);
        }
        let out = alsac(&args);
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        serde_json::from_str(&std::fs::read_to_string(&json).expect("eval json")).expect("json")
    };
    let plain = run(None, "plain.json");
    let with_base = run(Some(&residual), "residual.json");
    for key in ["success", "safety", "return"] {
        assert_eq!(plain[key], with_base[key], "{key}: {plain} vs {with_base}");
    }
    let _ = std::fs::remove_dir_all(&dir);
}
