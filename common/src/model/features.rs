//! Feature maps phi_j(s) in R^F of the local states (beyond the paper's tables; the theory,
//! Theorems 1-2 and Lemma 2, holds for any differentiable pi_i(. | s_i, theta_i, theta_{N_i})).
//!
//! The policy reads the state of agent j through phi_j(s): its logits are
//! z_j(s, a) = phi_j(s)^T (w_self theta_j[:, a] + (1 - w_self) / |M_j| sum_{m in M_j} theta_m[:, a])
//! (`policy`), theta_j laid out theta_j[f * |A| + a]. A table is the one-hot map
//! phi(s) = e_s (F = |S|): theta_j[s * |A| + a] is then the table of the paper, and the
//! policy computes it by indexing, as before features existed.
//!
//! Agents share F, as they share |A|; an agent with fewer measurements pads its vector with
//! zeros (a zero feature never moves a logit, and its gradient is zero).

use serde::{Deserialize, Deserializer, Serialize, Serializer};
use std::sync::Arc;

/// The scenario field `features`: `"one_hot"` (the default: the paper's tables), the name of
/// a map of the environment (`FactoredEnv::feature_names`), `{"matrix": [[...]]}` (one
/// |S| x F matrix, phi(s) = row s, for every agent) or `{"matrices": [[[...]]]}` (one per
/// agent).
#[derive(Clone, Debug, Default, PartialEq)]
pub enum FeatureSpec {
    #[default]
    OneHot,
    Named(String),
    Matrix(Vec<Vec<f64>>),
    Matrices(Vec<Vec<Vec<f64>>>),
}

impl FeatureSpec {
    pub fn is_one_hot(&self) -> bool {
        *self == FeatureSpec::OneHot
    }

    /// `one_hot` or a name (what `--features NAME` gives).
    pub fn named(name: &str) -> FeatureSpec {
        match name {
            "one_hot" => FeatureSpec::OneHot,
            other => FeatureSpec::Named(other.to_string()),
        }
    }
}

impl Serialize for FeatureSpec {
    fn serialize<S: Serializer>(&self, ser: S) -> Result<S::Ok, S::Error> {
        use serde::ser::SerializeMap;
        match self {
            FeatureSpec::OneHot => ser.serialize_str("one_hot"),
            FeatureSpec::Named(n) => ser.serialize_str(n),
            FeatureSpec::Matrix(m) => {
                let mut map = ser.serialize_map(Some(1))?;
                map.serialize_entry("matrix", m)?;
                map.end()
            }
            FeatureSpec::Matrices(m) => {
                let mut map = ser.serialize_map(Some(1))?;
                map.serialize_entry("matrices", m)?;
                map.end()
            }
        }
    }
}

impl<'de> Deserialize<'de> for FeatureSpec {
    fn deserialize<D: Deserializer<'de>>(de: D) -> Result<FeatureSpec, D::Error> {
        use serde::de::Error;
        #[derive(Deserialize)]
        #[serde(deny_unknown_fields)]
        struct Given {
            #[serde(default)]
            matrix: Option<Vec<Vec<f64>>>,
            #[serde(default)]
            matrices: Option<Vec<Vec<Vec<f64>>>>,
        }
        let v = serde_json::Value::deserialize(de)?;
        if let serde_json::Value::String(name) = &v {
            return Ok(FeatureSpec::named(name));
        }
        if !v.is_object() {
            return Err(D::Error::custom(format!(
                "expected \"one_hot\", a feature map's name, {{\"matrix\": ...}} or \
                 {{\"matrices\": ...}}, got {v}"
            )));
        }
        let g: Given = serde_json::from_value(v).map_err(D::Error::custom)?;
        match (g.matrix, g.matrices) {
            (Some(m), None) => Ok(FeatureSpec::Matrix(m)),
            (None, Some(m)) => Ok(FeatureSpec::Matrices(m)),
            _ => Err(D::Error::custom(
                "give exactly one of `matrix` (every agent's) and `matrices` (one per agent)",
            )),
        }
    }
}

