//! Network flags shared by every process, in the style of zenoh's examples.

use clap::{Args, ValueEnum};
use common::protocol::scenario::Setup;
use common::run::cli::{load_spec, Overrides};
use std::path::PathBuf;
use zenoh::Config;

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum Mode {
    Router,
    Peer,
    Client,
}

impl Mode {
    fn as_str(self) -> &'static str {
        match self {
            Mode::Router => "router",
            Mode::Peer => "peer",
            Mode::Client => "client",
        }
    }
}

#[derive(Args, Clone, Debug)]
pub struct NetArgs {
    /// Endpoints to connect to, e.g. tcp/10.0.0.1:7447 (repeatable).
    #[arg(long = "connect", short = 'e')]
    pub connect: Vec<String>,
    /// Endpoints to listen on, e.g. tcp/0.0.0.0:7447 (repeatable).
    #[arg(long = "listen", short = 'l')]
    pub listen: Vec<String>,
    /// A Zenoh configuration file (JSON5); the flags above are applied on top of it.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Zenoh session mode (default: router for the env-server, client for agents).
    #[arg(long, value_enum)]
    pub mode: Option<Mode>,
    /// The run name: the second chunk of every key (dscp/<run>/...).
    #[arg(long, default_value = "paper")]
    pub run: String,
    /// The first chunk of every key.
    #[arg(long, default_value = "dscp")]
    pub prefix: String,
}

impl NetArgs {
    /// The session configuration: the file (if any), then the mode and endpoints. Without a
    /// file, multicast scouting is off (it is slow or silent in sandboxes and containers) and
    /// `default_listen` / `default_connect` apply when no endpoint was given.
    pub fn zenoh_config(
        &self,
        default_mode: Mode,
        default_listen: &[&str],
        default_connect: &[&str],
    ) -> Result<Config, String> {
        let mut c = match &self.config {
            Some(path) => Config::from_file(path)
                .map_err(|e| format!("zenoh config {}: {e}", path.display()))?,
            None => {
                let mut c = Config::default();
                set(&mut c, "scouting/multicast/enabled", "false")?;
                c
            }
        };
        let mode = self.mode.unwrap_or(default_mode);
        if self.config.is_none() || self.mode.is_some() {
            set(&mut c, "mode", &format!("\"{}\"", mode.as_str()))?;
        }
        let pick = |given: &Vec<String>, default: &[&str]| -> Vec<String> {
            if !given.is_empty() {
                given.clone()
            } else if self.config.is_none() {
                default.iter().map(|s| s.to_string()).collect()
            } else {
                Vec::new()
            }
        };
        let listen = pick(&self.listen, default_listen);
        let connect = pick(&self.connect, default_connect);
        if !listen.is_empty() {
            set(
                &mut c,
                "listen/endpoints",
                &serde_json::to_string(&listen).expect("strings"),
            )?;
        }
        if !connect.is_empty() {
            set(
                &mut c,
                "connect/endpoints",
                &serde_json::to_string(&connect).expect("strings"),
            )?;
        }
        Ok(c)
    }

    /// `zenoh_config`, and (without a config file of the user's) a blocked publication waits
    /// `patience` seconds for room before Zenoh closes the link, instead of its default 5 s:
    /// a peer busy for seconds (an agent host of thousands writing its checkpoint) is a slow
    /// peer, not a dead one, and the run's own `--patience` decides when waiting is over.
    pub fn zenoh_config_patient(
        &self,
        default_mode: Mode,
        default_listen: &[&str],
        default_connect: &[&str],
        patience: f64,
    ) -> Result<Config, String> {
        let mut c = self.zenoh_config(default_mode, default_listen, default_connect)?;
        if self.config.is_none() {
            let us = (patience * 1e6).round().max(1.0) as u64;
            set(
                &mut c,
                "transport/link/tx/queue/congestion_control/block/wait_before_close",
                &us.to_string(),
            )?;
        }
        Ok(c)
    }
}

fn set(c: &mut Config, key: &str, value: &str) -> Result<(), String> {
    c.insert_json5(key, value)
        .map_err(|e| format!("zenoh config `{key}` = {value}: {e}"))
}

/// What every process of one run shares: the scenario with its overrides, and the network
/// flags. The scenario hash makes sure all processes were given the same.
#[derive(Args, Clone, Debug)]
pub struct RunArgs {
    /// Scenario file; every process of a run must use the same (checked by hash).
    #[arg(long, default_value = "scenarios/paper-path-planning.json")]
    pub scenario: PathBuf,
    #[command(flatten)]
    pub overrides: Overrides,
    #[command(flatten)]
    pub net: NetArgs,
    #[command(flatten)]
    pub faults: crate::faults::FaultArgs,
}

impl RunArgs {
    /// The validated scenario; errors name the file and the field.
    pub fn setup(&self) -> Result<Setup, String> {
        self.setup_with(common::protocol::scenario::no_custom_env)
    }

    /// `setup`, with `custom` building the environments of `"kind": "custom"`.
    pub fn setup_with(
        &self,
        custom: common::protocol::scenario::EnvFactory,
    ) -> Result<Setup, String> {
        let spec = load_spec(&self.scenario, &self.overrides)?;
        spec.build_with(custom)
            .map_err(|e| format!("scenario {}: {e}", self.scenario.display()))
    }

    pub fn keys(&self) -> Result<crate::Keys, String> {
        crate::Keys::new(&self.net.prefix, &self.net.run)
    }
}
