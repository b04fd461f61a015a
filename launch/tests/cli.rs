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
fn train_says_plainly_that_it_cannot_run_yet() {
    let out = alsac(&["train"]);
    assert!(!out.status.success(), "train must not pretend to succeed");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("not part of this build"), "{err}");
}
