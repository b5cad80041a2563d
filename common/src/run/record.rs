//! The run folder's JSON records that the in-process runner and the env-server write alike:
//! theta in final_theta.json's format, and the snapshots of theta that a policy evaluation
//! judges (`<run>/policy_eval/theta-<t>.json`, docs/TRAFFIC.md).

use crate::model::params::Params;
use crate::protocol::scenario::Setup;
use serde::Serialize;
use std::path::{Path, PathBuf};

/// Theta after `iterations` (row i = theta_i): final_theta.json's format.
pub fn theta_record(s: &Setup, thetas: &Params, iterations: u64) -> serde_json::Value {
    let rows: Vec<&[f64]> = (0..thetas.n()).map(|i| thetas.row(i)).collect();
    serde_json::json!({ "scenario_hash": s.hash, "iterations": iterations, "theta": rows })
}

/// Pretty JSON and a newline.
pub fn write_json(path: &Path, v: &impl Serialize) -> Result<(), String> {
    let text = serde_json::to_string_pretty(v).map_err(|e| e.to_string())?;
    std::fs::write(path, text + "\n").map_err(|e| format!("cannot write {}: {e}", path.display()))
}

/// The judge's rows of the snapshots (iteration, wall_time_s, the judge's numbers).
pub const JUDGED: &str = "policy_eval.csv";

/// Removes the snapshots and judged rows of an earlier run in folder `dir` (a run from the
/// start writes its own).
pub fn clear_snapshots(dir: &Path) {
    let _ = std::fs::remove_dir_all(snapshots(dir));
    let _ = std::fs::remove_file(dir.join(JUDGED));
}

/// The folder of the snapshots of theta in run folder `dir`.
pub fn snapshots(dir: &Path) -> PathBuf {
    dir.join("policy_eval")
}

/// The snapshot of theta after iteration t.
pub fn snapshot(dir: &Path, t: u64) -> PathBuf {
    snapshots(dir).join(format!("theta-{t}.json"))
}

/// Writes the snapshot of theta after iteration t (atomically: a judge reading it never sees
/// half a file).
pub fn write_snapshot(dir: &Path, s: &Setup, thetas: &Params, t: u64) -> Result<PathBuf, String> {
    let folder = snapshots(dir);
    std::fs::create_dir_all(&folder)
        .map_err(|e| format!("cannot create {}: {e}", folder.display()))?;
    let path = snapshot(dir, t);
    let tmp = folder.join(format!(".theta-{t}.json.tmp"));
    write_json(&tmp, &theta_record(s, thetas, t))?;
    std::fs::rename(&tmp, &path).map_err(|e| format!("cannot write {}: {e}", path.display()))?;
    Ok(path)
}

/// The iterations of the snapshots in run folder `dir`, in order.
pub fn snapshot_iterations(dir: &Path) -> Vec<u64> {
    let mut ts: Vec<u64> = std::fs::read_dir(snapshots(dir))
        .into_iter()
        .flatten()
        .flatten()
        .filter_map(|e| {
            let name = e.file_name().into_string().ok()?;
            name.strip_prefix("theta-")?
                .strip_suffix(".json")?
                .parse()
                .ok()
        })
        .collect();
    ts.sort_unstable();
    ts
}
