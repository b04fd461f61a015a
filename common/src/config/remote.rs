//! `[remote]`: actors on other hosts (crate `bridge`). The learner host's bridge accepts
//! `actors` remote actors; an actor host's bridge sends at most `window_batches` envelopes
//! (each up to 512 transitions of one actor) it has no acknowledgement for (its credits), so a slow learner blocks remote actors instead of
//! filling a network buffer. Authentication (zenoh's user/password) and TLS are optional and
//! named by file, so that no secret is written into a run's `config.toml`.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use super::check::Fields;
use super::ConfigError;

/// `[remote]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RemoteConfig {
    /// Learner host: the endpoint its bridge listens on, `tcp/ADDR:PORT` or `tls/ADDR:PORT`
    /// (absent: no bridge). `alsac train --listen` sets it; `alsac resume` listens there again.
    pub listen: Option<String>,
    /// Remote actors the learner host accepts (actor ids `run.actors ..
    /// run.actors + remote.actors`); the iceoryx2 services get a publisher slot for each.
    /// With PPO every slot is expected to join: an iteration takes one segment per env of
    /// every local and remote actor (`ppo.segments_per_iteration` unless set).
    /// Default 0 (no bridge). `alsac train --listen` sets it from `--remote-actors`.
    pub actors: u32,
    /// Envelopes (each the local batches of one actor waiting in a row, at most 512
    /// transitions) an actor host may have sent without an acknowledgement. Default 16.
    pub window_batches: u32,
    /// An unacknowledged batch is sent again after this long (the learner host drops the
    /// duplicate by its sequence number). Default 2,000 ms.
    pub ack_timeout_ms: u64,
    /// User name for zenoh's user/password authentication (actor host). Default: none.
    pub user: Option<String>,
    /// File holding the password of `user` (one line). Default: none.
    pub password_file: Option<PathBuf>,
    /// Learner host: the file of accepted `user:password` lines. When set, a peer without
    /// those credentials is refused at the handshake. Default: none.
    pub credentials_file: Option<PathBuf>,
    /// TLS (for `tls/...` endpoints): the certificate authority that signed the other side.
    pub tls_root_ca: Option<PathBuf>,
    /// TLS: this side's certificate (PEM); the learner host must have one.
    pub tls_certificate: Option<PathBuf>,
    /// TLS: this side's private key (PEM).
    pub tls_private_key: Option<PathBuf>,
}

impl Default for RemoteConfig {
    fn default() -> Self {
        Self {
            listen: None,
            actors: 0,
            window_batches: 16,
            ack_timeout_ms: 2_000,
            user: None,
            password_file: None,
            credentials_file: None,
            tls_root_ca: None,
            tls_certificate: None,
            tls_private_key: None,
        }
    }
}

impl RemoteConfig {
    /// Range checks, each error naming `remote.<field>`.
    pub fn validate(&self, origin: &Path) -> Result<(), ConfigError> {
        let f = Fields::new(origin, "remote.");
        if let Some(l) = &self.listen {
            let ok = l
                .split_once('/')
                .is_some_and(|(p, a)| (p == "tcp" || p == "tls") && a.rsplit_once(':').is_some());
            if !ok {
                return Err(f.invalid(
                    "listen",
                    format!("expected tcp/ADDR:PORT or tls/ADDR:PORT, got {l:?}"),
                ));
            }
            if self.actors == 0 {
                return Err(f.invalid(
                    "actors",
                    "a learner host that listens needs remote.actors >= 1",
                ));
            }
        }
        f.within("actors", self.actors, 0..=1024)?;
        f.within("window_batches", self.window_batches, 1..=4096)?;
        f.within("ack_timeout_ms", self.ack_timeout_ms, 10..=600000)?;
        if self.user.is_some() != self.password_file.is_some() {
            return Err(f.invalid(
                if self.user.is_some() {
                    "password_file"
                } else {
                    "user"
                },
                "user and password_file go together",
            ));
        }
        if let Some(u) = &self.user {
            if u.is_empty() || u.contains(':') || u.chars().any(char::is_whitespace) {
                return Err(f.invalid(
                    "user",
                    format!("must be non-empty, without ':' or spaces, got {u:?}"),
                ));
            }
        }
        if self.tls_certificate.is_some() != self.tls_private_key.is_some() {
            return Err(f.invalid(
                "tls_private_key",
                "tls_certificate and tls_private_key go together",
            ));
        }
        Ok(())
    }
}
