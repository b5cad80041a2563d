//! The simulated network: the order in which queued messages are delivered, and the JSON
//! round trip of `Transport::Json` (the bytes the wire would carry, counted).

use super::{Envelope, InProcess, Transport};
use crate::protocol::agent::AgentInput;
use crate::protocol::env_core::EnvInput;
use crate::protocol::wire::{Action, NeighbourMsg, Observation};

/// The number of agents from which `prefetch_upcoming` gives cache hints.
const PREFETCH_FROM: usize = 1000;

impl InProcess {
    pub(super) fn next_message(&mut self) -> Option<Envelope> {
        match &mut self.reorder {
            // Newest first, without faults: a message is handled while its sender's state and
            // the message itself are still in cache (at N = 10,000 agents, FIFO order meant
            // that every delivery touched memory last seen N messages earlier). Any order
            // gives the same bits (`set_reorder`); with faults, FIFO keeps "delayed" meaning
            // behind everything queued.
            None if self.faults.is_none() => self.queue.pop_back(),
            None => self.queue.pop_front(),
            Some(rng) => {
                use rand::Rng;
                if self.queue.is_empty() {
                    return None;
                }
                let k = rng.random_range(0..self.queue.len());
                self.queue.swap_remove_back(k)
            }
        }
    }

    /// Starts loading what the next deliveries will touch: the next receiving agent's heap
    /// lines and the one after's own lines. Only in newest-first order, where the next
    /// messages are known; a hint that changes no value.
    pub(super) fn prefetch_upcoming(&self) {
        // Below a thousand agents their states stay in cache and the hints only cost (4% of
        // the paper scenario's run in perf).
        if self.reorder.is_some() || self.faults.is_some() || self.agents.len() < PREFETCH_FROM {
            return;
        }
        let len = self.queue.len();
        if let Some(Envelope::ToAgent(j, _)) = len.checked_sub(2).and_then(|k| self.queue.get(k)) {
            self.agents[*j].prefetch_state();
        }
        if let Some(Envelope::ToAgent(j, next)) = self.queue.back() {
            self.agents[*j].prefetch_for(next);
        }
    }

    pub(super) fn carry_to_agent(&mut self, input: AgentInput) -> AgentInput {
        match (self.transport, input) {
            (Transport::Json, AgentInput::Observation(o)) => {
                AgentInput::Observation(self.roundtrip::<Observation>(&o))
            }
            (Transport::Json, AgentInput::Neighbour(m)) => {
                AgentInput::Neighbour(self.roundtrip::<NeighbourMsg>(&m))
            }
            (_, input) => input,
        }
    }

    pub(super) fn carry_to_env(&mut self, input: EnvInput) -> EnvInput {
        match (self.transport, input) {
            (Transport::Json, EnvInput::Action { from, action }) => EnvInput::Action {
                from,
                action: self.roundtrip::<Action>(&action),
            },
            (_, input) => input,
        }
    }

    pub(super) fn roundtrip<T: serde::Serialize + serde::de::DeserializeOwned>(
        &mut self,
        v: &T,
    ) -> T {
        let text = serde_json::to_string(v).expect("wire types serialise");
        self.stats.bytes += text.len() as u64;
        serde_json::from_str(&text).expect("wire types deserialise")
    }
}
