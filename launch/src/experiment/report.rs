//! The report of an `alsac experiment`: Table 2's columns (convergence episode, average
//! success, safety and reward after convergence) per algorithm x env x reward over seeds, the
//! evaluations of the final policies beside the baselines, as `report.md`, `report.json` and
//! PNG curves with the seeds' spread shaded.
//!
//! The convergence episode is the first episode after which the 20-episode moving mean of the
//! training success rate stays within 5 points of its final value (its value at the last
//! episode); the averages after convergence are over the training episodes from there on.

use std::fmt::Write as _;
use std::fs;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use serde::Serialize;

use super::plan::{algo_name, baseline_file, env_name, Cell, ExperimentConfig, EVAL_FILE};
use crate::eval::EvalReport;
use crate::train::EnvName;

/// The window of the moving means, episodes.
pub const WINDOW: usize = 20;
/// How close to its final value the moving mean must stay after convergence.
pub const CONVERGENCE_BAND: f64 = 0.05;

/// Reads `episodes.csv` by its header.
pub use crate::episodes::read_episodes;
/// One row of `metrics/episodes.csv` (the launcher's own row type).
pub use crate::episodes::EpisodeCsvRow as EpisodeMetrics;

/// One run of the grid, as read back from its folder.
#[derive(Debug, Clone)]
pub struct RunRecord {
    /// Its cell.
    pub cell: Cell,
    /// Its folder.
    pub dir: PathBuf,
    /// Its training episodes, in the order they ended.
    pub episodes: Vec<EpisodeMetrics>,
    /// `summary.json`, once it stopped.
    pub summary: Option<serde_json::Value>,
    /// `eval.json`, once evaluated.
    pub eval: Option<EvalReport>,
}

/// The trailing mean over [`WINDOW`] values at each point.
pub fn moving_mean(v: &[f64]) -> Vec<f64> {
    crate::plot::moving_average(v, WINDOW)
}

/// The convergence episode (1-based) of a success curve: see the module doc. `None` for an
/// empty curve.
pub fn convergence_episode(success: &[f64]) -> Option<usize> {
    let m = moving_mean(success);
    let last = *m.last()?;
    let mut first = m.len();
    for (i, v) in m.iter().enumerate().rev() {
        if (v - last).abs() > CONVERGENCE_BAND {
            break;
        }
        first = i;
    }
    Some(first + 1)
}

/// Mean and (population) standard deviation.
pub fn mean_std(v: &[f64]) -> (f64, f64) {
    if v.is_empty() {
        return (f64::NAN, f64::NAN);
    }
    let n = v.len() as f64;
    let m = v.iter().sum::<f64>() / n;
    (
        m,
        (v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / n).sqrt(),
    )
}

/// A rate in [0, 1] as `m.m% +- s.s`.
fn pct((m, s): (f64, f64)) -> String {
    if m.is_nan() {
        return "-".into();
    }
    format!("{:.1}% ± {:.1}", 100.0 * m, 100.0 * s)
}

/// `report.json`'s record of one run.
#[derive(Debug, Clone, Serialize)]
pub struct RunSummary {
    /// `sac`, `lstm-sac`, ...
    pub algo: String,
    /// `env1` or `env2`.
    pub env: String,
    /// The reward preset.
    pub reward: String,
    /// The training seed.
    pub seed: u64,
    /// Env steps trained.
    pub env_steps: u64,
    /// Learner updates.
    pub updates: Option<u64>,
    /// Wall time of training, s.
    pub wall_s: f64,
    /// See the module doc.
    pub convergence_episode: Option<usize>,
    /// Training success, safety and return after convergence (means).
    pub after_convergence: Option<Rates>,
    /// The final policy, deterministic, on fresh scenes.
    pub eval: Option<Rates>,
    /// The evaluated policy is the learner's averaged actor (`learner.actor_average`).
    pub eval_averaged_actor: bool,
    /// True once the run reached its budget and stopped by itself.
    pub finished: bool,
}

/// Success and safety (in [0, 1]) and return.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct Rates {
    /// Success rate.
    pub success: f64,
    /// Safety rate.
    pub safety: f64,
    /// Return.
    #[serde(rename = "return")]
    pub episode_return: f64,
}

impl From<&EvalReport> for Rates {
    fn from(r: &EvalReport) -> Self {
        Rates {
            success: r.success,
            safety: r.safety,
            episode_return: r.episode_return,
        }
    }
}

