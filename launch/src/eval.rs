//! `alsac eval`: the deterministic policy of a checkpoint on N fresh episodes: a table of
//! success rate, safety rate and return (mean and spread), and a PNG of one episode (top and
//! side views of the end-effector path, the target path and the obstacles).

use std::path::{Path, PathBuf};

use alsac_actor::sim::env::PandaEnv;
use alsac_actor::sim::model::RobotModel;
use alsac_common::config::{RunConfig, Task};
use alsac_common::nets::candle::{Device, Tensor};
use alsac_common::nets::candle_nn::VarMap;
use alsac_common::nets::{import_safetensors, ActingPolicy};
use alsac_common::wire::{ActorId, EnvId, EpisodeSummary, OBS_DIM};
use anyhow::{bail, Context, Result};
use serde::Serialize;

use crate::plot::{Axes, Canvas, COLOURS};
use crate::tools::resolve_asset;
use crate::train::EnvName;

/// What `alsac eval` measured.
#[derive(Debug, Clone, Serialize)]
pub struct EvalReport {
    /// The checkpoint evaluated.
    pub checkpoint: PathBuf,
    /// Its update count.
    pub updates: u64,
    /// Per episode: success rate, safety rate, return.
    pub episodes: Vec<(f32, f32, f64)>,
    /// Mean and standard deviation of the success rate.
    pub success: (f64, f64),
    /// Mean and standard deviation of the safety rate.
    pub safety: (f64, f64),
    /// Mean and standard deviation of the return.
    pub episode_return: (f64, f64),
    /// The PNG of the first episode.
    pub plot: PathBuf,
}

fn mean_std(v: impl Iterator<Item = f64> + Clone) -> (f64, f64) {
    let n = v.clone().count().max(1) as f64;
    let m = v.clone().sum::<f64>() / n;
    let var = v.map(|x| (x - m).powi(2)).sum::<f64>() / n;
    (m, var.sqrt())
}

/// Positions of one episode, for the plot.
struct Trace {
    ee: Vec<[f32; 3]>,
    target: Vec<[f32; 3]>,
    obstacles: Vec<[[f32; 3]; 3]>,
    radii: [f32; 3],
}

/// Evaluates the checkpoint `checkpoint` (or the newest of run `run`).
pub fn eval(
    run: Option<&Path>,
    checkpoint: Option<&Path>,
    env: Option<EnvName>,
    episodes: u64,
    seed: u64,
) -> Result<EvalReport> {
    let (ckpt_path, config_path) = match (run, checkpoint) {
        (Some(d), None) => {
            let (newest, warnings) = alsac_learner::checkpoint::newest(&d.join("checkpoints"))?;
            for w in warnings {
                eprintln!("alsac: warning: {w}");
            }
            let c = newest.with_context(|| format!("{}: no complete checkpoint", d.display()))?;
            (c.path, d.join("config.toml"))
        }
        (None, Some(p)) => {
            let config = p
                .parent()
                .and_then(Path::parent)
                .map(|r| r.join("config.toml"))
                .filter(|c| c.is_file())
                .with_context(|| {
                    format!(
                        "{}: no config.toml two folders up (a checkpoint lives in <run>/checkpoints/)",
                        p.display()
                    )
                })?;
            (p.to_path_buf(), config)
        }
        _ => bail!("give exactly one of --run D and --checkpoint P"),
    };
    let mut config = RunConfig::from_toml_file(&config_path)?;
    if let Some(e) = env {
        config.env.task = match e {
            EnvName::Env1 => Task::Env1,
            EnvName::Env2 => Task::Env2,
        };
    }
    let ckpt = alsac_learner::checkpoint::read(&ckpt_path)?;
    let varmap = VarMap::new();
    let policy = ActingPolicy::new(config.learner.algorithm, 0.0, &config.nets, &varmap)?;
    let actor_file = ckpt_path.join("actor.safetensors");
    let bytes =
        std::fs::read(&actor_file).with_context(|| format!("reading {}", actor_file.display()))?;
    import_safetensors(&varmap, &bytes).with_context(|| format!("{}", actor_file.display()))?;

    let urdf = resolve_asset(&config.env.urdf).context("env.urdf")?;
    let model = RobotModel::from_file(&urdf)?;
    let mut env = PandaEnv::new(&config.env, &model, seed, ActorId(0), EnvId(0))?;
    let k = config.nets.history_len as usize;
    let dev = Device::Cpu;
    let mut summaries: Vec<EpisodeSummary> = Vec::new();
    let mut trace = None;
    let mut obs = [0.0f32; OBS_DIM];
    for ep in 0..episodes.max(1) {
        env.reset(&mut obs);
        let (mut window, mut mask) = (vec![0.0f32; k * OBS_DIM], vec![0.0f32; k]);
        window[(k - 1) * OBS_DIM..].copy_from_slice(&obs);
        mask[k - 1] = 1.0;
        let (_, obstacles) = env.scene();
        let radii = [
            obstacles[0].radius,
            obstacles[1].radius,
            obstacles[2].radius,
        ];
        let mut t = Trace {
            ee: Vec::new(),
            target: Vec::new(),
            obstacles: Vec::new(),
            radii,
        };
        let record = |t: &mut Trace, o: &[f32; OBS_DIM]| {
            t.ee.push([o[0], o[1], o[2]]);
            t.target.push([o[6], o[7], o[8]]);
            t.obstacles.push(std::array::from_fn(|i| {
                [o[12 + 6 * i], o[13 + 6 * i], o[14 + 6 * i]]
            }));
        };
        record(&mut t, &obs);
        loop {
            let s = Tensor::from_slice(&window, (1, k, OBS_DIM), &dev)?;
            let m = Tensor::from_slice(&mask, (1, k), &dev)?;
            let a = policy.act(&s, &m)?.flatten_all()?.to_vec1::<f32>()?;
            if a.iter().any(|v| !v.is_finite()) {
                bail!(
                    "{}: the policy produced a non-finite action",
                    ckpt_path.display()
                );
            }
            let out = env.step([a[0], a[1], a[2]], &mut obs)?;
            record(&mut t, &obs);
            window.copy_within(OBS_DIM.., 0);
            window[(k - 1) * OBS_DIM..].copy_from_slice(&obs);
            mask.copy_within(1.., 0);
            mask[k - 1] = 1.0;
            if out.done() {
                break;
            }
        }
        summaries.push(env.summary());
        if ep == 0 {
            trace = Some(t);
        }
    }
    let plot = ckpt_path
        .parent()
        .and_then(Path::parent)
        .map(|r| r.join("plots"))
        .filter(|p| p.is_dir())
        .unwrap_or_else(|| PathBuf::from("."))
        .join(format!("eval-{}-episode0.png", ckpt.manifest.updates));
    if let Some(t) = &trace {
        draw_episode(&plot, t)?;
    }
    let rows: Vec<(f32, f32, f64)> = summaries
        .iter()
        .map(|s| (s.success_rate, s.safety_rate, s.episode_return))
        .collect();
    Ok(EvalReport {
        checkpoint: ckpt_path,
        updates: ckpt.manifest.updates,
        success: mean_std(rows.iter().map(|r| f64::from(r.0))),
        safety: mean_std(rows.iter().map(|r| f64::from(r.1))),
        episode_return: mean_std(rows.iter().map(|r| r.2)),
        episodes: rows,
        plot,
    })
}

