//! The durable state of an agent at an iteration boundary: `checkpoint` and `restore`.

use super::*;

impl AgentCore {
    /// An agent resumed from a checkpoint taken at an iteration boundary; a checkpoint whose
    /// shape does not fit the scenario is refused, naming the field.
    pub fn restore(setup: Arc<Setup>, c: AgentCheckpoint) -> Result<AgentCore, String> {
        let (s, d) = (&setup.spec, setup.dim());
        if c.id >= setup.n() {
            return Err(format!(
                "field `core.id`: {} outside 0..{}",
                c.id,
                setup.n()
            ));
        }
        if c.theta.len() != d {
            return Err(format!("field `core.theta`: expected {d} values"));
        }
        let push_sum = ParamEstimates::restore(
            &setup.graph,
            s.estimates,
            s.kappa_p,
            c.id,
            d,
            &c.breve,
            &c.p,
        )?;
        let last_sent = match &c.sent {
            None => None,
            Some(sc) => {
                if sc.delta.len() != d {
                    return Err(format!("field `core.sent.delta`: expected {d} values"));
                }
                if sc.actions.is_empty() || sc.relays.len() != setup.reward_radius() as usize {
                    return Err(format!(
                        "field `core.sent`: expected at least one action and {} relay rounds",
                        setup.reward_radius()
                    ));
                }
                Some(Sent {
                    t: c.completed,
                    mix: Some(push_sum.restore_sent(&sc.breve, &sc.p, "core.sent")?),
                    relays: sc.relays.clone(),
                    actions: sc.actions.clone(),
                    delta: Some(Arc::from(&sc.delta[..])),
                    crossed: None,
                })
            }
        };
        let baseline = Baseline::restore(
            s.q_baseline,
            setup.baseline_shape(c.id),
            c.q_baseline.clone(),
            "core.q_baseline",
        )?;
        c.optimizer.check(s.optimizer, d, "core.optimizer")?;
        let critic = match (s.critic, &c.critic) {
            (None, None) => None,
            (Some(spec), Some(state)) => Some(Critic::restore(
                spec,
                c.id,
                setup.policy.features().clone(),
                setup.policy.n_actions(),
                state.clone(),
                "core.critic",
            )?),
            (Some(_), None) => {
                return Err("field `core.critic`: missing, but the scenario has a critic".into())
            }
            (None, Some(_)) => {
                return Err("field `core.critic`: present, but the scenario has no critic".into())
            }
        };
        let mut core = AgentCore::assemble(setup.clone(), c.id, (push_sum, baseline, critic), c);
        core.last_sent = last_sent;
        Ok(core)
    }

    pub fn checkpoint(&self) -> AgentCheckpoint {
        self.checkpoint_reusing(None)
    }

    /// `checkpoint`, made in the buffers of an older checkpoint of this agent that is no
    /// longer kept (an agent host checkpoints every agent each iteration: this spares the
    /// allocation and the freeing of every array).
    pub fn checkpoint_reusing(&self, old: Option<AgentCheckpoint>) -> AgentCheckpoint {
        let empty = || (Params::zeros(0, 0), Weights::One(0.0));
        let (mut theta, mut durable, sent, mut q_baseline, mut optimizer) = match old {
            Some(c) => (c.theta, (c.breve, c.p), c.sent, c.q_baseline, c.optimizer),
            None => (
                Vec::new(),
                empty(),
                None,
                Default::default(),
                Default::default(),
            ),
        };
        theta.clone_from(&self.theta);
        self.push_sum.durable_into(&mut durable);
        q_baseline.clone_from(self.baseline.durable());
        optimizer.clone_from(&self.optimizer);
        let (breve, p) = durable;
        AgentCheckpoint {
            id: self.id,
            scenario_hash: self.setup.hash.clone(),
            completed: self.completed,
            theta,
            breve,
            p,
            q_baseline,
            optimizer,
            critic: self.critic.as_ref().map(|c| c.durable().clone()),
            sent: self.last_sent.as_ref().map(|s| {
                let (mut durable, mut actions, mut delta) = match sent {
                    Some(o) => ((o.breve, o.p), o.actions, o.delta),
                    None => (empty(), Vec::new(), Vec::new()),
                };
                match &s.crossed {
                    // Sent under the epoch before: in that epoch's rows, as it restores.
                    Some(c) => durable.clone_from(&c.durable),
                    None => {
                        let mix = s.mix.as_ref().expect("an iteration's mix is kept");
                        self.push_sum.durable_sent_into(mix, &mut durable);
                    }
                }
                actions.clone_from(&s.actions);
                delta.clear();
                delta.extend_from_slice(s.delta.as_ref().expect("a completed iteration's change"));
                let (breve, p) = durable;
                SentCheckpoint {
                    p,
                    breve,
                    relays: s.relays.clone(),
                    actions,
                    delta,
                }
            }),
        }
    }
}
