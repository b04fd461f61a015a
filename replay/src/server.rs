//! The replay server's loop: takes transitions from every actor, answers sample requests,
//! applies priority updates, publishes statistics, cleans up after dead peers and snapshots.

use std::collections::VecDeque;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use alsac_common::config::RunConfig;
use alsac_common::transport::topology::Topology;
use alsac_common::transport::{ActiveSample, TransitionsSubscriber, Transport};
use alsac_common::wire::{
    BatchLayout, PolicyVersion, ReplayStats, SampleStatus, ACTION_DIM, OBS_DIM,
};
use alsac_common::{RunId, Shutdown};

use crate::{log, snapshot};
use crate::{ReplayError, ReplayTable};

/// What the server needs to run.
#[derive(Debug, Clone)]
pub struct ReplaySettings {
    /// The run whose services to serve.
    pub run: RunId,
    /// The run's config (`[replay]`, `[nets]`, `[transport]` and the seed are used).
    pub config: RunConfig,
    /// Folder of the snapshots (`<run dir>/replay`).
    pub snapshot_dir: PathBuf,
}

/// What the server did, returned when it stops.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct ReplayReport {
    /// Transitions held at the end.
    pub size: u64,
    /// Transitions inserted in total (snapshots included).
    pub inserted: u64,
    /// Transitions sampled in total.
    pub sampled: u64,
    /// Transitions dropped for NaN or infinite values.
    pub rejected_non_finite: u64,
    /// Messages rejected by header validation.
    pub rejected_wire: u64,
    /// The snapshot restored at start.
    pub restored_from: Option<PathBuf>,
    /// The snapshot written at the end.
    pub final_snapshot: Option<PathBuf>,
}

struct Pending {
    active: ActiveSample,
    since: Instant,
}

