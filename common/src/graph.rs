//! The communication network G(N, E) (paper Section II-B): undirected, connected, with
//! k-hop neighbourhoods N^k_i and the push-sum weights W (scenarios.md section 3).

use std::collections::VecDeque;
use std::fmt;

/// Agent id, 0-based (the paper's agents are 1..N).
pub type AgentId = usize;

/// An undirected, connected graph with sorted adjacency lists.
#[derive(Clone, Debug, PartialEq)]
pub struct Graph {
    n: usize,
    /// neighbours[i] = N_i without i, sorted ascending.
    neighbours: Vec<Vec<AgentId>>,
    /// hops[i][j] = graph distance between i and j.
    hops: Vec<Vec<u32>>,
    /// rings[i][r] = agents at exactly r hops from i, sorted.
    rings: Vec<Vec<Vec<AgentId>>>,
}

/// What is wrong with an edge list.
#[derive(Clone, Debug, PartialEq)]
pub enum GraphError {
    Empty,
    OutOfRange { edge: usize, id: usize, n: usize },
    SelfLoop { edge: usize, id: usize },
    Duplicate { edge: usize, a: usize, b: usize },
    Disconnected { unreachable: AgentId },
    Generator(String),
}

impl fmt::Display for GraphError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            GraphError::Empty => write!(f, "the graph has no agents"),
            GraphError::OutOfRange { edge, id, n } => {
                write!(f, "edge #{edge} names agent {id}, but ids run from 0 to {}", n - 1)
            }
            GraphError::SelfLoop { edge, id } => {
                write!(f, "edge #{edge} is a self-loop on agent {id} (self-loops are implicit)")
            }
            GraphError::Duplicate { edge, a, b } => {
                write!(f, "edge #{edge} ({a}, {b}) appears more than once")
            }
            GraphError::Disconnected { unreachable } => write!(
                f,
                "the graph is not connected: agent {unreachable} cannot be reached from agent 0 (Assumption 1)"
            ),
            GraphError::Generator(m) => write!(f, "{m}"),
        }
    }
}

impl std::error::Error for GraphError {}

impl Graph {
    /// Builds and validates an undirected graph on agents 0..n from an edge list.
    pub fn from_edges(n: usize, edges: &[(usize, usize)]) -> Result<Graph, GraphError> {
        if n == 0 {
            return Err(GraphError::Empty);
        }
        let mut neighbours = vec![Vec::new(); n];
        for (k, &(a, b)) in edges.iter().enumerate() {
            for id in [a, b] {
                if id >= n {
                    return Err(GraphError::OutOfRange { edge: k, id, n });
                }
            }
            if a == b {
                return Err(GraphError::SelfLoop { edge: k, id: a });
            }
            if neighbours[a].contains(&b) {
                return Err(GraphError::Duplicate { edge: k, a, b });
            }
            neighbours[a].push(b);
            neighbours[b].push(a);
        }
        for list in &mut neighbours {
            list.sort_unstable();
        }
        let hops: Vec<Vec<u32>> = (0..n).map(|i| bfs(&neighbours, i)).collect();
        if let Some(unreachable) = hops[0].iter().position(|&h| h == u32::MAX) {
            return Err(GraphError::Disconnected { unreachable });
        }
        let rings = hops
            .iter()
            .map(|row| {
                let mut rings = vec![Vec::new(); *row.iter().max().unwrap_or(&0) as usize + 1];
                for (j, &h) in row.iter().enumerate() {
                    rings[h as usize].push(j);
                }
                rings
            })
            .collect();
        Ok(Graph {
            n,
            neighbours,
            hops,
            rings,
        })
    }

    /// Ring 0-1-...-(n-1)-0 (n >= 3), or a line for n = 2, a single agent for n = 1.
    pub fn ring(n: usize) -> Result<Graph, GraphError> {
        let edges: Vec<_> = match n {
            0 => return Err(GraphError::Empty),
            1 => vec![],
            2 => vec![(0, 1)],
            _ => (0..n).map(|i| (i, (i + 1) % n)).collect(),
        };
        Graph::from_edges(n, &edges)
    }

