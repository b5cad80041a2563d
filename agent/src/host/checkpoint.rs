//! A host's checkpoint file (`<state>/host-<h>.msgpack`): every agent's `AgentState`, kept
//! durable before anything of a completed iteration leaves (`Host::save_host`).
//!
//! The file is a stream of MessagePack values: a `HostState` (all the agents), written
//! atomically, then the `AgentState`s of the agents that completed an iteration since, each
//! appended when it changed; the last one of an agent is its checkpoint. Agents with a
//! neighbour in another host complete an iteration in later bursts than the others, and each
//! burst made the file durable again: rewriting all of it each time cost several times the
//! file per iteration (and a rename each), appending costs each agent's state once. When the
//! appended updates outgrow `COMPACT_AFTER` times the agents' states, the file is rewritten
//! whole (atomically), and so it is at the first write of a (restarted) process.

use super::Host;
use crate::AgentState;
use std::path::{Path, PathBuf};

/// A host's checkpoint file (`<state>/host-<h>.msgpack`) as first written: its agents'
/// checkpoints, in MessagePack (`net::state::to_msgpack`; `agent --show-checkpoint FILE`
/// prints it, with the updates appended since applied, as JSON).
#[derive(serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct HostState {
    pub host: String,
    pub agents: Vec<AgentState<'static>>,
}

/// The file is rewritten whole once the updates appended to it exceed this many times the
/// size of the agents' states (so it holds at most this many iterations of updates, and a
/// restart reads at most that much more than one state per agent).
const COMPACT_AFTER: u64 = 3;

/// The host's file and what this process wrote to it.
pub(crate) struct HostFile {
    pub path: PathBuf,
    sync: bool,
    /// Bytes of the whole `HostState` last written, and of the updates appended since (None:
    /// not written by this process yet, so the next write is a whole one).
    written: Option<(u64, u64)>,
    /// Writes (whole or appended), of them appended, and the bytes of all.
    pub writes: u64,
    pub appends: u64,
    pub bytes: u64,
}

impl HostFile {
    pub fn new(path: PathBuf, sync: bool) -> HostFile {
        HostFile {
            path,
            sync,
            written: None,
            writes: 0,
            appends: 0,
            bytes: 0,
        }
    }
}

/// A host's checkpoint as on disk: the `HostState` with every update applied (the last state
/// of each agent, in the order first seen); None if there is none.
pub(crate) fn load_host_file(path: &Path) -> Result<Option<HostState>, String> {
    let Some(stream) = net::state::load_msgpack_stream::<HostState, AgentState>(path)? else {
        return Ok(None);
    };
    if let Some(at) = stream.torn_at {
        tracing::warn!(
            "checkpoint {}: its last update (from byte {at}) was cut short by a crash and is ignored (nothing that followed it had left the host)",
            path.display()
        );
    }
    let mut h = stream.head;
    for u in stream.updates {
        match h.agents.iter_mut().find(|a| a.core.id == u.core.id) {
            Some(a) => *a = u,
            None => h.agents.push(u),
        }
    }
    Ok(Some(h))
}

/// `agent --show-checkpoint FILE`: a host's checkpoint (MessagePack, its updates applied) or
/// an agent's (JSON), as pretty JSON.
pub(crate) fn show_checkpoint(file: &Path) -> Result<String, String> {
    let missing = || format!("no checkpoint at {}", file.display());
    let json = if file.extension().is_some_and(|e| e == "msgpack") {
        let h = load_host_file(file)?.ok_or_else(missing)?;
        serde_json::to_string_pretty(&h)
    } else {
        let a = net::state::load::<AgentState>(file)
            .map_err(|e| not_an_agents(file).unwrap_or(e))?
            .ok_or_else(missing)?;
        serde_json::to_string_pretty(&a)
    };
    json.map_err(|e| e.to_string())
}

/// Why `file`, which does not read as an agent's checkpoint, is another process's: the
/// env-server's (`<state>/env-server.json`, JSON already) has a `scenario_hash` and an `env`
/// at its top, an agent's a `core`. None when it is neither (the parse error says more).
fn not_an_agents(file: &Path) -> Option<String> {
    let text = std::fs::read_to_string(file).ok()?;
    let v: serde_json::Value = serde_json::from_str(&text).ok()?;
    let top = v.as_object()?;
    (!top.contains_key("core") && top.contains_key("env") && top.contains_key("scenario_hash"))
        .then(|| {
            format!(
                "{} is the env-server's checkpoint, not an agent's: it is JSON already, read it as it is",
                file.display()
            )
        })
}

/// The first bytes of a `HostState` of `agents` agents, whose checkpoints, encoded one by one
/// (`Agent::encoded`, made when each completes an iteration), follow: a map of `host` and
/// `agents`.
pub(crate) fn host_file_head(host: &str, agents: usize) -> Result<Vec<u8>, String> {
    let len = u32::try_from(agents).map_err(|_| "too many agents".to_string())?;
    let mut bytes = Vec::with_capacity(64 + host.len());
    bytes.push(0x82); // a map of 2 entries
    for part in [
        net::state::to_msgpack(&"host")?,
        net::state::to_msgpack(&host)?,
        net::state::to_msgpack(&"agents")?,
    ] {
        bytes.extend_from_slice(&part);
    }
    bytes.push(0xdd); // an array, its length in 4 bytes (big-endian)
    bytes.extend_from_slice(&len.to_be_bytes());
    Ok(bytes)
}

impl Host {
    /// A host's checkpoint: the states of the agents that changed since the last write
    /// appended to the host's file, or every agent's latest written whole (atomically).
    pub(super) fn save_host(&mut self) -> Result<(), String> {
        let Some(file) = &mut self.host_file else {
            return Ok(());
        };
        if !self.slots.iter().any(|s| s.agent.unsaved) {
            return Ok(());
        }
        let encoded = || self.slots.iter().filter_map(|s| s.agent.encoded.as_deref());
        let size: u64 = encoded().map(|a| a.len() as u64).sum();
        let changed = || {
            self.slots
                .iter()
                .filter(|s| s.agent.unsaved)
                .filter_map(|s| s.agent.encoded.as_deref())
        };
        let update: u64 = changed().map(|a| a.len() as u64).sum();
        let wrote = match file.written {
            Some((whole, appended)) if appended + update <= COMPACT_AFTER * size.max(whole) => {
                let parts: Vec<&[u8]> = changed().collect();
                net::state::append_parts(&file.path, &parts, file.sync)?;
                file.written = Some((whole, appended + update));
                file.appends += 1;
                update
            }
            _ => {
                let host = self.links.borrow().batch.clone().unwrap_or_default();
                let head = host_file_head(&host, encoded().count())?;
                let parts: Vec<&[u8]> = std::iter::once(&head[..]).chain(encoded()).collect();
                net::state::save_parts(&file.path, &parts, file.sync)?;
                let bytes = head.len() as u64 + size;
                file.written = Some((bytes, 0));
                bytes
            }
        };
        file.writes += 1;
        file.bytes += wrote;
        for s in self.slots.iter_mut() {
            s.agent.unsaved = false;
        }
        Ok(())
    }
}