fn summarise(r: &RunRecord) -> RunSummary {
    let success: Vec<f64> = r.episodes.iter().map(|e| e.success_rate).collect();
    let conv = convergence_episode(&success);
    let after = conv.map(|c| {
        let tail = &r.episodes[c.saturating_sub(1)..];
        let n = tail.len().max(1) as f64;
        Rates {
            success: tail.iter().map(|e| e.success_rate).sum::<f64>() / n,
            safety: tail.iter().map(|e| e.safety_rate).sum::<f64>() / n,
            episode_return: tail.iter().map(|e| e.episode_return).sum::<f64>() / n,
        }
    });
    let updates = r
        .summary
        .as_ref()
        .and_then(|s| s["learner"]["updates"].as_u64())
        .or_else(|| r.eval.as_ref().and_then(|e| e.updates));
    let finished = r
        .summary
        .as_ref()
        .is_some_and(|s| s["interrupted"] == serde_json::Value::Bool(false));
    RunSummary {
        algo: algo_name(r.cell.algo),
        env: env_name(r.cell.env),
        reward: r.cell.reward.name().into(),
        seed: r.cell.seed,
        env_steps: r.episodes.last().map_or(0, |e| e.env_steps_total),
        updates,
        wall_s: r.episodes.last().map_or(0.0, |e| e.wall_secs),
        convergence_episode: conv,
        after_convergence: after,
        eval: r.eval.as_ref().map(Rates::from),
        eval_averaged_actor: r.eval.as_ref().is_some_and(|e| e.averaged_actor),
        finished,
    }
}

/// One environment's cell of the paper's Table 2: (convergence episode, average success %,
/// average reward).
pub type PaperCell = (u32, f64, f64);

/// The paper's Table 2 (SPEC section 5): algorithm, then Env1 and Env2 each as (convergence
/// episode, average success %, average reward).
pub const PAPER_TABLE_2: [(&str, [PaperCell; 2]); 5] = [
    ("SAC", [(1920, 80.7, 1388.0), (4000, 64.49, 1224.1)]),
    ("LSTM-SAC", [(1100, 81.09, 1415.4), (1960, 71.8, 1302.45)]),
    ("AL-SAC", [(600, 83.15, 1483.1), (1000, 74.1, 1343.5)]),
    ("PPO", [(3500, 82.0, 1452.4), (7500, 69.12, 1278.08)]),
    ("TD3", [(5000, 80.54, 1467.5), (6000, 69.3, 776.78)]),
];

fn paper_name(algo: &str) -> &'static str {
    match algo {
        "sac" => "SAC",
        "lstm-sac" => "LSTM-SAC",
        "al-sac" => "AL-SAC",
        "td3" => "TD3",
        "ppo" => "PPO",
        _ => "?",
    }
}

/// Writes `report.md`, `report.json` and the curves of the experiment under `root`.
pub fn write(exp: &ExperimentConfig, root: &Path) -> Result<()> {
    let cells = exp.cells()?;
    let records: Vec<RunRecord> = cells.iter().filter_map(|c| load_run(root, c)).collect();
    let runs: Vec<RunSummary> = records.iter().map(summarise).collect();
    let mut envs: Vec<EnvName> = cells.iter().map(|c| c.env).collect();
    envs.dedup();
    let baselines_by_env: serde_json::Map<String, serde_json::Value> = envs
        .iter()
        .map(|e| (env_name(*e), baselines_json(exp, root, *e)))
        .collect();
    let json = serde_json::json!({
        "experiment": exp.name,
        "env_steps_budget": exp.env_steps,
        "env_steps_budgets": exp.budgets,
        "eval_episodes": exp.eval_episodes,
        "eval_seed": exp.eval_seed,
        "convergence": format!(
            "first episode after which the {WINDOW}-episode mean training success stays within {} points of its final value",
            100.0 * CONVERGENCE_BAND
        ),
        "runs": runs,
        "baselines": envs.first().map_or(serde_json::Value::Null, |e| baselines_json(exp, root, *e)),
        "baselines_by_env": baselines_by_env,
    });
    fs::write(
        root.join("report.json"),
        serde_json::to_string_pretty(&json)?,
    )
    .with_context(|| format!("writing {}", root.join("report.json").display()))?;
    let curves = write_curves(root, &records)?;
    fs::write(
        root.join("report.md"),
        markdown(exp, root, &runs, &envs, &curves),
    )
    .with_context(|| format!("writing {}", root.join("report.md").display()))?;
    Ok(())
}

