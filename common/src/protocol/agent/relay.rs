//! Stage 3: the relay rounds that bring the snapshots of N^{kappa_p}_i and the rewards of N^{kappa_p+kappa_r}_i (Assumptions 3, 6).

use super::*;
use crate::model::policy::CoupledSoftmax;

impl AgentCore {
    /// Sends relay round `round` carrying the given origins, and enters that round.
    pub(super) fn send_reports(
        &mut self,
        round: u32,
        origins: Vec<usize>,
        out: &mut Vec<AgentOutput>,
    ) {
        let kappa_p = self.setup.spec.kappa_p;
        let scope = &self.reward_scope;
        let w = self.work.as_mut().expect("in an iteration");
        let reports: Arc<[Report]> = origins
            .iter()
            .map(|o| {
                let pos = scope
                    .binary_search(o)
                    .expect("reported origins are in scope");
                let k = w.known[pos].as_ref().expect("reported origins are known");
                let within = round <= kappa_p;
                Report {
                    origin: *o,
                    snapshot: if within { k.snapshot } else { None },
                    rewards: k.rewards.clone(),
                    earlier: if within {
                        k.earlier.clone()
                    } else {
                        Arc::from([])
                    },
                    features: if within {
                        k.features.clone()
                    } else {
                        Arc::from([])
                    },
                    values: k.values.clone(),
                }
            })
            .collect();
        let relay = Relay { round, reports };
        for &l in &self.neighbours {
            out.push(AgentOutput::Send(NeighbourMsg {
                iteration: w.t,
                from: self.id,
                to: l,
                body: NeighbourBody::Relay(relay.clone()),
            }));
        }
        w.sent.relays.push(relay);
        w.stage = Stage::Relay(round);
    }

    pub(super) fn try_relay(&mut self, r: u32, out: &mut Vec<AgentOutput>) -> bool {
        let radius = self.setup.reward_radius();
        let scope = &self.reward_scope;
        let w = self.work.as_mut().expect("in an iteration");
        let h = w.horizons.expect("relay follows the rollout");
        let estimator = self.setup.estimator_shape();
        let idx = r as usize - 1;
        // Messages filed before T2 was known are checked now.
        for (k, slot) in w.relays[idx].iter_mut().enumerate() {
            if let Some((m, checked @ false)) = slot {
                *checked = true;
                let from = self.neighbours[k];
                let expected = &self.origins[k][idx];
                if let Err(e) =
                    check_relay(m, from, expected, estimator, &self.setup.policy, Some(h))
                {
                    drop_input(
                        out,
                        DropKind::Invalid,
                        format!("relay round {r} from {from}: {e}"),
                    );
                    *slot = None;
                    w.relay_count[idx] -= 1;
                }
            }
        }
        if w.relay_count[idx] < self.neighbours.len() {
            return false;
        }
        let mut learnt = Vec::new();
        for slot in w.relays[idx].iter_mut() {
            let (msg, _) = slot.take().expect("all relays in");
            for rep in msg.reports.iter() {
                let pos = scope
                    .binary_search(&rep.origin)
                    .expect("checked: origins within the relay radius");
                if w.known[pos].is_none() {
                    learnt.push(rep.origin);
                    w.known[pos] = Some(Known {
                        snapshot: rep.snapshot,
                        rewards: rep.rewards.clone(),
                        earlier: rep.earlier.clone(),
                        features: rep.features.clone(),
                        values: rep.values.clone(),
                    });
                }
            }
        }
        learnt.sort_unstable();
        if r < radius {
            self.send_reports(r + 1, learnt, out);
        } else {
            self.update(out);
        }
        true
    }
}