/// Top (x-y) and side (x-z) views side by side, equal scales.
fn draw_episode(path: &Path, t: &Trace) -> Result<()> {
    let (w, h) = (1000usize, 520usize);
    let mut c = Canvas::new(w, h);
    for (panel, (j, name)) in [(1usize, "TOP VIEW (X-Y)"), (2usize, "SIDE VIEW (X-Z)")]
        .iter()
        .enumerate()
    {
        let pts =
            t.ee.iter()
                .chain(&t.target)
                .chain(t.obstacles.iter().flatten());
        let (mut lo, mut hi) = ([f32::MAX; 2], [f32::MIN; 2]);
        for p in pts {
            for (d, v) in [p[0], p[*j]].iter().enumerate() {
                lo[d] = lo[d].min(*v - 0.3);
                hi[d] = hi[d].max(*v + 0.3);
            }
        }
        // Equal scales: the larger span for both axes.
        let span = (hi[0] - lo[0]).max(hi[1] - lo[1]) as f64;
        let (cx, cy) = (
            f64::from(lo[0] + hi[0]) / 2.0,
            f64::from(lo[1] + hi[1]) / 2.0,
        );
        let left = 70.0 + panel as f64 * 490.0;
        let axes = Axes {
            area: (left, 50.0, left + 400.0, 450.0),
            x: (cx - span / 2.0, cx + span / 2.0),
            y: (cy - span / 2.0, cy + span / 2.0),
        };
        let yname = if *j == 1 { "Y (M)" } else { "Z (M)" };
        axes.draw(&mut c, name, "X (M)", yname);
        let px_per_m = 400.0 / span;
        for (i, radius) in t.radii.iter().enumerate() {
            for (s, o) in t.obstacles.iter().enumerate() {
                if s % 10 == 0 || s + 1 == t.obstacles.len() {
                    let p = axes.at(f64::from(o[i][0]), f64::from(o[i][*j]));
                    c.circle(p, f64::from(*radius) * px_per_m, [170, 170, 170]);
                }
            }
        }
        for (series, colour) in [(&t.target, COLOURS[1]), (&t.ee, COLOURS[0])] {
            for pair in series.windows(2) {
                let a = axes.at(f64::from(pair[0][0]), f64::from(pair[0][*j]));
                let b = axes.at(f64::from(pair[1][0]), f64::from(pair[1][*j]));
                c.line(a, b, colour, 2);
            }
        }
    }
    c.line((380.0, 490.0), (400.0, 490.0), COLOURS[0], 3);
    c.text(406, 487, "END EFFECTOR", [0, 0, 0], 1);
    c.line((500.0, 490.0), (520.0, 490.0), COLOURS[1], 3);
    c.text(526, 487, "TARGET", [0, 0, 0], 1);
    c.circle((610.0, 490.0), 6.0, [170, 170, 170]);
    c.text(622, 487, "OBSTACLES", [0, 0, 0], 1);
    c.save(path)
}

/// Prints the report as a table.
pub fn print(report: &EvalReport) {
    println!(
        "checkpoint {} (update {})",
        report.checkpoint.display(),
        report.updates
    );
    println!(
        "{:>8} {:>9} {:>9} {:>11}",
        "episode", "success", "safety", "return"
    );
    for (i, (s, f, r)) in report.episodes.iter().enumerate() {
        println!(
            "{:>8} {:>8.1}% {:>8.1}% {:>11.1}",
            i,
            100.0 * s,
            100.0 * f,
            r
        );
    }
    println!(
        "{:>8} {:>8.1}% {:>8.1}% {:>11.1}\n{:>8} {:>8.1}% {:>8.1}% {:>11.1}",
        "mean",
        100.0 * report.success.0,
        100.0 * report.safety.0,
        report.episode_return.0,
        "std",
        100.0 * report.success.1,
        100.0 * report.safety.1,
        report.episode_return.1
    );
    println!("episode 0: {}", report.plot.display());
}
