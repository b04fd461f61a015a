//! Helpers for the end-to-end tests: the real binaries, child processes that never outlive a
//! test, and unique run ids.

pub mod run;

use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::sync::mpsc::Receiver;
use std::sync::OnceLock;
use std::time::Duration;

use anyhow::{anyhow, bail, Context, Result};

/// The path of a workspace binary, with every workspace binary rebuilt first if stale.
///
/// One `cargo build --workspace --bins --tests` per test process: with `--tests` it resolves
/// features exactly as `cargo test --workspace` does, so after that command it only checks
/// freshness (a fraction of a second), and a filtered run (`cargo test -p alsac-tests`) never
/// uses a stale binary of another package.
pub fn binary(_package: &str, name: &str) -> Result<PathBuf> {
    static BUILT: OnceLock<std::result::Result<(), String>> = OnceLock::new();
    let exe = std::env::current_exe()?;
    // target/<profile>/deps/<test binary>
    let profile_dir = exe
        .parent()
        .and_then(|p| p.parent())
        .context("locating the target directory")?
        .to_path_buf();
    let release = profile_dir.ends_with("release");
    BUILT
        .get_or_init(|| {
            let manifest = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../Cargo.toml");
            let mut cargo = Command::new(option_env!("CARGO").unwrap_or("cargo"));
            cargo
                .args([
                    "build",
                    "--quiet",
                    "--workspace",
                    "--bins",
                    "--tests",
                    "--manifest-path",
                ])
                .arg(&manifest);
            if release {
                cargo.arg("--release");
            }
            match cargo.status() {
                Ok(s) if s.success() => Ok(()),
                Ok(s) => Err(format!("cargo build of the workspace binaries failed: {s}")),
                Err(e) => Err(format!("running cargo build: {e}")),
            }
        })
        .clone()
        .map_err(|e| anyhow!(e))?;
    let path = profile_dir.join(name);
    if !path.exists() {
        bail!("{} is missing after the build", path.display());
    }
    Ok(path)
}

/// The `alsac` binary.
pub fn alsac() -> Result<PathBuf> {
    binary("alsac-launch", "alsac")
}

/// A run id of its own for one test.
pub fn run_id(stem: &str) -> alsac_common::RunId {
    alsac_launch::unique_run_id(stem)
}

/// A child process that is killed (SIGKILL) and reaped when dropped, with its stdout read
/// line by line on a thread so a test can wait for a line with a timeout.
pub struct Proc {
    child: Child,
    lines: Receiver<String>,
}

impl Proc {
    /// Starts `cmd` with stdout captured.
    pub fn spawn(mut cmd: Command) -> Result<Self> {
        let mut child = cmd
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .context("spawning a child")?;
        let lines = alsac_launch::supervisor::stdout_lines(&mut child).context("child stdout")?;
        Ok(Self { child, lines })
    }

    /// The next stdout line, or an error after `timeout`.
    pub fn line(&self, timeout: Duration) -> Result<String> {
        self.lines
            .recv_timeout(timeout)
            .map_err(|e| anyhow!("no line from the child within {timeout:?}: {e}"))
    }

    /// The next stdout line parsed as JSON.
    pub fn json(&self, timeout: Duration) -> Result<serde_json::Value> {
        let line = self.line(timeout)?;
        serde_json::from_str(&line).with_context(|| format!("child printed {line:?}"))
    }

    /// Waits for the child to exit (up to `timeout`) and returns its exit code.
    pub fn wait(&mut self, timeout: Duration) -> Result<Option<i32>> {
        let start = std::time::Instant::now();
        loop {
            if let Some(status) = self.child.try_wait()? {
                return Ok(status.code());
            }
            if start.elapsed() > timeout {
                bail!("child did not exit within {timeout:?}");
            }
            std::thread::sleep(Duration::from_millis(10));
        }
    }

    /// SIGKILLs the child and reaps it (liveness in iceoryx2 is decided by file locks, which a
    /// zombie still holds until reaped).
    pub fn kill(&mut self) -> Result<()> {
        self.child.kill().ok();
        self.child.wait()?;
        Ok(())
    }

    /// True once the child has exited (its status is kept for [`Proc::wait`]).
    pub fn exited(&mut self) -> Result<bool> {
        Ok(self.child.try_wait()?.is_some())
    }

    /// The child's pid.
    pub fn pid(&self) -> u32 {
        self.child.id()
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// `alsac transport-probe <args>` as a command.
pub fn probe(args: &[&str]) -> Result<Command> {
    let mut cmd = Command::new(alsac()?);
    cmd.arg("transport-probe").args(args);
    Ok(cmd)
}