/// A relay round r from neighbour `from` carries exactly the origins at r - 1 hops from it,
/// with snapshots iff r <= kappa_p and T2 + 1 rewards each (checked once T2 is known). With
/// the every-step estimator (`every_step`), T1 + T2 + 1 rewards, and T1 earlier snapshots
/// beside each snapshot (checked once T1 is known). With a model that answers feature vectors,
/// the states are the indices of their vectors (earlier 0, 1, ..., then the snapshot), which
/// travel beside them (`check_vectors`).
pub(super) fn check_relay(
    m: &Relay,
    from: usize,
    expected: &[usize],
    (kappa_p, every_step, critic): (u32, bool, bool),
    policy: &CoupledSoftmax,
    h: Option<Horizons>,
) -> Result<(), String> {
    let observed = policy.features().is_observed();
    let n_states = if observed {
        usize::MAX
    } else {
        policy.n_states()
    };
    let ok = |j: usize, (s, a): (usize, usize)| s < n_states && policy.is_valid(j, a);
    if !m
        .reports
        .iter()
        .map(|r| r.origin)
        .eq(expected.iter().copied())
    {
        let got: Vec<usize> = m.reports.iter().map(|r| r.origin).collect();
        return Err(format!(
            "origins {got:?}, expected those {} hops from {from} in order: {expected:?}",
            m.round - 1
        ));
    }
    for rep in m.reports.iter() {
        match (rep.snapshot, m.round <= kappa_p) {
            (Some(z), true) if ok(rep.origin, z) => {}
            (Some(_), true) => return Err(format!("snapshot of {} out of range", rep.origin)),
            (None, false) => {}
            (Some(_), false) => {
                return Err(format!(
                    "snapshot of {} beyond kappa_p = {kappa_p} hops",
                    rep.origin
                ))
            }
            (None, true) => return Err(format!("snapshot of {} missing", rep.origin)),
        }
        if !all_finite(&rep.rewards) {
            return Err(format!("non-finite reward of {}", rep.origin));
        }
        if rep.earlier.iter().any(|&z| !ok(rep.origin, z)) {
            return Err(format!("earlier snapshot of {} out of range", rep.origin));
        }
        match observed {
            true => check_vectors(rep, policy.features().n_features())?,
            false if !rep.features.is_empty() => {
                return Err(format!(
                    "feature vectors of {}, but the model answers states",
                    rep.origin
                ))
            }
            false => {}
        }
        if !all_finite(&rep.values) {
            return Err(format!("non-finite critic value of {}", rep.origin));
        }
        if !critic && !rep.values.is_empty() {
            return Err(format!(
                "critic values of {}, but the scenario has no critic",
                rep.origin
            ));
        }
        if !every_step && !rep.earlier.is_empty() {
            return Err(format!(
                "earlier snapshots of {} under the paper's estimator",
                rep.origin
            ));
        }
        if let Some(h) = h {
            let (len, what) = match every_step {
                false => (h.t2 + 1, "T2 + 1"),
                true => (h.steps(), "T1 + T2 + 1"),
            };
            if rep.rewards.len() as u64 != len {
                return Err(format!(
                    "{} rewards of {}, expected {what} = {len}",
                    rep.rewards.len(),
                    rep.origin,
                ));
            }
            if critic && rep.values.len() != rep.rewards.len() {
                return Err(format!(
                    "{} critic values of {}, expected one per reward ({})",
                    rep.values.len(),
                    rep.origin,
                    rep.rewards.len()
                ));
            }
            let earlier = if every_step && rep.snapshot.is_some() {
                h.t1
            } else {
                0
            };
            if rep.earlier.len() as u64 != earlier {
                return Err(format!(
                    "{} earlier snapshots of {}, expected {earlier}",
                    rep.earlier.len(),
                    rep.origin,
                ));
            }
        }
    }
    Ok(())
}

/// A report's states under a model that answers feature vectors: the indices of its vectors,
/// in order (earlier 0, 1, ..., then the snapshot), F finite numbers each.
fn check_vectors(rep: &Report, f: usize) -> Result<(), String> {
    let states = rep.earlier.iter().chain(&rep.snapshot).map(|&(s, _)| s);
    if let Some((k, s)) = states.enumerate().find(|&(k, s)| s != k) {
        return Err(format!(
            "visit {k} of {} names state {s}: with feature vectors it is the vector's index {k}",
            rep.origin
        ));
    }
    let visits = rep.earlier.len() + rep.snapshot.is_some() as usize;
    if rep.features.len() != visits * f {
        return Err(format!(
            "{} feature values of {}, expected {visits} visits x F = {f}",
            rep.features.len(),
            rep.origin
        ));
    }
    if !all_finite(&rep.features) {
        return Err(format!("non-finite feature value of {}", rep.origin));
    }
    Ok(())
}