fn read_baseline(root: &Path, env: EnvName, b: &str) -> Option<EvalReport> {
    fs::read_to_string(baseline_file(root, env, b))
        .ok()
        .and_then(|t| serde_json::from_str(&t).ok())
}

/// The spec's form: `{"random": {..}, "scripted": {..}, "apf": [{.., "gain"}], "oracle": {..}}`.
fn baselines_json(exp: &ExperimentConfig, root: &Path, env: EnvName) -> serde_json::Value {
    let mut out = serde_json::Map::new();
    let mut apf = Vec::new();
    for b in &exp.baselines {
        let Some(r) = read_baseline(root, env, b) else {
            continue;
        };
        let mut v = serde_json::json!({
            "success": r.success,
            "safety": r.safety,
            "return": r.episode_return,
            "episodes": r.episodes,
            "policy": r.policy,
        });
        if let Some(gain) = b.strip_prefix("apf") {
            let gain = gain.strip_prefix(':').and_then(|g| g.parse::<f64>().ok());
            v["gain"] = serde_json::json!(gain.unwrap_or(1.0));
            apf.push(v);
        } else {
            let key = b.split(':').next().unwrap_or(b).to_string();
            if key == "oracle" && out.contains_key("oracle") {
                out.insert(b.clone(), v);
            } else {
                out.insert(key, v);
            }
        }
    }
    out.insert("apf".into(), serde_json::Value::Array(apf));
    serde_json::Value::Object(out)
}

/// Runs grouped by algorithm x env x reward, in grid order.
fn groups(runs: &[RunSummary]) -> Vec<Vec<&RunSummary>> {
    let mut out: Vec<Vec<&RunSummary>> = Vec::new();
    for r in runs {
        match out
            .iter_mut()
            .find(|g| g[0].algo == r.algo && g[0].env == r.env && g[0].reward == r.reward)
        {
            Some(g) => g.push(r),
            None => out.push(vec![r]),
        }
    }
    out
}

