//! What a host does with a sample off Zenoh: the agents it concerns and what each gets (an
//! `ObsBatch` split into its observations, a resend request decoded once, `ctl/*` to all).

use super::*;

impl Host {
    /// The agents a sample concerns, and what each gets.
    pub(super) fn route(&mut self, m: Incoming) -> Vec<(usize, Delivery)> {
        let local = |links: &Links, i: usize| links.local.get(&i).copied();
        match m.source {
            OBS_HOST => {
                let batch = match decode_gen::<ObsBatch>(&m.key, &m.payload, &self.run, "env") {
                    Ok(b) => b,
                    Err(e) => {
                        self.slots[0].agent.reject(&e);
                        return Vec::new();
                    }
                };
                let (b, copy, gen) = batch;
                let links = self.links.borrow();
                if let Some((i, _)) = b.obs.iter().find(|(i, _)| local(&links, *i).is_none()) {
                    let why = format!("key {}: the batch holds an observation for agent {i}, which this host does not run: the batch is refused", m.key);
                    drop(links);
                    self.slots[0].agent.reject(&why);
                    return Vec::new();
                }
                b.obs
                    .into_iter()
                    .map(|(i, obs)| (links.local[&i], Delivery::Obs { obs, copy, gen }))
                    .collect()
            }
            EDGE => {
                let to_from = match self.keys.chunks(&m.key).as_deref() {
                    Some(["edge", from, to, _]) => {
                        from.parse::<usize>().ok().zip(to.parse::<usize>().ok())
                    }
                    _ => None,
                };
                let links = self.links.borrow();
                match to_from {
                    // A copy of a message this host delivered in memory (--publish-internal).
                    Some((from, _)) if self.hosted && links.local.contains_key(&from) => Vec::new(),
                    Some((_, to)) if local(&links, to).is_some() => {
                        vec![(links.local[&to], Delivery::Wire(m))]
                    }
                    // The agent's own checks name what is wrong with it.
                    _ => vec![(0, Delivery::Wire(m))],
                }
            }
            RESEND => {
                let to = match self.keys.chunks(&m.key).as_deref() {
                    Some(["resend", "env"]) => Peer::Env,
                    Some(["resend", l]) => match l.parse::<usize>() {
                        Ok(l) => Peer::Agent(l),
                        // The agent's own checks name what is wrong with it.
                        Err(_) => return vec![(0, Delivery::Wire(m))],
                    },
                    _ => return vec![(0, Delivery::Wire(m))],
                };
                // Decoded once here, not by each agent it concerns: the env's targeted
                // request at N = 10,000 names thousands of agents, and a host of 2,500
                // decoding it 2,500 times spent most of its time in it.
                let sender = match to {
                    Peer::Env => "env".to_string(),
                    Peer::Agent(l) => agent_name(l),
                };
                let ask = match decode::<Resend>(&m.key, &m.payload, &self.run, &sender) {
                    Ok(a) => a,
                    Err(e) => {
                        self.slots[0].agent.reject(&e);
                        return Vec::new();
                    }
                };
                let slots: Vec<usize> = match (to, &ask.want) {
                    // The env's targeted request concerns the agents it names only; each is
                    // told of itself alone (what it answers depends on nothing else).
                    (Peer::Env, Some(w)) => {
                        let links = self.links.borrow();
                        return w
                            .from
                            .iter()
                            .filter_map(|i| links.local.get(i).map(|&k| (*i, k)))
                            .map(|(i, k)| {
                                let want = Want {
                                    iteration: w.iteration,
                                    what: w.what,
                                    from: vec![i],
                                };
                                let ask = Resend {
                                    since: ask.since,
                                    want: Some(want),
                                };
                                (k, Delivery::Resend { to, ask })
                            })
                            .collect();
                    }
                    (Peer::Env, None) => (0..self.slots.len()).collect(),
                    (Peer::Agent(l), _) => self.hearers.get(&l).cloned().unwrap_or_default(),
                };
                let each = |k| {
                    (
                        k,
                        Delivery::Resend {
                            to,
                            ask: ask.clone(),
                        },
                    )
                };
                slots.into_iter().map(each).collect()
            }
            // ctl/*, the env's liveliness: every agent.
            CTL | ENV_ALIVE => fan_out(m, &(0..self.slots.len()).collect::<Vec<_>>()),
            _ => vec![(0, Delivery::Wire(m))],
        }
    }
}

/// The same sample for each of `to` (the last gets the original).
fn fan_out(m: Incoming, to: &[usize]) -> Vec<(usize, Delivery)> {
    let mut v = Vec::with_capacity(to.len());
    if let Some((&last, rest)) = to.split_last() {
        for &k in rest {
            let copy = Incoming {
                key: m.key.clone(),
                payload: m.payload.clone(),
                kind: m.kind,
                source: m.source,
            };
            v.push((k, Delivery::Wire(copy)));
        }
        v.push((last, Delivery::Wire(m)));
    }
    v
}
