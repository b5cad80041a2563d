//! A table of per-agent parameter vectors: row j is theta_j (length d = |S| |A|, laid out
//! as theta_j[s * |A| + a]). Used for the true parameters theta, for agent i's estimates
//! theta-hat^i and for the push-sum variables breve-theta^i.

use serde::{Deserialize, Serialize};

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Params {
    n: usize,
    d: usize,
    #[serde(with = "crate::model::f64_bytes")]
    data: Vec<f64>,
}

impl Params {
    pub fn zeros(n: usize, d: usize) -> Params {
        Params {
            n,
            d,
            data: vec![0.0; n * d],
        }
    }

    /// Every entry uniform in [-half_width, half_width), drawn from `rng` in order (for tests
    /// and measurements at a fixed random theta).
    pub fn uniform(
        n: usize,
        d: usize,
        half_width: f64,
        rng: &mut crate::model::rng::Stream,
    ) -> Params {
        use rand::Rng;
        Params {
            n,
            d,
            data: (0..n * d)
                .map(|_| rng.random_range(-half_width..half_width))
                .collect(),
        }
    }

    pub fn from_rows(rows: &[Vec<f64>]) -> Params {
        let n = rows.len();
        let d = rows.first().map_or(0, |r| r.len());
        assert!(rows.iter().all(|r| r.len() == d), "rows of unequal length");
        Params {
            n,
            d,
            data: rows.concat(),
        }
    }

    /// Becomes a copy of `other`, reusing its buffer.
    pub fn assign(&mut self, other: &Params) {
        self.assign_rows(other.n, other.d, &other.data);
    }

    /// Becomes the n x d table of `data` (row-major), reusing its buffer.
    pub fn assign_rows(&mut self, n: usize, d: usize, data: &[f64]) {
        assert_eq!(data.len(), n * d, "{n} x {d} values");
        (self.n, self.d) = (n, d);
        self.data.clear();
        self.data.extend_from_slice(data);
    }

    pub fn n(&self) -> usize {
        self.n
    }

    pub fn d(&self) -> usize {
        self.d
    }

    pub fn row(&self, j: usize) -> &[f64] {
        &self.data[j * self.d..(j + 1) * self.d]
    }

    pub fn row_mut(&mut self, j: usize) -> &mut [f64] {
        &mut self.data[j * self.d..(j + 1) * self.d]
    }

    pub fn as_slice(&self) -> &[f64] {
        &self.data
    }

    pub fn as_mut_slice(&mut self) -> &mut [f64] {
        &mut self.data
    }

    /// Euclidean norm of the whole table.
    pub fn norm(&self) -> f64 {
        self.data.iter().map(|x| x * x).sum::<f64>().sqrt()
    }
}

/// Read access to parameter rows by agent id: the policy and the gradient read theta_j (or
/// an agent's estimate of it) through this, whether the table holds all N rows or a ball.
pub trait Rows {
    /// Row j; panics if j is not held (a bug of the caller: the cores only read rows within
    /// the radius they hold).
    fn row(&self, j: usize) -> &[f64];
}

impl Rows for Params {
    fn row(&self, j: usize) -> &[f64] {
        Params::row(self, j)
    }
}

/// The rows of some agents only (`ids`, ascending): agent i's estimates theta-hat^i_j for
/// the j it tracks. With all N agents (`ids` = 0..N) it is a plain table.
#[derive(Clone, Debug, PartialEq)]
pub struct HeldRows {
    ids: std::sync::Arc<[usize]>,
    dense: bool,
    table: Params,
}

impl HeldRows {
    pub fn zeros(ids: std::sync::Arc<[usize]>, d: usize) -> HeldRows {
        let dense = ids.iter().enumerate().all(|(k, &j)| k == j);
        HeldRows {
            table: Params::zeros(ids.len(), d),
            ids,
            dense,
        }
    }

    /// Rows `table` (in `ids` order) of the agents `ids`.
    pub fn from_table(ids: std::sync::Arc<[usize]>, table: Params) -> HeldRows {
        assert_eq!(ids.len(), table.n(), "one row per id");
        let mut h = HeldRows::zeros(ids, table.d());
        h.table = table;
        h
    }

    /// The agents whose rows are held, ascending.
    pub fn ids(&self) -> &[usize] {
        &self.ids
    }

    /// Position of agent j's row, if held.
    pub fn position(&self, j: usize) -> Option<usize> {
        if self.dense {
            (j < self.ids.len()).then_some(j)
        } else {
            self.ids.binary_search(&j).ok()
        }
    }

    /// Row j, if held.
    pub fn get(&self, j: usize) -> Option<&[f64]> {
        self.position(j).map(|k| self.table.row(k))
    }

    /// The rows in `ids` order.
    pub fn table(&self) -> &Params {
        &self.table
    }

    pub fn table_mut(&mut self) -> &mut Params {
        &mut self.table
    }

    pub fn as_slice(&self) -> &[f64] {
        self.table.as_slice()
    }
}

impl Rows for HeldRows {
    fn row(&self, j: usize) -> &[f64] {
        match self.position(j) {
            Some(k) => self.table.row(k),
            None => panic!("row {j} is not held (held: {} rows)", self.ids.len()),
        }
    }
}

/// Euclidean distance of two vectors.
pub fn distance(a: &[f64], b: &[f64]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y) * (x - y))
        .sum::<f64>()
        .sqrt()
}