fn markdown(
    exp: &ExperimentConfig,
    root: &Path,
    runs: &[RunSummary],
    envs: &[EnvName],
    curves: &[PathBuf],
) -> String {
    let mut md = String::new();
    let _ = writeln!(md, "# Experiment `{}`\n", exp.name);
    let _ = writeln!(
        md,
        "{} env steps per run{}; final policies evaluated deterministically on {} fresh scenes \
         (base seed {}). Convergence episode: the first episode after which the {WINDOW}-episode \
         mean training success stays within {} points of its final value; \"after convergence\" \
         averages the training episodes from there on. Rates are mean ± std over seeds.\n",
        exp.env_steps,
        if exp.budgets.is_empty() {
            String::new()
        } else {
            format!(
                " ({})",
                exp.budgets
                    .iter()
                    .map(|(a, s)| format!("{a}: {s}"))
                    .collect::<Vec<_>>()
                    .join(", ")
            )
        },
        exp.eval_episodes,
        exp.eval_seed,
        100.0 * CONVERGENCE_BAND
    );
    let _ = writeln!(md, "## Ours, in Table 2's form\n");
    let _ = writeln!(
        md,
        "| algorithm | env | reward | seeds done | convergence episode | success after conv. | safety after conv. | reward after conv. | eval success | eval safety | eval return | best seed (eval success / safety) |"
    );
    let _ = writeln!(md, "|---|---|---|---|---|---|---|---|---|---|---|---|");
    for g in groups(runs) {
        let conv: Vec<f64> = g
            .iter()
            .filter_map(|r| r.convergence_episode.map(|c| c as f64))
            .collect();
        let after = |f: fn(&Rates) -> f64| -> Vec<f64> {
            g.iter()
                .filter_map(|r| r.after_convergence.as_ref().map(f))
                .collect()
        };
        let eval = |f: fn(&Rates) -> f64| -> Vec<f64> {
            g.iter().filter_map(|r| r.eval.as_ref().map(f)).collect()
        };
        let (cm, cs) = mean_std(&conv);
        let (rm, rs) = mean_std(&after(|r| r.episode_return));
        let (em, es) = mean_std(&eval(|r| r.episode_return));
        let best = g
            .iter()
            .filter(|r| r.eval.is_some())
            .max_by(|a, b| {
                let key = |r: &RunSummary| r.eval.map_or(0.0, |e| e.success + e.safety);
                key(a).total_cmp(&key(b))
            })
            .and_then(|r| r.eval.map(|e| (r.seed, e)))
            .map_or("-".into(), |(s, e)| {
                format!(
                    "seed {s}: {:.1}% / {:.1}%",
                    100.0 * e.success,
                    100.0 * e.safety
                )
            });
        let _ = writeln!(
            md,
            "| {} | {} | {} | {}/{} | {} | {} | {} | {} | {} | {} | {} | {} |",
            g[0].algo,
            g[0].env,
            g[0].reward,
            g.iter().filter(|r| r.finished).count(),
            exp.seeds.len(),
            if cm.is_nan() {
                "-".into()
            } else {
                format!("{cm:.0} ± {cs:.0}")
            },
            pct(mean_std(&after(|r| r.success))),
            pct(mean_std(&after(|r| r.safety))),
            if rm.is_nan() {
                "-".into()
            } else {
                format!("{rm:.1} ± {rs:.1}")
            },
            pct(mean_std(&eval(|r| r.success))),
            pct(mean_std(&eval(|r| r.safety))),
            if em.is_nan() {
                "-".into()
            } else {
                format!("{em:.1} ± {es:.1}")
            },
            best
        );
    }
    let _ = writeln!(md, "\n## Every run\n");
    let _ = writeln!(
        md,
        "| run | env steps | updates | wall (min) | convergence episode | eval success | eval safety | eval return |"
    );
    let _ = writeln!(md, "|---|---|---|---|---|---|---|---|");
    for r in runs {
        let e = r.eval;
        let _ = writeln!(
            md,
            "| {}-{}-{}-s{}{}{} | {} | {} | {:.0} | {} | {} | {} | {} |",
            r.algo,
            r.env,
            r.reward,
            r.seed,
            if r.finished { "" } else { " (running)" },
            if r.eval_averaged_actor {
                " (averaged actor)"
            } else {
                ""
            },
            r.env_steps,
            r.updates.map_or("-".into(), |u| u.to_string()),
            r.wall_s / 60.0,
            r.convergence_episode.map_or("-".into(), |c| c.to_string()),
            e.map_or("-".into(), |e| format!("{:.1}%", 100.0 * e.success)),
            e.map_or("-".into(), |e| format!("{:.1}%", 100.0 * e.safety)),
            e.map_or("-".into(), |e| format!("{:.1}", e.episode_return)),
        );
    }
    for env in envs {
        let _ = writeln!(md, "\n## Baselines on {} (same scenes)\n", env_name(*env));
        let _ = writeln!(md, "| policy | success | safety | return |");
        let _ = writeln!(md, "|---|---|---|---|");
        for b in &exp.baselines {
            if let Some(r) = read_baseline(root, *env, b) {
                let _ = writeln!(
                    md,
                    "| {} | {} | {} | {:.1} ± {:.1} |",
                    r.policy,
                    pct((r.success, r.success_std)),
                    pct((r.safety, r.safety_std)),
                    r.episode_return,
                    r.return_std
                );
            }
        }
    }
    let _ = writeln!(md, "\n## The paper's Table 2 beside ours\n");
    let _ = writeln!(
        md,
        "The paper reports success only (no safety); its rewards cannot come from its own eq. \
         11-14 (SPEC section 5), so compare success and safety, not reward.\n"
    );
    let _ = writeln!(
        md,
        "| algorithm | env | paper convergence episode | paper avg success | paper avg reward | our convergence episode | our success after conv. | our safety after conv. | our eval success | our eval safety |"
    );
    let _ = writeln!(md, "|---|---|---|---|---|---|---|---|---|---|");
    for g in groups(runs) {
        let env_i = usize::from(g[0].env == "env2");
        let Some((_, cols)) = PAPER_TABLE_2
            .iter()
            .find(|(n, _)| *n == paper_name(&g[0].algo))
        else {
            continue;
        };
        let (pc, ps, pr) = cols[env_i];
        let conv: Vec<f64> = g
            .iter()
            .filter_map(|r| r.convergence_episode.map(|c| c as f64))
            .collect();
        let after = |f: fn(&Rates) -> f64| -> Vec<f64> {
            g.iter()
                .filter_map(|r| r.after_convergence.as_ref().map(f))
                .collect()
        };
        let eval = |f: fn(&Rates) -> f64| -> Vec<f64> {
            g.iter().filter_map(|r| r.eval.as_ref().map(f)).collect()
        };
        let (cm, _) = mean_std(&conv);
        let _ = writeln!(
            md,
            "| {} ({} reward) | {} | {pc} | {ps}% | {pr} | {} | {} | {} | {} | {} |",
            paper_name(&g[0].algo),
            g[0].reward,
            g[0].env,
            if cm.is_nan() {
                "-".into()
            } else {
                format!("{cm:.0}")
            },
            pct(mean_std(&after(|r| r.success))),
            pct(mean_std(&after(|r| r.safety))),
            pct(mean_std(&eval(|r| r.success))),
            pct(mean_std(&eval(|r| r.safety))),
        );
    }
    if !curves.is_empty() {
        let _ = writeln!(md, "\n## Curves\n");
        for c in curves {
            let rel = c.strip_prefix(root).unwrap_or(c);
            let _ = writeln!(md, "![{}]({})", rel.display(), rel.display());
        }
    }
    md
}

