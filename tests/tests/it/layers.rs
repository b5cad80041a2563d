//! The layers of `common` and the absence of import circles, read from the code's own
//! `crate::` and `super::` paths (docs/ARCHITECTURE.md, "Layers"):
//! - `common/src` has four folders, model < learn < protocol < run, and every module imports
//!   only from its own layer or the ones below;
//! - no two modules of `common` or of `agent` import each other, directly or around a circle.
//!   A module here is a file with its sub-modules (`protocol::agent` and its stage files are
//!   one); the crate root, which only declares and wires the modules, is left out.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

const LAYERS: [&str; 4] = ["model", "learn", "protocol", "run"];

/// Module path (e.g. `protocol::agent::relay`) of every .rs file under `src`.
fn modules(src: &Path) -> BTreeMap<String, PathBuf> {
    let mut out = BTreeMap::new();
    let mut stack = vec![src.to_path_buf()];
    while let Some(dir) = stack.pop() {
        for e in std::fs::read_dir(&dir).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else if p.extension().is_some_and(|x| x == "rs") {
                let rel = p.strip_prefix(src).unwrap().with_extension("");
                let mut parts: Vec<String> = rel
                    .components()
                    .map(|c| c.as_os_str().to_string_lossy().into_owned())
                    .collect();
                if parts
                    .last()
                    .is_some_and(|l| l == "mod" || l == "lib" || l == "main")
                {
                    parts.pop();
                }
                out.insert(parts.join("::"), p);
            }
        }
    }
    out
}

/// The source without comments (string literals kept: serde's `with = "crate::..."` is an
/// import too).
fn strip_comments(s: &str) -> String {
    let mut out = String::with_capacity(s.len());
    let b: Vec<char> = s.chars().collect();
    let (mut k, mut in_str) = (0, false);
    while k < b.len() {
        let c = b[k];
        if in_str {
            out.push(c);
            if c == '\\' && k + 1 < b.len() {
                out.push(b[k + 1]);
                k += 1;
            } else if c == '"' {
                in_str = false;
            }
        } else if c == '"' {
            in_str = true;
            out.push(c);
        } else if c == '/' && b.get(k + 1) == Some(&'/') {
            while k < b.len() && b[k] != '\n' {
                k += 1;
            }
            continue;
        } else if c == '\'' && b.get(k + 2) == Some(&'\'') {
            // a char literal such as '"'
            out.push_str("' '");
            k += 3;
            continue;
        } else {
            out.push(c);
        }
        k += 1;
    }
    out
}

fn ident_at(b: &[u8], mut k: usize) -> (String, usize) {
    let start = k;
    while k < b.len() && (b[k].is_ascii_alphanumeric() || b[k] == b'_') {
        k += 1;
    }
    (String::from_utf8_lossy(&b[start..k]).into_owned(), k)
}

/// The paths that follow `prefix::` at k (a path, or a `{...}` group of them), joined to
/// `base`.
fn paths_at(b: &[u8], mut k: usize, base: Vec<String>, out: &mut Vec<Vec<String>>) -> usize {
    let mut path = base;
    loop {
        while k < b.len() && b[k].is_ascii_whitespace() {
            k += 1;
        }
        if k < b.len() && b[k] == b'{' {
            k += 1;
            loop {
                k = paths_at(b, k, path.clone(), out);
                while k < b.len() && b[k].is_ascii_whitespace() {
                    k += 1;
                }
                match b.get(k) {
                    Some(b',') => k += 1,
                    Some(b'}') => return k + 1,
                    _ => return k,
                }
                while k < b.len() && b[k].is_ascii_whitespace() {
                    k += 1;
                }
                if b.get(k) == Some(&b'}') {
                    return k + 1;
                }
            }
        }
        let (id, next) = ident_at(b, k);
        if id.is_empty() {
            out.push(path);
            return k;
        }
        path.push(id);
        k = next;
        if b.get(k) == Some(&b':') && b.get(k + 1) == Some(&b':') {
            k += 2;
        } else {
            out.push(path);
            return k;
        }
    }
}

/// The modules `module` (a file's module path) imports, as known module paths.
fn imports(module: &str, text: &str, known: &BTreeMap<String, PathBuf>) -> BTreeSet<String> {
    let text = strip_comments(text);
    let b = text.as_bytes();
    let here: Vec<String> = if module.is_empty() {
        vec![]
    } else {
        module.split("::").map(String::from).collect()
    };
    let mut found = Vec::new();
    let mut k = 0;
    while k < b.len() {
        let boundary =
            k == 0 || !(b[k - 1].is_ascii_alphanumeric() || b[k - 1] == b'_' || b[k - 1] == b':');
        if boundary && b[k..].starts_with(b"crate::") {
            k = paths_at(b, k + 7, vec![], &mut found);
        } else if boundary && b[k..].starts_with(b"super::") {
            // super of module a::b (a/b.rs or a/b/mod.rs) is a.
            let mut base = here.clone();
            let mut j = k;
            while b[j..].starts_with(b"super::") {
                base.pop();
                j += 7;
            }
            k = paths_at(b, j, base, &mut found);
        } else {
            k += 1;
        }
    }
    let mut out = BTreeSet::new();
    for p in found {
        // The longest prefix that is a module.
        for len in (1..=p.len()).rev() {
            let m = p[..len].join("::");
            if known.contains_key(&m) {
                if m != module {
                    out.insert(m);
                }
                break;
            }
        }
    }
    out
}

/// The unit a module belongs to: `depth` leading segments (a file and its sub-modules).
fn unit(module: &str, depth: usize) -> String {
    module
        .split("::")
        .take(depth)
        .collect::<Vec<_>>()
        .join("::")
}

