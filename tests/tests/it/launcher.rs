//! The launcher's failure path, as a user meets it: `launch/local.sh` runs the paper scenario,
//! one of its children (an agent, or the env-server) is killed with SIGKILL; the launcher must
//! stop the others and exit within seconds, non-zero, naming the failed process and the
//! command that resumes; that command must finish the run bit-identical to the in-process run.

use dscp_tests::deploy::{
    bin_dir, final_theta_bits, free_port, in_process_bits, serial, temp_dir, wait_child,
};
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

const ITERATIONS: u64 = 80;

/// Pids of the processes whose command line contains every one of `parts`.
fn pids_with(parts: &[&str]) -> Vec<u32> {
    let mut pids = Vec::new();
    for e in std::fs::read_dir("/proc").unwrap().flatten() {
        let Ok(pid) = e.file_name().to_string_lossy().parse::<u32>() else {
            continue;
        };
        let Ok(raw) = std::fs::read(e.path().join("cmdline")) else {
            continue;
        };
        let cmd = String::from_utf8_lossy(&raw).replace('\0', " ");
        if parts.iter().all(|p| cmd.contains(p)) {
            pids.push(pid);
        }
    }
    pids
}

fn launch(dir: &Path, run: &str, port: u16, extra: &[&str], log: &Path) -> std::process::Child {
    let target = bin_dir().parent().expect("target dir").to_path_buf();
    let it = ITERATIONS.to_string();
    let port = port.to_string();
    let out = dir.to_string_lossy().to_string();
    let mut args = vec![
        "launch/local.sh",
        "--iterations",
        &it,
        "--monitor-every",
        "0",
        "--run",
        run,
        "--out",
        &out,
        "--port",
        &port,
    ];
    args.extend_from_slice(extra);
    let file = std::fs::File::create(log).unwrap();
    Command::new("bash")
        .args(&args)
        .current_dir(Path::new(env!("CARGO_MANIFEST_DIR")).join(".."))
        .env("CARGO_TARGET_DIR", target)
        .stdout(file.try_clone().unwrap())
        .stderr(file)
        .stdin(Stdio::null())
        .spawn()
        .expect("bash runs the launcher")
}

/// `wait_child`, killing the launcher if it did not exit in time.
fn wait_exit(
    child: &mut std::process::Child,
    timeout: Duration,
) -> Option<std::process::ExitStatus> {
    let status = wait_child(child, timeout);
    if status.is_none() {
        let _ = child.kill();
    }
    status
}

#[test]
fn the_launcher_stops_on_a_failed_child_names_it_and_the_run_resumes_bit_identically() {
    let _one = serial();
    let reference = in_process_bits("paper-path-planning", ITERATIONS);
    for (case, program, named) in [
        ("agent", "/agent --id 4 ", "agent 4 (pid"),
        ("env", "/env-server ", "the env-server (pid"),
    ] {
        let run = format!("launcher-{case}");
        let dir = temp_dir(&run);
        let port = free_port();
        let log = dir.with_extension("launch.log");
        let mut launcher = launch(&dir, &run, port, &[], &log);
        let env_log = dir.join("logs/env-server.log");
        let deadline = Instant::now() + Duration::from_secs(60);
        while !std::fs::read_to_string(&env_log)
            .unwrap_or_default()
            .contains("starting")
        {
            assert!(Instant::now() < deadline, "{case}: the run did not start");
            std::thread::sleep(Duration::from_millis(20));
        }
        std::thread::sleep(Duration::from_secs(1));
        let run_arg = format!("--run {run} ");
        let victims = pids_with(&[program, &run_arg]);
        assert_eq!(victims.len(), 1, "{case}: the process to kill: {victims:?}");
        let killed = Instant::now();
        assert!(Command::new("kill")
            .args(["-9", &victims[0].to_string()])
            .status()
            .unwrap()
            .success());
        let status = wait_exit(&mut launcher, Duration::from_secs(30));
        let took = killed.elapsed();
        let text = std::fs::read_to_string(&log).unwrap_or_default();
        let status = status.unwrap_or_else(|| {
            panic!("{case}: the launcher still runs 30 s after the kill:\n{text}")
        });
        println!("{case}: the launcher exited {took:?} after the kill with {status}");
        assert!(!status.success(), "{case}: the launcher exited 0:\n{text}");
        assert!(
            took < Duration::from_secs(15),
            "{case}: the launcher took {took:?}"
        );
        assert!(
            text.contains(named),
            "{case}: the failed process is not named:\n{text}"
        );
        assert!(
            text.contains("--resume"),
            "{case}: no resume command:\n{text}"
        );
        std::thread::sleep(Duration::from_millis(300));
        assert!(
            pids_with(&[&run_arg]).is_empty(),
            "{case}: processes of the run outlive the launcher"
        );
        let mut resumed = launch(
            &dir,
            &run,
            port,
            &["--resume"],
            &log.with_extension("resume.log"),
        );
        let status = wait_exit(&mut resumed, Duration::from_secs(180));
        let text = std::fs::read_to_string(log.with_extension("resume.log")).unwrap_or_default();
        assert!(
            status.is_some_and(|s| s.success()),
            "{case}: the resumed run failed:\n{text}"
        );
        assert_eq!(
            final_theta_bits(&dir),
            reference,
            "{case}: the resumed run differs"
        );
        // The launcher's logs sit beside the folder (kept above if the case failed).
        let _ = std::fs::remove_file(log.with_extension("resume.log"));
        let _ = std::fs::remove_file(&log);
    }
}
