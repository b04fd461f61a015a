//! The experiment harness without training: its file is checked field by field, the
//! convergence episode follows its definition, and a report is built from run folders as
//! `alsac train` and `alsac eval` leave them.

use std::fs;
use std::path::Path;

use alsac_launch::experiment::report::{convergence_episode, write};
use alsac_launch::experiment::ExperimentConfig;

fn write_file(path: &Path, text: &str) {
    fs::create_dir_all(path.parent().expect("parent")).expect("mkdir");
    fs::write(path, text).expect("write");
}

#[test]
fn the_convergence_episode_is_where_the_moving_mean_settles_within_five_points() {
    // 100 episodes at 0, then 0.8 for good: the 20-episode mean first comes within 0.05 of 0.8
    // when 19 of its 20 episodes are at 0.8 (0.76), the 119th episode.
    let mut curve = vec![0.0; 100];
    curve.extend(std::iter::repeat_n(0.8, 200));
    assert_eq!(convergence_episode(&curve), Some(119));
    // A late dip resets it: the mean must stay in the band until the end.
    let mut dipped = curve.clone();
    for v in &mut dipped[250..255] {
        *v = 0.0;
    }
    assert!(convergence_episode(&dipped).expect("some") > 250);
    assert_eq!(convergence_episode(&[]), None);
    assert_eq!(convergence_episode(&[0.3]), Some(1));
}

#[test]
fn a_bad_experiment_file_names_the_field() {
    let dir = tempdir("bad-exp");
    for (text, field) in [
        ("name = \"x\"\nalgos = [\"ppo2\"]\n", "algos"),
        ("name = \"x\"\nenvs = [\"env3\"]\n", "envs"),
        ("name = \"x\"\nrewards = [\"nice\"]\n", "rewards"),
        ("name = \"x\"\nseeds = []\n", "empty"),
        ("name = \"x y\"\n", "name"),
        ("name = \"x\"\nenv_steps = 0\n", "env_steps"),
        ("name = \"x\"\nbaselines = [\"apf:-2\"]\n", "baselines"),
        ("name = \"x\"\nepisodes = 3\n", "episodes"),
        ("name = \"x\"\n[budgets]\nsac2 = 5\n", "budgets.sac2"),
        ("name = \"x\"\n[budgets]\nppo = 0\n", "budgets.ppo"),
        (
            "name = \"x\"\n[learner_threads]\nlstm = 2\n",
            "learner_threads.lstm",
        ),
        (
            "name = \"x\"\n[learner_threads]\nal-sac = 0\n",
            "learner_threads.al-sac",
        ),
        (
            "name = \"x\"\n[learner_threads]\nsac = 1000\n",
            "learner_threads.sac",
        ),
    ] {
        let path = dir.join("e.toml");
        fs::write(&path, text).expect("write");
        let err = format!("{:#}", ExperimentConfig::from_file(&path).expect_err(text));
        assert!(
            err.contains("e.toml") && err.contains(field),
            "{text}: {err}"
        );
    }
    let _ = fs::remove_dir_all(&dir);
}

fn tempdir(stem: &str) -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!("alsac-{stem}-{}", std::process::id()));
    let _ = fs::remove_dir_all(&d);
    fs::create_dir_all(&d).expect("mkdir");
    d
}

fn episodes_csv(success: impl Fn(usize) -> f64, n: usize) -> String {
    let mut s = String::from(
        "episode,actor,env,actor_episode,return,success_rate,safety_rate,collision_steps,length_steps,final_distance_m,policy_version,env_steps_total,wall_secs\n",
    );
    for i in 0..n {
        s.push_str(&format!(
            "{},0,0,{i},{:.1},{:.3},0.9,10,100,0.1,0,{},{}\n",
            i + 1,
            -10.0 + 20.0 * success(i),
            success(i),
            100 * (i + 1),
            i as f64 * 1.5
        ));
    }
    s
}

fn eval_json(success: f64, safety: f64) -> String {
    serde_json::json!({
        "policy": "sac-mlp", "source": null, "updates": 1000, "env": "env1", "seed": 1,
        "episodes": 50, "success": success, "safety": safety, "return": 12.5,
        "success_std": 0.1, "safety_std": 0.1, "return_std": 3.0, "per_episode": [], "plot": null
    })
    .to_string()
}

