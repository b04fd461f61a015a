//! The children of a run as the launcher supervises them: starting one (its `argv[0]`, log,
//! thread limit, core and death signal), restarting the ones that exit within their budget
//! (`tend`, one pass of `train`'s and `actors`' loops), stopping them (SIGTERM, then SIGKILL
//! past a grace), a child's final report line, a child's stdout read line by line on a thread
//! (for the benches and the end-to-end tests), and the `pids` file tools and tests read.

use std::collections::VecDeque;
use std::fs;
use std::io::{BufRead, BufReader};
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::AtomicBool;
use std::sync::mpsc::{self, Receiver};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{Context, Result};

use crate::run_dir::RunDir;

/// Takes `child`'s piped stdout and reads it line by line on a thread, so that a caller can
/// wait for a line with a timeout; the thread ends at end of file or when the receiver is
/// dropped. `None` when stdout was not piped (or was taken already).
pub fn stdout_lines(child: &mut Child) -> Option<Receiver<String>> {
    let stdout = child.stdout.take()?;
    let (tx, lines) = mpsc::channel();
    std::thread::spawn(move || {
        for line in BufReader::new(stdout).lines() {
            let Ok(line) = line else { break };
            if tx.send(line).is_err() {
                break;
            }
        }
    });
    Some(lines)
}

/// One child's recent restarts: the back-off before the next, or none when the budget of the
/// window is spent (`run.max_restarts` within `run.restart_window_secs`). The back-off doubles
/// with each restart in the window (by default 0.5 s, 1 s, ... 16 s).
#[derive(Debug)]
pub(crate) struct RestartBudget {
    max: u32,
    window: Duration,
    first_backoff: Duration,
    recent: VecDeque<Instant>,
}

impl RestartBudget {
    /// `max` restarts within `window`, the first after `first_backoff`.
    pub(crate) fn new(max: u32, window: Duration, first_backoff: Duration) -> Self {
        Self {
            max,
            window,
            first_backoff,
            recent: VecDeque::new(),
        }
    }

    /// The budget `[run]` gives.
    pub(crate) fn of(run: &alsac_common::config::RunSection) -> Self {
        Self::new(
            run.max_restarts,
            Duration::from_secs(run.restart_window_secs),
            Duration::from_millis(run.restart_backoff_ms),
        )
    }

    /// Restarts allowed within the window.
    pub(crate) fn max(&self) -> u32 {
        self.max
    }

    /// The window.
    pub(crate) fn window(&self) -> Duration {
        self.window
    }

    /// Counts a restart at `now` and returns its back-off, or `None` (and counts nothing) when
    /// `max` restarts already fall within the last `window`.
    pub(crate) fn next(&mut self, now: Instant) -> Option<Duration> {
        while self
            .recent
            .front()
            .is_some_and(|t| now.duration_since(*t) >= self.window)
        {
            self.recent.pop_front();
        }
        let n = self.recent.len() as u32;
        if n >= self.max {
            return None;
        }
        self.recent.push_back(now);
        Some(self.first_backoff * (1 << n.min(5)))
    }
}
/// The niceness actors run at (`spawn_child` sets it).
pub const ACTOR_NICE: i32 = 19;

/// One child of a run: how to start it again, and its restarts so far.
pub(crate) struct Supervised {
    pub(crate) name: String,
    /// argv[0] as `ps` shows it (`alsac-replay`, ...).
    pub(crate) arg0: String,
    pub(crate) command: Vec<std::ffi::OsString>,
    pub(crate) threads: u32,
    pub(crate) log: PathBuf,
    pub(crate) child: Option<Child>,
    pub(crate) restarts: u32,
    /// The restarts of the recent window, for the budget and the back-off.
    pub(crate) budget: RestartBudget,
    /// When a child that died is due to start again (its back-off).
    pub(crate) restart_at: Option<Instant>,
    /// The learner's thread count where the learner gets cores of its own (see
    /// [`cores_for`]); None where it shares them or no learner runs (an actor host).
    pub(crate) pin: Option<u32>,
}

