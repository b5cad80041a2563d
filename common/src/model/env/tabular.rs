//! Any tabular factored MDP given in the scenario file (paper Section III-A): per agent the
//! initial distribution rho_i, the local transitions P_i(s' | s, a) and the reward
//! r_i = u_i(s_i, a_i) + sum_{j in N^kr_i, j != i} v_ij(s_i, a_i, s_j, a_j).
//!
//! What this form cannot express: transitions that read a neighbour's state (contagion,
//! queues fed by neighbours; the paper's model has local transitions only), rewards that are
//! not a sum of pairwise terms (power control's SINR reads the sum of all neighbours' powers
//! inside a logarithm), continuous or time-varying tables.
//!
//! The file's tables are dense (`initial[s]`, `transition[s][a][s']`, `unary[s][a]`,
//! `pairwise[s_i][a_i][s_j][a_j]`); a distribution keeps its non-zero entries in index
//! order, which is the order the simulator draws from.

use super::{pairwise_reward, FactoredEnv, LocalPair, RewardForm};
use crate::model::graph::Graph;
use serde::{Deserialize, Serialize};

/// `initial[s]`.
pub type Initial = Vec<f64>;
/// `transition[s][a][s']`.
pub type Transition = Vec<Vec<Vec<f64>>>;
/// `unary[s][a]`.
pub type Unary = Vec<Vec<f64>>;
/// `pairwise[s_i][a_i][s_j][a_j]`.
pub type Pairwise = Vec<Vec<Vec<Vec<f64>>>>;

/// The `environment` of `"kind": "tabular"`. A table an agent does not give itself is the
/// shared one of the same name.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TabularSpec {
    /// |S_i|, the same for every agent.
    pub n_states: usize,
    /// |A_i|, the same for every agent.
    pub n_actions: usize,
    /// rho_i shared by every agent without its own.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub initial: Option<Initial>,
    /// P_i shared by every agent without its own.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub transition: Option<Transition>,
    /// u_i shared by every agent without its own.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub unary: Option<Unary>,
    /// v_ij for every ordered pair (i, j != i) within kappa_r hops that `pairs` does not
    /// name; absent = 0.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub pairwise: Option<Pairwise>,
    /// Per agent (empty, or one entry per agent).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub agents: Vec<TabularAgentSpec>,
    /// v_ij of particular ordered pairs.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub pairs: Vec<TabularPairSpec>,
}

#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TabularAgentSpec {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub initial: Option<Initial>,
    /// The actions open to this agent (absent: all of 0..n_actions); the policy's softmax
    /// runs over these only (agents with fewer actions than others, as signals with fewer
    /// phases).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub valid_actions: Option<Vec<usize>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub transition: Option<Transition>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub unary: Option<Unary>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TabularPairSpec {
    pub i: usize,
    pub j: usize,
    pub v: Pairwise,
}

/// An error in the tables: the field (relative to `environment`) and what is wrong.
#[derive(Debug, PartialEq)]
pub struct TableError {
    pub field: String,
    pub message: String,
}

fn fail(field: impl Into<String>, message: impl Into<String>) -> TableError {
    TableError {
        field: field.into(),
        message: message.into(),
    }
}

/// Probabilities that sum to 1 within this (rounding in the writer's arithmetic).
const SUM_TOLERANCE: f64 = 1e-9;

pub struct Tabular {
    n: usize,
    n_states: usize,
    n_actions: usize,
    scope: Vec<Vec<usize>>,
    initial: Vec<Vec<(usize, f64)>>,
    /// transitions[i][s * A + a].
    transitions: Vec<Vec<Vec<(usize, f64)>>>,
    /// unary[i][s * A + a].
    unary: Vec<Vec<f64>>,
    /// pair_of[i][k]: the table of v_{i, scope[i][k]} in `tables` (None: 0).
    pair_of: Vec<Vec<Option<usize>>>,
    /// Dense v tables, [z_i * S A + z_j] with z = s A + a.
    tables: Vec<Vec<f64>>,
    bound: f64,
    /// valid[i][a], where some agent's actions are restricted.
    valid: Option<Vec<Vec<bool>>>,
}

