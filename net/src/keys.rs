//! Key expressions of one run. Everything lives under `<prefix>/<run>/`:
//!
//! | key | from -> to | payload |
//! |---|---|---|
//! | `env/obs/<i>` | env -> agent i | `Observation`: its own state and reward only |
//! | `env/act/<i>` | agent i -> env | `Action` |
//! | `env/obs/host/<h>` | env -> agent host h | `ObsBatch`: the observations of its agents |
//! | `env/act/host/<h>` | agent host h -> env | `ActBatch`: its agents' actions |
//! | `edge/<from>/<to>/mix` | agent -> graph neighbour | `NeighbourMsg` (eq. 10) |
//! | `edge/<from>/<to>/relay` | agent -> graph neighbour | `NeighbourMsg` (snapshots, rewards) |
//! | `edge/<from>/<to>/delta` | agent -> graph neighbour | `NeighbourMsg` (eq. 20) |
//! | `ctl/go`, `ctl/stop`, `ctl/abort`, `ctl/members` (membership decisions) | env -> all | `Control` |
//! | `status/<i>` | agent i -> env | `Status` (done, final theta_i) |
//! | `monitor/<i>` | agent i -> env (opt-in) | `Monitor`: theta_i and theta-hat^i, reveals parameters |
//! | `resend/<i>`, `resend/env` | agent i -> its neighbours and env; env -> all agents | `Resend`: ask again for what was sent since an iteration |
//! | `model/info`, `model/reset`, `model/step` | env -> served model (queries) | `ModelHello`, `ModelQuery` -> `ModelInfo`, `ModelReply` |
//! | `alive/env/<hash>/<nonce>`, `alive/agent/<i>/<hash>/<nonce>` | liveliness tokens | |
//! | `alive/host/<h>/<hash>/<nonce>/<ids>` | an agent host's token: the ids it runs (`0-249`) | |

#[derive(Clone, Debug)]
pub struct Keys {
    base: String,
}

impl Keys {
    pub fn new(prefix: &str, run: &str) -> Result<Keys, String> {
        for (what, v) in [("prefix", prefix), ("run", run)] {
            if v.is_empty() || v.contains(['/', '*', '$', '?', '#']) {
                return Err(format!(
                    "--{what} `{v}` must be one non-empty key chunk without / * $ ? #"
                ));
            }
        }
        Ok(Keys {
            base: format!("{prefix}/{run}"),
        })
    }

