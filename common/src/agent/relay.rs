//! Stage 3: the relay rounds that bring the snapshots of N^{kappa_p}_i and the rewards of N^{kappa_p+kappa_r}_i (Assumptions 3, 6).

use super::*;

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
                Report {
                    origin: *o,
                    snapshot: if round <= kappa_p { k.snapshot } else { None },
                    rewards: k.rewards.clone(),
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
        let kappa_p = self.setup.spec.kappa_p;
        let radius = self.setup.reward_radius();
        let (n_states, n_actions) = (self.setup.env.n_states(), self.setup.env.n_actions());
        let scope = &self.reward_scope;
        let w = self.work.as_mut().expect("in an iteration");
        let t2 = w.horizons.expect("relay follows the rollout").t2;
        let idx = r as usize - 1;
        // Messages filed before T2 was known are checked now.
        for (k, slot) in w.relays[idx].iter_mut().enumerate() {
            if let Some((m, checked @ false)) = slot {
                *checked = true;
                let from = self.neighbours[k];
                let expected = &self.origins[k][idx];
                if let Err(e) =
                    check_relay(m, from, expected, kappa_p, n_states, n_actions, Some(t2))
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
/// with snapshots iff r <= kappa_p and T2 + 1 rewards each (checked once T2 is known).
pub(super) fn check_relay(
    m: &Relay,
    from: usize,
    expected: &[usize],
    kappa_p: u32,
    n_states: usize,
    n_actions: usize,
    t2: Option<u64>,
) -> Result<(), String> {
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
            (Some((s, a)), true) if s < n_states && a < n_actions => {}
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
        if let Some(t2) = t2 {
            if rep.rewards.len() as u64 != t2 + 1 {
                return Err(format!(
                    "{} rewards of {}, expected T2 + 1 = {}",
                    rep.rewards.len(),
                    rep.origin,
                    t2 + 1
                ));
            }
        }
    }
    Ok(())
}