/// The non-zero entries of a checked distribution, in index order.
fn distribution(
    field: &str,
    who: &str,
    p: &[f64],
    n_states: usize,
) -> Result<Vec<(usize, f64)>, TableError> {
    if p.len() != n_states {
        return Err(fail(
            field,
            format!("{who}: has {} entries, n_states is {n_states}", p.len()),
        ));
    }
    for (s, &x) in p.iter().enumerate() {
        if !(x.is_finite() && x >= 0.0) {
            return Err(fail(
                format!("{field}[{s}]"),
                format!("{who}: a probability must be non-negative and finite, got {x}"),
            ));
        }
    }
    let sum: f64 = p.iter().sum();
    if (sum - 1.0).abs() > SUM_TOLERANCE {
        return Err(fail(
            field,
            format!("{who}: probabilities sum to {sum}, not 1"),
        ));
    }
    Ok(p.iter()
        .enumerate()
        .filter(|(_, &x)| x > 0.0)
        .map(|(s, &x)| (s, x))
        .collect())
}

fn finite(field: &str, who: &str, x: f64) -> Result<f64, TableError> {
    if x.is_finite() {
        Ok(x)
    } else {
        Err(fail(field, format!("{who}: must be finite, got {x}")))
    }
}

/// `t` has `len` rows, naming the field otherwise.
fn rows<'a, T>(
    field: &str,
    who: &str,
    t: &'a [T],
    len: usize,
    what: &str,
) -> Result<&'a [T], TableError> {
    if t.len() == len {
        Ok(t)
    } else {
        Err(fail(
            field,
            format!("{who}: has {} entries, needs {len} ({what})", t.len()),
        ))
    }
}

