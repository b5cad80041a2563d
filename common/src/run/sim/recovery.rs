//! The simulated timeout: when the network falls silent before an iteration is complete,
//! every process still waiting asks for what it misses, as a deployed process does when its
//! resend timer fires.

use super::{Envelope, InProcess};
use crate::protocol::agent::AgentInput;
use crate::protocol::env_core::EnvInput;
use crate::protocol::wire::{Peer, Wanted};

impl InProcess {
    /// The simulated timeout: every process still waiting asks the senders of the one
    /// message it misses for it (`Want`), or with `full` asks all its peers for everything.
    pub(super) fn request_resends(&mut self, full: bool) {
        if !full {
            if let Some(want) = self.env.wanted() {
                for &i in &want.from {
                    let ask = AgentInput::Want {
                        to: Peer::Env,
                        want: want.clone(),
                    };
                    self.queue.push_back(Envelope::ToAgent(i, ask));
                }
            }
            for k in 0..self.setup.members.len() {
                let i = self.setup.members[k];
                let Some(want) = self.agents[i].wanted() else {
                    continue;
                };
                if let Wanted::Observation { .. } = want.what {
                    self.queue
                        .push_back(Envelope::ToEnv(EnvInput::Want { to: i, want }));
                    continue;
                }
                for &l in &want.from {
                    let ask = AgentInput::Want {
                        to: Peer::Agent(i),
                        want: want.clone(),
                    };
                    self.queue.push_back(Envelope::ToAgent(l, ask));
                }
            }
            return;
        }
        self.stats.full_rounds += 1;
        let t_env = self.env.completed() + 1;
        let env_waiting = !self.env.is_idle();
        for k in 0..self.setup.members.len() {
            let i = self.setup.members[k];
            if env_waiting {
                let ask = AgentInput::Resend {
                    to: Peer::Env,
                    since: t_env,
                };
                self.queue.push_back(Envelope::ToAgent(i, ask));
            }
            let a = &self.agents[i];
            if a.is_idle() {
                continue;
            }
            let since = a.completed() + 1;
            self.ask_resend(i, since);
        }
    }

    /// Agent i asks its neighbours and the env for what they sent it of `since` and later.
    pub(super) fn ask_resend(&mut self, i: usize, since: u64) {
        for &l in self.setup.graph.neighbours(i) {
            let ask = AgentInput::Resend {
                to: Peer::Agent(i),
                since,
            };
            self.queue.push_back(Envelope::ToAgent(l, ask));
        }
        self.queue
            .push_back(Envelope::ToEnv(EnvInput::Resend { to: i, since }));
    }
}
