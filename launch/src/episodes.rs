//! A run's episode metrics, `metrics/episodes.csv` (one row per finished episode, appended
//! across sessions), and the learning curves drawn from it into `plots/`.

use std::fs;
use std::path::{Path, PathBuf};

use alsac_common::wire::EpisodeSummary;
use anyhow::{Context, Result};
use serde::{Deserialize, Serialize};

use crate::run_dir::RunDir;

/// One row of `metrics/episodes.csv`: one finished episode. Written and read by its header
/// through the `csv` crate (the report and the tests read it the same way).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeCsvRow {
    /// 1-based episode number of the run (all actors, all sessions).
    pub episode: u64,
    /// The actor that ran it.
    pub actor: u32,
    /// Its env within the actor.
    pub env: u32,
    /// The episode's number within its env.
    pub actor_episode: u64,
    /// Undiscounted return.
    #[serde(rename = "return")]
    pub episode_return: f64,
    /// Share of steps within delta of the target, in [0, 1].
    pub success_rate: f64,
    /// Share of steps without a collision, in [0, 1].
    pub safety_rate: f64,
    /// Steps in collision.
    pub collision_steps: u32,
    /// Steps of the episode.
    pub length_steps: u32,
    /// Distance to the target at the end, m.
    pub final_distance_m: f64,
    /// The learner update of the policy that acted (0: random warm-up).
    pub policy_version: u64,
    /// Env steps of the whole run when the episode ended (earlier sessions included).
    pub env_steps_total: u64,
    /// Seconds of the run's sessions so far.
    pub wall_secs: f64,
}

fn round(x: f64, places: i32) -> f64 {
    let k = 10f64.powi(places);
    (x * k).round() / k
}

impl EpisodeCsvRow {
    /// The row of episode `episode` of the run, from the actor's summary and header.
    pub fn new(
        episode: u64,
        h: &alsac_common::wire::Header,
        s: &EpisodeSummary,
        env_steps_total: u64,
        wall_secs: f64,
    ) -> Self {
        Self {
            episode,
            actor: s.actor.0,
            env: s.env.0,
            actor_episode: s.episode.0,
            episode_return: round(s.episode_return, 4),
            success_rate: round(f64::from(s.success_rate), 4),
            safety_rate: round(f64::from(s.safety_rate), 4),
            collision_steps: s.collision_steps,
            length_steps: s.length_steps,
            final_distance_m: round(f64::from(s.final_distance_m), 4),
            policy_version: h.policy_version.0,
            env_steps_total,
            wall_secs: round(wall_secs, 3),
        }
    }
}

/// Appends rows to `episodes.csv`, writing the header only into a new (or empty) file.
pub struct EpisodesWriter {
    path: PathBuf,
    out: csv::Writer<fs::File>,
}

impl EpisodesWriter {
    /// Opens `path` for appending.
    pub fn open(path: &Path) -> Result<Self> {
        let fresh = fs::metadata(path).map_or(true, |m| m.len() == 0);
        let file = fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(path)
            .with_context(|| format!("opening {}", path.display()))?;
        let out = csv::WriterBuilder::new()
            .has_headers(fresh)
            .from_writer(file);
        Ok(Self {
            path: path.to_path_buf(),
            out,
        })
    }

    /// Appends one row (buffered until [`Self::flush`]).
    pub fn append(&mut self, row: &EpisodeCsvRow) -> Result<()> {
        self.out
            .serialize(row)
            .with_context(|| format!("writing {}", self.path.display()))
    }

    /// Writes the buffered rows out.
    pub fn flush(&mut self) -> Result<()> {
        self.out
            .flush()
            .with_context(|| format!("writing {}", self.path.display()))
    }
}

/// Every row of `path`, by its header; the error names the file and the row.
pub fn read_episodes(path: &Path) -> Result<Vec<EpisodeCsvRow>> {
    let mut r = csv::Reader::from_path(path).with_context(|| format!("{}", path.display()))?;
    r.deserialize()
        .map(|row| row.with_context(|| format!("{}", path.display())))
        .collect()
}

/// The rows of `path` for the launcher's own use (none if it is missing; a row that does not
/// parse, such as one cut short by a kill, is skipped).
pub(crate) fn read_episodes_lenient(path: &Path) -> Vec<EpisodeCsvRow> {
    let Ok(mut r) = csv::Reader::from_path(path) else {
        return Vec::new();
    };
    r.deserialize().filter_map(Result::ok).collect()
}

/// Writes the learning curves of `metrics/episodes.csv` to `plots/`.
pub fn write_plots(dir: &RunDir) -> Result<()> {
    let rows = read_episodes_lenient(&dir.metrics().join("episodes.csv"));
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
                0 => 100.0 * r.success_rate,
                1 => 100.0 * r.safety_rate,
                _ => r.episode_return,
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

#[cfg(test)]
mod tests {
    use super::*;
    use alsac_common::wire::{ActorId, EnvId, EpisodeId, Header, PolicyVersion};

    fn row(episode: u64, success: f32) -> EpisodeCsvRow {
        let h = Header {
            policy_version: PolicyVersion(700 + episode),
            ..Header::default()
        };
        let s = EpisodeSummary {
            actor: ActorId(1),
            env: EnvId(3),
            episode: EpisodeId(episode),
            episode_return: -12.345678,
            success_rate: success,
            safety_rate: 0.78,
            collision_steps: 22,
            length_steps: 100,
            final_distance_m: 0.123456,
            diverged_resets: 0,
        };
        EpisodeCsvRow::new(episode, &h, &s, 100 * episode, 1.5 * episode as f64)
    }

    #[test]
    fn rows_appended_over_two_sessions_read_back_under_one_header() -> Result<()> {
        let dir = std::env::temp_dir().join(format!("alsac-episodes-{}", std::process::id()));
        fs::create_dir_all(&dir)?;
        let path = dir.join("episodes.csv");
        let _ = fs::remove_file(&path);
        let rows = [row(1, 0.25), row(2, 0.5), row(3, 0.0)];
        let mut w = EpisodesWriter::open(&path)?;
        w.append(&rows[0])?;
        w.append(&rows[1])?;
        w.flush()?;
        drop(w);
        let mut w = EpisodesWriter::open(&path)?;
        w.append(&rows[2])?;
        w.flush()?;
        let text = fs::read_to_string(&path)?;
        assert_eq!(text.matches("episode,actor").count(), 1, "{text}");
        // Rates as written, not as f32 widened: 0.78, not 0.7799999713897705.
        assert!(
            text.contains(",0.78,") && text.contains(",-12.3457,"),
            "{text}"
        );
        assert_eq!(read_episodes(&path)?, rows.to_vec());
        // A row cut short by a kill is an error for the report, skipped by the launcher.
        fs::write(&path, format!("{text}4,1,3,4,-1.0,0.5"))?;
        assert!(read_episodes(&path).is_err());
        assert_eq!(read_episodes_lenient(&path), rows.to_vec());
        fs::remove_dir_all(&dir)?;
        Ok(())
    }
}