/// Unit-level edges (a -> b: a imports b), ancestors and descendants of one unit merged.
fn unit_edges(src: &Path, depth: usize) -> BTreeMap<String, BTreeSet<String>> {
    let known = modules(src);
    let mut edges: BTreeMap<String, BTreeSet<String>> = BTreeMap::new();
    for (m, path) in &known {
        if m.is_empty() {
            continue; // the crate root
        }
        let text = std::fs::read_to_string(path).unwrap();
        let from = unit(m, depth);
        for to in imports(m, &text, &known) {
            let to = unit(&to, depth);
            if to != from {
                edges.entry(from.clone()).or_default().insert(to);
            }
        }
        edges.entry(from).or_default();
    }
    edges
}

/// A circle of the graph, if there is one (as a path that closes on its first element).
fn find_cycle(edges: &BTreeMap<String, BTreeSet<String>>) -> Option<Vec<String>> {
    fn visit(
        n: &str,
        edges: &BTreeMap<String, BTreeSet<String>>,
        state: &mut BTreeMap<String, u8>,
        stack: &mut Vec<String>,
    ) -> Option<Vec<String>> {
        state.insert(n.to_string(), 1);
        stack.push(n.to_string());
        for m in edges.get(n).into_iter().flatten() {
            match state.get(m.as_str()).copied().unwrap_or(0) {
                1 => {
                    let at = stack.iter().position(|x| x == m).unwrap();
                    let mut c = stack[at..].to_vec();
                    c.push(m.clone());
                    return Some(c);
                }
                0 => {
                    if let Some(c) = visit(m, edges, state, stack) {
                        return Some(c);
                    }
                }
                _ => {}
            }
        }
        stack.pop();
        state.insert(n.to_string(), 2);
        None
    }
    let mut state = BTreeMap::new();
    for n in edges.keys() {
        if state.get(n.as_str()).copied().unwrap_or(0) == 0 {
            if let Some(c) = visit(n, edges, &mut state, &mut Vec::new()) {
                return Some(c);
            }
        }
    }
    None
}

/// The crate's sources; `DSCP_LAYERS_ROOT` points the checks at another checkout (to see
/// them fail on one from before the layers).
fn src_of(krate: &str) -> PathBuf {
    let root = std::env::var_os("DSCP_LAYERS_ROOT")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join(".."));
    root.join(krate).join("src")
}

#[test]
fn common_imports_only_from_the_layers_below() {
    let src = src_of("common");
    let known = modules(&src);
    let top: BTreeSet<String> = known
        .keys()
        .map(|m| unit(m, 1))
        .filter(|u| !u.is_empty())
        .collect();
    assert_eq!(
        top,
        LAYERS.iter().map(|s| s.to_string()).collect(),
        "common/src should hold exactly the folders {LAYERS:?} (and lib.rs)"
    );
    let rank = |m: &str| LAYERS.iter().position(|l| *l == unit(m, 1)).unwrap();
    let mut wrong = Vec::new();
    for (m, path) in &known {
        if m.is_empty() {
            continue;
        }
        let text = std::fs::read_to_string(path).unwrap();
        for to in imports(m, &text, &known) {
            if rank(&to) > rank(m) {
                wrong.push(format!("{} ({m}) imports {to}", path.display()));
            }
        }
    }
    assert!(
        wrong.is_empty(),
        "imports from a higher layer:\n{}",
        wrong.join("\n")
    );
}

#[test]
fn common_has_no_import_circle() {
    let edges = unit_edges(&src_of("common"), 2);
    assert!(edges.len() > 20, "too few modules found: {edges:?}");
    if let Some(c) = find_cycle(&edges) {
        panic!("an import circle in common: {}", c.join(" -> "));
    }
}

#[test]
fn agent_has_no_import_circle() {
    let edges = unit_edges(&src_of("agent"), 1);
    assert!(edges.len() >= 4, "too few modules found: {edges:?}");
    if let Some(c) = find_cycle(&edges) {
        panic!("an import circle in agent: {}", c.join(" -> "));
    }
}

/// The checker itself finds the circles and the upward imports it is there to find.
#[test]
fn the_checker_sees_a_circle_and_a_group_import() {
    let dir = std::env::temp_dir().join(format!("dscp-layers-{}", std::process::id()));
    let src = dir.join("src");
    std::fs::create_dir_all(src.join("a")).unwrap();
    std::fs::write(src.join("lib.rs"), "pub mod a; pub mod b;").unwrap();
    std::fs::write(src.join("a/mod.rs"), "pub mod x; pub mod y;").unwrap();
    std::fs::write(
        src.join("a/x.rs"),
        "use crate::{b::Thing, a::y};\n// crate::zzz\n",
    )
    .unwrap();
    std::fs::write(src.join("a/y.rs"), "use super::super::b;").unwrap();
    std::fs::write(src.join("b.rs"), "fn f() { crate::a::x::g() }").unwrap();
    let known = modules(&src);
    let text = std::fs::read_to_string(src.join("a/x.rs")).unwrap();
    let got = imports("a::x", &text, &known);
    assert_eq!(got, ["a::y", "b"].iter().map(|s| s.to_string()).collect());
    let y = imports("a::y", "use super::super::b;", &known);
    assert_eq!(y, ["b"].iter().map(|s| s.to_string()).collect());
    let edges = unit_edges(&src, 1);
    let c = find_cycle(&edges).expect("a <-> b is a circle");
    assert!(
        c.contains(&"a".to_string()) && c.contains(&"b".to_string()),
        "{c:?}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}
