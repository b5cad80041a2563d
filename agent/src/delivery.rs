//! What reaches one agent's shell (`Delivery`: off Zenoh or in memory from its host) and how
//! it stands against the agent's membership generation (`Admit`). Below both `host` and
//! `decisions`, which hand deliveries to each other.

use common::protocol::wire::{NeighbourMsg, Observation, Peer, Resend};
use net::session::Incoming;

/// What reaches one agent: a sample off Zenoh, or a message from the same process (in
/// memory, with the envelope fields a sample would carry).
pub(crate) enum Delivery {
    Wire(Incoming),
    Edge {
        msg: NeighbourMsg,
        copy: bool,
        gen: u32,
    },
    Obs {
        obs: Observation,
        copy: bool,
        gen: u32,
    },
    /// A resend request, decoded once by the host (`to`: who asks).
    Resend {
        to: Peer,
        ask: Resend,
    },
}

/// An input's standing at the receiver's generation (`Agent::admit`).
pub(crate) enum Admit {
    Yes,
    Later,
    No,
}
