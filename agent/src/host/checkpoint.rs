//! A host's checkpoint file (`<state>/host-<h>.msgpack`): every agent's `AgentState` in one
//! file, written atomically when the host has nothing else ready to take (`Host::save_host`).

use super::Host;
use crate::AgentState;

/// A host's checkpoint file (`<state>/host-<h>.msgpack`): its agents' checkpoints, in
/// MessagePack (`net::state::to_msgpack`; `agent --show-checkpoint FILE` prints it as JSON).
#[derive(serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct HostState {
    pub host: String,
    pub agents: Vec<AgentState>,
}

/// `agent --show-checkpoint FILE`: a host's checkpoint (MessagePack) or an agent's (JSON),
/// as pretty JSON.
pub(crate) fn show_checkpoint(file: &std::path::Path) -> Result<String, String> {
    let missing = || format!("no checkpoint at {}", file.display());
    let json = if file.extension().is_some_and(|e| e == "msgpack") {
        let h = net::state::load_msgpack::<HostState>(file)?.ok_or_else(missing)?;
        serde_json::to_string_pretty(&h)
    } else {
        let a = net::state::load::<AgentState>(file)?.ok_or_else(missing)?;
        serde_json::to_string_pretty(&a)
    };
    json.map_err(|e| e.to_string())
}

/// The bytes of a `HostState` from its agents' checkpoints encoded one by one
/// (`Agent::encoded`, made when each completes an iteration): a map of `host` and `agents`.
fn host_file_bytes(host: &str, agents: &[&[u8]]) -> Result<Vec<u8>, String> {
    let len = u32::try_from(agents.len()).map_err(|_| "too many agents".to_string())?;
    let mut bytes =
        Vec::with_capacity(64 + host.len() + agents.iter().map(|a| a.len()).sum::<usize>());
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
    for a in agents {
        bytes.extend_from_slice(a);
    }
    Ok(bytes)
}

impl Host {
    /// A host's checkpoint: every agent's latest, in one file written atomically.
    pub(super) fn save_host(&mut self) -> Result<(), String> {
        let Some((path, sync)) = &self.host_file else {
            return Ok(());
        };
        if !self.slots.iter().any(|s| s.agent.unsaved) {
            return Ok(());
        }
        let host = self.links.borrow().batch.clone().unwrap_or_default();
        let agents: Vec<&[u8]> = self
            .slots
            .iter()
            .filter_map(|s| s.agent.encoded.as_deref())
            .collect();
        let bytes = host_file_bytes(&host, &agents)?;
        net::state::save_bytes(path, &bytes, *sync)?;
        self.writes.0 += 1;
        self.writes.1 += bytes.len() as u64;
        for s in self.slots.iter_mut() {
            s.agent.unsaved = false;
        }
        Ok(())
    }
}