    /// Path 0-1-...-(n-1).
    pub fn line(n: usize) -> Result<Graph, GraphError> {
        let edges: Vec<_> = (1..n).map(|i| (i - 1, i)).collect();
        Graph::from_edges(n, &edges)
    }

    /// rows x cols grid, agent r*cols + c, 4-neighbour.
    pub fn grid(rows: usize, cols: usize) -> Result<Graph, GraphError> {
        let mut edges = Vec::new();
        for r in 0..rows {
            for c in 0..cols {
                let i = r * cols + c;
                if c + 1 < cols {
                    edges.push((i, i + 1));
                }
                if r + 1 < rows {
                    edges.push((i, i + cols));
                }
            }
        }
        Graph::from_edges(rows * cols, &edges)
    }

    /// Prism over two k-rings: ring 0..k, ring k..2k, rungs i-(i+k). k = 5 is the paper's
    /// pentagonal prism (scenarios.md section 1).
    pub fn prism(k: usize) -> Result<Graph, GraphError> {
        if k < 3 {
            return Err(GraphError::Generator(format!(
                "a prism needs rings of at least 3, got {k}"
            )));
        }
        let mut edges = Vec::new();
        for i in 0..k {
            edges.push((i, (i + 1) % k));
            edges.push((k + i, k + (i + 1) % k));
            edges.push((i, i + k));
        }
        Graph::from_edges(2 * k, &edges)
    }

    /// Random geometric graph: n points uniform in the unit square from a seeded stream, an
    /// edge where the distance is at most `radius`. Fails (naming the seed) if disconnected.
    pub fn random_geometric(n: usize, radius: f64, seed: u64) -> Result<Graph, GraphError> {
        use rand::Rng;
        let mut rng = crate::rng::stream(seed, crate::rng::Who::Graph, 0);
        let pts: Vec<(f64, f64)> = (0..n)
            .map(|_| (rng.random::<f64>(), rng.random::<f64>()))
            .collect();
        let mut edges = Vec::new();
        for a in 0..n {
            for b in a + 1..n {
                let (dx, dy) = (pts[a].0 - pts[b].0, pts[a].1 - pts[b].1);
                if (dx * dx + dy * dy).sqrt() <= radius {
                    edges.push((a, b));
                }
            }
        }
        Graph::from_edges(n, &edges).map_err(|e| match e {
            GraphError::Disconnected { unreachable } => GraphError::Generator(format!(
                "random geometric graph (n = {n}, radius = {radius}, seed = {seed}) is not connected \
                 (agent {unreachable} unreachable): raise the radius or change the seed"
            )),
            other => other,
        })
    }

    pub fn n(&self) -> usize {
        self.n
    }

    /// N_i \ {i}, sorted.
    pub fn neighbours(&self, i: AgentId) -> &[AgentId] {
        &self.neighbours[i]
    }

    pub fn degree(&self, i: AgentId) -> usize {
        self.neighbours[i].len()
    }

    pub fn hops(&self, i: AgentId, j: AgentId) -> u32 {
        self.hops[i][j]
    }

    pub fn are_neighbours(&self, i: AgentId, j: AgentId) -> bool {
        self.hops[i][j] == 1
    }

    /// N^k_i: agents within k hops of i, including i, sorted (paper Section II-B).
    pub fn k_hop(&self, i: AgentId, k: u32) -> Vec<AgentId> {
        (0..self.n).filter(|&j| self.hops[i][j] <= k).collect()
    }

    /// Agents at exactly r hops from i, sorted.
    pub fn ring_at(&self, i: AgentId, r: u32) -> &[AgentId] {
        self.rings[i].get(r as usize).map_or(&[], |v| v.as_slice())
    }

    /// N_i with i itself, sorted: the index set of the sums over l in eq. (10) and (20).
    pub fn closed_neighbours(&self, i: AgentId) -> Vec<AgentId> {
        self.k_hop(i, 1)
    }