impl Tabular {
    /// Checks every table against the graph and kappa_r and builds the environment.
    /// Errors name the field (below `environment`) and the agent.
    pub fn new(spec: &TabularSpec, graph: &Graph, kappa_r: u32) -> Result<Tabular, TableError> {
        let n = graph.n();
        let (ns, na) = (spec.n_states, spec.n_actions);
        if ns == 0 {
            return Err(fail("n_states", "must be at least 1"));
        }
        if na == 0 {
            return Err(fail("n_actions", "must be at least 1"));
        }
        if !spec.agents.is_empty() && spec.agents.len() != n {
            return Err(fail(
                "agents",
                format!(
                    "has {} entries; give one per agent ({n}) or none (the shared tables)",
                    spec.agents.len()
                ),
            ));
        }
        let own = |i: usize| spec.agents.get(i).cloned().unwrap_or_default();
        let mut initial = Vec::with_capacity(n);
        let mut transitions = Vec::with_capacity(n);
        let mut unary = Vec::with_capacity(n);
        for i in 0..n {
            let a = own(i);
            let who_of = |mine: bool| {
                if mine {
                    format!("agent {i}")
                } else {
                    format!("the shared table (used by agent {i})")
                }
            };
            let who = format!("agent {i}");
            // The field named in errors: the agent's own table, or the shared one it uses.
            let pick = |mine: bool, name: &str| {
                if mine {
                    format!("agents[{i}].{name}")
                } else {
                    name.to_string()
                }
            };
            let missing = |name: &str| {
                fail(
                    format!("agents[{i}].{name}"),
                    format!("{who}: missing (and there is no shared `{name}`)"),
                )
            };

            let field = pick(a.initial.is_some(), "initial");
            let rho = a
                .initial
                .as_ref()
                .or(spec.initial.as_ref())
                .ok_or_else(|| missing("initial"))?;
            initial.push(distribution(&field, &who_of(a.initial.is_some()), rho, ns)?);

            let field = pick(a.transition.is_some(), "transition");
            let p = a
                .transition
                .as_ref()
                .or(spec.transition.as_ref())
                .ok_or_else(|| missing("transition"))?;
            let mut lists = Vec::with_capacity(ns * na);
            let who_p = who_of(a.transition.is_some());
            for (s, row) in rows(&field, &who_p, p, ns, "one per state")?
                .iter()
                .enumerate()
            {
                let f = format!("{field}[{s}]");
                for (act, dist) in rows(&f, &who_p, row, na, "one per action")?
                    .iter()
                    .enumerate()
                {
                    let f = format!("{f}[{act}]");
                    let who = format!("{who_p}, state {s}, action {act}");
                    lists.push(distribution(&f, &who, dist, ns)?);
                }
            }
            transitions.push(lists);

            let field = pick(a.unary.is_some(), "unary");
            let u = a
                .unary
                .as_ref()
                .or(spec.unary.as_ref())
                .ok_or_else(|| missing("unary"))?;
            let mut flat = Vec::with_capacity(ns * na);
            let who_u = who_of(a.unary.is_some());
            for (s, row) in rows(&field, &who_u, u, ns, "one per state")?
                .iter()
                .enumerate()
            {
                let f = format!("{field}[{s}]");
                for (act, &x) in rows(&f, &who_u, row, na, "one per action")?
                    .iter()
                    .enumerate()
                {
                    flat.push(finite(&format!("{f}[{act}]"), &who_u, x)?);
                }
            }
            unary.push(flat);
        }

        let scope: Vec<Vec<usize>> = (0..n).map(|i| graph.k_hop(i, kappa_r)).collect();
        let mut tables = Vec::new();
        let dense = |field: &str, who: &str, v: &Pairwise| -> Result<Vec<f64>, TableError> {
            let mut flat = Vec::with_capacity(ns * na * ns * na);
            for (si, a1) in rows(field, who, v, ns, "one per state of i")?
                .iter()
                .enumerate()
            {
                let f1 = format!("{field}[{si}]");
                for (ai, a2) in rows(&f1, who, a1, na, "one per action of i")?
                    .iter()
                    .enumerate()
                {
                    let f2 = format!("{f1}[{ai}]");
                    for (sj, a3) in rows(&f2, who, a2, ns, "one per state of j")?
                        .iter()
                        .enumerate()
                    {
                        let f3 = format!("{f2}[{sj}]");
                        for (aj, &x) in rows(&f3, who, a3, na, "one per action of j")?
                            .iter()
                            .enumerate()
                        {
                            flat.push(finite(&format!("{f3}[{aj}]"), who, x)?);
                        }
                    }
                }
            }
            Ok(flat)
        };
        let shared = match &spec.pairwise {
            Some(v) => {
                tables.push(dense("pairwise", "the shared pairwise table", v)?);
                Some(0)
            }
            None => None,
        };
        let mut pair_of: Vec<Vec<Option<usize>>> = scope
            .iter()
            .enumerate()
            .map(|(i, sc)| {
                sc.iter()
                    .map(|&j| if j == i { None } else { shared })
                    .collect()
            })
            .collect();
        let mut named = std::collections::HashSet::new();
        for (k, p) in spec.pairs.iter().enumerate() {
            let field = format!("pairs[{k}]");
            if p.i >= n || p.j >= n {
                return Err(fail(
                    &field,
                    format!(
                        "agents ({}, {}): the scenario has agents 0..={}",
                        p.i,
                        p.j,
                        n - 1
                    ),
                ));
            }
            if p.i == p.j {
                return Err(fail(
                    &field,
                    format!(
                        "agent {}: a pair needs two agents (put i's own term in unary)",
                        p.i
                    ),
                ));
            }
            let Some(pos) = scope[p.i].iter().position(|&j| j == p.j) else {
                return Err(fail(
                    &field,
                    format!(
                        "agent {} is not within kappa_r = {kappa_r} hops of agent {} in the graph \
                         (r_i reads only N^kappa_r_i; for kappa_r = 1, only the graph's edges)",
                        p.j, p.i
                    ),
                ));
            };
            if !named.insert((p.i, p.j)) {
                return Err(fail(
                    &field,
                    format!("the pair ({}, {}) is given twice", p.i, p.j),
                ));
            }
            tables.push(dense(
                &format!("{field}.v"),
                &format!("pair ({}, {})", p.i, p.j),
                &p.v,
            )?);
            pair_of[p.i][pos] = Some(tables.len() - 1);
        }

        let mut valid: Option<Vec<Vec<bool>>> = None;
        for (i, a) in spec.agents.iter().enumerate() {
            let Some(list) = &a.valid_actions else {
                continue;
            };
            let mask = super::action_mask(list, na, i)
                .map_err(|m| fail(format!("agents[{i}].valid_actions"), m))?;
            valid.get_or_insert_with(|| vec![vec![true; na]; n])[i] = mask;
        }

        let max_abs = |t: &[f64]| t.iter().fold(0.0f64, |m, x| m.max(x.abs()));
        let bound = (0..n)
            .map(|i| {
                max_abs(&unary[i])
                    + pair_of[i]
                        .iter()
                        .flatten()
                        .map(|&t| max_abs(&tables[t]))
                        .sum::<f64>()
            })
            .fold(0.0f64, f64::max);
        Ok(Tabular {
            n,
            n_states: ns,
            n_actions: na,
            scope,
            initial,
            transitions,
            unary,
            pair_of,
            tables,
            bound,
            valid,
        })
    }
}

