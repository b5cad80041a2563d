//! Access control for an authenticated deployment, generated from the scenario's graph: one
//! user/password per process (Zenoh `auth_usrpwd`) and ACL rules, enforced by the router (the
//! env-server), so that agent i may publish only on its own outgoing edge keys, its action,
//! status, telemetry and resend keys, and receive only its incoming edges, its own
//! observation, the control keys and the resend requests of its neighbours and the env.
//! Everything else is denied by default. A read-only `watch` user may see the whole run.

use crate::Keys;
use common::model::graph::Graph;
use serde_json::{json, Value};

/// One process's identity.
pub struct Credential {
    pub user: String,
    pub password: String,
}

/// What one process may do: the keys it may publish and those it may receive.
struct Grants {
    publish: Vec<String>,
    receive: Vec<String>,
    subscribe: Vec<String>,
    tokens: Vec<String>,
    watch_tokens: Vec<String>,
    routes: Vec<String>,
}

/// The ids each identity may exchange edge messages with: for an agent of the run, its
/// neighbours in every epoch of `graphs` (the scenario's graph, and the epochs of its
/// membership schedule) and every spare id; for a spare id (an agent not yet in the graph,
/// which joins with `agent --join`: its neighbours are chosen then), every other id. The
/// env-server checks a join and receivers reject a message from a non-neighbour of the
/// epoch, so a spare's wider grant lets it reach no agent that does not neighbour it.
pub fn peers(graphs: &[Graph], spares: usize) -> Vec<Vec<usize>> {
    let u = graphs.iter().map(|g| g.n()).max().unwrap_or(0);
    let total = u + spares;
    (0..total)
        .map(|i| {
            let mut l: Vec<usize> = match i < u {
                true => graphs
                    .iter()
                    .flat_map(|g| g.neighbours(i).to_vec())
                    .chain(u..total)
                    .collect(),
                false => (0..total).filter(|&j| j != i).collect(),
            };
            l.sort_unstable();
            l.dedup();
            l
        })
        .collect()
}

/// Every id may exchange edge messages with every other (`dscp-acl --movable`).
pub fn all_pairs(total: usize) -> Vec<Vec<usize>> {
    (0..total)
        .map(|i| (0..total).filter(|&j| j != i).collect())
        .collect()
}

fn agent_grants(keys: &Keys, ns: &[usize], i: usize) -> Grants {
    let b = keys.base();
    let mut publish = vec![keys.act(i), keys.status(i), keys.monitor(i), keys.resend(i)];
    publish.extend(ns.iter().map(|&l| format!("{b}/edge/{i}/{l}/*")));
    let mut receive = vec![keys.obs(i), keys.ctl_all(), keys.resend_env()];
    receive.extend(ns.iter().map(|&l| format!("{b}/edge/{l}/{i}/*")));
    receive.extend(ns.iter().map(|&l| keys.resend(l)));
    // The subscriptions as the agent declares them (incoming edges by one wildcard).
    let mut subscribe = vec![
        keys.obs(i),
        keys.edges_into(i),
        keys.ctl_all(),
        keys.resend_env(),
    ];
    subscribe.extend(ns.iter().map(|&l| keys.resend(l)));
    Grants {
        publish,
        receive,
        subscribe,
        tokens: vec![format!("{b}/alive/agent/{i}/**")],
        watch_tokens: vec![format!("{b}/alive/env/**")],
        routes: vec![keys.all()],
    }
}

/// An agent host (`agent --ids`): the union of its agents' grants (its session speaks for all
/// of them), and its batch keys: the host's observations in, its actions and its requests for
/// them out, its liveliness token.
fn host_grants(keys: &Keys, peers: &[Vec<usize>], name: &str, ids: &[usize]) -> Grants {
    let b = keys.base();
    let mut g = Grants {
        publish: vec![keys.act_host(name), keys.resend_host(name)],
        receive: vec![keys.obs_host(name)],
        subscribe: vec![keys.obs_host(name)],
        tokens: vec![format!("{b}/alive/host/{name}/**")],
        watch_tokens: vec![],
        routes: vec![],
    };
    for &i in ids {
        let a = agent_grants(keys, &peers[i], i);
        g.publish.extend(a.publish);
        g.receive.extend(a.receive);
        g.subscribe.extend(a.subscribe);
        g.tokens.extend(a.tokens);
        g.watch_tokens.extend(a.watch_tokens);
        g.routes.extend(a.routes);
    }
    for v in [
        &mut g.publish,
        &mut g.receive,
        &mut g.subscribe,
        &mut g.tokens,
        &mut g.watch_tokens,
        &mut g.routes,
    ] {
        v.sort();
        v.dedup();
    }
    g
}

fn env_grants(keys: &Keys) -> Grants {
    let b = keys.base();
    let subscribe = vec![
        keys.act_all(),
        keys.act_hosts_all(),
        keys.status_all(),
        keys.monitor_all(),
        keys.resend_all(),
        keys.resend_hosts_all(),
    ];
    Grants {
        publish: vec![
            format!("{b}/env/obs/*"),
            format!("{b}/env/obs/host/*"),
            keys.ctl_all(),
            keys.resend_env(),
        ],
        receive: subscribe.clone(),
        subscribe,
        tokens: vec![format!("{b}/alive/env/**")],
        watch_tokens: vec![keys.alive_all()],
        routes: vec![keys.all()],
    }
}

