//! Stages 1-2 of an iteration: the push-sum mix (eq. 10) and the rollout of the coupled policy.

use super::*;

impl AgentCore {
    /// eq. (10): p_{i,t+1} and theta-hat^i_t from the neighbours' (p, breve-theta).
    pub(super) fn try_mix(&mut self) -> bool {
        if !self.push_sum.ready() {
            return false;
        }
        self.push_sum.mix();
        let w = self.work.as_mut().expect("in an iteration");
        let policy = &self.setup.policy;
        if policy.features().is_observed() {
            // No states to tabulate: each step's pi_i(. | phi) comes from the mixed parameters.
            w.own_table.resize(policy.dim(), 0.0);
            policy.mixed_into(self.id, self.push_sum.estimates(), &mut w.own_table);
        } else {
            w.own_table.resize(policy.table_len(), 0.0);
            policy.table_into(self.id, self.push_sum.estimates(), &mut w.own_table);
        }
        w.stage = Stage::Rollout;
        true
    }

    /// One rollout step: act on the next observation in step order.
    pub(super) fn try_step(&mut self, out: &mut Vec<AgentOutput>) -> bool {
        let na = self.setup.env.n_actions();
        let every_step = self.setup.spec.gradient_estimator.every_step();
        let w = self.work.as_mut().expect("in an iteration");
        // Taken from its slot; the slot goes when the step is done (an invalid observation
        // leaves it empty for a valid copy).
        let Some(o) = w.obs.take_front() else {
            return false;
        };
        let h = match w.horizons {
            Some(h) => h,
            None if o.step == 0 => {
                let h = Horizons { t1: o.t1, t2: o.t2 };
                w.horizons = Some(h);
                h
            }
            None => unreachable!("steps are taken in order from 0"),
        };
        if (o.t1, o.t2) != (h.t1, h.t2) || o.done != (o.step == h.steps()) || o.step > h.steps() {
            drop_input(
                out,
                DropKind::Invalid,
                format!(
                    "observation of step {} disagrees with T1 = {}, T2 = {}",
                    o.step, h.t1, h.t2
                ),
            );
            return true;
        }
        if o.step > 0 {
            let r = o.reward.expect("checked: reward present after step 0");
            if o.step > h.t1 || every_step {
                w.rewards.push(r);
            }
        }
        w.next_step += 1;
        w.obs.shift();
        if o.done {
            let me = self
                .reward_scope
                .binary_search(&self.id)
                .expect("i in its scope");
            w.known[me] = Some(Known {
                snapshot: w.snapshot,
                rewards: Arc::from(w.rewards.as_slice()),
                earlier: Arc::from(w.earlier.as_slice()),
                features: Arc::from(w.own_features.as_slice()),
                values: Arc::from(w.values.as_slice()),
            });
            self.send_reports(1, vec![self.id], out);
            return true;
        }
        let recorded = o.step == h.t1 || (every_step && o.step < h.t1);
        let (s, a) = if o.features.is_empty() {
            let s = o.state;
            (
                s,
                rng::categorical(&mut w.rng, &w.own_table[s * na..(s + 1) * na]),
            )
        } else {
            // A model that answers feature vectors: the state of a recorded visit is the index
            // of its vector among those recorded.
            let f = o.features.len();
            let s = w.own_features.len() / f;
            w.probs.resize(na, 0.0);
            let policy = &self.setup.policy;
            policy.probs_of_vector(self.id, &w.own_table, &o.features, &mut w.probs);
            if recorded {
                w.own_features.extend_from_slice(&o.features);
            }
            (s, rng::categorical(&mut w.rng, &w.probs))
        };
        if let Some(c) = &self.critic {
            // c_{i,t} = q_i(s_{i,t}, a_{i,t}), by the critic as it was before this episode.
            let phi = (!o.features.is_empty()).then_some(&o.features[..]);
            w.values.push(c.value(s, phi, a));
        }
        if o.step == h.t1 {
            w.snapshot = Some((s, a));
        } else if every_step && o.step < h.t1 {
            w.earlier.push((s, a));
        }
        let action = Action {
            iteration: w.t,
            step: o.step,
            action: a,
        };
        w.sent.actions.push(a);
        out.push(AgentOutput::Act(action));
        true
    }
}
