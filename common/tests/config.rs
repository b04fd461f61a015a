//! The run config as a user meets it: the shipped files, and the errors for bad ones.

use std::path::{Path, PathBuf};

use alsac_common::config::{ConfigError, EncoderKind, RunConfig, Task};

fn shipped(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../assets/configs")
        .join(name)
}

fn parse(text: &str) -> Result<RunConfig, ConfigError> {
    RunConfig::from_toml_str(text, Path::new("bad.toml"))
}

#[test]
fn env1_toml_is_the_embedded_default() {
    let c = RunConfig::from_toml_file(&shipped("env1.toml")).expect("env1.toml loads");
    assert_eq!(c, RunConfig::embedded());
}

#[test]
fn env2_toml_is_the_default_with_the_env2_task() {
    let c = RunConfig::from_toml_file(&shipped("env2.toml")).expect("env2.toml loads");
    let mut expected = RunConfig::embedded();
    expected.env.task = Task::Env2;
    assert_eq!(c, expected);
    assert_eq!(c.env.delta_m(), 0.05);
}

#[test]
fn smoke_toml_loads_and_is_small() {
    let c = RunConfig::from_toml_file(&shipped("smoke.toml")).expect("smoke.toml loads");
    assert_eq!(c.nets.encoder, EncoderKind::AttnLstm);
    assert!(c.nets.embed_dim <= 32 && c.learner.batch_size <= 64);
}

#[test]
fn unknown_key_names_the_file_and_field() {
    let err = parse("[learner]\nlearning_rate = 0.1\n").expect_err("unknown key must fail");
    let msg = err.to_string();
    assert!(matches!(err, ConfigError::Parse { .. }), "{msg}");
    assert!(msg.contains("bad.toml"), "{msg}");
    assert!(msg.contains("learning_rate"), "{msg}");
    assert!(msg.contains("learner"), "{msg}");
}

#[test]
fn unknown_section_is_refused() {
    let err = parse("[optimiser]\nlr = 0.1\n").expect_err("unknown section must fail");
    assert!(err.to_string().contains("optimiser"), "{err}");
}

#[test]
fn wrong_type_names_the_field() {
    let err = parse("[replay]\ncapacity = \"lots\"\n").expect_err("wrong type must fail");
    let msg = err.to_string();
    assert!(msg.contains("replay.capacity"), "{msg}");
}

#[test]
fn an_unknown_precision_names_the_field_and_the_choices() {
    let err = parse("[learner]\nprecision = \"fp16\"\n").expect_err("fp16 is no choice");
    let msg = err.to_string();
    for part in ["bad.toml", "learner.precision", "auto", "bf16", "fp32"] {
        assert!(msg.contains(part), "{part}: {msg}");
    }
    let ok = parse("[learner]\nprecision = \"fp32\"\n").expect("fp32");
    assert_eq!(ok.learner.precision, alsac_common::config::Precision::Fp32);
}

#[test]
fn out_of_range_values_name_the_field_and_reason() {
    for (text, field) in [
        ("[learner]\nactor_lr = -0.001\n", "learner.actor_lr"),
        ("[learner]\nbatch_size = 0\n", "learner.batch_size"),
        ("[learner]\ngamma = 1.5\n", "learner.gamma"),
        ("[learner]\nreward_scale = 0.0\n", "learner.reward_scale"),
        (
            "[replay]\ncapacity = 100\nmin_size = 1000\n",
            "replay.min_size",
        ),
        ("[nets]\nhidden = []\n", "nets.hidden"),
        ("[run]\nname = \"a/b\"\n", "run.name"),
        (
            "[env]\nworkspace_min_m = [0.9, -0.5, 0.05]\n",
            "env.workspace_max_m",
        ),
        (
            "[env]\nbase_action = \"apf\"\nbase_repulsion_gain = -1.0\n",
            "env.base_repulsion_gain",
        ),
        (
            "[learner.lagrangian]\ncost_limit = 0.0\n",
            "learner.lagrangian.cost_limit",
        ),
        ("[learner.lagrangian]\nki = -1.0\n", "learner.lagrangian.ki"),
        (
            "[learner]\nalgorithm = \"ppo\"\n\n[learner.lagrangian]\n",
            "learner.lagrangian",
        ),
        ("[learner]\ncost_critic = true\n", "learner.cost_critic"),
        (
            "[learner]\nalgorithm = \"td3\"\ncost_critic = true\n\n[learner.lagrangian]\n",
            "learner.cost_critic",
        ),
    ] {
        let err = parse(text).expect_err(text);
        assert!(matches!(err, ConfigError::Invalid { .. }), "{text}: {err}");
        let msg = err.to_string();
        assert!(
            msg.contains(field) && msg.contains("bad.toml"),
            "{text}: {msg}"
        );
    }
}

