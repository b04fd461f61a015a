//! A run's episode metrics, `metrics/episodes.csv` (one row per finished episode, appended
//! across sessions), and the learning curves drawn from it into `plots/`.

use std::fs;
use std::io::BufRead;
use std::path::Path;

use alsac_common::wire::EpisodeSummary;
use anyhow::Result;

use crate::run_dir::RunDir;

/// The episode metrics file: one row per finished episode, appended across sessions.
pub(crate) const EPISODES_HEADER: &str = "episode,actor,env,actor_episode,return,success_rate,safety_rate,collision_steps,length_steps,final_distance_m,policy_version,env_steps_total,wall_secs";

/// Appends one `episodes.csv` row (columns of [`EPISODES_HEADER`]).
pub(crate) fn episode_row(
    rows: &mut String,
    episode: u64,
    h: &alsac_common::wire::Header,
    s: &EpisodeSummary,
    env_steps: u64,
    wall_secs: f64,
) {
    use std::fmt::Write as _;
    let _ = writeln!(
        rows,
        "{},{},{},{},{:.4},{:.4},{:.4},{},{},{:.4},{},{},{:.3}",
        episode,
        s.actor.0,
        s.env.0,
        s.episode.0,
        s.episode_return,
        s.success_rate,
        s.safety_rate,
        s.collision_steps,
        s.length_steps,
        s.final_distance_m,
        h.policy_version.0,
        env_steps,
        wall_secs
    );
}

/// The columns of an `episodes.csv` row that the launcher reads back.
pub(crate) struct EpisodeRow {
    pub(crate) ret: f64,
    pub(crate) success: f64,
    pub(crate) safety: f64,
    /// Env steps of the run so far (0 in files written before the column counted across
    /// sessions).
    pub(crate) env_steps_total: u64,
    pub(crate) wall_secs: f64,
}

/// The rows of `path` (none if it cannot be read; unreadable rows are skipped).
pub(crate) fn read_episode_rows(path: &Path) -> Vec<EpisodeRow> {
    let Ok(f) = fs::File::open(path) else {
        return Vec::new();
    };
    std::io::BufReader::new(f)
        .lines()
        .map_while(Result::ok)
        .skip(1)
        .filter_map(|l| {
            let c: Vec<&str> = l.split(',').collect();
            Some(EpisodeRow {
                ret: c.get(4)?.parse().ok()?,
                success: c.get(5)?.parse().ok()?,
                safety: c.get(6)?.parse().ok()?,
                env_steps_total: c.get(11).and_then(|v| v.parse().ok()).unwrap_or(0),
                wall_secs: c.get(12).and_then(|v| v.parse().ok()).unwrap_or(0.0),
            })
        })
        .collect()
}

/// Writes the learning curves of `metrics/episodes.csv` to `plots/`.
pub fn write_plots(dir: &RunDir) -> Result<()> {
    let rows = read_episode_rows(&dir.metrics().join("episodes.csv"));
    let x: Vec<f64> = (1..=rows.len()).map(|i| i as f64).collect();
    let curves = [
        ("success_rate.png", "SUCCESS RATE", Some((0.0, 100.0))),
        ("safety_rate.png", "SAFETY RATE", Some((0.0, 100.0))),
        ("return.png", "RETURN", None),
    ];
    for (i, (file, title, range)) in curves.into_iter().enumerate() {
        let v: Vec<f64> = rows
            .iter()
            .map(|r| match i {
                0 => 100.0 * r.success,
                1 => 100.0 * r.safety,
                _ => r.ret,
            })
            .collect();
        let avg = crate::plot::moving_average(&v, 20);
        let raw: Vec<(f64, f64)> = x.iter().copied().zip(v).collect();
        let smooth: Vec<(f64, f64)> = x.iter().copied().zip(avg).collect();
        let yname = if range.is_some() { "%" } else { "" };
        crate::plot::line_chart(
            &dir.plots().join(file),
            title,
            "EPISODE",
            yname,
            &[("EPISODE", &raw), ("MEAN OF 20", &smooth)],
            range,
        )?;
    }
    Ok(())
}
