//! When a waiting process asks again for what it misses: TCP's retransmission timer
//! (RFC 6298) over the gaps between the inputs that make progress. Each gap g updates
//! SRTT <- 7/8 SRTT + 1/8 g and RTTVAR <- 3/4 RTTVAR + 1/4 |SRTT - g| (the first sets
//! SRTT = g, RTTVAR = g / 2); the wait before asking is RTO = SRTT + 4 RTTVAR within
//! [`min`, `max`], doubled after each ask that brought nothing (back-off) and reset by
//! progress. A wait ended by a copy sent again on request gives no sample (it measured the
//! recovery, not the network: Karn's rule); answers are marked in their envelope
//! (`resent`), as TCP's timestamps mark retransmissions, so a wait ended by the late
//! original counts (censored at the first ask's timeout) and the long waits of a loaded
//! machine raise the timeout instead of causing asks in vain forever. A silence of RTO is
//! far outside what
//! this run has seen, so the message is most likely lost: the process asks for exactly that
//! message (a targeted `Resend`). Once the back-off reaches `max` (`--resend-after`), it
//! asks for everything held instead, the last resort that covers whatever a targeted request
//! cannot name.

//!
//! One estimator per kind of wait (`ResendTimers`): what is awaited (mix, relay round, change,
//! an episode's first observation or action, a later one) decides what a normal silence is.
//! The env's wait for the first actions of an episode spans the agents' whole update and push-
//! sum; its wait for the actions of a later step, one lockstep step. An agent's wait for the
//! observation of step 1 spans the same boundary seen from the other side (it comes once every
//! agent of the run has acted at step 0, the slowest to finish its update included), so it
//! has its own estimate too. (It was split off while the observation requests of the hosts of
//! a 10,000-agent run were blamed on it; those came from the end of the run instead, see
//! `session::Publishers`, and on its own the split changed no measured rate.) Mixed into one estimate,
//! the long waits would set the timeout of the short ones. A kind not seen yet (a wait that
//! only a loss causes, such as for an episode's first observation, which is normally there
//! before it is needed) uses the estimate over all kinds.

use common::protocol::wire::{Want, Wanted};
use std::time::Duration;

/// SRTT and RTTVAR of one kind of wait, in seconds.
#[derive(Clone, Copy, Default)]
struct Estimate {
    srtt: Option<f64>,
    rttvar: f64,
}

impl Estimate {
    fn sample(&mut self, g: f64) {
        match self.srtt {
            None => {
                self.srtt = Some(g);
                self.rttvar = g / 2.0;
            }
            Some(s) => {
                self.rttvar = 0.75 * self.rttvar + 0.25 * (s - g).abs();
                self.srtt = Some(0.875 * s + 0.125 * g);
            }
        }
    }

    fn rto(&self) -> Option<f64> {
        self.srtt.map(|s| s + 4.0 * self.rttvar)
    }
}

/// The kinds of wait, each with its own estimate.
const KINDS: usize = 9;
const NAMES: [&str; KINDS] = [
    "other",
    "mix",
    "relay",
    "delta",
    "first observation",
    "observation",
    "first actions",
    "actions",
    "second observation",
];

/// The waits for an observation (first, second, later).
const OBSERVATION_KINDS: [usize; 3] = [4, 5, 8];

/// An agent's wait for an observation asks at this many times its RTO
/// (`ResendTimers::observations_backstopped`, an agent process of its own): it is a backstop.
/// The env-server waits for every agent's action of each step with a timer of its own, and
/// its targeted request to the agent whose action is missing makes that agent ask at once
/// for an observation it still waits for (`agent`'s `resend_input`): that is what recovers a
/// lost observation. The agents' own timers, with the env's, were the false asks of clean
/// runs (an agent waits on the slowest agent of the run at every step; a process of 11 on 2
/// cores that is not scheduled for a few ms looked lost to all of them). Not in an agent
/// host, whose one request asks for the observations of all its agents at once: there the
/// env's prompts would come to each agent and each would ask on its own.
pub const OBSERVATION_BACKSTOP: f64 = 8.0;

fn kind(want: Option<&Want>) -> usize {
    match want.map(|w| w.what) {
        None => 0,
        Some(Wanted::Mix) => 1,
        Some(Wanted::Relay { .. }) => 2,
        Some(Wanted::Delta) => 3,
        Some(Wanted::Observation { step: 0 }) => 4,
        Some(Wanted::Observation { step: 1 }) => 8,
        Some(Wanted::Observation { .. }) => 5,
        Some(Wanted::Action { step: 0 }) => 6,
        Some(Wanted::Action { .. }) => 7,
    }
}

/// The resend timer of one process: an estimate per kind of wait and one over all kinds,
/// and the back-off of the wait in progress.
pub struct ResendTimers {
    kinds: [Estimate; KINDS],
    pooled: Estimate,
    current: usize,
    backoff: u32,
    /// The timeout at which the wait in progress first asked, if it did.
    first_ask: Option<f64>,
    min: f64,
    max: f64,
    /// The factor of the waits for an observation (1, or `OBSERVATION_BACKSTOP`).
    observation_backstop: f64,
}

