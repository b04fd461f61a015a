//! The learner's metrics file, `<run dir>/metrics/learner.csv`: opened for appending across
//! sessions (an older build's narrower file widened, a foreign one refused), one row per
//! logging interval. The SAC and TD3 loop's rows are written here; PPO's loop writes its own
//! columns (`ppo_process::PPO_METRICS_HEADER`) through `open_csv`.

use std::fs;
use std::io::Write;
use std::path::{Path, PathBuf};

use crate::algorithm::UpdateStats;
use crate::error::LearnerError;

/// Columns of `learner.csv`.
pub const METRICS_HEADER: &str =
    "updates,wall_secs,critic_loss,actor_loss,alpha,entropy,mean_q,updates_per_sec,sampled_transitions,cost_rate,multiplier";

/// `learner.csv` of the SAC and TD3 loop, open for appending.
pub(crate) struct Metrics {
    path: PathBuf,
    file: fs::File,
}

/// Opens `path` for appending (its folder created), writing `header` first when the file is
/// new or empty: `learner.csv` of either loop, continued across sessions. A file an older build
/// wrote with fewer columns (its header a prefix of `header`) is first rewritten under `header`,
/// its short rows padded with empty fields, so that every row has the header's columns; a file with
/// other columns is refused, naming both headers, rather than appended to.
pub(crate) fn open_csv(path: &Path, header: &str) -> Result<fs::File, LearnerError> {
    let err = |source| LearnerError::Metrics {
        path: path.to_path_buf(),
        source,
    };
    if let Some(parent) = path.parent() {
        fs::create_dir_all(parent).map_err(err)?;
    }
    let text = match fs::read_to_string(path) {
        Ok(text) => text,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => String::new(),
        Err(e) => return Err(err(e)),
    };
    let fresh = text.is_empty();
    if !fresh {
        let found = text.lines().next().unwrap_or_default();
        if found != header {
            let Some(added) = header
                .strip_prefix(found)
                .filter(|rest| !found.is_empty() && rest.starts_with(','))
            else {
                return Err(LearnerError::MetricsColumns {
                    path: path.to_path_buf(),
                    found: found.to_string(),
                    expected: header.to_string(),
                });
            };
            // Rows already as wide as the header (a newer build appended before this check
            // existed) keep their fields. The columns are numbers: no field holds a comma.
            let commas = header.matches(',').count();
            let mut out = String::with_capacity(text.len() + text.len() / 8 + added.len());
            out.push_str(header);
            out.push('\n');
            for line in text.lines().skip(1) {
                out.push_str(line);
                for _ in line.matches(',').count()..commas {
                    out.push(',');
                }
                out.push('\n');
            }
            let tmp = path.with_extension("csv.tmp");
            fs::write(&tmp, out)
                .and_then(|()| fs::rename(&tmp, path))
                .map_err(err)?;
        }
    }
    let mut file = fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(path)
        .map_err(err)?;
    if fresh {
        writeln!(file, "{header}").map_err(err)?;
    }
    Ok(file)
}

impl Metrics {
    pub(crate) fn open(path: &Path) -> Result<Self, LearnerError> {
        Ok(Self {
            path: path.to_path_buf(),
            file: open_csv(path, METRICS_HEADER)?,
        })
    }

    /// One row; the last two columns (the constraint's cost rate and multiplier) are empty
    /// without `[learner.lagrangian]`, the cost rate until its first window is full.
    pub(crate) fn row(
        &mut self,
        updates: u64,
        wall: f64,
        s: &UpdateStats,
        ups: f64,
        sampled: u64,
        constraint: Option<(Option<f64>, f64)>,
    ) -> Result<(), LearnerError> {
        let (cost, multiplier) = match constraint {
            Some((c, m)) => (c.map(|c| c.to_string()).unwrap_or_default(), m.to_string()),
            None => (String::new(), String::new()),
        };
        writeln!(
            self.file,
            "{updates},{wall:.3},{},{},{},{},{},{ups:.2},{sampled},{cost},{multiplier}",
            s.critic_loss, s.actor_loss, s.alpha, s.entropy, s.mean_q
        )
        .and_then(|_| self.file.flush())
        .map_err(|source| LearnerError::Metrics {
            path: self.path.clone(),
            source,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::open_csv;
    use crate::error::LearnerError;
    use std::io::Write;

    #[test]
    fn an_older_metrics_file_is_widened_and_a_foreign_one_refused() {
        let dir = std::env::temp_dir().join(format!("alsac-csv-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let path = dir.join("learner.csv");
        // New: the header, then the rows.
        let mut f = open_csv(&path, "a,b").expect("new");
        writeln!(f, "1,2").expect("row");
        drop(f);
        // A build with a third column continues it: the old rows get an empty field, a row
        // already three wide keeps its own, and the new rows follow.
        std::fs::write(&path, "a,b\n1,2\n3,4,5\n").expect("old file");
        let mut f = open_csv(&path, "a,b,c").expect("widened");
        writeln!(f, "6,7,8").expect("row");
        drop(f);
        let text = std::fs::read_to_string(&path).expect("read");
        assert_eq!(text, "a,b,c\n1,2,\n3,4,5\n6,7,8\n");
        // The same header again: appended as it is.
        drop(open_csv(&path, "a,b,c").expect("same"));
        assert_eq!(std::fs::read_to_string(&path).expect("read"), text);
        // Columns that are not a prefix: refused, naming the file and both headers, and the
        // file is left as it was.
        let e = open_csv(&path, "a,x,c,d").expect_err("foreign");
        assert!(matches!(e, LearnerError::MetricsColumns { .. }), "{e}");
        let shown = e.to_string();
        assert!(
            shown.contains("learner.csv") && shown.contains("`a,b,c`"),
            "{shown}"
        );
        assert_eq!(std::fs::read_to_string(&path).expect("read"), text);
        std::fs::remove_dir_all(&dir).ok();
    }
}
