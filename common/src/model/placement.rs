//! Placement of agents on hosts: lists of ids as written on a command line and in a host's
//! liveliness token (`0-249,300,310-320`), and a partition of the graph into H parts that
//! keeps most edges inside a part (contiguous runs of a breadth-first order).

use crate::model::graph::Graph;

/// Parses a list of ids and ranges: `3`, `0-249`, `0-9,12,20-29` (each id once).
pub fn parse_ids(text: &str) -> Result<Vec<usize>, String> {
    let mut ids = Vec::new();
    for part in text.split(',') {
        let part = part.trim();
        let number = |s: &str| {
            s.trim().parse::<usize>().map_err(|_| {
                format!("the id list `{text}`: `{s}` is not an id (write ids and ranges such as 0-9,12,20-29)")
            })
        };
        match part.split_once('-') {
            Some((a, b)) => {
                let (a, b) = (number(a)?, number(b)?);
                if a > b {
                    return Err(format!(
                        "the id list `{text}`: the range {a}-{b} is empty (write the smaller id first)"
                    ));
                }
                ids.extend(a..=b);
            }
            None => ids.push(number(part)?),
        }
    }
    let mut sorted = ids.clone();
    sorted.sort_unstable();
    if let Some(w) = sorted.windows(2).find(|w| w[0] == w[1]) {
        return Err(format!("the id list `{text}` names agent {} twice", w[0]));
    }
    Ok(sorted)
}

/// Writes sorted ids in the compact form `parse_ids` reads (runs of consecutive ids as ranges).
pub fn format_ids(ids: &[usize]) -> String {
    let mut parts = Vec::new();
    let mut i = 0;
    while i < ids.len() {
        let mut j = i;
        while j + 1 < ids.len() && ids[j + 1] == ids[j] + 1 {
            j += 1;
        }
        parts.push(match j > i {
            true => format!("{}-{}", ids[i], ids[j]),
            false => ids[i].to_string(),
        });
        i = j + 1;
    }
    parts.join(",")
}

/// Splits the vertices of `graph` into `hosts` parts of sizes differing by at most one, by
/// growing regions: each part is a breadth-first search from the lowest id not placed yet,
/// over the vertices not placed yet, stopped at the part's size (and continued from the next
/// free id when a component runs out). So a part is a connected region where the graph
/// allows, and most edges stay inside a part (a ring splits into arcs). Each part is sorted.
pub fn bfs_parts(graph: &Graph, hosts: usize) -> Result<Vec<Vec<usize>>, String> {
    let n = graph.n();
    if hosts == 0 || hosts > n {
        return Err(format!(
            "--hosts {hosts}: a run of {n} agents takes 1 to {n} hosts"
        ));
    }
    let mut placed = vec![false; n];
    let mut next_free = 0;
    let mut parts = Vec::with_capacity(hosts);
    for h in 0..hosts {
        let size = n / hosts + usize::from(h < n % hosts);
        let mut part = Vec::with_capacity(size);
        let mut queue = std::collections::VecDeque::new();
        while part.len() < size {
            let v = match queue.pop_front() {
                Some(v) => v,
                None => {
                    while placed[next_free] {
                        next_free += 1;
                    }
                    placed[next_free] = true;
                    next_free
                }
            };
            part.push(v);
            for &w in graph.neighbours(v) {
                if !placed[w] && part.len() + queue.len() < size {
                    placed[w] = true;
                    queue.push_back(w);
                }
            }
        }
        part.sort_unstable();
        parts.push(part);
    }
    Ok(parts)
}

/// The edges of `graph` whose ends lie in different parts.
pub fn cut_edges(graph: &Graph, parts: &[Vec<usize>]) -> usize {
    let mut part_of = vec![usize::MAX; graph.n()];
    for (p, ids) in parts.iter().enumerate() {
        for &i in ids {
            part_of[i] = p;
        }
    }
    graph
        .edges()
        .iter()
        .filter(|(a, b)| part_of[*a] != part_of[*b])
        .count()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn id_lists_round_trip_and_errors_name_the_problem() {
        assert_eq!(parse_ids("0-3,7,9-10").unwrap(), vec![0, 1, 2, 3, 7, 9, 10]);
        assert_eq!(format_ids(&[0, 1, 2, 3, 7, 9, 10]), "0-3,7,9-10");
        assert_eq!(parse_ids(&format_ids(&[5])).unwrap(), vec![5]);
        assert!(parse_ids("1,x").unwrap_err().contains("`x` is not an id"));
        assert!(parse_ids("4-2").unwrap_err().contains("empty"));
        assert!(parse_ids("1-3,2").unwrap_err().contains("agent 2 twice"));
    }

    #[test]
    fn a_ring_splits_into_arcs() {
        let g = Graph::ring(100).unwrap();
        let parts = bfs_parts(&g, 4).unwrap();
        assert_eq!(parts.iter().map(Vec::len).collect::<Vec<_>>(), vec![25; 4]);
        let mut all: Vec<usize> = parts.concat();
        all.sort_unstable();
        assert_eq!(all, (0..100).collect::<Vec<_>>());
        // Regions grow both ways round the ring from the lowest free id: 4 arcs, 4 cut edges.
        assert_eq!(cut_edges(&g, &parts), 4);
        assert!(bfs_parts(&g, 0).is_err() && bfs_parts(&g, 101).is_err());
    }
}
