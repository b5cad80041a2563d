//! The wire form of the host batches (`ObsBatch`, `ActBatch`): in columns. The observations
//! of one burst share their iteration, step and horizons, and the actions their iteration,
//! step and generation; the batch is a list of groups, each those shared fields once and
//! one array per field that differs (ids, states, rewards; ids, actions), consecutive
//! entries with the same shared fields in one group, so the order of the batch is kept. Each
//! entry's field names and shared numbers written once per agent were most of a batch's
//! bytes and of the time to decode it. Still JSON, readable with any Zenoh subscriber:
//!
//! `{"groups":[{"iteration":7,"step":3,"t1":5,"t2":2,"done":false,"ids":[0,1],"states":[4,6],"rewards":[-1.0,-0.5]}]}`

use super::{ActBatch, Action, HostedAction, ObsBatch, Observation};
use serde::{Deserialize, Serialize, Serializer};
use std::sync::Arc;

#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ObsColumns {
    groups: Vec<ObsGroup>,
}

#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct ObsGroup {
    iteration: u64,
    step: u64,
    t1: u64,
    t2: u64,
    done: bool,
    ids: Vec<usize>,
    states: Vec<usize>,
    /// r_{i,step-1} of each (null at step 0).
    rewards: Vec<Option<f64>>,
    /// phi_i(s_{i,step}) of each, from a model that answers feature vectors (else absent).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    features: Vec<Arc<[f64]>>,
}

#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ActColumns {
    groups: Vec<ActGroup>,
}

#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct ActGroup {
    iteration: u64,
    step: u64,
    /// The generation of these agents (`HostedAction::gen`); absent when 0.
    #[serde(default, skip_serializing_if = "super::is_zero")]
    gen: u32,
    ids: Vec<usize>,
    actions: Vec<usize>,
}

impl From<&ObsBatch> for ObsColumns {
    fn from(b: &ObsBatch) -> ObsColumns {
        let mut groups: Vec<ObsGroup> = Vec::new();
        for (i, o) in &b.obs {
            let same = |g: &ObsGroup| {
                (g.iteration, g.step, g.t1, g.t2, g.done)
                    == (o.iteration, o.step, o.t1, o.t2, o.done)
            };
            if !groups.last().is_some_and(same) {
                groups.push(ObsGroup {
                    iteration: o.iteration,
                    step: o.step,
                    t1: o.t1,
                    t2: o.t2,
                    done: o.done,
                    ids: Vec::new(),
                    states: Vec::new(),
                    rewards: Vec::new(),
                    features: Vec::new(),
                });
            }
            let g = groups.last_mut().expect("pushed");
            g.ids.push(*i);
            g.states.push(o.state);
            g.rewards.push(o.reward);
            if !o.features.is_empty() {
                g.features.push(o.features.clone());
            }
        }
        ObsColumns { groups }
    }
}

impl TryFrom<ObsColumns> for ObsBatch {
    type Error = String;
    fn try_from(c: ObsColumns) -> Result<ObsBatch, String> {
        let mut obs = Vec::with_capacity(c.groups.iter().map(|g| g.ids.len()).sum());
        for (k, g) in c.groups.into_iter().enumerate() {
            let (n, s, r) = (g.ids.len(), g.states.len(), g.rewards.len());
            if s != n || r != n {
                return Err(format!(
                    "observation group {k}: {n} ids, {s} states and {r} rewards (one of each per agent)"
                ));
            }
            let f = g.features.len();
            if f != 0 && f != n {
                return Err(format!(
                    "observation group {k}: {n} ids and {f} feature vectors (one per agent, or none)"
                ));
            }
            let mut features = g.features.into_iter();
            for ((i, state), reward) in g.ids.into_iter().zip(g.states).zip(g.rewards) {
                let (iteration, step, t1, t2, done) = (g.iteration, g.step, g.t1, g.t2, g.done);
                obs.push((
                    i,
                    Observation {
                        iteration,
                        step,
                        state,
                        reward,
                        t1,
                        t2,
                        done,
                        features: features.next().unwrap_or_default(),
                    },
                ));
            }
        }
        Ok(ObsBatch { obs })
    }
}

impl Serialize for ObsBatch {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        ObsColumns::from(self).serialize(s)
    }
}

