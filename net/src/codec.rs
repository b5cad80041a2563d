//! JSON payloads in an `Envelope` (schema version, run, sender). Decoding errors name the key
//! and the problem; the caller counts, logs and drops the message.

use common::protocol::wire::{Envelope, SCHEMA_VERSION};
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};

pub fn encode<T: Serialize>(run: &str, from: &str, msg: &T) -> Vec<u8> {
    encode_copy(run, from, msg, false)
}

/// `encode`, marking the payload as a copy sent again on request when `resent`.
pub fn encode_copy<T: Serialize>(run: &str, from: &str, msg: &T, resent: bool) -> Vec<u8> {
    encode_gen(run, from, msg, resent, 0)
}

/// `encode_copy` at the sender's generation `gen` (membership decisions it knows).
pub fn encode_gen<T: Serialize>(run: &str, from: &str, msg: &T, resent: bool, gen: u32) -> Vec<u8> {
    #[derive(Serialize)]
    struct Out<'a, T> {
        v: u32,
        run: &'a str,
        from: &'a str,
        #[serde(skip_serializing_if = "std::ops::Not::not")]
        resent: bool,
        #[serde(skip_serializing_if = "is_zero")]
        gen: u32,
        msg: &'a T,
    }
    fn is_zero(g: &u32) -> bool {
        *g == 0
    }
    serde_json::to_vec(&Out {
        v: SCHEMA_VERSION,
        run,
        from,
        resent,
        gen,
        msg,
    })
    .expect("wire types serialise")
}

/// Decodes a payload received on `key`, checking the schema version, the run and that the
/// sender is `expected_from`.
pub fn decode<T: DeserializeOwned>(
    key: &str,
    bytes: &[u8],
    run: &str,
    expected_from: &str,
) -> Result<T, String> {
    decode_copy(key, bytes, run, expected_from).map(|(msg, _)| msg)
}

/// `decode`, also telling whether the payload is a copy sent again on request.
pub fn decode_copy<T: DeserializeOwned>(
    key: &str,
    bytes: &[u8],
    run: &str,
    expected_from: &str,
) -> Result<(T, bool), String> {
    decode_gen(key, bytes, run, expected_from).map(|(msg, copy, _)| (msg, copy))
}

/// `decode_copy`, also returning the sender's generation (`Envelope::gen`).
pub fn decode_gen<T: DeserializeOwned>(
    key: &str,
    bytes: &[u8],
    run: &str,
    expected_from: &str,
) -> Result<(T, bool, u32), String> {
    let env: Envelope<T> = serde_json::from_slice(bytes).map_err(|e| {
        // A better reason when the header itself is off.
        #[derive(Deserialize)]
        struct Header {
            v: Option<u32>,
        }
        match serde_json::from_slice::<Header>(bytes) {
            Ok(Header { v: Some(v) }) if v != SCHEMA_VERSION => {
                format!("key {key}: schema version {v}, this build speaks {SCHEMA_VERSION}")
            }
            _ => format!("key {key}: malformed payload: {e}"),
        }
    })?;
    if env.v != SCHEMA_VERSION {
        return Err(format!(
            "key {key}: schema version {}, this build speaks {SCHEMA_VERSION}",
            env.v
        ));
    }
    if env.run != run {
        return Err(format!(
            "key {key}: payload of run `{}`, expected `{run}`",
            env.run
        ));
    }
    if env.from != expected_from {
        return Err(format!(
            "key {key}: sender `{}` does not match the key (expected `{expected_from}`)",
            env.from
        ));
    }
    Ok((env.msg, env.resent, env.gen))
}

pub fn agent_name(i: usize) -> String {
    format!("agent/{i}")
}

/// The sender name of an agent host's batches.
pub fn host_name(h: &str) -> String {
    format!("host/{h}")
}
