//! The env-server's checkpoint file (written at every episode boundary, atomically).

use crate::*;

/// The checkpoint file of the env-server.
#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct EnvState {
    pub(crate) run: String,
    pub(crate) scenario_hash: String,
    pub(crate) monitor_every: u64,
    pub(crate) env: EnvCheckpoint,
    pub(crate) monitor: monitor::MonitorState,
    pub(crate) steps: u64,
    pub(crate) rejected: u64,
    pub(crate) duplicates: u64,
    /// Wall-clock seconds of the run before this checkpoint.
    pub(crate) elapsed_s: f64,
    /// The membership decisions so far (`--evict-after`).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub(crate) decisions: Vec<Decision>,
    /// With `--evict-after`: the env core at the boundary before `env`'s (a decision may redo
    /// the iteration `env` completed).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub(crate) previous: Option<EnvCheckpoint>,
    /// The final statuses received: a leaver's is sent once, and it is gone after it.
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub(crate) statuses: BTreeMap<usize, Status>,
}
