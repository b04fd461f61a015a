//! What an actor host asks the learner host before its actors start: its block of actor ids
//! and the run's config ([`Join`] -> [`Hello`] on the run's `hello` key).
//!
//! The actor host does not know the run id yet, so it asks on `alsac/*/hello`: the learner
//! host listens on one endpoint and the actor host connects only to it, so one run answers;
//! if several did (a zenoh router in between), `run` picks one and the others are refused.

use std::time::{Duration, Instant};

use alsac_common::config::RemoteConfig;
use alsac_common::wire::WIRE_VERSION;
use zenoh::Wait;

use crate::envelope::{decode_control, encode_control, Hello, Join};
use crate::session::{open, Side};
use crate::BridgeError;

/// Joins the run behind `endpoint` (the one named `run`, if given) with `actors` actors
/// under `name`, waiting up to `patience` for the learner host to answer.
pub fn join(
    endpoint: &str,
    remote: &RemoteConfig,
    run: Option<&str>,
    name: &str,
    actors: u32,
    patience: Duration,
) -> Result<Hello, BridgeError> {
    let session = open(Side::Connect, endpoint, remote)?;
    let fail = |reason: String| BridgeError::Join {
        endpoint: endpoint.to_string(),
        reason,
    };
    let key = format!("alsac/{}/hello", run.unwrap_or("*"));
    let ask = encode_control(&Join {
        wire_version: WIRE_VERSION,
        name: name.to_string(),
        actors,
    });
    let deadline = Instant::now() + patience;
    let mut last = String::from("no learner host answered");
    while Instant::now() < deadline {
        let replies = session
            .get(&key)
            .payload(ask.clone())
            .timeout(Duration::from_secs(2))
            .wait()
            .map_err(|e| fail(e.to_string()))?;
        while let Ok(reply) = replies.recv() {
            match reply.result() {
                Ok(sample) => match decode_control::<Hello>(&sample.payload().to_bytes()) {
                    Ok(hello) if hello.wire_version == WIRE_VERSION => {
                        let _ = session.close().wait();
                        return Ok(hello);
                    }
                    Ok(hello) => {
                        last = format!(
                            "the learner host speaks wire version {} (this build {WIRE_VERSION})",
                            hello.wire_version
                        )
                    }
                    Err(e) => last = format!("malformed hello: {e}"),
                },
                // The learner host refused: no use asking again.
                Err(e) => {
                    let _ = session.close().wait();
                    return Err(fail(
                        String::from_utf8_lossy(&e.payload().to_bytes()).into(),
                    ));
                }
            }
        }
        std::thread::sleep(Duration::from_millis(200));
    }
    let _ = session.close().wait();
    Err(fail(format!("{last} within {} s", patience.as_secs())))
}
