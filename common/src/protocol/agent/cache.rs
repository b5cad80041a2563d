//! Cache hints for the in-process runner (`prefetch`).

use super::*;

/// Cache hints for the in-process runner, which knows the next inputs before it delivers
/// them. They read no value of the core and change none (`prefetch`).
impl AgentCore {
    /// The lines `handle` reads for every input (`completed` and the iteration's work, laid
    /// out together by `repr(C)`), without reading them: for an input two deliveries ahead.
    pub fn prefetch_state(&self) {
        prefetch::line(&self.completed);
        prefetch::lines_of(&self.work);
    }

    /// The heap lines `handle(input)` will touch, found through this core's (by now cached)
    /// fields: for the next input. An observation's step reads one row of the own policy
    /// table and appends to the reward and action logs.
    pub fn prefetch_for(&self, input: &AgentInput) {
        let Some(w) = self.work.as_ref() else { return };
        match input {
            AgentInput::Observation(o) => {
                let na = self.setup.env.n_actions();
                if let Some(row) = w.own_table.get(o.state * na) {
                    prefetch::line(row);
                }
                prefetch::line(w.rewards.as_ptr().wrapping_add(w.rewards.len()));
                prefetch::line(w.sent.actions.as_ptr().wrapping_add(w.sent.actions.len()));
            }
            AgentInput::Neighbour(_) => prefetch::line(self.neighbours.as_ptr()),
            AgentInput::Start(_) | AgentInput::Resend { .. } | AgentInput::Want { .. } => {}
        }
    }
}
