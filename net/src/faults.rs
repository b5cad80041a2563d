//! Seeded fault injection on the sending side, for testing recovery over a real network:
//! each data message (observations, actions, edge messages, telemetry, status, resend
//! requests) is lost, sent twice, or held back and sent after the next one, with the given
//! probabilities. Control messages (`ctl/*`) are never touched. Off by default.

use clap::Args;
use common::rng::{self, Stream, Who};
use rand::Rng;

#[derive(Args, Clone, Debug, Default)]
pub struct FaultArgs {
    /// Testing: lose each outgoing data message with this probability.
    #[arg(long, default_value_t = 0.0)]
    pub fault_drop: f64,
    /// Testing: send each outgoing data message twice with this probability.
    #[arg(long, default_value_t = 0.0)]
    pub fault_duplicate: f64,
    /// Testing: hold each outgoing data message back (sent after the next one, or at the
    /// next idle moment) with this probability.
    #[arg(long, default_value_t = 0.0)]
    pub fault_delay: f64,
    /// Seed of the fault draws (each process also mixes in its own identity).
    #[arg(long, default_value_t = 0)]
    pub fault_seed: u64,
}

impl FaultArgs {
    pub fn active(&self) -> bool {
        self.fault_drop > 0.0 || self.fault_duplicate > 0.0 || self.fault_delay > 0.0
    }

    pub fn check(&self) -> Result<(), String> {
        for (name, p) in [
            ("--fault-drop", self.fault_drop),
            ("--fault-duplicate", self.fault_duplicate),
            ("--fault-delay", self.fault_delay),
        ] {
            if !(0.0..1.0).contains(&p) {
                return Err(format!("{name} {p} must be in [0, 1)"));
            }
        }
        Ok(())
    }
}

/// What to do with one outgoing message.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Fate {
    Send,
    Lose,
    Twice,
    Hold,
}

/// The seeded draws of one process, with counts of what was injected.
pub struct FaultLayer {
    args: FaultArgs,
    rng: Stream,
    pub lost: u64,
    pub duplicated: u64,
    pub delayed: u64,
}

impl FaultLayer {
    /// `who`: the process (agent i or the env), so that processes draw independently.
    pub fn new(args: &FaultArgs, who: Who) -> FaultLayer {
        FaultLayer {
            args: args.clone(),
            rng: rng::stream(args.fault_seed, who, u64::MAX - 7),
            lost: 0,
            duplicated: 0,
            delayed: 0,
        }
    }

    pub fn fate(&mut self) -> Fate {
        let (a, b, c) = (
            self.rng.random::<f64>(),
            self.rng.random::<f64>(),
            self.rng.random::<f64>(),
        );
        if a < self.args.fault_drop {
            self.lost += 1;
            Fate::Lose
        } else if b < self.args.fault_delay {
            self.delayed += 1;
            Fate::Hold
        } else if c < self.args.fault_duplicate {
            self.duplicated += 1;
            Fate::Twice
        } else {
            Fate::Send
        }
    }

    pub fn summary(&self) -> String {
        format!(
            "faults injected: {} lost, {} duplicated, {} delayed",
            self.lost, self.duplicated, self.delayed
        )
    }
}