impl Supervised {
    pub(crate) fn spawn(&mut self) -> Result<()> {
        self.child = Some(spawn_child(
            &self.name,
            &self.arg0,
            &self.command,
            self.threads,
            &self.log,
            self.pin,
        )?);
        Ok(())
    }

    pub(crate) fn pid(&self) -> Option<u32> {
        self.child.as_ref().map(|c| c.id())
    }
}

/// The learner's threads where a run's learner gets cores of its own ([`spawn_child`]'s
/// `pin`), None where it shares them. SAC's and TD3's
/// learner is the bottleneck and never waits, so it keeps its cores. PPO's learner waits for
/// its actors' segments for part of every iteration and its actors for its weights: pinned,
/// the learner's core idled while the actors queued on the other one (the full system on 2
/// cores collected 4,497 env steps/s with 1.4 of the 2 cores busy). Unpinned, the actors at
/// nice 19 still yield to the learner whenever it runs, and take both cores when it waits.
pub(crate) fn pins_learner(config: &alsac_common::config::RunConfig) -> Option<u32> {
    (config.learner.algorithm != alsac_common::config::AlgorithmKind::Ppo)
        .then(|| config.learner.threads.max(1))
}

/// The cores a child started as `arg0` may run on, where the learner's `pin` threads get cores
/// of their own on a machine of `cores`: the learner runs on `0..T` and everything else on
/// `T..cores`. Nothing is pinned where that would leave no core for the rest: a learner that
/// asks for every core gets them all, and the actors (at nice 19) take what it leaves. (Before
/// this, such a learner was held to `cores - 1` cores, and `learner.threads = 2` on 2 cores ran
/// two threads on one core.)
pub(crate) fn cores_for(
    arg0: &str,
    pin: Option<u32>,
    cores: usize,
) -> Option<std::ops::Range<usize>> {
    let t = pin? as usize;
    if t == 0 || t >= cores {
        return None;
    }
    match arg0 {
        "alsac-learner" => Some(0..t),
        "alsac-actor" | "alsac-replay" => Some(t..cores),
        _ => None,
    }
}

/// Starts `command` (argv[0] shown as `arg0`) with its output appended to `log`, compute
/// threads limited to `threads`, and SIGTERM delivered to it when the launcher dies. With
/// `pin` (a run with a learner: its thread count), the learner and the rest get separate
/// cores ([`cores_for`]).
pub(crate) fn spawn_child(
    name: &str,
    arg0: &str,
    command: &[std::ffi::OsString],
    threads: u32,
    log: &Path,
    pin: Option<u32>,
) -> Result<Child> {
    // Actors yield the CPU to the learner: on 2 cores, N actors at the default priority would
    // take a learner's core share down to 2/(N+1). At nice 19 the scheduler weighs them 15/1024
    // of the learner, so the learner keeps its core and the actors share what is left (nice 10
    // left the learner 80% of a core: 79% efficiency in `alsac bench system`).
    let nice = if arg0 == "alsac-actor" { ACTOR_NICE } else { 0 };
    // And the learner gets cores of its own: without this, 25 times a second an actor took
    // the learner's core for a time slice (72% of a core, 73% efficiency).
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let cpus = cores_for(arg0, pin, cores);
    let out = fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(log)
        .with_context(|| format!("opening {}", log.display()))?;
    let err = out.try_clone().context("cloning a log handle")?;
    let mut cmd = Command::new(&command[0]);
    cmd.arg0(arg0)
        .args(&command[1..])
        .env("RAYON_NUM_THREADS", threads.to_string())
        .env("OMP_NUM_THREADS", threads.to_string())
        .stdin(Stdio::null())
        .stdout(out)
        .stderr(err);
    let launcher = std::process::id() as libc::pid_t;
    // SAFETY: sigprocmask, prctl, getppid and _exit are async-signal-safe; the closure
    // allocates nothing. The child gets SIGTERM when the launcher dies, so none outlives it
    // holding shared memory. A launcher that died between the fork and the prctl sends no
    // signal: the child then has another parent already and exits at once, before it starts
    // anything. One that dies after the prctl but before the exec sends its SIGTERM to a child
    // that still runs the launcher's own handler, which would swallow it: so SIGTERM is blocked
    // first, stays pending across the exec, and reaches the child's handler when the child
    // unblocks it once that is installed (`common::process_args`).
    unsafe {
        cmd.pre_exec(move || {
            let mut term: libc::sigset_t = std::mem::zeroed();
            libc::sigemptyset(&mut term);
            libc::sigaddset(&mut term, libc::SIGTERM);
            if libc::sigprocmask(libc::SIG_BLOCK, &term, std::ptr::null_mut()) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            if libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            if libc::getppid() != launcher {
                libc::_exit(1);
            }
            if nice != 0 && libc::setpriority(libc::PRIO_PROCESS, 0, nice) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            if let Some(range) = cpus.clone() {
                let mut set: libc::cpu_set_t = std::mem::zeroed();
                for cpu in range {
                    libc::CPU_SET(cpu, &mut set);
                }
                // Best effort: a container may forbid it; the run still works without.
                libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set);
            }
            Ok(())
        });
    }
    cmd.spawn()
        .with_context(|| format!("starting {name} ({:?})", command[0]))
}