    /// `<prefix>/<run>`.
    pub fn base(&self) -> &str {
        &self.base
    }
    /// Everything of the run: `<prefix>/<run>/**`.
    pub fn all(&self) -> String {
        format!("{}/**", self.base)
    }
    pub fn obs(&self, i: usize) -> String {
        format!("{}/env/obs/{i}", self.base)
    }
    pub fn act(&self, i: usize) -> String {
        format!("{}/env/act/{i}", self.base)
    }
    pub fn act_all(&self) -> String {
        format!("{}/env/act/*", self.base)
    }
    /// The observations for the agents of host h, one batch per burst.
    pub fn obs_host(&self, h: &str) -> String {
        format!("{}/env/obs/host/{h}", self.base)
    }
    /// The actions of the agents of host h, one batch per burst.
    pub fn act_host(&self, h: &str) -> String {
        format!("{}/env/act/host/{h}", self.base)
    }
    pub fn act_hosts_all(&self) -> String {
        format!("{}/env/act/host/*", self.base)
    }
    pub fn edge(&self, from: usize, to: usize, kind: &str) -> String {
        format!("{}/edge/{from}/{to}/{kind}", self.base)
    }
    /// Every incoming edge message of agent i.
    pub fn edges_into(&self, i: usize) -> String {
        format!("{}/edge/*/{i}/*", self.base)
    }
    pub fn ctl(&self, what: &str) -> String {
        format!("{}/ctl/{what}", self.base)
    }
    pub fn ctl_all(&self) -> String {
        format!("{}/ctl/*", self.base)
    }
    pub fn status(&self, i: usize) -> String {
        format!("{}/status/{i}", self.base)
    }
    pub fn status_all(&self) -> String {
        format!("{}/status/*", self.base)
    }
    pub fn monitor(&self, i: usize) -> String {
        format!("{}/monitor/{i}", self.base)
    }
    pub fn monitor_all(&self) -> String {
        format!("{}/monitor/*", self.base)
    }
    /// Resend requests of agent i (heard by its neighbours and the env).
    pub fn resend(&self, i: usize) -> String {
        format!("{}/resend/{i}", self.base)
    }
    /// An agent host's requests for the env's observations of its agents (one request for
    /// all of them: the env sends the host's observations in one batch).
    pub fn resend_host(&self, h: &str) -> String {
        format!("{}/resend/host/{h}", self.base)
    }
    pub fn resend_hosts_all(&self) -> String {
        format!("{}/resend/host/*", self.base)
    }
    /// Resend requests of the env (heard by every agent).
    pub fn resend_env(&self) -> String {
        format!("{}/resend/env", self.base)
    }
    pub fn resend_all(&self) -> String {
        format!("{}/resend/*", self.base)
    }
    /// A served model's queryable for `kind` = info, reset or step (`model.rs`).
    pub fn model(&self, kind: &str) -> String {
        format!("{}/model/{kind}", self.base)
    }
    pub fn alive_env(&self, hash: &str, nonce: &str) -> String {
        format!("{}/alive/env/{hash}/{nonce}", self.base)
    }
    pub fn alive_agent(&self, i: usize, hash: &str, nonce: &str) -> String {
        format!("{}/alive/agent/{i}/{hash}/{nonce}", self.base)
    }
    /// An agent host's token: its name, and the ids it runs (`placement::format_ids`).
    pub fn alive_host(&self, h: &str, hash: &str, nonce: &str, ids: &[usize]) -> String {
        let ids = common::model::placement::format_ids(ids);
        format!("{}/alive/host/{h}/{hash}/{nonce}/{ids}", self.base)
    }
    pub fn alive_hosts_all(&self) -> String {
        format!("{}/alive/host/**", self.base)
    }
    pub fn alive_all(&self) -> String {
        format!("{}/alive/**", self.base)
    }

    /// The chunks of `key` after `<prefix>/<run>/`, or None for a key of another run.
    pub fn chunks<'a>(&self, key: &'a str) -> Option<Vec<&'a str>> {
        key.strip_prefix(&self.base)?
            .strip_prefix('/')
            .map(|rest| rest.split('/').collect())
    }
}

/// Who a liveliness token speaks for.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Member {
    Env {
        hash: String,
        nonce: String,
    },
    Agent {
        id: usize,
        hash: String,
        nonce: String,
    },
    /// An agent host (`agent --ids`): the ids it runs, in batches on `env/*/host/<name>`.
    Host {
        name: String,
        hash: String,
        nonce: String,
        ids: Vec<usize>,
    },
}

/// A host name is one key chunk.
pub fn check_host_name(h: &str) -> Result<(), String> {
    if h.is_empty() || h.contains(['/', '*', '$', '?', '#']) {
        return Err(format!(
            "--host-name `{h}` must be one non-empty key chunk without / * $ ? #"
        ));
    }
    Ok(())
}

impl Keys {
    /// Parses a liveliness token key of this run.
    pub fn member(&self, key: &str) -> Result<Member, String> {
        match self.chunks(key).as_deref() {
            Some(["alive", "env", hash, nonce]) => Ok(Member::Env {
                hash: hash.to_string(),
                nonce: nonce.to_string(),
            }),
            Some(["alive", "agent", id, hash, nonce]) => Ok(Member::Agent {
                id: id.parse().map_err(|_| {
                    format!("liveliness token `{key}`: agent id `{id}` is not a number")
                })?,
                hash: hash.to_string(),
                nonce: nonce.to_string(),
            }),
            Some(["alive", "host", name, hash, nonce, ids]) => Ok(Member::Host {
                name: name.to_string(),
                hash: hash.to_string(),
                nonce: nonce.to_string(),
                ids: common::model::placement::parse_ids(ids)
                    .map_err(|e| format!("liveliness token `{key}`: {e}"))?,
            }),
            _ => Err(format!(
                "liveliness token `{key}` is not of this run's form"
            )),
        }
    }
}
