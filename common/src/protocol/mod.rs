//! What the processes of a run share: the scenario they agree on (`scenario`: the spec, its
//! hash and the built `Setup`; `epochs`: one setup per membership epoch), the wire types
//! (`wire`), membership changes (`membership`), the estimates of the others' parameters
//! (`estimates`: push-sum, eq. 10 and 20), the protocol of a served model (`served`), and the
//! two deterministic cores: `agent` (Algorithm 1, one agent) and `env_core` (the episodes in
//! lockstep). Imports only from `learn` and `model`.

pub mod agent;
pub mod env_core;
pub mod epochs;
pub mod estimates;
pub mod membership;
pub mod scenario;
pub mod served;
pub mod wire;