/// Per group, success and safety against episodes: the seeds' mean of the 20-episode moving
/// means, with the band between the lowest and the highest seed shaded.
fn write_curves(root: &Path, records: &[RunRecord]) -> Result<Vec<PathBuf>> {
    let dir = root.join("curves");
    fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    let mut groups: Vec<Vec<&RunRecord>> = Vec::new();
    for r in records {
        match groups.iter_mut().find(|g| {
            g[0].cell.algo == r.cell.algo
                && g[0].cell.env == r.cell.env
                && g[0].cell.reward == r.cell.reward
        }) {
            Some(g) => g.push(r),
            None => groups.push(vec![r]),
        }
    }
    let mut out = Vec::new();
    for g in groups {
        let stem = format!(
            "{}-{}-{}",
            algo_name(g[0].cell.algo),
            env_name(g[0].cell.env),
            g[0].cell.reward.name()
        );
        let mut bands = Vec::new();
        for (name, pick) in [
            (
                "SUCCESS",
                (|e: &EpisodeMetrics| e.success_rate) as fn(&EpisodeMetrics) -> f64,
            ),
            ("SAFETY", |e: &EpisodeMetrics| e.safety_rate),
        ] {
            let per_seed: Vec<Vec<f64>> = g
                .iter()
                .map(|r| moving_mean(&r.episodes.iter().map(pick).collect::<Vec<_>>()))
                .collect();
            let n = per_seed.iter().map(Vec::len).min().unwrap_or(0);
            let band: Vec<(f64, f64, f64, f64)> = (0..n)
                .map(|i| {
                    let v: Vec<f64> = per_seed.iter().map(|s| 100.0 * s[i]).collect();
                    let (m, _) = mean_std(&v);
                    let lo = v.iter().cloned().fold(f64::MAX, f64::min);
                    let hi = v.iter().cloned().fold(f64::MIN, f64::max);
                    ((i + 1) as f64, m, lo, hi)
                })
                .collect();
            bands.push((name, band));
        }
        let path = dir.join(format!("{stem}.png"));
        let title = format!("{} ({} SEEDS)", stem.to_uppercase(), g.len());
        let series: Vec<(&str, &[crate::plot::BandPoint])> =
            bands.iter().map(|(n, b)| (*n, b.as_slice())).collect();
        crate::plot::band_chart(&path, &title, "EPISODE", "%", &series, Some((0.0, 100.0)))?;
        out.push(path);
    }
    Ok(out)
}

/// What the report needs of one run folder: its cell, metrics and evaluation.
pub fn load_run(root: &Path, cell: &Cell) -> Option<RunRecord> {
    let dir = root.join("runs").join(cell.name());
    let eval: Option<EvalReport> = fs::read_to_string(dir.join(EVAL_FILE))
        .ok()
        .and_then(|t| serde_json::from_str(&t).ok());
    let summary: Option<serde_json::Value> = fs::read_to_string(dir.join("summary.json"))
        .ok()
        .and_then(|t| serde_json::from_str(&t).ok());
    let episodes = read_episodes(&dir.join("metrics").join("episodes.csv")).ok()?;
    if episodes.is_empty() {
        return None;
    }
    Some(RunRecord {
        cell: cell.clone(),
        dir,
        episodes,
        summary,
        eval,
    })
}