/// phi_j(s) for every agent j and every (enumerable) state s.
#[derive(Clone, Debug, PartialEq)]
pub enum FeatureMap {
    /// phi(s) = e_s, F = |S|: the policy is a table theta_j[s, a] (the paper's).
    OneHot { n_states: usize },
    /// phi_j(s) = `rows[j][s * F .. (s + 1) * F]`; agents may share one matrix (one Arc),
    /// and a clone of the map shares them all.
    Table {
        n_states: usize,
        n_features: usize,
        rows: Arc<[Arc<[f64]>]>,
    },
    /// The model answers phi_j(s_j) itself, a vector per agent and step (a served model over
    /// non-enumerable states): nothing to look up. Each agent core builds the iteration's
    /// rows from the vectors of its episode (`episode`), so the states of that iteration are
    /// indices into them.
    Observed { n_features: usize },
    /// One iteration's rows of an observed map, as one agent core knows them: phi_j(s) =
    /// `rows[k][s * F .. (s + 1) * F]` for j = `ids[k]` (sorted: the agents within kappa_p
    /// hops, whose snapshots it holds), s indexing that agent's recorded visits.
    Episode {
        n_states: usize,
        n_features: usize,
        ids: Arc<[usize]>,
        rows: Arc<[Arc<[f64]>]>,
    },
}

/// A feature matrix that does not fit: what is wrong, for the scenario error.
#[derive(Clone, Debug, PartialEq)]
pub struct FeatureError(pub String);

impl FeatureMap {
    pub fn one_hot(n_states: usize) -> FeatureMap {
        FeatureMap::OneHot { n_states }
    }

    /// One |S| x F matrix (`rows[s][f]`) per agent (`per_agent.len()` = N), or one shared by
    /// all (`per_agent.len()` = 1). Every value finite; every row of one length F >= 1.
    pub fn from_matrices(
        n_agents: usize,
        n_states: usize,
        per_agent: &[Vec<Vec<f64>>],
    ) -> Result<FeatureMap, FeatureError> {
        if per_agent.len() != 1 && per_agent.len() != n_agents {
            return Err(FeatureError(format!(
                "{} matrices: give one for every agent ({n_agents}) or one for all",
                per_agent.len()
            )));
        }
        let f = per_agent[0].first().map_or(0, |r| r.len());
        if f == 0 {
            return Err(FeatureError(
                "a matrix needs at least one feature (column)".into(),
            ));
        }
        let mut flat: Vec<Arc<[f64]>> = Vec::with_capacity(per_agent.len());
        for (j, m) in per_agent.iter().enumerate() {
            let who = if per_agent.len() == 1 {
                String::new()
            } else {
                format!("agent {j}: ")
            };
            if m.len() != n_states {
                return Err(FeatureError(format!(
                    "{who}{} rows, expected one per state ({n_states})",
                    m.len()
                )));
            }
            let mut v = Vec::with_capacity(n_states * f);
            for (s, row) in m.iter().enumerate() {
                if row.len() != f {
                    return Err(FeatureError(format!(
                        "{who}state {s} has {} features, the others {f} (pad with zeros)",
                        row.len()
                    )));
                }
                if let Some(x) = row.iter().position(|x| !x.is_finite()) {
                    return Err(FeatureError(format!(
                        "{who}state {s}, feature {x}: {} is not finite",
                        row[x]
                    )));
                }
                v.extend_from_slice(row);
            }
            flat.push(Arc::from(v));
        }
        let rows: Arc<[Arc<[f64]>]> = if flat.len() == 1 {
            vec![flat[0].clone(); n_agents].into()
        } else {
            flat.into()
        };
        Ok(FeatureMap::Table {
            n_states,
            n_features: f,
            rows,
        })
    }

    /// One map phi(s) for every agent, from a function of the state.
    pub fn shared(
        n_agents: usize,
        n_states: usize,
        n_features: usize,
        phi: impl Fn(usize) -> Vec<f64>,
    ) -> FeatureMap {
        let mut v = Vec::with_capacity(n_states * n_features);
        for s in 0..n_states {
            let row = phi(s);
            assert_eq!(row.len(), n_features, "phi({s}) has the declared length");
            v.extend(row);
        }
        let m: Arc<[f64]> = Arc::from(v);
        FeatureMap::Table {
            n_states,
            n_features,
            rows: vec![m; n_agents].into(),
        }
    }

