//! A stranger on the network, for the tests: it connects to a learner host's endpoint (with
//! whatever credentials it is given), sends one sample of each kind of bad input to the run's
//! batch key, and listens for weights. What it reports says what got in and what came out.

use std::time::{Duration, Instant};

use alsac_common::config::RemoteConfig;
use alsac_common::wire::{Transition, WIRE_VERSION};
use serde::Serialize;
use zenoh::Wait;

use crate::envelope::{decode_control, encode, Ack, EnvelopeHeader, RemoteKind};
use crate::keys::Keys;
use crate::session::{open, Side};
use crate::BridgeError;

/// The bad inputs the probe sends, by name.
pub const BAD_INPUTS: [&str; 6] = [
    "garbage",
    "bad-magic",
    "bad-version",
    "other-run",
    "nan-transition",
    "foreign-actor",
];

/// What the probe saw.
#[derive(Debug, Clone, Default, Serialize)]
pub struct ProbeReport {
    /// Each bad input and the learner host's answer (`none`: no answer at all).
    pub answers: Vec<(String, String)>,
    /// Weights samples received while listening.
    pub weights_received: u64,
}

fn sample(kind: &str, run: &str) -> Vec<u8> {
    let mut t = Transition::default();
    let batch = |t: &Transition| bytemuck::bytes_of(t).to_vec();
    let header = |run: &str, actor: u32, payload: &[u8]| {
        EnvelopeHeader::new(RemoteKind::Transitions, run, 7, actor, payload)
    };
    match kind {
        "garbage" => b"\x03\x00\x00\x00not an envelope".to_vec(),
        "bad-magic" => {
            let p = batch(&t);
            let mut h = header(run, 0, &p);
            h.magic ^= 0xffff;
            encode(&h, &p)
        }
        "bad-version" => {
            let p = batch(&t);
            let mut h = header(run, 0, &p);
            h.wire_version = WIRE_VERSION + 1;
            encode(&h, &p)
        }
        "other-run" => {
            let p = batch(&t);
            encode(&header("another-run", 0, &p), &p)
        }
        "nan-transition" => {
            t.reward = f32::NAN;
            let p = batch(&t);
            encode(&header(run, 0, &p), &p)
        }
        // An actor id no host was given.
        _ => {
            t.actor = alsac_common::wire::ActorId(100_000);
            let p = batch(&t);
            encode(&header(run, 100_000, &p), &p)
        }
    }
}

/// Sends every bad input to `run`'s batch key at `endpoint`, then listens for weights for
/// `listen`.
pub fn run(
    endpoint: &str,
    remote: &RemoteConfig,
    run: &alsac_common::RunId,
    listen: Duration,
) -> Result<ProbeReport, BridgeError> {
    let session = open(Side::Connect, endpoint, remote)?;
    let keys = Keys::new(run);
    let zerr = |e: zenoh::Error| BridgeError::Zenoh {
        what: "probing",
        message: e.to_string(),
    };
    let weights = session
        .declare_subscriber(keys.weights())
        .wait()
        .map_err(zerr)?;
    // Give the link time to come up (or to be refused).
    std::thread::sleep(Duration::from_secs(2));
    let mut report = ProbeReport::default();
    for kind in BAD_INPUTS {
        let replies = session
            .get(keys.up(7))
            .payload(sample(kind, run.as_str()))
            .timeout(Duration::from_secs(3))
            .wait()
            .map_err(zerr)?;
        let answer = match replies.recv() {
            Ok(reply) => match reply.result() {
                Ok(s) => match decode_control::<Ack>(&s.payload().to_bytes()) {
                    Ok(Ack::Stored) => "stored".to_string(),
                    Ok(Ack::Duplicate) => "duplicate".to_string(),
                    Ok(Ack::Rejected(r)) => format!("rejected: {r}"),
                    Err(e) => format!("unreadable answer: {e}"),
                },
                Err(e) => format!(
                    "error: {}",
                    String::from_utf8_lossy(&e.payload().to_bytes())
                ),
            },
            Err(_) => "none".to_string(),
        };
        report.answers.push((kind.to_string(), answer));
    }
    let deadline = Instant::now() + listen;
    while Instant::now() < deadline {
        if let Ok(Some(_)) = weights.recv_timeout(Duration::from_millis(100)) {
            report.weights_received += 1;
        }
    }
    let _ = session.close().wait();
    Ok(report)
}
