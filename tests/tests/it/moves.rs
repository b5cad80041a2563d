//! Live edge changes (`agent --move-at T --move-to ...`, a robot that moved): a member asks the
//! env-server to change its neighbours; the env-server decides it at its next boundary like a
//! join (nothing is redone), records it in membership.jsonl, and the run goes on with the new
//! graph. `dscp run --membership` of that log must end bit-identical to the deployed run. A
//! request that cannot be made (a neighbour that is no member, the agent itself, a graph that
//! falls apart) is refused with the reason in the env-server's log, and the run goes on.

use dscp_tests::deploy::{
    metrics_rows as metrics, paper_deployment, replay_membership as replay, serial, theta_rows,
};
use std::time::Duration;

/// On the paper's graph (agent 3's neighbours 2, 4 and 8): agent 3 moves after iteration 30 to
/// 2, 7 and 9 (edges (3, 4) and (3, 8) removed, (3, 7) and (3, 9) added); agent 5 asks after
/// iteration 20 for itself as a neighbour and agent 0 for agent 42, both refused; agent 7 asks
/// for the neighbours it has (2, 6, 8), which makes no decision.
#[test]
fn an_agent_that_moves_changes_its_edges_at_the_next_boundary_and_matches_the_replay() {
    let _one = serial();
    let flags = |i: usize| -> Vec<String> {
        let (at, to) = match i {
            3 => ("30", "2,7,9"),
            5 => ("20", "5,6"),
            0 => ("20", "1,42"),
            7 => ("25", "2,6,8"),
            _ => return vec![],
        };
        ["--move-at", at, "--move-to", to]
            .map(String::from)
            .to_vec()
    };
    let (dir, file, _, _, mut procs) =
        paper_deployment("move-paper", 80, &["--monitor-every", "20"], flags);
    let env_log = |procs: &[dscp_tests::deploy::Proc]| procs[0].log_text();
    dscp_tests::deploy::expect_success(&mut procs, Duration::from_secs(300));
    let results = dir.join("results");
    let log_path = results.join("membership.jsonl");
    let log = std::fs::read_to_string(&log_path).unwrap();
    let m = common::protocol::membership::Membership::from_jsonl(&log, "membership.jsonl").unwrap();
    assert_eq!(m.epochs().len(), 2, "membership.jsonl:\n{log}");
    let e = &m.epochs()[1];
    let has = |a: usize, b: usize| e.edges.contains(&(a.min(b), a.max(b)));
    assert!(
        e.first > 30
            && e.members.len() == 10
            && has(3, 7)
            && has(3, 9)
            && has(3, 2)
            && !has(3, 4)
            && !has(3, 8)
            && e.cause.contains("changed their neighbours"),
        "the second epoch should move agent 3; membership.jsonl:\n{log}"
    );
    let text = env_log(&procs);
    for why in [
        "refused agent 5's request to change its neighbours: agent 5 names itself",
        "refused agent 0's request to change its neighbours: neighbour 42 is not a member",
        "agent 7 has the neighbours [2, 6, 8] already",
    ] {
        assert!(
            text.contains(why),
            "the env-server's log lacks `{why}`:\n{text}"
        );
    }
    let replay = replay(&file, &log_path, &dir, 20);
    assert!(
        theta_rows(&results) == theta_rows(&replay),
        "the final theta differs from the replay's"
    );
    assert_eq!(metrics(&results), metrics(&replay), "metrics.csv");
    println!(
        "agent 3 moved from iteration {}; bit-identical to the replay",
        e.first
    );
}

/// The log a move leaves, exactly: the decision's edges applied at its boundary, and, when a
/// later eviction redoes an earlier boundary, the move made again without the edges that name
/// the evicted agent (as its joins and leaves are).
#[test]
fn a_move_is_applied_at_its_boundary_and_made_again_without_an_evicted_agent() {
    use common::protocol::membership::{Decision, EdgeChange, Membership};
    let setup = dscp_tests::spec("paper-path-planning").build().unwrap();
    let moved = Decision {
        gen: 1,
        at: 10,
        leave: vec![],
        join: vec![],
        edges: Some(EdgeChange {
            add: vec![(3, 7)],
            remove: vec![(3, 4)],
        }),
        cause: "agents [3] changed their neighbours".into(),
        requested: true,
    };
    let m = Membership::decided(&setup.graph, &[], std::slice::from_ref(&moved)).unwrap();
    let e = &m.epochs()[1];
    assert!(e.first == 10 && e.edges.contains(&(3, 7)) && !e.edges.contains(&(3, 4)));
    assert_eq!(m.epochs()[0].edges.len(), e.edges.len());
    let evicted = Decision {
        gen: 2,
        at: 8,
        leave: vec![7],
        edges: None,
        cause: "evicted [7]".into(),
        requested: false,
        ..moved.clone()
    };
    let m = Membership::decided(&setup.graph, &[], &[moved.clone(), evicted]).unwrap();
    let firsts: Vec<u64> = m.epochs().iter().map(|e| e.first).collect();
    assert_eq!(firsts, [1, 8, 10]);
    let last = &m.epochs()[2];
    assert!(
        !last.is_member(7)
            && !last.edges.contains(&(3, 4))
            && !last.edges.iter().any(|e| e.0 == 7 || e.1 == 7),
        "{last:?}"
    );
    // An edge that is not there cannot be removed: the decision is refused by field.
    let bad = Decision {
        edges: Some(EdgeChange {
            add: vec![],
            remove: vec![(3, 9)],
        }),
        ..moved
    };
    let err = Membership::decided(&setup.graph, &[], &[bad])
        .unwrap_err()
        .to_string();
    assert!(err.contains("edges") && err.contains("(3, 9)"), "{err}");
}

/// Under access control a moved agent's new edges must be granted beforehand:
/// `dscp-acl --movable` grants every agent the edge keys to every other, while the default
/// rules (the router's, in env-server.json5) grant only the schedule's edges (agent 3's to 7
/// is not among them).
#[test]
fn dscp_acl_movable_grants_the_edges_a_move_can_make() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let dir = dscp_tests::deploy::temp_dir("acl-movable");
    let rules = |movable: bool| {
        let out = dir.join(if movable { "movable" } else { "fixed" });
        let mut cmd = std::process::Command::new(dscp_tests::deploy::bin_dir().join("dscp-acl"));
        cmd.current_dir(&root)
            .args(["--run", "moves", "--out", out.to_str().unwrap()]);
        if movable {
            cmd.arg("--movable");
        }
        let status = cmd.status().unwrap();
        assert!(status.success(), "dscp-acl failed");
        std::fs::read_to_string(out.join("env-server.json5")).unwrap()
    };
    let (fixed, movable) = (rules(false), rules(true));
    assert!(
        fixed.contains("dscp/moves/edge/3/4/*") && !fixed.contains("dscp/moves/edge/3/7/*"),
        "{fixed}"
    );
    assert!(
        movable.contains("dscp/moves/edge/3/7/*") && movable.contains("dscp/moves/edge/7/3/*"),
        "{movable}"
    );
}