    pub fn is_one_hot(&self) -> bool {
        matches!(self, FeatureMap::OneHot { .. })
    }

    /// Are the features vectors that the model answers (states not enumerable)?
    pub fn is_observed(&self) -> bool {
        matches!(self, FeatureMap::Observed { .. })
    }

    /// The rows of one iteration of an observed map: `blocks[k]` holds the vectors of agent
    /// `ids[k]` (sorted) that this agent core recorded or was relayed (F numbers each), so
    /// that state s of that agent is row s of its block.
    pub fn episode(n_features: usize, ids: &[usize], blocks: Vec<Arc<[f64]>>) -> FeatureMap {
        assert_eq!(ids.len(), blocks.len(), "a block per id");
        let n_states = blocks
            .iter()
            .map(|b| b.len() / n_features.max(1))
            .max()
            .unwrap_or(0);
        FeatureMap::Episode {
            n_states,
            n_features,
            ids: ids.into(),
            rows: blocks.into(),
        }
    }

    /// F.
    pub fn n_features(&self) -> usize {
        match self {
            FeatureMap::OneHot { n_states } => *n_states,
            FeatureMap::Table { n_features, .. }
            | FeatureMap::Observed { n_features }
            | FeatureMap::Episode { n_features, .. } => *n_features,
        }
    }

    /// |S| (0 for an observed map: its states are not enumerable).
    pub fn n_states(&self) -> usize {
        match self {
            FeatureMap::OneHot { n_states }
            | FeatureMap::Table { n_states, .. }
            | FeatureMap::Episode { n_states, .. } => *n_states,
            FeatureMap::Observed { .. } => 0,
        }
    }

    /// phi_j(s) of a matrix map (None for the one-hot map, which is never materialised).
    /// An observed map has no rows of its own: the callers use the iteration's (`episode`).
    pub fn row(&self, j: usize, s: usize) -> Option<&[f64]> {
        match self {
            FeatureMap::OneHot { .. } => None,
            FeatureMap::Observed { .. } => {
                unreachable!("phi_j({s}) of agent {j} looked up in an observed map")
            }
            FeatureMap::Table {
                n_features, rows, ..
            } => Some(&rows[j][s * n_features..(s + 1) * n_features]),
            FeatureMap::Episode {
                n_features,
                ids,
                rows,
                ..
            } => {
                let k = ids
                    .binary_search(&j)
                    .unwrap_or_else(|_| panic!("agent {j}'s vectors are not in this iteration's"));
                Some(&rows[k][s * n_features..(s + 1) * n_features])
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matrices_are_checked_and_shared() {
        let m = vec![vec![vec![1.0, 0.5], vec![0.0, 2.0], vec![1.0, 1.0]]];
        let f = FeatureMap::from_matrices(4, 3, &m).unwrap();
        assert_eq!((f.n_features(), f.n_states()), (2, 3));
        assert_eq!(f.row(3, 1), Some(&[0.0, 2.0][..]));
        let short = vec![vec![vec![1.0, 0.5], vec![0.0], vec![1.0, 1.0]]];
        let e = FeatureMap::from_matrices(4, 3, &short).unwrap_err().0;
        assert!(e.contains("state 1 has 1 features"), "{e}");
        let nan = vec![vec![vec![1.0, f64::NAN], vec![0.0, 1.0], vec![1.0, 1.0]]];
        let e = FeatureMap::from_matrices(4, 3, &nan).unwrap_err().0;
        assert!(
            e.contains("state 0, feature 1") && e.contains("not finite"),
            "{e}"
        );
        let e = FeatureMap::from_matrices(4, 2, &m).unwrap_err().0;
        assert!(e.contains("3 rows, expected one per state (2)"), "{e}");
        let two = vec![m[0].clone(), m[0].clone()];
        let e = FeatureMap::from_matrices(4, 3, &two).unwrap_err().0;
        assert!(e.contains("2 matrices"), "{e}");
        assert_eq!(FeatureMap::one_hot(3).row(0, 1), None, "never materialised");
    }
}