/// Serves until `shutdown` is triggered, then writes a final snapshot.
pub fn run(settings: ReplaySettings, shutdown: Shutdown) -> Result<ReplayReport, ReplayError> {
    let config = &settings.config;
    let max_batch = config.transport.max_batch as usize;
    let history = config.nets.history_len as usize;
    let template = ReplayTable::new(
        &config.replay,
        config.learner.batch_size as usize,
        config.run.seed,
    )?;
    eprintln!(
        "replay: capacity {} transitions, {:.1} MiB of columns",
        template.table.capacity(),
        template.table.bytes() as f64 / (1 << 20) as f64
    );
    let restored = snapshot::restore(&settings.snapshot_dir, template)?;
    for skipped in &restored.skipped {
        eprintln!("replay: warning: skipped {skipped}");
    }
    if let Some(from) = &restored.from {
        eprintln!(
            "replay: restored {} transitions from {}",
            restored.replay.len(),
            from.display()
        );
    }
    let restored_from = restored.from.clone();
    let mut replay = restored.replay;
    let mut log = if config.replay.append_log {
        let (replayed, warnings) = log::replay_logs(&settings.snapshot_dir, &mut replay);
        for w in &warnings {
            eprintln!("replay: warning: log {w}");
        }
        if replayed > 0 {
            eprintln!("replay: replayed {replayed} transitions from the append log");
        }
        Some(log::TransitionLog::start(
            &settings.snapshot_dir,
            replay.table.inserted(),
        )?)
    } else {
        None
    };

    let transport = Transport::connect(
        &settings.run,
        Topology::new(config),
        Duration::from_secs(config.transport.send_timeout_secs),
        "replay",
    )?;
    let mut transitions = transport.transitions_subscriber()?;
    let mut priorities = transport.priorities_subscriber()?;
    let mut server = transport.sample_server()?;
    let mut stats = transport.replay_stats_publisher()?;

    let min_size = config.replay.min_size;
    let snapshot_every = Duration::from_secs(config.replay.snapshot_interval_secs);
    let cleanup_every = Duration::from_secs(config.transport.cleanup_interval_secs);
    let stats_every = Duration::from_millis(250);
    let mut last_snapshot = Instant::now();
    let mut last_cleanup = Instant::now();
    let mut last_stats = Instant::now();
    let mut rate_base = (Instant::now(), replay.table.inserted(), replay.sampled);
    let mut pending: VecDeque<Pending> = VecDeque::new();

    while !shutdown.is_triggered() {
        let mut busy = false;

        while let Some(active) = server.receive()? {
            pending.push_back(Pending {
                active,
                since: Instant::now(),
            });
        }
        while let Some(front) = pending.front() {
            let request = *front.active.request();
            let b = request.batch_size as usize;
            let size = replay.len() as u64;
            let status = if b == 0 || b > max_batch || b > replay.table.capacity() {
                Some(SampleStatus::BadRequest)
            } else if size < min_size.max(1).max(b as u64) {
                // Too few items yet, or fewer than the batch: come back later.
                Some(SampleStatus::NotReady)
            } else if replay.limiter.can_sample(size, b) {
                None
            } else if front.since.elapsed() >= Duration::from_millis(request.max_wait_ms as u64) {
                Some(SampleStatus::RateLimited)
            } else {
                break; // keep the queue in order: wait for inserts
            };
            let Some(Pending { active, .. }) = pending.pop_front() else {
                break;
            };
            busy = true;
            if !active.is_connected() {
                continue; // the learner that asked is gone
            }
            match status {
                Some(status) => server.respond_status(active, status, size, min_size)?,
                None => {
                    let layout = BatchLayout {
                        batch_size: b,
                        history_len: history,
                        obs_dim: OBS_DIM,
                        action_dim: ACTION_DIM,
                    };
                    let beta = request.beta as f64;
                    server.respond_batch(
                        active,
                        layout,
                        size,
                        min_size,
                        PolicyVersion(0),
                        |cols| replay.sample_into(cols, beta),
                    )?;
                }
            }
        }

        // Take transitions only while the limiter allows: otherwise they wait in the actors'
        // queues and the actors block (backpressure, nothing dropped).
        let mut batches = 0;
        while batches < 64 && replay.limiter.can_insert() {
            let got = take_batch(&mut transitions, &mut replay, &mut log)?;
            if got == 0 {
                break;
            }
            batches += got;
        }
        if let Some(log) = log.as_mut() {
            log.flush()?;
        }
        busy |= batches > 0;

        busy |= priorities.drain(usize::MAX, |_, updates| {
            replay.update_priorities(updates);
        })? > 0;

        let now = Instant::now();
        if now - last_stats >= stats_every {
            let elapsed = (now - rate_base.0).as_secs_f64().max(1e-9);
            let size = replay.len() as u64;
            let s = ReplayStats {
                size,
                capacity: replay.table.capacity() as u64,
                inserted_total: replay.table.inserted(),
                sampled_total: replay.sampled,
                inserts_per_sec: ((replay.table.inserted() - rate_base.1) as f64 / elapsed) as f32,
                samples_per_sec: ((replay.sampled - rate_base.2) as f64 / elapsed) as f32,
                inserts_blocked: u32::from(!replay.limiter.can_insert()),
                samples_blocked: u32::from(!replay.limiter.can_sample(size, 1)),
                rejected_non_finite: replay.rejected_non_finite,
                rejected_wire: transitions.rejected() + priorities.rejected() + server.rejected(),
            };
            stats.publish(s, PolicyVersion(0))?;
            stats.update_connections()?;
            rate_base = (now, replay.table.inserted(), replay.sampled);
            last_stats = now;
        }
        if now - last_cleanup >= cleanup_every {
            transport.cleanup_dead_nodes();
            last_cleanup = now;
        }
        if config.replay.snapshot_interval_secs > 0 && now - last_snapshot >= snapshot_every {
            snapshot::write(&settings.snapshot_dir, &replay)?;
            rotate(&mut log, &settings.snapshot_dir, &replay)?;
            last_snapshot = Instant::now();
        }
        if !busy {
            std::thread::sleep(Duration::from_micros(100));
        }
    }

    // Stopping (the launcher stops the actors first): store what they left queued, which the
    // rate limiter was holding back, so that nothing delivered is lost with the process.
    while take_batch(&mut transitions, &mut replay, &mut log)? > 0 {}
    if let Some(log) = log.as_mut() {
        log.flush()?;
    }
    let final_snapshot = Some(snapshot::write(&settings.snapshot_dir, &replay)?);
    rotate(&mut log, &settings.snapshot_dir, &replay)?;
    Ok(ReplayReport {
        size: replay.len() as u64,
        inserted: replay.table.inserted(),
        sampled: replay.sampled,
        rejected_non_finite: replay.rejected_non_finite,
        rejected_wire: transitions.rejected() + priorities.rejected() + server.rejected(),
        restored_from,
        final_snapshot,
    })
}

/// Takes one queued batch of transitions into the table (and the append log); returns the
/// batches taken, 0 when the queue is empty.
fn take_batch(
    transitions: &mut TransitionsSubscriber,
    replay: &mut ReplayTable,
    log: &mut Option<log::TransitionLog>,
) -> Result<usize, ReplayError> {
    let mut log_error = None;
    // Fair between actors: with the limiter holding inserts back, a plain drain would serve
    // the first actor's queue only.
    let got = transitions.drain_fair(1, |_, batch| {
        for t in batch {
            if replay.insert(t).is_some() {
                if let Some(log) = log.as_mut() {
                    if let Err(e) = log.append(t) {
                        log_error.get_or_insert(e);
                    }
                }
            }
        }
    })?;
    match log_error {
        Some(e) => Err(e),
        None => Ok(got),
    }
}

/// After a snapshot: a new log from the snapshot's key; logs older than every kept snapshot go.
fn rotate(
    log: &mut Option<log::TransitionLog>,
    dir: &std::path::Path,
    replay: &ReplayTable,
) -> Result<(), ReplayError> {
    if let Some(log) = log.as_mut() {
        let oldest = snapshot::keys(dir).last().copied().unwrap_or(0);
        log.rotate(replay.table.inserted(), oldest)?;
    }
    Ok(())
}
