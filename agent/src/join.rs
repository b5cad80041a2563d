//! A live join (`agent --id K --join --neighbours a,b`): a new agent asks the env-server of a
//! running deployment to admit it. The env-server decides the join at its next boundary b (a
//! `Decision` with `join`, announced on `ctl/members`, or a refusal with the reason) and sends
//! the start signal again; the agent then builds the run's epochs from the decisions and
//! begins iteration b from theta = 0 (or `--initial-theta`, recorded in the decision) with the
//! push-sum of a new member
//! (`AgentCore::join`), like an agent whose join the scenario scripts.

use crate::inputs::{CTL, ENV_ALIVE};
use common::protocol::membership::Decision;
use common::protocol::wire::{Control, ControlKind, Status};
use net::codec::decode;
use net::session::{Inbox, Incoming, Outbox};
use net::Keys;
use std::time::{Duration, Instant};

/// What admission gives the new agent.
pub(crate) struct Admitted {
    pub go: Control,
    /// Every decision so far; the last one that names this agent admits it.
    pub decisions: Vec<Decision>,
    /// The first iteration as a member.
    pub first: u64,
    /// Inputs that came while it waited (the first of iteration `first` may be among them).
    pub early: Vec<Incoming>,
}

/// Asks to join (again every second) until the env-server admits or refuses this agent, or
/// `timeout` passes.
pub(crate) async fn ask_to_join(
    out: &mut Outbox,
    inbox: &mut Inbox,
    keys: &Keys,
    (run, id, hash): (&str, usize, &str),
    (neighbours, theta): (&[usize], &[f64]),
    timeout: Duration,
) -> Result<Admitted, String> {
    let deadline = Instant::now() + timeout;
    let request = Status {
        iteration: 0,
        theta: theta.to_vec(),
        dropped: 0,
        duplicates: 0,
        peak_rss_mib: None,
        leaving: false,
        join: Some(neighbours.to_vec()),
        moving: None,
    };
    let mut go: Option<Control> = None;
    let mut admitted: Option<(Vec<Decision>, u64)> = None;
    let mut early = Vec::new();
    let mut next_ask = Instant::now();
    loop {
        if let (Some(g), Some((decisions, first))) = (&go, &admitted) {
            return Ok(Admitted {
                go: g.clone(),
                decisions: decisions.clone(),
                first: *first,
                early,
            });
        }
        let now = Instant::now();
        if now >= deadline {
            return Err(format!(
                "the env-server of run `{run}` did not admit agent {id} within {timeout:?} (is the run going, and are the neighbours {neighbours:?} members?)"
            ));
        }
        if now >= next_ask {
            out.send(&keys.status(id), &request).await?;
            next_ask = now + Duration::from_secs(1);
        }
        let Some(m) = inbox.next_before(next_ask.min(deadline)).await else {
            continue;
        };
        if m.source == ENV_ALIVE {
            continue; // the env-server's token: the run is going
        }
        if m.source != CTL {
            if early.len() < 4096 {
                early.push(m); // filed once admitted (the decision comes first)
            }
            continue;
        }
        let c = match decode::<Control>(&m.key, &m.payload, run, "env") {
            Ok(c) => c,
            Err(e) => {
                tracing::warn!("agent {id}: rejected input: {e}");
                continue;
            }
        };
        if c.scenario_hash != hash {
            return Err(format!(
                "the env-server runs scenario hash {}, this agent {hash}: start it with the run's scenario and overrides",
                c.scenario_hash
            ));
        }
        match c.kind {
            ControlKind::Go => go = Some(c),
            ControlKind::Members => {
                if let Some(why) = c.refused.get(&id) {
                    return Err(format!(
                        "the env-server refused agent {id}'s request to join run `{run}`: {why}"
                    ));
                }
                let first = c
                    .decisions
                    .iter()
                    .rev()
                    .find(|d| d.join.iter().any(|j| j.id == id))
                    .map(|d| d.at);
                if let Some(first) = first {
                    admitted = Some((c.decisions, first));
                }
            }
            ControlKind::Abort => {
                return Err(format!(
                    "the env-server aborted the run: {}",
                    c.reason.unwrap_or_default()
                ))
            }
            ControlKind::Stop => {
                return Err(format!("run `{run}` ended before agent {id} was admitted"))
            }
        }
    }
}

/// `--initial-theta FILE`: a JSON array of `d` finite numbers, or (with `row`) a run's
/// final_theta.json (`{"theta": [[...], ...]}`) and the row to take.
pub(crate) fn read_theta(
    file: &std::path::Path,
    row: Option<usize>,
    d: usize,
) -> Result<Vec<f64>, String> {
    let f = file.display();
    let text = std::fs::read_to_string(file).map_err(|e| format!("cannot read {f}: {e}"))?;
    let v: serde_json::Value =
        serde_json::from_str(&text).map_err(|e| format!("{f}: not JSON: {e}"))?;
    let values = match row {
        Some(k) => v["theta"]
            .get(k)
            .cloned()
            .ok_or_else(|| format!("{f}: field `theta` has no row {k} (--initial-theta-row)"))?,
        None => v,
    };
    let theta: Vec<f64> = serde_json::from_value(values)
        .map_err(|e| format!("{f}: expected an array of numbers: {e}"))?;
    if theta.len() != d || !theta.iter().all(|x| x.is_finite()) {
        return Err(format!(
            "{f}: the initial theta must be {d} finite numbers (|S| |A| of the scenario), got {}",
            theta.len()
        ));
    }
    Ok(theta)
}
