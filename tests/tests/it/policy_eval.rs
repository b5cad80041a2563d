//! The policy evaluation of a deployed run: `env-server --theta-snapshots` writes theta at
//! every monitor point (and at 0) as `dscp run --policy-eval` does in process, and `dscp
//! policy-eval RUN` judges them afterwards with the same command into the same rows of
//! policy_eval.csv (docs/TRAFFIC.md: a SUMO run's delay on the whole demand).

use dscp_tests::deploy::{bin_dir, expect_success, paper_deployment, serial};
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::Duration;

/// A judge that is a function of theta alone: the sum of theta and its first coordinate.
const JUDGE: &str = "python3 -c 'import json, os; th = json.load(open(os.environ[\"DSCP_THETA\"]))[\"theta\"]; json.dump({\"sum\": sum(map(sum, th)), \"first\": th[0][0]}, open(os.environ[\"DSCP_EVAL_OUT\"], \"w\"))'";

/// policy_eval.csv without its wall-time column.
fn rows(dir: &Path) -> Vec<String> {
    let text = std::fs::read_to_string(dir.join("policy_eval.csv")).expect("policy_eval.csv");
    let drop_wall = |l: &str| {
        let v: Vec<&str> = l.split(',').collect();
        [&v[..1], &v[2..]].concat().join(",")
    };
    text.lines().map(drop_wall).collect()
}

fn policy_eval(run: &Path) -> String {
    let out = Command::new(bin_dir().join("dscp"))
        .arg("policy-eval")
        .arg(run)
        .args(["--command", JUDGE])
        .output()
        .expect("dscp runs");
    let text =
        String::from_utf8_lossy(&out.stdout).into_owned() + &String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "dscp policy-eval failed: {text}");
    text
}

#[test]
fn a_deployed_runs_snapshots_are_judged_as_in_process() {
    let _one = serial();
    let env_extra = ["--monitor-every", "20", "--theta-snapshots"];
    let (dir, file, _, _, mut procs) = paper_deployment("snapshots", 60, &env_extra, |_| vec![]);
    expect_success(&mut procs, Duration::from_secs(120));
    let deployed = dir.join("results");
    let local = dir.join("in-process");
    let status = Command::new(bin_dir().join("dscp"))
        .arg("run")
        .arg(&file)
        .args(["--eval-every", "20", "--policy-eval", JUDGE, "--out"])
        .arg(&local)
        .stdout(Stdio::null())
        .status()
        .expect("dscp runs");
    assert!(status.success(), "dscp run --policy-eval failed");
    for t in [0, 20, 40, 60] {
        let read =
            |d: &Path| std::fs::read_to_string(d.join(format!("policy_eval/theta-{t}.json")));
        assert_eq!(
            read(&deployed).expect("the deployed snapshot"),
            read(&local).expect("the in-process snapshot"),
            "theta-{t}.json"
        );
    }
    let first = policy_eval(&deployed);
    assert!(
        first.contains("4 snapshots judged, 0 judged before"),
        "{first}"
    );
    assert_eq!(rows(&deployed), rows(&local), "policy_eval.csv");
    assert!(deployed.join("policy_eval_sum.svg").exists());
    // Judged once: a second call finds nothing to do.
    let again = policy_eval(&deployed);
    assert!(
        again.contains("0 snapshots judged, 4 judged before"),
        "{again}"
    );
    assert_eq!(rows(&deployed).len(), 5);
    println!(
        "4 deployed snapshots bit-identical to the in-process ones, judged into the same rows"
    );
}
