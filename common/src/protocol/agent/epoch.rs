//! Membership changes (`membership`): at an iteration boundary the core switches to the setup
//! of the next epoch (new neighbours, scopes, relay routes, coupled policy and push-sum balls),
//! and a new member joins with a fresh core.

use super::resend::Crossed;
use super::*;
use crate::protocol::estimates::Reseeded;

impl AgentCore {
    /// A new member, joining at the first iteration of `setup`'s epoch with theta_i = `theta`
    /// (when None: the theta its join brought, `Setup::start_theta`, else 0), breve-theta^i = 0 but its own row |B_i| theta_i, p = 1: the
    /// paper's initial condition shifted to theta_i (so the invariant of its balls holds).
    pub fn join(
        setup: Arc<Setup>,
        id: usize,
        theta: Option<Vec<f64>>,
    ) -> Result<AgentCore, String> {
        if !setup.is_member(id) {
            return Err(format!(
                "agent {id} is not a member of the epoch of iteration {}",
                setup.first
            ));
        }
        let d = setup.dim();
        let theta = theta.unwrap_or_else(|| AgentCore::joining_theta(&setup, id));
        if theta.len() != d || !all_finite(&theta) {
            return Err(format!(
                "agent {id}: the initial theta must be {d} finite values, got {}",
                theta.len()
            ));
        }
        let mut core = AgentCore::new(setup.clone(), id);
        core.completed = setup.first - 1;
        let s = &setup.spec;
        let (push_sum, _) =
            ParamEstimates::joining(&setup.graph, s.estimates, s.kappa_p, id, &theta);
        core.push_sum = push_sum;
        core.theta = theta;
        Ok(core)
    }

    /// theta_i of a member that joins at the first iteration of `setup`'s epoch without a
    /// theta of its own: the one its join brought (`Setup::start_theta`), else 0.
    pub fn joining_theta(setup: &Setup, id: usize) -> Vec<f64> {
        setup
            .start_theta
            .get(&id)
            .cloned()
            .unwrap_or_else(|| vec![0.0; setup.dim()])
    }

    /// Switches to the setup of the next epoch at the boundary before its first iteration
    /// (idle, iteration `first - 1` complete). theta_i is kept; the push-sum rows whose ball
    /// changed restart (`ParamEstimates::reseed`); a learnt baseline whose scopes changed
    /// starts over. What the last iteration sent stays held for resends, in the form it was
    /// sent in (`Crossed`).
    pub fn switch_epoch(&mut self, setup: Arc<Setup>) -> Result<Reseeded, String> {
        if self.work.is_some() || self.completed + 1 != setup.first {
            return Err(format!(
                "agent {}: the epoch of iteration {} begins after iteration {}, but the agent \
                 has completed {} and is {}in an iteration",
                self.id,
                setup.first,
                setup.first.saturating_sub(1),
                self.completed,
                if self.work.is_some() { "" } else { "not " }
            ));
        }
        if !setup.is_member(self.id) {
            return Err(format!(
                "agent {} is not a member of the epoch of iteration {}",
                self.id, setup.first
            ));
        }
        // The universe may grow (a new id joins); ids are never taken away.
        if setup.n() < self.setup.n() {
            return Err(format!(
                "agent {}: an epoch over {} ids after one over {}",
                self.id,
                setup.n(),
                self.setup.n()
            ));
        }
        let s = &setup.spec;
        let (push_sum, reseeded) = ParamEstimates::reseed(
            &self.push_sum,
            (&self.setup.graph, &setup.graph),
            s.estimates,
            s.kappa_p,
            &self.theta,
        );
        let (kp, kr) = (s.kappa_p, setup.reward_radius());
        let same_scopes = self.policy_scope == setup.graph.k_hop(self.id, kp)
            && self.reward_scope == setup.graph.k_hop(self.id, kr)
            && self.setup.n_members() == setup.n_members();
        let baseline = if same_scopes {
            std::mem::replace(
                &mut self.baseline,
                Baseline::new(s.q_baseline, setup.baseline_shape(self.id)),
            )
        } else {
            Baseline::new(s.q_baseline, setup.baseline_shape(self.id))
        };
        // What the last iteration sent is answered as it was sent: made now, under its own
        // epoch's neighbours and balls.
        let mut last_sent = self.last_sent.take();
        if let Some(s) = last_sent.as_mut().filter(|s| s.crossed.is_none()) {
            s.crossed = Some(Box::new(Crossed::of(s, &self.push_sum, &self.neighbours)));
        }
        let future = std::mem::take(&mut self.future);
        let theta = std::mem::take(&mut self.theta);
        // q_i reads agent i's own state and action only: no scope of it changed.
        let critic = self.critic.take();
        let mut core = AgentCore::assemble(
            setup.clone(),
            self.id,
            (push_sum, baseline, critic),
            AgentCheckpoint {
                id: self.id,
                scenario_hash: String::new(),
                completed: self.completed,
                theta,
                breve: Params::zeros(0, 0),
                p: Weights::One(1.0),
                q_baseline: BaselineState::default(),
                optimizer: std::mem::take(&mut self.optimizer),
                critic: None,
                sent: None,
            },
        );
        core.last_sent = last_sent;
        core.future = future;
        *self = core;
        Ok(reseeded)
    }
}
