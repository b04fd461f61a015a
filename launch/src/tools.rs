//! Tools for users: forward kinematics of a URDF, and environment rollouts to CSV.

use std::io::Write;
use std::path::{Path, PathBuf};

use alsac_actor::sim::baselines::{Baseline, Controller};
use alsac_actor::sim::{PandaEnv, RobotModel};
use alsac_common::config::{BaseAction, RunConfig, TaskConfig};
use alsac_common::wire::{ActorId, EnvId, EpisodeSummary, OBS_DIM};
use anyhow::{bail, Context, Result};
use serde::Serialize;

/// Finds an asset named in a config: as given (relative to the working directory), else
/// relative to the source tree this binary was built from. The error names every place tried.
pub fn resolve_asset(path: &Path) -> Result<PathBuf> {
    if path.exists() {
        return Ok(path.to_path_buf());
    }
    let mut tried = vec![path.to_path_buf()];
    if path.is_relative() {
        let built = Path::new(env!("CARGO_MANIFEST_DIR")).join("..").join(path);
        if built.exists() {
            return Ok(built);
        }
        tried.push(built);
    }
    bail!("{} not found (looked at {tried:?})", path.display())
}

/// One link frame in the `robot fk` output.
#[derive(Debug, Serialize)]
pub struct LinkPose {
    /// Link name.
    pub name: String,
    /// Position, m.
    pub position: [f64; 3],
    /// Orientation as a unit quaternion (x, y, z, w).
    pub quaternion_xyzw: [f64; 4],
}

/// The `robot fk` output.
#[derive(Debug, Serialize)]
pub struct FkReport {
    /// Every link, in URDF order.
    pub links: Vec<LinkPose>,
}

/// Parses `q1,q2,...`.
pub fn parse_q(text: &str) -> Result<Vec<f64>> {
    text.split(',')
        .map(|v| {
            let v = v.trim();
            v.parse::<f64>()
                .ok()
                .filter(|x| x.is_finite())
                .with_context(|| format!("--q: {v:?} is not a finite number"))
        })
        .collect()
}

/// World poses of every link of `urdf` at `q`, the base fixed at the origin.
pub fn forward_kinematics(urdf: &Path, q: &[f64]) -> Result<FkReport> {
    let model = RobotModel::from_file(urdf)?;
    let frames = model.forward_kinematics(q)?;
    Ok(FkReport {
        links: model
            .links
            .iter()
            .zip(&frames)
            .map(|(l, f)| LinkPose {
                name: l.name.clone(),
                position: f.translation.to_array(),
                quaternion_xyzw: alsac_actor::sim::model::quat_xyzw(f),
            })
            .collect(),
    })
}

/// Runs `episodes` episodes of a baseline policy and writes one CSV row per step.
pub fn rollout(
    config: &RunConfig,
    baseline: Baseline,
    seed: u64,
    episodes: u64,
    out: &Path,
) -> Result<Vec<EpisodeSummary>> {
    let urdf = resolve_asset(&config.env.urdf).context("env.urdf")?;
    let model = RobotModel::from_file(&urdf)?;
    // A baseline is a whole policy, never a residual on the config's base action.
    let task = TaskConfig {
        base_action: BaseAction::None,
        ..config.env.clone()
    };
    let mut env = PandaEnv::new(&task, &model, seed, ActorId(0), EnvId(0))?;
    let mut policy = Controller::new(baseline, &env, &model, seed ^ 0x524f_4c4c)?;
    let file = std::fs::File::create(out).with_context(|| format!("creating {}", out.display()))?;
    let mut csv = std::io::BufWriter::new(file);
    let mut header = vec!["episode".to_string(), "step".into(), "time_s".into()];
    header.extend((1..=7).map(|j| format!("q{j}")));
    for p in ["ee", "target", "obstacle1", "obstacle2", "obstacle3"] {
        header.extend(["x", "y", "z"].map(|a| format!("{p}_{a}")));
    }
    header.extend(["d_t", "d_o", "reward", "terminal", "truncated", "diverged"].map(String::from));
    writeln!(csv, "{}", header.join(","))?;
    let control_period = config.env.physics_dt_secs * config.env.substeps as f32;
    let mut summaries = Vec::new();
    let mut obs = [0.0; OBS_DIM];
    for episode in 0..episodes {
        env.reset(&mut obs);
        loop {
            let a = policy.act(&env)?;
            let o = env.step(a, &mut obs)?;
            let (_, step) = env.position();
            let q = env.joint_positions().to_vec();
            let mut row = vec![
                episode.to_string(),
                step.to_string(),
                format!("{:.6}", step as f32 * control_period),
            ];
            row.extend(q.iter().map(|v| format!("{v:.6}")));
            for k in [0usize, 6, 12, 18, 24] {
                row.extend(obs[k..k + 3].iter().map(|v| format!("{v:.6}")));
            }
            row.extend([
                format!("{:.6}", o.distance_to_target_m),
                format!("{:.6}", o.distance_to_obstacles_m),
                format!("{:.6}", o.reward),
                u8::from(o.terminal).to_string(),
                u8::from(o.truncated).to_string(),
                u8::from(o.diverged).to_string(),
            ]);
            writeln!(csv, "{}", row.join(","))?;
            if o.done() {
                break;
            }
        }
        summaries.push(env.summary());
    }
    csv.flush()?;
    Ok(summaries)
}

/// Prints episode metrics as a table with the means.
pub fn print_summaries(summaries: &[EpisodeSummary]) {
    println!(
        "{:>8} {:>9} {:>8} {:>10} {:>10} {:>9}",
        "episode", "success", "safety", "return", "collisions", "final_d_t"
    );
    for (i, s) in summaries.iter().enumerate() {
        println!(
            "{:>8} {:>8.1}% {:>7.1}% {:>10.1} {:>10} {:>9.3}",
            i,
            100.0 * s.success_rate,
            100.0 * s.safety_rate,
            s.episode_return,
            s.collision_steps,
            s.final_distance_m
        );
    }
    let n = summaries.len().max(1) as f64;
    let mean = |f: &dyn Fn(&EpisodeSummary) -> f64| summaries.iter().map(f).sum::<f64>() / n;
    println!(
        "{:>8} {:>8.1}% {:>7.1}% {:>10.1} {:>10.1} {:>9.3}",
        "mean",
        100.0 * mean(&|s| s.success_rate as f64),
        100.0 * mean(&|s| s.safety_rate as f64),
        mean(&|s| s.episode_return),
        mean(&|s| s.collision_steps as f64),
        mean(&|s| s.final_distance_m as f64)
    );
}