    /// Undirected edges (a < b), sorted.
    pub fn edges(&self) -> Vec<(AgentId, AgentId)> {
        let mut out = Vec::new();
        for a in 0..self.n {
            for &b in &self.neighbours[a] {
                if a < b {
                    out.push((a, b));
                }
            }
        }
        out
    }

    pub fn diameter(&self) -> u32 {
        self.hops.iter().flatten().copied().max().unwrap_or(0)
    }

    /// Push-sum weight w_il = 1/(deg_l + 1) for i in N^out_l = N_l + {l}, else 0
    /// (scenarios.md section 3; W is column-stochastic).
    pub fn push_sum_weight(&self, i: AgentId, l: AgentId) -> f64 {
        if self.hops[i][l] <= 1 {
            1.0 / (self.degree(l) as f64 + 1.0)
        } else {
            0.0
        }
    }
}

fn bfs(neighbours: &[Vec<AgentId>], src: AgentId) -> Vec<u32> {
    let mut dist = vec![u32::MAX; neighbours.len()];
    dist[src] = 0;
    let mut queue = VecDeque::from([src]);
    while let Some(u) = queue.pop_front() {
        for &v in &neighbours[u] {
            if dist[v] == u32::MAX {
                dist[v] = dist[u] + 1;
                queue.push_back(v);
            }
        }
    }
    dist
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pentagonal_prism_matches_scenarios_md() {
        let g = Graph::prism(5).unwrap();
        assert_eq!(g.n(), 10);
        assert_eq!(g.diameter(), 3);
        for i in 0..10 {
            assert_eq!(g.degree(i), 3);
            assert_eq!(g.k_hop(i, 1).len(), 4);
            assert_eq!(g.k_hop(i, 2).len(), 8);
            assert_eq!(g.k_hop(i, 3).len(), 10);
            assert!(g.are_neighbours(i, (i + 5) % 10), "rung {i}");
        }
    }

    #[test]
    fn push_sum_weights_are_column_stochastic() {
        let g = Graph::from_edges(5, &[(0, 1), (1, 2), (2, 3), (1, 3), (3, 4)]).unwrap();
        for l in 0..5 {
            let col: f64 = (0..5).map(|i| g.push_sum_weight(i, l)).sum();
            assert!((col - 1.0).abs() < 1e-15, "column {l} sums to {col}");
        }
        assert_eq!(g.push_sum_weight(0, 1), 0.25);
        assert_eq!(g.push_sum_weight(0, 4), 0.0);
    }

    #[test]
    fn validation_errors_name_the_problem() {
        assert_eq!(Graph::from_edges(0, &[]), Err(GraphError::Empty));
        assert_eq!(
            Graph::from_edges(3, &[(0, 1), (1, 3)]),
            Err(GraphError::OutOfRange {
                edge: 1,
                id: 3,
                n: 3
            })
        );
        assert_eq!(
            Graph::from_edges(3, &[(0, 1), (1, 1)]),
            Err(GraphError::SelfLoop { edge: 1, id: 1 })
        );
        assert_eq!(
            Graph::from_edges(3, &[(0, 1), (1, 2), (1, 0)]),
            Err(GraphError::Duplicate {
                edge: 2,
                a: 1,
                b: 0
            })
        );
        assert_eq!(
            Graph::from_edges(4, &[(0, 1), (2, 3)]),
            Err(GraphError::Disconnected { unreachable: 2 })
        );
        let msg = GraphError::Disconnected { unreachable: 2 }.to_string();
        assert!(msg.contains("agent 2"), "{msg}");
    }

    #[test]
    fn generators() {
        assert_eq!(Graph::ring(6).unwrap().edges().len(), 6);
        assert_eq!(Graph::grid(4, 4).unwrap().edges().len(), 24);
        assert_eq!(Graph::line(3).unwrap().diameter(), 2);
        let g = Graph::random_geometric(30, 0.4, 1).unwrap();
        assert_eq!(g, Graph::random_geometric(30, 0.4, 1).unwrap(), "seeded");
        assert!(matches!(
            Graph::random_geometric(30, 0.01, 1),
            Err(GraphError::Generator(_))
        ));
    }
}