impl FactoredEnv for Tabular {
    fn name(&self) -> &'static str {
        "tabular"
    }
    fn n_agents(&self) -> usize {
        self.n
    }
    fn n_states(&self) -> usize {
        self.n_states
    }
    fn n_actions(&self) -> usize {
        self.n_actions
    }
    fn initial(&self, i: usize) -> &[(usize, f64)] {
        &self.initial[i]
    }
    fn transition(&self, i: usize, s: usize, a: usize) -> &[(usize, f64)] {
        &self.transitions[i][s * self.n_actions + a]
    }
    fn reward_scope(&self, i: usize) -> &[usize] {
        &self.scope[i]
    }
    fn reward_form(&self) -> RewardForm {
        RewardForm::Pairwise
    }
    fn reward(&self, i: usize, local: &[LocalPair]) -> f64 {
        pairwise_reward(self, i, local)
    }
    fn unary(&self, i: usize, (s, a): LocalPair) -> f64 {
        self.unary[i][s * self.n_actions + a]
    }
    fn valid_actions(&self, i: usize) -> Option<&[bool]> {
        self.valid.as_ref().map(|v| &v[i][..])
    }
    fn pairwise(&self, i: usize, j: usize, (si, ai): LocalPair, (sj, aj): LocalPair) -> f64 {
        let k = self.scope[i]
            .binary_search(&j)
            .expect("j in the reward scope of i");
        match self.pair_of[i][k] {
            Some(t) => {
                let sa = self.n_states * self.n_actions;
                self.tables[t][(si * self.n_actions + ai) * sa + sj * self.n_actions + aj]
            }
            None => 0.0,
        }
    }
    fn reward_bound(&self) -> f64 {
        self.bound
    }
}

/// Any pairwise environment written as tabular tables (shared where every agent or pair has
/// the same): for checking the tabular kind against a built-in one, and as a template.
pub fn to_spec(env: &dyn FactoredEnv) -> Result<TabularSpec, String> {
    if env.reward_form() != RewardForm::Pairwise {
        return Err(format!(
            "the {} environment's reward is not a sum of unary and pairwise terms, so it has \
             no tabular form",
            env.name()
        ));
    }
    let (n, ns, na) = (env.n_agents(), env.n_states(), env.n_actions());
    let mut agents = Vec::with_capacity(n);
    for i in 0..n {
        let mut rho = vec![0.0; ns];
        for &(s, p) in env.initial(i) {
            rho[s] += p;
        }
        let transition = (0..ns)
            .map(|s| {
                (0..na)
                    .map(|a| {
                        let mut row = vec![0.0; ns];
                        for &(s2, p) in env.transition(i, s, a) {
                            row[s2] += p;
                        }
                        row
                    })
                    .collect()
            })
            .collect();
        let unary = (0..ns)
            .map(|s| (0..na).map(|a| env.unary(i, (s, a))).collect())
            .collect();
        agents.push(TabularAgentSpec {
            initial: Some(rho),
            transition: Some(transition),
            unary: Some(unary),
            valid_actions: env
                .valid_actions(i)
                .map(|m| (0..na).filter(|&a| m[a]).collect()),
        });
    }
    let mut pairs = Vec::new();
    for i in 0..n {
        for &j in env.reward_scope(i).iter().filter(|&&j| j != i) {
            let v: Pairwise = (0..ns)
                .map(|si| {
                    (0..na)
                        .map(|ai| {
                            (0..ns)
                                .map(|sj| {
                                    (0..na)
                                        .map(|aj| env.pairwise(i, j, (si, ai), (sj, aj)))
                                        .collect()
                                })
                                .collect()
                        })
                        .collect()
                })
                .collect();
            pairs.push(TabularPairSpec { i, j, v });
        }
    }
    let mut spec = TabularSpec {
        n_states: ns,
        n_actions: na,
        initial: None,
        transition: None,
        unary: None,
        pairwise: None,
        agents,
        pairs,
    };
    // Share what is the same for everyone (bit for bit).
    fn all_same<T: PartialEq + Clone>(items: impl Iterator<Item = T>) -> Option<T> {
        let mut it = items;
        let first = it.next()?;
        it.all(|x| x == first).then_some(first)
    }
    if let Some(rho) = all_same(spec.agents.iter().map(|a| a.initial.clone())) {
        spec.initial = rho;
        spec.agents.iter_mut().for_each(|a| a.initial = None);
    }
    if let Some(p) = all_same(spec.agents.iter().map(|a| a.transition.clone())) {
        spec.transition = p;
        spec.agents.iter_mut().for_each(|a| a.transition = None);
    }
    if let Some(u) = all_same(spec.agents.iter().map(|a| a.unary.clone())) {
        spec.unary = u;
        spec.agents.iter_mut().for_each(|a| a.unary = None);
    }
    if spec
        .agents
        .iter()
        .all(|a| *a == TabularAgentSpec::default())
    {
        spec.agents.clear();
    }
    if let Some(v) = all_same(spec.pairs.iter().map(|p| p.v.clone())) {
        spec.pairwise = Some(v);
        spec.pairs.clear();
    }
    Ok(spec)
}