/// The last line of `path` that parses as a JSON object (a child's final report).
pub(crate) fn last_json_line(path: &Path) -> Option<serde_json::Value> {
    let f = fs::File::open(path).ok()?;
    let mut last = None;
    for line in std::io::BufReader::new(f).lines().map_while(Result::ok) {
        if line.starts_with('{') {
            if let Ok(v) = serde_json::from_str::<serde_json::Value>(&line) {
                last = Some(v);
            }
        }
    }
    last
}

/// `pids`: one `name pid` line per child (0 while it waits for a restart), for tools and tests.
pub(crate) fn write_pids(dir: &RunDir, children: &[Supervised]) {
    let text: String = children
        .iter()
        .map(|c| format!("{} {}\n", c.name, c.pid().unwrap_or(0)))
        .collect();
    let tmp = dir.root.join("pids.tmp");
    if fs::write(&tmp, text).is_ok() {
        let _ = fs::rename(&tmp, dir.root.join("pids"));
    }
}

/// The `<name> <pid>` lines [`write_pids`] wrote at `path`, children not running (pid 0) and
/// unreadable lines left out; nothing where the file cannot be read.
pub(crate) fn read_pids(path: &Path) -> Vec<(String, u32)> {
    fs::read_to_string(path)
        .unwrap_or_default()
        .lines()
        .filter_map(|l| {
            let (name, pid) = l.rsplit_once(' ')?;
            let pid: u32 = pid.trim().parse().ok()?;
            (pid > 0).then(|| (name.to_string(), pid))
        })
        .collect()
}

/// A flag raised by SIGINT or SIGTERM.
pub(crate) fn install_stop_flag() -> Result<Arc<AtomicBool>> {
    let flag = Arc::new(AtomicBool::new(false));
    for s in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
        signal_hook::flag::register(s, flag.clone()).context("installing signal handlers")?;
    }
    Ok(flag)
}

/// What one pass of `tend` did.
pub(crate) struct Tended {
    /// A child was started again, so the `pids` file is out of date.
    pub(crate) respawned: bool,
    /// Why the run cannot go on: a child whose status could not be read, or one whose
    /// restart budget is spent.
    pub(crate) failure: Option<String>,
}