#[test]
fn missing_file_names_the_path() {
    let err = RunConfig::from_toml_file(Path::new("/nonexistent/alsac.toml")).expect_err("missing");
    assert!(err.to_string().contains("/nonexistent/alsac.toml"), "{err}");
}

#[test]
fn reward_presets_resolve_and_the_collision_ramp_runs_from_start_to_end() {
    use alsac_common::config::RewardVariant;
    let c = parse(
        "[env]\nreward = \"additive\"\nreward_collision = -1.0\nreward_collision_final = -3.0\nreward_collision_ramp_updates = [100, 300]\n",
    )
    .expect("valid");
    let e = &c.env;
    assert_eq!(e.collision_reward_at(0), -1.0);
    assert_eq!(e.collision_reward_at(100), -1.0);
    assert_eq!(e.collision_reward_at(200), -2.0);
    assert_eq!(e.collision_reward_at(300), -3.0);
    assert_eq!(e.collision_reward_at(10_000), -3.0);
    // Evaluations use the end of the ramp.
    assert_eq!(e.reward_weights().collision, -3.0);
    // A resolved config names every constant and keeps the ramp's start.
    let mut resolved = c.env.clone();
    resolved.resolve_reward();
    assert_eq!(resolved.reward_collision, Some(-1.0));
    assert_eq!(resolved.reward_goal, Some(1.0));
    assert_eq!(resolved.reward_weights(), e.reward_weights());
    // The proximity weight ramps over the same window (the new key name), evaluations use
    // its end, and a resolved config keeps its start.
    let c = parse("[env]\nreward_obstacle_weight_final = -1.0\nreward_ramp_updates = [0, 1000]\n")
        .expect("valid");
    let e = &c.env;
    assert!(e.reward_ramps());
    assert_eq!(e.obstacle_weight_at(0), 0.0);
    assert_eq!(e.obstacle_weight_at(250), -0.25);
    assert_eq!(e.obstacle_weight_at(5_000), -1.0);
    assert_eq!(
        e.collision_reward_at(5_000),
        -1.0,
        "the collision cost stays"
    );
    assert_eq!(e.reward_weights().obstacle, -1.0);
    let mut resolved = e.clone();
    resolved.resolve_reward();
    assert_eq!(resolved.reward_obstacle_weight, Some(0.0));
    assert_eq!(resolved.reward_weights(), e.reward_weights());
    assert!(!RunConfig::default().env.reward_ramps());
    // The old name of the paper's preset still parses.
    let p = parse("[env]\nreward = \"dense-diff\"\n").expect("valid");
    assert_eq!(p.env.reward, RewardVariant::Paper);
    assert_eq!(p.env.reward_weights().distance, -800.0);
    // A ramp that ends before it starts, and a non-finite constant, are refused by name.
    let err = parse("[env]\nreward_collision_ramp_updates = [5, 1]\n").expect_err("bad ramp");
    assert!(err.to_string().contains("env.reward_ramp_updates"), "{err}");
    let err = parse("[env]\nreward_goal = nan\n").expect_err("nan");
    assert!(err.to_string().contains("env.reward_goal"), "{err}");
    let err = parse("[env]\nobservation = \"egocentric\"\n").expect_err("unknown kind");
    assert!(err.to_string().contains("env.observation"), "{err}");
}
