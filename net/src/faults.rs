//! Seeded fault injection on the sending side, for testing recovery over a real network:
//! each data message (observations, actions, edge messages, telemetry, status, resend
//! requests) is lost, sent twice, or held back and sent after the next one, with the given
//! probabilities. Control messages (`ctl/*`) are never touched. Off by default.
//!
//! Every injected fault is appended to the process's fault journal (a line per fault, next
//! to its checkpoint) before the message's fate is carried out, and a restarted process
//! counts on from its journal: the totals stay exact across SIGKILLs, including the faults
//! of an iteration that died unfinished (counts kept in the checkpoint would lose those).

use clap::Args;
use common::model::rng::{self, Stream, Who};
use rand::Rng;
use std::io::Write;
use std::path::{Path, PathBuf};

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

    /// The fault layer of a process whose checkpoint is `state` (None when no fault is
    /// asked for), journaling to `<state>.faults`; `resume`: the process restarted.
    pub fn layer(
        &self,
        who: Who,
        state: &Path,
        resume: bool,
    ) -> Result<Option<FaultLayer>, String> {
        if !self.active() {
            return Ok(None);
        }
        FaultLayer::new(self, who)
            .with_journal(&state.with_extension("faults"), resume)
            .map(Some)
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

/// The seeded draws of one process, with counts of what was injected (over all of its runs
/// since the journal was started).
pub struct FaultLayer {
    args: FaultArgs,
    rng: Stream,
    pub lost: u64,
    pub duplicated: u64,
    pub delayed: u64,
    journal: Option<(PathBuf, std::fs::File)>,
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
            journal: None,
        }
    }

    /// Appends every injected fault to `path`; `resume`: count on from what it holds (a
    /// restart), else start it over (a fresh run).
    pub fn with_journal(mut self, path: &Path, resume: bool) -> Result<FaultLayer, String> {
        let err = |e: std::io::Error| format!("fault journal {}: {e}", path.display());
        if resume {
            match std::fs::read_to_string(path) {
                Ok(text) => {
                    for line in text.lines() {
                        match line.split_whitespace().next() {
                            Some("lost") => self.lost += 1,
                            Some("duplicated") => self.duplicated += 1,
                            Some("delayed") => self.delayed += 1,
                            _ => {} // a line cut short by a kill
                        }
                    }
                }
                Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
                Err(e) => return Err(err(e)),
            }
        }
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).map_err(err)?;
        }
        let file = std::fs::OpenOptions::new()
            .create(true)
            .append(resume)
            .write(true)
            .truncate(!resume)
            .open(path)
            .map_err(err)?;
        self.journal = Some((path.to_path_buf(), file));
        Ok(self)
    }

    /// The fate of the message on `key`.
    pub fn fate(&mut self, key: &str) -> Result<Fate, String> {
        let (a, b, c) = (
            self.rng.random::<f64>(),
            self.rng.random::<f64>(),
            self.rng.random::<f64>(),
        );
        let (fate, name) = if a < self.args.fault_drop {
            self.lost += 1;
            (Fate::Lose, "lost")
        } else if b < self.args.fault_delay {
            self.delayed += 1;
            (Fate::Hold, "delayed")
        } else if c < self.args.fault_duplicate {
            self.duplicated += 1;
            (Fate::Twice, "duplicated")
        } else {
            return Ok(Fate::Send);
        };
        if let Some((path, file)) = &mut self.journal {
            // One write per line (append mode), so a kill cannot interleave two lines.
            file.write_all(format!("{name} {key}\n").as_bytes())
                .map_err(|e| format!("fault journal {}: {e}", path.display()))?;
        }
        Ok(fate)
    }

    pub fn summary(&self) -> String {
        format!(
            "faults injected: {} lost, {} duplicated, {} delayed",
            self.lost, self.duplicated, self.delayed
        )
    }
}
