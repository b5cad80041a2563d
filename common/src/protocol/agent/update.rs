//! Stages 4-5: the update (eq. 16-19) and the push-sum correction with the neighbours' changes (eq. 20).

use super::*;
use crate::learn::critic::{lambda_q_hats, own_targets};
use crate::model::features::FeatureMap;

impl AgentCore {
    /// eq. (16)-(19): the local policy update, then the change goes to the neighbours.
    pub(super) fn update(&mut self, out: &mut Vec<AgentOutput>) {
        let s = &self.setup;
        let w = self.work.as_mut().expect("in an iteration");
        let scope = &self.reward_scope;
        let known = |j: usize| {
            let pos = scope.binary_search(&j).expect("in scope");
            w.known[pos]
                .as_ref()
                .expect("the relay reached N^(kappa_p+kappa_r)_i")
        };
        // With a model that answers feature vectors, the policy over this iteration's vectors
        // of N^{kappa_p}_i (the snapshots' states index them); the baseline reads the same.
        let episode_policy = s.policy.features().is_observed().then(|| {
            let blocks = self
                .policy_scope
                .iter()
                .map(|&j| known(j).features.clone())
                .collect();
            let f = s.policy.features().n_features();
            let rows = FeatureMap::episode(f, &self.policy_scope, blocks);
            self.baseline.set_episode_features(rows.clone());
            s.policy.with_episode(rows)
        });
        let policy = episode_policy.as_ref().unwrap_or(&s.policy);
        let rewards: Vec<&[f64]> = self
            .reward_scope
            .iter()
            .map(|&j| &known(j).rewards[..])
            .collect();
        let grad = if s.spec.gradient_estimator.every_step() {
            // Beyond the paper: every tau <= T1 (`every_step_gradient`).
            let h = w.horizons.expect("the update follows the rollout");
            let snapshots: Vec<Vec<(usize, usize, usize)>> = (0..=h.t1 as usize)
                .map(|tau| {
                    self.policy_scope
                        .iter()
                        .map(|&j| {
                            let (sj, aj) = known(j).visit(tau);
                            (j, sj, aj)
                        })
                        .collect()
                })
                .collect();
            let discount = s.gamma().sqrt();
            let lambda = self.critic.as_ref().map_or(1.0, |c| c.spec().lambda);
            let (q, b) = if lambda < 1.0 {
                // Beyond the paper: Q-hat^lambda with the critics of the reward scope.
                let values: Vec<&[f64]> = scope.iter().map(|&j| &known(j).values[..]).collect();
                let (q, terms) =
                    lambda_q_hats(&rewards, &values, h, discount, s.n_members(), lambda);
                let b = self
                    .baseline
                    .take_every_step_terms(&q, &snapshots, scope, &terms, h.t2);
                (q, b)
            } else {
                let q = q_hats(&rewards, h, discount, s.n_members());
                let b = self
                    .baseline
                    .take_every_step(&q, &snapshots, scope, &rewards, h.t2);
                (q, b)
            };
            if let Some(critic) = self.critic.as_mut() {
                // q_i learns from its own targets y^lambda_{i,tau}, tau = 0..=T1.
                let own = known(self.id);
                let y = own_targets(&own.rewards, &own.values, h, discount, lambda);
                let f = s.policy.features().n_features();
                let observed = s.policy.features().is_observed();
                for (tau, y) in y.into_iter().enumerate() {
                    let (si, ai) = own.visit(tau);
                    let phi = observed.then(|| &own.features[tau * f..(tau + 1) * f]);
                    critic.learn(si, phi, ai, y);
                }
            }
            every_step_gradient(
                policy,
                self.id,
                &snapshots,
                self.push_sum.estimates(),
                &q,
                &b,
            )
        } else {
            let q = q_hat(&rewards, s.gamma().sqrt(), s.n_members());
            let snapshot: Vec<(usize, usize, usize)> = self
                .policy_scope
                .iter()
                .map(|&j| {
                    let (sj, aj) = known(j).snapshot.expect("snapshots cover N^kappa_p_i");
                    (j, sj, aj)
                })
                .collect();
            // Beyond the paper (optional): subtract b_i, fixed before this sample, then learn.
            let b = self
                .baseline
                .take(q, &snapshot, &self.reward_scope, &rewards);
            baselined_gradient(
                policy,
                self.id,
                &snapshot,
                self.push_sum.estimates(),
                q,
                &b,
                s.gamma(),
            )
        };
        let eta = s.spec.step_size.at(w.t);
        let mut delta: Arc<[f64]> = std::iter::repeat_n(0.0, grad.len()).collect();
        let change = Arc::get_mut(&mut delta).expect("just made, not shared");
        // eq. (19), theta_i + eta g_i, or (beyond the paper) an adaptive step on g_i alone;
        // what is sent is the change as applied, theta_{i,t+1} - theta_{i,t}.
        self.optimizer.step(s.spec.optimizer, &grad, eta, change);
        for (th, c) in self.theta.iter_mut().zip(change) {
            let new = *th + *c;
            *c = new - *th;
            *th = new;
        }
        for &l in &self.neighbours {
            out.push(AgentOutput::Send(NeighbourMsg {
                iteration: w.t,
                from: self.id,
                to: l,
                body: NeighbourBody::Delta(Delta {
                    delta: delta.clone(),
                }),
            }));
        }
        w.sent.delta = Some(delta);
        w.stage = Stage::Deltas;
    }

    /// eq. (20): breve-theta^i_{t+1}; the iteration is complete.
    pub(super) fn try_deltas(&mut self, out: &mut Vec<AgentOutput>) -> bool {
        let w = self.work.as_ref().expect("in an iteration");
        if w.delta_count < self.neighbours.len() {
            return false;
        }
        let mut w = self.work.take().expect("in an iteration");
        let me = self.me;
        self.push_sum.correct(|c| {
            let delta = if c == me {
                w.sent
                    .delta
                    .as_ref()
                    .expect("the change was sent before the deltas stage")
            } else {
                w.deltas[c - (c > me) as usize]
                    .as_ref()
                    .expect("all deltas in")
            };
            &delta[..]
        });
        self.completed = w.t;
        // This iteration's messages stay answerable during the next one; the buffers of the
        // one before are recycled.
        let last = self.last_sent.get_or_insert_with(Sent::default);
        std::mem::swap(last, &mut w.sent);
        out.push(AgentOutput::Done(w.t));
        self.spare = Some(w);
        true
    }
}
