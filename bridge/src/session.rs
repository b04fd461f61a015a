//! The zenoh session of a bridge: one endpoint, nothing found by scouting, and the
//! authentication and TLS of `[remote]`.
//!
//! The learner host *listens* on exactly the endpoint it is given and connects nowhere; an
//! actor host *connects* to exactly the learner host's endpoint (and retries while it is away).
//! Multicast and gossip scouting are off on both sides, so no other port is opened and no peer
//! found on the network is joined. With `remote.credentials_file` the learner host refuses, at
//! zenoh's handshake, a peer without a listed user and password: it never sees a key
//! expression of the run, let alone the weights.

use std::path::Path;

use alsac_common::config::RemoteConfig;
use zenoh::{Config, Session, Wait};

/// A bridge's side of the link.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Side {
    /// The learner host: listens.
    Listen,
    /// An actor host: connects.
    Connect,
}

/// Why a session could not be opened.
#[derive(Debug, thiserror::Error)]
pub enum SessionError {
    /// The endpoint is not `tcp/HOST:PORT` or `tls/HOST:PORT`.
    #[error("endpoint {0:?}: expected tcp/HOST:PORT or tls/HOST:PORT")]
    Endpoint(String),
    /// A file the config names could not be read.
    #[error("[remote] {field}: cannot read {path}: {source}")]
    File {
        /// The `[remote]` field.
        field: &'static str,
        /// The file.
        path: String,
        /// The I/O error.
        source: std::io::Error,
    },
    /// A `[remote]` setting zenoh refused.
    #[error("[remote]: zenoh refused {key}: {message}")]
    Config {
        /// The zenoh config key.
        key: String,
        /// What zenoh said.
        message: String,
    },
    /// TLS asked for without what it needs.
    #[error("[remote]: a tls/ endpoint needs {0}")]
    Tls(&'static str),
    /// zenoh could not open the session (for a listener: the address is not this host's,
    /// or taken).
    #[error("opening the zenoh session on {endpoint}: {message}")]
    Open {
        /// The endpoint.
        endpoint: String,
        /// What zenoh said.
        message: String,
    },
}

/// Checks the shape of an endpoint: `tcp/` or `tls/`, then `HOST:PORT`.
pub fn check_endpoint(endpoint: &str) -> Result<(), SessionError> {
    let bad = || SessionError::Endpoint(endpoint.to_string());
    let (proto, addr) = endpoint.split_once('/').ok_or_else(bad)?;
    if proto != "tcp" && proto != "tls" {
        return Err(bad());
    }
    let (host, port) = addr.rsplit_once(':').ok_or_else(bad)?;
    if host.is_empty() || port.parse::<u16>().map_or(true, |p| p == 0) {
        return Err(bad());
    }
    Ok(())
}

fn set(config: &mut Config, key: &str, json5: &str) -> Result<(), SessionError> {
    config
        .insert_json5(key, json5)
        .map_err(|e| SessionError::Config {
            key: key.to_string(),
            message: e.to_string(),
        })
}

fn quoted(s: &str) -> String {
    serde_json::Value::String(s.to_string()).to_string()
}

fn path_of(field: &'static str, p: &Path) -> Result<String, SessionError> {
    // zenoh reads the file itself; check it here so the error names the field.
    std::fs::metadata(p).map_err(|source| SessionError::File {
        field,
        path: p.display().to_string(),
        source,
    })?;
    Ok(quoted(&p.display().to_string()))
}

/// The zenoh config of one side (checked, not yet opened).
pub fn config(side: Side, endpoint: &str, remote: &RemoteConfig) -> Result<Config, SessionError> {
    check_endpoint(endpoint)?;
    let mut c = Config::default();
    set(&mut c, "mode", "\"peer\"")?;
    set(&mut c, "scouting/multicast/enabled", "false")?;
    set(&mut c, "scouting/gossip/enabled", "false")?;
    let list = format!("[{}]", quoted(endpoint));
    match side {
        Side::Listen => {
            set(&mut c, "listen/endpoints", &list)?;
            set(&mut c, "connect/endpoints", "[]")?;
        }
        Side::Connect => {
            set(&mut c, "listen/endpoints", "[]")?;
            set(&mut c, "connect/endpoints", &list)?;
            // Keep trying while the learner host is away, never give up the session.
            set(&mut c, "connect/timeout_ms", "-1")?;
            set(&mut c, "connect/exit_on_failure", "false")?;
        }
    }
    // Samples of several MB (weights) and batches in flight: larger link buffers.
    set(&mut c, "transport/link/rx/buffer_size", "1048576")?;
    if let (Some(user), Some(file)) = (&remote.user, &remote.password_file) {
        let password = std::fs::read_to_string(file).map_err(|source| SessionError::File {
            field: "password_file",
            path: file.display().to_string(),
            source,
        })?;
        set(&mut c, "transport/auth/usrpwd/user", &quoted(user))?;
        set(
            &mut c,
            "transport/auth/usrpwd/password",
            &quoted(password.trim_end_matches(['\n', '\r'])),
        )?;
    }
    if let Some(file) = &remote.credentials_file {
        set(
            &mut c,
            "transport/auth/usrpwd/dictionary_file",
            &path_of("credentials_file", file)?,
        )?;
    }
    if endpoint.starts_with("tls/") {
        let ca = remote
            .tls_root_ca
            .as_deref()
            .ok_or(SessionError::Tls("remote.tls_root_ca"))?;
        set(
            &mut c,
            "transport/link/tls/root_ca_certificate",
            &path_of("tls_root_ca", ca)?,
        )?;
        match (side, &remote.tls_certificate, &remote.tls_private_key) {
            (Side::Listen, Some(cert), Some(key)) => {
                set(
                    &mut c,
                    "transport/link/tls/listen_certificate",
                    &path_of("tls_certificate", cert)?,
                )?;
                set(
                    &mut c,
                    "transport/link/tls/listen_private_key",
                    &path_of("tls_private_key", key)?,
                )?;
            }
            (Side::Listen, _, _) => {
                return Err(SessionError::Tls(
                    "remote.tls_certificate and remote.tls_private_key on the learner host",
                ))
            }
            (Side::Connect, Some(cert), Some(key)) => {
                set(
                    &mut c,
                    "transport/link/tls/connect_certificate",
                    &path_of("tls_certificate", cert)?,
                )?;
                set(
                    &mut c,
                    "transport/link/tls/connect_private_key",
                    &path_of("tls_private_key", key)?,
                )?;
            }
            (Side::Connect, _, _) => {}
        }
    }
    Ok(c)
}

/// Opens the session of one side.
pub fn open(side: Side, endpoint: &str, remote: &RemoteConfig) -> Result<Session, SessionError> {
    let c = config(side, endpoint, remote)?;
    zenoh::open(c).wait().map_err(|e| SessionError::Open {
        endpoint: endpoint.to_string(),
        message: e.to_string(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn endpoints_are_checked_before_zenoh_sees_them() {
        for good in [
            "tcp/192.0.2.1:7447",
            "tls/learner.example:7447",
            "tcp/[::1]:7447",
        ] {
            assert!(check_endpoint(good).is_ok(), "{good}");
        }
        for bad in [
            "192.0.2.1:7447",
            "udp/1.2.3.4:5",
            "tcp/:7447",
            "tcp/host:0",
            "tcp/host",
        ] {
            assert!(
                matches!(check_endpoint(bad), Err(SessionError::Endpoint(_))),
                "{bad}"
            );
        }
    }

    #[test]
    fn a_tls_endpoint_without_its_files_is_refused_naming_the_field() {
        let r = RemoteConfig::default();
        let Err(e) = config(Side::Listen, "tls/127.0.0.1:7447", &r) else {
            panic!("a tls endpoint without a CA was accepted")
        };
        assert!(e.to_string().contains("remote.tls_root_ca"), "{e}");
        let r = RemoteConfig {
            credentials_file: Some("/nonexistent/alsac-credentials".into()),
            ..RemoteConfig::default()
        };
        let Err(e) = config(Side::Listen, "tcp/127.0.0.1:7447", &r) else {
            panic!("a missing credentials file was accepted")
        };
        assert!(e.to_string().contains("credentials_file"), "{e}");
    }
}
