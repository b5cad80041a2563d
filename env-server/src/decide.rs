//! Membership decisions during a deployed run (`--evict-after`): which agents are due for
//! eviction, the boundary the run is redone from, and the epochs after a decision.
//!
//! The boundary b. When the env-server decides, it has completed episode c and runs episode
//! c + 1 (or, c = T, waits for the final statuses). Every member acted in all of episode c,
//! so every member has completed iteration c - 1 (an agent acts in episode t only after its
//! iteration t - 1 is complete). If every remaining member has acted in episode c + 1, each
//! has completed iteration c: b = c + 1 (nothing completed is redone). Otherwise some may
//! still be waiting for the lost agent's messages of iteration c: b = c, and those that
//! completed it go back to the checkpoint before their last (kept while decisions are
//! possible). Right after a decision at b, until episode b is complete, b stays the boundary
//! (everyone holds the state after b - 1 again). No half-iteration with a lost agent's
//! contributions is used: every message carries its sender's generation and one computed
//! before a decision, for an iteration the decision redoes, is dropped (`is_current`).

use crate::*;
use common::wire::Wanted;

pub(crate) struct Decider {
    pub(crate) after: Duration,
}

impl Decider {
    /// `--evict-after S`: S must be a positive number of seconds below --patience, and the
    /// environment one whose model can change members.
    pub(crate) fn new(after: f64, patience: f64, base: &Setup) -> Result<Decider, String> {
        if !(after.is_finite() && after > 0.0) {
            return Err(format!(
                "--evict-after must be a positive number of seconds, got {after}"
            ));
        }
        if after >= patience {
            return Err(format!(
                "--evict-after {after} must be shorter than --patience {patience} (the run would abort before evicting)"
            ));
        }
        base.spec
            .check_changes_supported()
            .map_err(|e| format!("--evict-after: {e}"))?;
        Ok(Decider {
            after: Duration::from_secs_f64(after),
        })
    }

    /// The members of the epoch in flight whose process has been gone for `after`.
    pub(crate) fn due(&self, server: &Server, epoch: &Setup) -> Vec<usize> {
        server
            .left_at
            .iter()
            .filter(|(id, at)| epoch.is_member(**id) && at.elapsed() >= self.after)
            .map(|(&id, _)| id)
            .collect()
    }

    /// When the next member of `epoch` falls due (None: nobody is gone).
    pub(crate) fn next_due(&self, server: &Server, epoch: &Setup) -> Option<Instant> {
        server
            .left_at
            .iter()
            .filter(|(id, _)| epoch.is_member(**id))
            .map(|(_, &at)| at + self.after)
            .min()
    }
}

/// The epochs of the scenario with `decisions` applied. Leaked: the telemetry's exact
/// evaluators borrow them for the rest of the process (a few per run).
/// Also writes them to `<out>/membership.jsonl` (one epoch per line: what
/// `dscp run --membership` replays).
pub(crate) fn epochs_after(
    base: &Arc<Setup>,
    decisions: &[Decision],
    out: &std::path::Path,
) -> Result<&'static EpochSetups, String> {
    let (e, m) = EpochSetups::decided(base.clone(), decisions).map_err(|e| e.to_string())?;
    let path = out.join("membership.jsonl");
    net::state::write_atomic(&path, m.to_jsonl().as_bytes())?;
    Ok(Box::leak(Box::new(e)))
}

/// One more decision, (at, leave, cause, requested): the epochs after it (membership.jsonl
/// written); the server takes it (its decisions and generation) only if they can be made.
pub(crate) fn decide(
    server: &mut Server,
    base: &Arc<Setup>,
    out: &std::path::Path,
    (at, leave, cause, requested): (u64, Vec<usize>, String, bool),
) -> Result<&'static EpochSetups, String> {
    let mut decisions = server.decisions.clone();
    decisions.push(Decision {
        gen: server.gen() + 1,
        at,
        leave,
        cause,
        requested,
    });
    let next = epochs_after(base, &decisions, out)?;
    server.decisions = decisions;
    server.out.gen = server.gen();
    Ok(next)
}

/// The boundary b a decision removing `leaving` takes effect at (see the module doc).
pub(crate) fn boundary(env: &EnvCore, decisions: &[Decision], leaving: &[usize]) -> u64 {
    let c = env.completed();
    if decisions.last().is_some_and(|d| d.at == c + 1) {
        return c + 1;
    }
    let all_acted = match env.wanted() {
        Some(w) if w.iteration == c + 1 => match w.what {
            Wanted::Action { step } => step > 0 || w.from.iter().all(|i| leaving.contains(i)),
            _ => false,
        },
        _ => false,
    };
    if all_acted {
        c + 1
    } else {
        c.max(1)
    }
}