impl From<&ActBatch> for ActColumns {
    fn from(b: &ActBatch) -> ActColumns {
        let mut groups: Vec<ActGroup> = Vec::new();
        for a in &b.acts {
            let same =
                |g: &ActGroup| (g.iteration, g.step, g.gen) == (a.act.iteration, a.act.step, a.gen);
            if !groups.last().is_some_and(same) {
                groups.push(ActGroup {
                    iteration: a.act.iteration,
                    step: a.act.step,
                    gen: a.gen,
                    ids: Vec::new(),
                    actions: Vec::new(),
                });
            }
            let g = groups.last_mut().expect("pushed");
            g.ids.push(a.id);
            g.actions.push(a.act.action);
        }
        ActColumns { groups }
    }
}

impl TryFrom<ActColumns> for ActBatch {
    type Error = String;
    fn try_from(c: ActColumns) -> Result<ActBatch, String> {
        let mut acts = Vec::with_capacity(c.groups.iter().map(|g| g.ids.len()).sum());
        for (k, g) in c.groups.into_iter().enumerate() {
            let (n, m) = (g.ids.len(), g.actions.len());
            if m != n {
                return Err(format!(
                    "action group {k}: {n} ids and {m} actions (one of each per agent)"
                ));
            }
            for (id, action) in g.ids.into_iter().zip(g.actions) {
                let act = Action {
                    iteration: g.iteration,
                    step: g.step,
                    action,
                };
                acts.push(HostedAction {
                    id,
                    gen: g.gen,
                    act,
                });
            }
        }
        Ok(ActBatch { acts })
    }
}

impl Serialize for ActBatch {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        ActColumns::from(self).serialize(s)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn obs(iteration: u64, step: u64, state: usize, reward: Option<f64>) -> Observation {
        Observation {
            iteration,
            step,
            state,
            reward,
            t1: 3,
            t2: 1,
            done: false,
            features: Arc::default(),
        }
    }

    /// A batch mixing iterations, steps and generations comes back entry for entry, in its
    /// order, every f64 bit-exact; consecutive entries that share their fields share a group.
    #[test]
    fn batches_round_trip_in_order_through_their_columns() {
        let b = ObsBatch {
            obs: vec![
                (4, obs(7, 0, 2, None)),
                (2, obs(7, 0, 1, None)),
                (9, obs(7, 1, 0, Some(-0.1 - 0.2))),
                (3, obs(8, 0, 5, None)),
                (1, obs(7, 1, 3, Some(f64::MIN_POSITIVE))),
            ],
        };
        let json = serde_json::to_string(&b).unwrap();
        assert_eq!(json.matches("\"iteration\"").count(), 4, "{json}");
        assert_eq!(serde_json::from_str::<ObsBatch>(&json).unwrap(), b);
        let act = |id, gen, iteration, step, action| HostedAction {
            id,
            gen,
            act: Action {
                iteration,
                step,
                action,
            },
        };
        let a = ActBatch {
            acts: vec![
                act(0, 0, 7, 2, 1),
                act(1, 0, 7, 2, 0),
                act(5, 2, 7, 2, 1),
                act(6, 0, 8, 0, 3),
            ],
        };
        let json = serde_json::to_string(&a).unwrap();
        assert_eq!(json.matches("\"gen\"").count(), 1, "{json}");
        assert_eq!(serde_json::from_str::<ActBatch>(&json).unwrap(), a);
        let empty = r#"{"groups":[]}"#;
        let no_obs = serde_json::from_str::<ObsBatch>(empty).unwrap();
        let no_acts = serde_json::from_str::<ActBatch>(empty).unwrap();
        assert!(no_obs.obs.is_empty() && no_acts.acts.is_empty());
    }

    /// Columns of different lengths are refused with a reason naming the group.
    #[test]
    fn ragged_columns_are_refused() {
        let bad = r#"{"groups":[{"iteration":1,"step":0,"t1":1,"t2":1,"done":false,"ids":[0,1],"states":[2],"rewards":[null,null]}]}"#;
        let e = serde_json::from_str::<ObsBatch>(bad)
            .unwrap_err()
            .to_string();
        assert!(e.contains("observation group 0: 2 ids, 1 states"), "{e}");
        let bad = r#"{"groups":[{"iteration":1,"step":0,"ids":[0],"actions":[]}]}"#;
        let e = serde_json::from_str::<ActBatch>(bad)
            .unwrap_err()
            .to_string();
        assert!(e.contains("action group 0: 1 ids and 0 actions"), "{e}");
    }
}
