//! Unit checks of the agent's files (its library has no test harness of its own: compiling it
//! a second time as one took 40 s of a cold build): an agent host's checkpoint file cut short
//! anywhere by a crash during an append loads as the file before it; `--show-checkpoint` of
//! the env-server's file says whose it is.

use agent::testing::{encoded_agent_state, host_file_agents, host_file_head, show_checkpoint};

/// Every prefix of the file that a crash during an append can leave loads as the file
/// before that append (the cut-short update ignored), and the updates replace the states
/// they name.
#[test]
fn an_update_cut_short_anywhere_leaves_the_checkpoint_before_it() {
    let dir = std::env::temp_dir().join(format!("dscp-hostfile-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("host-h0.msgpack");
    let (a0, b0) = (encoded_agent_state(3, 0), encoded_agent_state(7, 0));
    let head = host_file_head("h0", 2).unwrap();
    net::state::save_parts(&path, &[&head, &a0, &b0], false).unwrap();
    let b1 = encoded_agent_state(7, 1);
    net::state::append_parts(&path, &[&b1], false).unwrap();
    let before = std::fs::read(&path).unwrap();
    let h = host_file_agents(&path).unwrap().unwrap();
    assert_eq!(h, [(3, 0), (7, 1)]);
    // The next write: agent 3's state of iteration 1, cut short at every byte.
    let a1 = encoded_agent_state(3, 1);
    for cut in 0..=a1.len() {
        let mut bytes = before.clone();
        bytes.extend_from_slice(&a1[..cut]);
        std::fs::write(&path, &bytes).unwrap();
        let h = host_file_agents(&path).unwrap().unwrap();
        let want: &[(usize, u64)] = match cut == a1.len() {
            true => &[(3, 1), (7, 1)],
            false => &[(3, 0), (7, 1)],
        };
        assert_eq!(h, want, "cut after {cut} of {} bytes", a1.len());
    }
    // A damaged update (not cut short) is an error that names it.
    let mut bytes = before.clone();
    bytes.extend_from_slice(&[0x93, 1, 2, 3]);
    std::fs::write(&path, &bytes).unwrap();
    let e = host_file_agents(&path).err().unwrap();
    assert!(
        e.contains("update 2") && e.contains("host-h0.msgpack"),
        "{e}"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

/// `--show-checkpoint` of the env-server's file says whose it is instead of a parse error
/// about a field of an agent's checkpoint.
#[test]
fn show_checkpoint_names_the_env_servers_file() {
    let dir = std::env::temp_dir().join(format!("dscp-show-ckpt-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("env-server.json");
    std::fs::write(
        &path,
        r#"{"run":"r","scenario_hash":"ab","env":{},"steps":0}"#,
    )
    .unwrap();
    let e = show_checkpoint(&path).err().unwrap();
    assert!(
        e.contains("env-server's checkpoint") && e.contains("env-server.json"),
        "{e}"
    );
    // Anything else keeps the parse error that names the field.
    std::fs::write(&path, r#"{"run":"r","core":{}}"#).unwrap();
    let e = show_checkpoint(&path).err().unwrap();
    assert!(
        !e.contains("env-server's checkpoint") && e.contains("field"),
        "{e}"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}