impl ResendTimers {
    pub fn new(min: Duration, max: Duration) -> ResendTimers {
        ResendTimers {
            kinds: [Estimate::default(); KINDS],
            pooled: Estimate::default(),
            current: 0,
            backoff: 0,
            first_ask: None,
            min: min.as_secs_f64(),
            max: max.as_secs_f64().max(min.as_secs_f64()),
            observation_backstop: 1.0,
        }
    }

    /// The timer of an agent process of its own: it waits for an observation
    /// `OBSERVATION_BACKSTOP` times its RTO before asking (the env's request recovers it).
    pub fn observations_backstopped(mut self) -> ResendTimers {
        self.observation_backstop = OBSERVATION_BACKSTOP;
        self
    }

    /// The process now waits for `want` (None: for nothing it can name).
    pub fn waiting_for(&mut self, want: Option<&Want>) {
        self.current = kind(want);
    }

    /// An input ended the current wait `gap` after the last progress. `copy`: the input is a
    /// copy sent again on request, so the gap measured the recovery, not the network: no
    /// sample (Karn's rule). An original that arrives after the process asked shows the ask
    /// was too early: a sample censored at the timeout of that first ask (the wait was at
    /// least that long; how much longer may be another loss upstream), so the long waits of
    /// a loaded machine raise the timeout instead of causing asks in vain forever.
    pub fn progress(&mut self, gap: Duration, copy: bool) {
        let sample = match (copy, self.first_ask) {
            (true, _) => None,
            (false, Some(t)) => Some(t),
            (false, None) => Some(gap.as_secs_f64()),
        };
        if let Some(g) = sample {
            self.kinds[self.current].sample(g);
            self.pooled.sample(g);
        }
        self.backoff = 0;
        self.first_ask = None;
    }

    /// The silence after which to ask (the upper bound until any gap was seen).
    pub fn timeout(&self) -> Duration {
        let rto = self.kinds[self.current]
            .rto()
            .or(self.pooled.rto())
            .map_or(self.max, |r| r.clamp(self.min, self.max));
        let backstop = if OBSERVATION_KINDS.contains(&self.current) {
            self.observation_backstop
        } else {
            1.0
        };
        Duration::from_secs_f64((backstop * rto * f64::from(1u32 << self.backoff)).min(self.max))
    }

    /// The smoothed gap over all kinds, in seconds (None before the first sample).
    pub fn pooled_srtt(&self) -> Option<f64> {
        self.pooled.srtt
    }

    /// True once any kind of wait has a sample.
    pub fn sampled(&self) -> bool {
        self.kinds.iter().any(|e| e.srtt.is_some())
    }

    /// True once the wait has reached the upper bound: ask for everything held.
    pub fn at_bound(&self) -> bool {
        self.timeout().as_secs_f64() >= self.max
    }

    /// An ask went out: wait twice as long before the next one.
    pub fn backed_off(&mut self) {
        if self.first_ask.is_none() {
            self.first_ask = Some(self.timeout().as_secs_f64());
        }
        self.backoff = (self.backoff + 1).min(20);
    }

    /// "mix: SRTT a ms, RTTVAR b ms; ...": the estimates so far (for logs).
    pub fn describe(&self) -> String {
        let one = |e: &Estimate| {
            format!(
                "SRTT {:.2} ms, RTTVAR {:.2} ms",
                e.srtt.unwrap_or(0.0) * 1e3,
                e.rttvar * 1e3
            )
        };
        let mut parts = vec![format!("all: {}", one(&self.pooled))];
        for (e, name) in self.kinds.iter().zip(NAMES) {
            if e.srtt.is_some() {
                parts.push(format!("{name}: {}", one(e)));
            }
        }
        parts.join("; ")
    }
}

/// What a receiver waits for, to sample its timer per wait when its inputs come in bursts (an
/// agent host's agents, the env-server with agent hosts): the inputs of one burst come close
/// together, and the gaps between them say nothing of how long a whole wait takes; a timer fed
/// with them asks again in every long wait (and, by Karn's rule, never learns otherwise). In
/// bursts the sample runs from the start of a wait to the input that completes it.
pub struct WaitSampler {
    waited: Option<(u64, Wanted)>,
    began: std::time::Instant,
}

impl WaitSampler {
    /// Waiting since `now` for `waited`.
    pub fn new(now: std::time::Instant, waited: Option<(u64, Wanted)>) -> WaitSampler {
        WaitSampler { waited, began: now }
    }

    /// An input that made progress at `now` (the last one at `last`); `wait`: what the
    /// receiver waits for after it (iteration, what). Without bursts every gap is a sample.
    pub fn progress(
        &mut self,
        timer: &mut ResendTimers,
        bursts: bool,
        now: std::time::Instant,
        last: std::time::Instant,
        wait: Option<(u64, Wanted)>,
        copy: bool,
    ) {
        if !bursts {
            timer.progress(now - last, copy);
        } else if wait != self.waited {
            timer.progress(now - self.began, copy);
            self.began = now;
        }
        self.waited = wait;
    }
}
