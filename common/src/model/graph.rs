//! The communication network G(N, E) (paper Section II-B): undirected, connected, with
//! k-hop neighbourhoods N^k_i and the push-sum weights W (scenarios.md section 3).

use std::collections::VecDeque;
use std::fmt;

/// Agent id, 0-based (the paper's agents are 1..N).
pub type AgentId = usize;

/// An undirected, connected graph with sorted adjacency lists. Only the adjacency is
/// stored (O(N + |E|)): distances and k-hop neighbourhoods come from BFS truncated at the
/// radius asked for, so nothing here grows as N^2 (10,000 agents fit).
#[derive(Clone, Debug, PartialEq)]
pub struct Graph {
    n: usize,
    /// neighbours[i] = N_i without i, sorted ascending.
    neighbours: Vec<Vec<AgentId>>,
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
        let g = Graph::epoch(n, edges)?;
        if let Some(unreachable) = bfs(&g.neighbours, 0).iter().position(|&h| h == u32::MAX) {
            return Err(GraphError::Disconnected { unreachable });
        }
        Ok(g)
    }

    /// The graph of one membership epoch (`membership`): validated like `from_edges`, but
    /// it may be disconnected (isolated vertices are the ids that are not members).
    pub fn epoch(n: usize, edges: &[(usize, usize)]) -> Result<Graph, GraphError> {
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
        Ok(Graph { n, neighbours })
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
        Graph::geometric(n, radius, seed, false)
    }

    /// As `random_geometric`; with `bridge`, every component but the largest is joined to the
    /// nearest point outside it (repeated until connected), so that sparse graphs (mean
    /// degree about 4, below the connectivity threshold) can be used.
    #[allow(clippy::needless_range_loop)] // `a` indexes the points and names the agent
    pub fn geometric(n: usize, radius: f64, seed: u64, bridge: bool) -> Result<Graph, GraphError> {
        use rand::Rng;
        let mut rng = crate::model::rng::stream(seed, crate::model::rng::Who::Graph, 0);
        let pts: Vec<(f64, f64)> = (0..n)
            .map(|_| (rng.random::<f64>(), rng.random::<f64>()))
            .collect();
        let grid = CellGrid::new(&pts, radius);
        let dist = |a: usize, b: usize| {
            let (dx, dy) = (pts[a].0 - pts[b].0, pts[a].1 - pts[b].1);
            (dx * dx + dy * dy).sqrt()
        };
        let mut edges = Vec::new();
        let mut near = Vec::new();
        for a in 0..n {
            near.clear();
            grid.around(pts[a], 1, &mut near);
            near.retain(|&b| b > a);
            near.sort_unstable();
            for &b in &near {
                if dist(a, b) <= radius {
                    edges.push((a, b));
                }
            }
        }
        if bridge && n > 1 {
            loop {
                let comp = components(n, &edges);
                let count = comp.iter().max().map_or(0, |&c| c + 1);
                if count <= 1 {
                    break;
                }
                let mut size = vec![0usize; count];
                comp.iter().for_each(|&c| size[c] += 1);
                let giant = (0..count)
                    .max_by_key(|&c| (size[c], usize::MAX - c))
                    .expect("some");
                // For each other component, its shortest edge to a point outside it.
                let mut best: Vec<Option<(f64, usize, usize)>> = vec![None; count];
                for a in 0..n {
                    let c = comp[a];
                    if c == giant {
                        continue;
                    }
                    let mut ring = 1;
                    loop {
                        near.clear();
                        grid.around(pts[a], ring, &mut near);
                        let found = near
                            .iter()
                            .filter(|&&b| comp[b] != c)
                            .map(|&b| (dist(a, b), a.min(b), a.max(b)))
                            .min_by(|x, y| x.partial_cmp(y).expect("finite"));
                        // The first ring with an outside point, widened by one ring: the
                        // nearest such point (up to the cells' corners; deterministic).
                        if let Some(f) = found {
                            near.clear();
                            grid.around(pts[a], ring + 1, &mut near);
                            let f = near
                                .iter()
                                .filter(|&&b| comp[b] != c)
                                .map(|&b| (dist(a, b), a.min(b), a.max(b)))
                                .fold(f, |m, x| if x < m { x } else { m });
                            if best[c].is_none_or(|b| f < b) {
                                best[c] = Some(f);
                            }
                            break;
                        }
                        ring += 1;
                    }
                }
                let mut added: Vec<(usize, usize)> =
                    best.into_iter().flatten().map(|(_, a, b)| (a, b)).collect();
                added.sort_unstable();
                added.dedup();
                edges.extend(added);
            }
        }
        Graph::from_edges(n, &edges).map_err(|e| match e {
            GraphError::Disconnected { unreachable } => GraphError::Generator(format!(
                "random geometric graph (n = {n}, radius = {radius}, seed = {seed}) is not connected \
                 (agent {unreachable} unreachable): raise the radius, change the seed or set bridge"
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

    /// The agents reachable from i, i included, sorted: its connected component.
    pub fn component(&self, i: AgentId) -> Vec<AgentId> {
        self.k_hop(i, u32::MAX)
    }

    /// True when every agent reaches every other.
    pub fn is_connected(&self) -> bool {
        bfs(&self.neighbours, 0).iter().all(|&h| h != u32::MAX)
    }

    /// The graph distance between i and j (a BFS from i that stops at j; u32::MAX when j
    /// is in another component).
    pub fn hops(&self, i: AgentId, j: AgentId) -> u32 {
        let mut r = 0;
        let mut it = Bfs::new(self, i, u32::MAX);
        while let Some(ring) = it.next_ring() {
            if ring.binary_search(&j).is_ok() {
                return r;
            }
            r += 1;
        }
        u32::MAX
    }

    pub fn are_neighbours(&self, i: AgentId, j: AgentId) -> bool {
        i < self.n && self.neighbours[i].binary_search(&j).is_ok()
    }

    /// The rings of i out to radius k: rings[r] = agents at exactly r hops, sorted.
    pub fn rings(&self, i: AgentId, k: u32) -> Vec<Vec<AgentId>> {
        let mut it = Bfs::new(self, i, k);
        let mut out = Vec::new();
        while let Some(ring) = it.next_ring() {
            out.push(ring.to_vec());
        }
        out
    }

    /// N^k_i: agents within k hops of i, including i, sorted (paper Section II-B).
    pub fn k_hop(&self, i: AgentId, k: u32) -> Vec<AgentId> {
        let mut out: Vec<AgentId> = self.rings(i, k).concat();
        out.sort_unstable();
        out
    }

    /// Agents at exactly r hops from i, sorted.
    pub fn ring_at(&self, i: AgentId, r: u32) -> Vec<AgentId> {
        let mut rings = self.rings(i, r);
        if rings.len() == r as usize + 1 {
            rings.pop().expect("non-empty")
        } else {
            Vec::new()
        }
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

    /// The largest distance (a BFS from every agent: O(N (N + |E|)), for tests and reports).
    pub fn diameter(&self) -> u32 {
        (0..self.n)
            .map(|i| self.rings(i, u32::MAX).len() as u32 - 1)
            .max()
            .unwrap_or(0)
    }

    /// Push-sum weight w_il = 1/(deg_l + 1) for i in N^out_l = N_l + {l}, else 0
    /// (scenarios.md section 3; W is column-stochastic).
    pub fn push_sum_weight(&self, i: AgentId, l: AgentId) -> f64 {
        if i == l || self.are_neighbours(i, l) {
            1.0 / (self.degree(l) as f64 + 1.0)
        } else {
            0.0
        }
    }
}

/// Points bucketed in square cells of side >= radius (at most 4096 per axis): neighbours
/// within the radius lie in the 3 x 3 cells around a point, so building a geometric graph
/// costs O(N) for a fixed mean degree instead of N^2 / 2 distance checks.
struct CellGrid {
    cells: usize,
    bucket: Vec<Vec<usize>>,
}

impl CellGrid {
    fn new(pts: &[(f64, f64)], radius: f64) -> CellGrid {
        let cells = ((1.0 / radius).floor() as usize).clamp(1, 4096);
        let mut g = CellGrid {
            cells,
            bucket: vec![Vec::new(); cells * cells],
        };
        for (k, &p) in pts.iter().enumerate() {
            let (x, y) = g.cell(p);
            g.bucket[x * cells + y].push(k);
        }
        g
    }

    fn cell(&self, (x, y): (f64, f64)) -> (usize, usize) {
        let c = |v: f64| ((v * self.cells as f64) as usize).min(self.cells - 1);
        (c(x), c(y))
    }

    /// The points in the cells within `ring` cells of p's (in no particular order).
    fn around(&self, p: (f64, f64), ring: usize, out: &mut Vec<usize>) {
        let (cx, cy) = self.cell(p);
        let hi = |c: usize| (c + ring).min(self.cells - 1);
        for x in cx.saturating_sub(ring)..=hi(cx) {
            for y in cy.saturating_sub(ring)..=hi(cy) {
                out.extend_from_slice(&self.bucket[x * self.cells + y]);
            }
        }
    }
}

/// Component labels 0.. of the graph on 0..n with these edges (union-find).
fn components(n: usize, edges: &[(usize, usize)]) -> Vec<usize> {
    let mut parent: Vec<usize> = (0..n).collect();
    fn root(p: &mut [usize], mut x: usize) -> usize {
        while p[x] != x {
            p[x] = p[p[x]];
            x = p[x];
        }
        x
    }
    for &(a, b) in edges {
        let (ra, rb) = (root(&mut parent, a), root(&mut parent, b));
        if ra != rb {
            parent[ra.max(rb)] = ra.min(rb);
        }
    }
    let mut label = vec![usize::MAX; n];
    let mut next = 0;
    (0..n)
        .map(|x| {
            let r = root(&mut parent, x);
            if label[r] == usize::MAX {
                label[r] = next;
                next += 1;
            }
            label[r]
        })
        .collect()
}

/// A BFS from one agent, ring by ring, out to a radius. Visited agents are kept in a
/// sorted list per ring and a hash set, so a small radius costs the size of the ball, not N.
struct Bfs<'g> {
    g: &'g Graph,
    radius: u32,
    done: u32,
    seen: std::collections::HashSet<AgentId>,
    ring: Vec<AgentId>,
    started: bool,
}

impl<'g> Bfs<'g> {
    fn new(g: &'g Graph, src: AgentId, radius: u32) -> Bfs<'g> {
        Bfs {
            g,
            radius,
            done: 0,
            seen: std::collections::HashSet::from([src]),
            ring: vec![src],
            started: false,
        }
    }

    /// The next ring (0 first), sorted; None past the radius or the graph's end.
    fn next_ring(&mut self) -> Option<&[AgentId]> {
        if !self.started {
            self.started = true;
            return Some(&self.ring);
        }
        if self.done >= self.radius {
            return None;
        }
        let mut next = Vec::new();
        for &u in &self.ring {
            for &v in &self.g.neighbours[u] {
                if self.seen.insert(v) {
                    next.push(v);
                }
            }
        }
        if next.is_empty() {
            return None;
        }
        next.sort_unstable();
        self.ring = next;
        self.done += 1;
        Some(&self.ring)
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
    fn geometric_cells_give_the_all_pairs_edges_and_bridging_connects() {
        use rand::Rng;
        let (n, radius, seed) = (300, 0.09, 5);
        let mut rng = crate::model::rng::stream(seed, crate::model::rng::Who::Graph, 0);
        let pts: Vec<(f64, f64)> = (0..n).map(|_| (rng.random(), rng.random())).collect();
        let mut all_pairs = Vec::new();
        for a in 0..n {
            for b in a + 1..n {
                let (dx, dy) = (pts[a].0 - pts[b].0, pts[a].1 - pts[b].1);
                if (dx * dx + dy * dy).sqrt() <= radius {
                    all_pairs.push((a, b));
                }
            }
        }
        assert!(
            Graph::geometric(n, radius, seed, false).is_err(),
            "sparse: disconnected"
        );
        let g = Graph::geometric(n, radius, seed, true).unwrap();
        let edges = g.edges();
        assert!(
            all_pairs.iter().all(|e| edges.contains(e)),
            "every geometric edge kept"
        );
        let mean = 2.0 * edges.len() as f64 / n as f64;
        assert!(
            edges.len() > all_pairs.len() && mean < 8.0,
            "bridges added: mean degree {mean}"
        );
        let dense = Graph::geometric(60, 0.3, 2, false).unwrap();
        let mut rng = crate::model::rng::stream(2, crate::model::rng::Who::Graph, 0);
        let pts: Vec<(f64, f64)> = (0..60).map(|_| (rng.random(), rng.random())).collect();
        let expected = (0..60)
            .flat_map(|a| (a + 1..60).map(move |b| (a, b)))
            .filter(|&(a, b)| {
                let (dx, dy) = (pts[a].0 - pts[b].0, pts[a].1 - pts[b].1);
                (dx * dx + dy * dy).sqrt() <= 0.3
            })
            .count();
        assert_eq!(dense.edges().len(), expected);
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