/// One pass of a launcher's supervision loop: starts again each child whose back-off has
/// passed, and schedules a restart (within its budget, noted on `progress`) of each that
/// exited. `expected(c)` says that child's exit is the end of the run and not a failure (an
/// actor host's bridge after the learner host's stop): the pass ends there. `event` hears each
/// exit and restart, for the launcher's log.
pub(crate) fn tend(
    children: &mut [Supervised],
    progress: &crate::progress::ProgressOutput,
    expected: impl Fn(&Supervised) -> bool,
    mut event: impl FnMut(&str),
) -> Result<Tended> {
    let mut respawned = false;
    for c in children.iter_mut() {
        if let Some(at) = c.restart_at {
            if Instant::now() >= at {
                c.restart_at = None;
                c.spawn()?;
                event(&format!(
                    "restarted {} (pid {:?}, restart {})",
                    c.name,
                    c.pid(),
                    c.restarts
                ));
                respawned = true;
            }
            continue;
        }
        let status = match c.child.as_mut().map(|ch| ch.try_wait()) {
            Some(Ok(Some(s))) => s,
            Some(Ok(None)) | None => continue,
            Some(Err(e)) => {
                let failure = Some(format!("{}: {e}", c.name));
                return Ok(Tended { respawned, failure });
            }
        };
        c.child = None;
        if expected(c) {
            break;
        }
        let msg = format!("{} exited ({status}); see {}", c.name, c.log.display());
        event(&msg);
        let Some(backoff) = c.budget.next(Instant::now()) else {
            let failure = Some(format!(
                "{msg}; restart budget of {} in {} s spent (run.max_restarts, \
                 run.restart_window_secs)",
                c.budget.max(),
                c.budget.window().as_secs()
            ));
            return Ok(Tended { respawned, failure });
        };
        c.restarts += 1;
        c.restart_at = Some(Instant::now() + backoff);
        progress.note(&format!(
            "alsac: {msg}; restarting in {:.1} s",
            backoff.as_secs_f64()
        ));
    }
    Ok(Tended {
        respawned,
        failure: None,
    })
}

/// Stops a group of children: SIGTERM to all, then waits up to `grace` for each, and SIGKILLs
/// (and reaps) whoever is still running at the deadline.
pub(crate) fn stop_group(group: &mut [Supervised], grace: Duration) {
    stop_children(group.iter_mut().filter_map(|c| c.child.as_mut()), grace);
}