fn watch_grants(keys: &Keys) -> Grants {
    Grants {
        publish: vec![],
        receive: vec![keys.all()],
        subscribe: vec![keys.all()],
        tokens: vec![format!("{}/alive/watch/**", keys.base())],
        watch_tokens: vec![keys.alive_all()],
        routes: vec![],
    }
}

fn rule(id: &str, keys: &[String], messages: &[&str], flow: &str) -> Option<Value> {
    (!keys.is_empty()).then(|| {
        json!({ "id": id, "permission": "allow", "flows": [flow], "messages": messages, "key_exprs": keys })
    })
}

/// The rules of one subject (a username).
fn rules_for(user: &str, g: &Grants) -> Vec<Value> {
    [
        // What it sends into the router.
        rule(
            &format!("{user}-put"),
            &g.publish,
            &["put", "delete"],
            "ingress",
        ),
        rule(
            &format!("{user}-subscribe"),
            &g.subscribe,
            &["declare_subscriber"],
            "ingress",
        ),
        rule(
            &format!("{user}-token"),
            &g.tokens,
            &["liveliness_token"],
            "ingress",
        ),
        rule(
            &format!("{user}-watch-tokens"),
            &g.watch_tokens,
            &["declare_liveliness_subscriber", "liveliness_query"],
            "ingress",
        ),
        // What the router sends to it: data it may receive, the subscribers it publishes to
        // (writer-side routing), the tokens it watches.
        rule(
            &format!("{user}-receive"),
            &g.receive,
            &["put", "delete"],
            "egress",
        ),
        // Subscriber declarations carry no data; every process learns of all of them so
        // that its publications are routed.
        rule(
            &format!("{user}-routes"),
            &g.routes,
            &["declare_subscriber"],
            "egress",
        ),
        rule(
            &format!("{user}-tokens-in"),
            &g.watch_tokens,
            &["liveliness_token", "reply"],
            "egress",
        ),
    ]
    .into_iter()
    .flatten()
    .collect()
}

/// The generated deployment: the router's config (env-server) and one per client.
pub struct Deployment {
    /// (file stem, JSON5 config)
    pub configs: Vec<(String, Value)>,
    /// `user:password` lines, the router's dictionary.
    pub dictionary: String,
}

/// `peers[i]`: the ids agent i may exchange edge messages with (`peers`), one entry per
/// identity; `hosts`: the agent hosts (name, ids), one identity `host-<name>` each besides the
/// agents' own; `password(user)` supplies each process's secret; `dictionary_file` is where
/// the router will read the dictionary.
pub fn generate(
    keys: &Keys,
    peers: &[Vec<usize>],
    hosts: &[(String, Vec<usize>)],
    listen: &str,
    connect: &str,
    dictionary_file: &str,
    mut password: impl FnMut(&str) -> String,
) -> Deployment {
    let mut creds: Vec<(Credential, Grants)> = vec![(cred("env", &mut password), env_grants(keys))];
    for (i, ns) in peers.iter().enumerate() {
        creds.push((
            cred(&format!("agent-{i}"), &mut password),
            agent_grants(keys, ns, i),
        ));
    }
    for (name, ids) in hosts {
        creds.push((
            cred(&format!("host-{name}"), &mut password),
            host_grants(keys, peers, name, ids),
        ));
    }
    creds.push((cred("watch", &mut password), watch_grants(keys)));
    let mut rules = Vec::new();
    let mut subjects = Vec::new();
    let mut policies = Vec::new();
    for (c, grants) in &creds {
        let r = rules_for(&c.user, grants);
        policies.push(json!({
            "id": format!("{}-policy", c.user),
            "subjects": [c.user],
            "rules": r.iter().map(|x| x["id"].clone()).collect::<Vec<_>>(),
        }));
        rules.extend(r);
        subjects.push(json!({ "id": c.user, "usernames": [c.user] }));
    }
    let base = |mode: &str, c: &Credential| {
        json!({
            "mode": mode,
            "scouting": { "multicast": { "enabled": false } },
            "transport": { "auth": { "usrpwd": { "user": c.user, "password": c.password } } },
        })
    };
    let mut router = base("router", &creds[0].0);
    router["listen"] = json!({ "endpoints": [listen] });
    router["transport"]["auth"]["usrpwd"]["dictionary_file"] = json!(dictionary_file);
    router["access_control"] = json!({
        "enabled": true,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    });
    let mut configs = vec![("env-server".to_string(), router)];
    for (c, _) in &creds[1..] {
        let mut cfg = base("client", c);
        cfg["connect"] = json!({ "endpoints": [connect] });
        configs.push((c.user.clone(), cfg));
    }
    let dictionary = creds
        .iter()
        .map(|(c, _)| format!("{}:{}\n", c.user, c.password))
        .collect();
    Deployment {
        configs,
        dictionary,
    }
}

fn cred(user: &str, password: &mut impl FnMut(&str) -> String) -> Credential {
    Credential {
        user: user.to_string(),
        password: password(user),
    }
}