#[test]
fn a_report_shows_every_run_its_group_and_the_baselines() {
    let root_parent = tempdir("report");
    let exp: ExperimentConfig = toml::from_str(&format!(
        "name = \"t\"\nout_dir = \"{}\"\nseeds = [1, 2]\nbaselines = [\"random\", \"apf:2\"]\n",
        root_parent.display()
    ))
    .expect("experiment");
    let root = exp.root();
    for (seed, level) in [(1u64, 0.8), (2, 0.6)] {
        let run = root.join("runs").join(format!("sac-env1-additive-s{seed}"));
        write_file(
            &run.join("metrics/episodes.csv"),
            &episodes_csv(|i| if i < 50 { 0.0 } else { level }, 200),
        );
        write_file(
            &run.join("summary.json"),
            &serde_json::json!({"interrupted": false, "episodes": 200, "learner": {"updates": 19000}})
                .to_string(),
        );
        write_file(&run.join("eval.json"), &eval_json(level + 0.05, 0.85));
    }
    write_file(
        &root.join("baselines/env1-random.json"),
        &eval_json(0.014, 0.75).replace("sac-mlp", "random"),
    );
    write_file(
        &root.join("baselines/env1-apf-2.json"),
        &eval_json(0.79, 0.76).replace("sac-mlp", "apf(gain=2)"),
    );
    write(&exp, &root).expect("report");

    let json: serde_json::Value =
        serde_json::from_str(&fs::read_to_string(root.join("report.json")).expect("json"))
            .expect("parses");
    let runs = json["runs"].as_array().expect("runs");
    assert_eq!(runs.len(), 2);
    assert_eq!(runs[0]["algo"], "sac");
    assert_eq!(runs[0]["seed"], 1);
    assert_eq!(runs[0]["updates"], 19000);
    assert_eq!(runs[0]["env_steps"], 20000);
    assert_eq!(runs[0]["convergence_episode"], 69);
    assert!((runs[1]["eval"]["success"].as_f64().expect("rate") - 0.65).abs() < 1e-9);
    assert!(
        (json["baselines"]["random"]["success"]
            .as_f64()
            .expect("rate")
            - 0.014)
            .abs()
            < 1e-9
    );
    assert_eq!(json["baselines"]["apf"][0]["gain"], 2.0);

    let md = fs::read_to_string(root.join("report.md")).expect("md");
    // The group's eval success is the seeds' mean (85% and 65%: 75.0% +- 10.0).
    assert!(md.contains("75.0% ± 10.0"), "{md}");
    assert!(md.contains("seed 1: 85.0% / 85.0%"), "{md}");
    assert!(md.contains("| apf(gain=2) |"), "{md}");
    assert!(
        md.contains("| SAC (additive reward) | env1 | 1920 | 80.7%"),
        "{md}"
    );
    assert!(root.join("curves/sac-env1-additive.png").is_file());
    let _ = fs::remove_dir_all(&root_parent);
}

#[test]
fn the_table2_preset_is_every_algorithm_on_both_envs_with_its_budgets() {
    use alsac_launch::train::Algo;
    let (exp, text) = ExperimentConfig::load(std::path::Path::new("table2")).expect("preset");
    assert!(text.contains("[budgets]"));
    assert_eq!(exp.name, "table2");
    let cells = exp.cells().expect("cells");
    assert_eq!(cells.len(), 5 * 2 * 3, "5 algorithms x 2 envs x 3 seeds");
    assert_eq!(exp.env_steps_for(Algo::Sac), 200_000);
    assert_eq!(exp.env_steps_for(Algo::Td3), 200_000);
    assert_eq!(exp.env_steps_for(Algo::AlSac), 20_000);
    assert_eq!(exp.env_steps_for(Algo::LstmSac), 50_000);
    assert_eq!(exp.env_steps_for(Algo::Ppo), 2_000_000);
    // The recurrent learners get both cores (their actors wait on them); the rest keep one.
    assert_eq!(exp.learner_threads_for(Algo::LstmSac), Some(2));
    assert_eq!(exp.learner_threads_for(Algo::AlSac), Some(2));
    assert_eq!(exp.learner_threads_for(Algo::Sac), None);
    assert_eq!(exp.learner_threads_for(Algo::Ppo), None);
    let err = format!(
        "{:#}",
        ExperimentConfig::load(std::path::Path::new("table3")).expect_err("no such preset")
    );
    assert!(err.contains("table3") && err.contains("table2"), "{err}");
}