/// `stop_group` for bare children (`bench system`'s phases).
pub(crate) fn stop_children<'a>(
    children: impl IntoIterator<Item = &'a mut Child>,
    grace: Duration,
) {
    let mut children: Vec<&mut Child> = children.into_iter().collect();
    for c in &children {
        // SAFETY: kill(2) on our own child's pid.
        unsafe {
            libc::kill(c.id() as i32, libc::SIGTERM);
        }
    }
    let deadline = Instant::now() + grace;
    for child in children.iter_mut() {
        loop {
            match child.try_wait() {
                Ok(Some(_)) | Err(_) => break,
                Ok(None) if Instant::now() >= deadline => {
                    let _ = child.kill();
                    let _ = child.wait();
                    break;
                }
                Ok(None) => std::thread::sleep(Duration::from_millis(20)),
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The cores a child started as `arg0` may run on, as its `/proc/self/status` says.
    fn allowed_cores(arg0: &str, pin: Option<u32>, dir: &Path) -> String {
        let log = dir.join(format!("{arg0}-{pin:?}.log"));
        let cmd: Vec<std::ffi::OsString> = vec![
            "/bin/sh".into(),
            "-c".into(),
            "grep Cpus_allowed_list /proc/self/status".into(),
        ];
        let mut child = spawn_child("probe", arg0, &cmd, 1, &log, pin).expect("spawning sh");
        assert!(child.wait().expect("waiting for sh").success());
        let text = fs::read_to_string(&log).expect("the probe's log");
        text.split(':')
            .nth(1)
            .expect("a Cpus_allowed_list line")
            .trim()
            .to_string()
    }

    #[test]
    fn a_ppo_learner_shares_the_cores_and_an_off_policy_one_gets_its_own() {
        let mut config = alsac_common::config::RunConfig::default();
        assert_eq!(
            pins_learner(&config),
            Some(1),
            "SAC's learner keeps a core of its own"
        );
        config.learner.threads = 2;
        assert_eq!(
            pins_learner(&config),
            Some(2),
            "and its threads decide how many"
        );
        config.learner.algorithm = alsac_common::config::AlgorithmKind::Ppo;
        assert_eq!(
            pins_learner(&config),
            None,
            "PPO's learner waits on its actors"
        );
        let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
        if cores < 2 {
            eprintln!("skipped: pinning needs 2 cores, this machine has {cores}");
            return;
        }
        let dir = std::env::temp_dir().join(format!("alsac-pin-{}", std::process::id()));
        fs::create_dir_all(&dir).expect("a temp dir");
        let everything = allowed_cores("alsac-learner", None, &dir);
        if !everything.starts_with("0-") {
            eprintln!("skipped: this process may run on cores {everything}, not 0 and more");
            let _ = fs::remove_dir_all(&dir);
            return;
        }
        assert_eq!(allowed_cores("alsac-actor", None, &dir), everything);
        assert_eq!(allowed_cores("alsac-learner", Some(1), &dir), "0");
        let rest = allowed_cores("alsac-actor", Some(1), &dir);
        assert!(
            rest != everything && !rest.starts_with('0'),
            "actors on {rest}"
        );
        let _ = fs::remove_dir_all(&dir);
    }

    #[test]
    fn the_learner_gets_its_threads_cores_and_the_rest_the_others_unless_it_asks_for_all() {
        // One learner thread on 2 cores: core 0 for it, core 1 for the rest.
        assert_eq!(cores_for("alsac-learner", Some(1), 2), Some(0..1));
        assert_eq!(cores_for("alsac-actor", Some(1), 2), Some(1..2));
        assert_eq!(cores_for("alsac-replay", Some(1), 2), Some(1..2));
        // Two on 4: the actors' cores start where the learner's end (they overlapped on core
        // 1 when each child counted from its own thread count).
        assert_eq!(cores_for("alsac-learner", Some(2), 4), Some(0..2));
        assert_eq!(cores_for("alsac-actor", Some(2), 4), Some(2..4));
        // A learner that asks for every core (or more) gets them all: nothing is pinned.
        for arg0 in ["alsac-learner", "alsac-actor", "alsac-replay"] {
            assert_eq!(cores_for(arg0, Some(2), 2), None, "{arg0}");
            assert_eq!(cores_for(arg0, Some(8), 4), None, "{arg0}");
            assert_eq!(cores_for(arg0, Some(1), 1), None, "{arg0}");
            assert_eq!(cores_for(arg0, None, 4), None, "{arg0}");
        }
        // Other children (the bridge, a probe) are never pinned.
        assert_eq!(cores_for("alsac-bridge", Some(1), 4), None);
    }

    #[test]
    fn the_restart_budget_counts_only_the_recent_window_and_backs_off() {
        let t0 = Instant::now();
        let window = Duration::from_secs(600);
        let budget = || RestartBudget::new(5, window, Duration::from_millis(500));
        let mut b = budget();
        let backoffs: Vec<Option<Duration>> = (0..6)
            .map(|i| b.next(t0 + Duration::from_secs(i)))
            .collect();
        assert_eq!(
            backoffs,
            [500, 1000, 2000, 4000, 8000]
                .map(|ms| Some(Duration::from_millis(ms)))
                .into_iter()
                .chain([None])
                .collect::<Vec<_>>(),
            "five restarts in a minute, then the budget is spent"
        );
        // Ten minutes after the first, one restart has left the window.
        let later = t0 + window;
        assert_eq!(b.next(later), Some(Duration::from_millis(8000)));
        assert_eq!(b.next(later), None);
        // A child that crashes once an hour is restarted for ever, at the shortest back-off.
        let mut rare = budget();
        for h in 0..100u64 {
            assert_eq!(
                rare.next(t0 + Duration::from_secs(3600 * h)),
                Some(Duration::from_millis(500))
            );
        }
        // The back-off stops doubling at 32 times the first.
        let mut many = RestartBudget::new(100, window, Duration::from_millis(10));
        let last = (0..20).filter_map(|_| many.next(t0)).last();
        assert_eq!(last, Some(Duration::from_millis(320)));
    }
}
