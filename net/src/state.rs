//! Durable process state: JSON files written atomically (a temporary file in the same
//! folder, then a rename), so that a process killed at any moment leaves either the previous
//! checkpoint or the new one, never a torn file.

use serde::{de::DeserializeOwned, Serialize};
use std::io::Write;
use std::path::{Path, PathBuf};

/// The checkpoint flags of a process.
#[derive(clap::Args, Clone, Debug)]
pub struct StateArgs {
    /// The checkpoint file (default: see the process's help).
    #[arg(long)]
    pub state: Option<PathBuf>,
    /// Start from scratch even if a checkpoint exists (it is overwritten).
    #[arg(long)]
    pub fresh: bool,
    /// fsync each checkpoint before renaming it (survives power loss, not only crashes).
    #[arg(long)]
    pub sync_state: bool,
}

impl StateArgs {
    /// The checkpoint path, and the checkpoint found there (None with `--fresh`).
    pub fn load<T: DeserializeOwned>(
        &self,
        default: PathBuf,
    ) -> Result<(PathBuf, Option<T>), String> {
        let path = self.state.clone().unwrap_or(default);
        let found = if self.fresh { None } else { load(&path)? };
        Ok((path, found))
    }
}

/// How long a process waits for peers, and when it asks them again.
#[derive(clap::Args, Clone, Debug)]
pub struct RecoveryArgs {
    /// Seconds any wait of the run may go without progress (a peer that restarts has this
    /// long to come back) before the process gives up.
    #[arg(long = "patience", alias = "step-timeout", default_value_t = 30.0)]
    pub patience: f64,
    /// Upper bound, in seconds, of the silence before asking again for a missing message:
    /// the wait adapts to the gaps between inputs measured in the run (`retransmit`), and
    /// at this bound the process asks for everything held instead.
    #[arg(long, default_value_t = 1.0)]
    pub resend_after: f64,
    /// Lower bound, in seconds, of that wait. Default: 0.001 (tokio's timers tick in
    /// milliseconds) in a process that injects faults (`--fault-*`), else
    /// `RELIABLE_RESEND_MIN`.
    #[arg(long)]
    pub resend_min: Option<f64>,
}

/// The resend timer's floor, in seconds, where no fault is injected: there Zenoh's links (TCP,
/// blocking congestion control) lose no message to a live session, and a message is lost only
/// with a session that goes away (a process or the router restarting, a link that breaks):
/// a restarted process asks for everything held since its checkpoint, and what else was in
/// flight is asked for by this timer, at most the floor later than with a floor of 1 ms.
/// That floor only asked for messages that were late: about 0.25 asks per iteration in clean
/// runs of 11 processes on 2 cores (docs/ARCHITECTURE.md, "Resend requests").
pub const RELIABLE_RESEND_MIN: f64 = 0.1;

impl RecoveryArgs {
    pub fn check(&self) -> Result<(), String> {
        if let Some(min) = self.resend_min {
            if !(min > 0.0 && min <= self.resend_after) {
                return Err(format!(
                    "--resend-min {min} must be positive and at most --resend-after {}",
                    self.resend_after
                ));
            }
        }
        Ok(())
    }

    /// The floor of the resend wait: `--resend-min`, or its default for a process that does
    /// (`faults`) or does not inject faults.
    pub fn resend_min(&self, faults: bool) -> f64 {
        let default = if faults { 0.001 } else { RELIABLE_RESEND_MIN };
        self.resend_min.unwrap_or(default.min(self.resend_after))
    }

    /// The adaptive resend timers of this process (`faults`: it injects faults).
    pub fn timer(&self, faults: bool) -> crate::retransmit::ResendTimers {
        crate::retransmit::ResendTimers::new(
            std::time::Duration::from_secs_f64(self.resend_min(faults)),
            std::time::Duration::from_secs_f64(self.resend_after),
        )
    }
}

/// Writes `value` to `path` atomically. With `sync`, the data is on disk before the rename
/// (survives power loss; a process crash is survived without it).
pub fn save<T: Serialize>(path: &Path, value: &T, sync: bool) -> Result<(), String> {
    let text =
        serde_json::to_vec(value).map_err(|e| format!("cannot encode {}: {e}", path.display()))?;
    save_parts(path, &[&text], sync)
}

/// Writes an encoded checkpoint to `path` atomically, its parts one after the other as they
/// lie (an agent host's: a head and every agent's encoded state, not copied into one buffer
/// first); with `sync`, on disk before the rename.
pub fn save_parts(path: &Path, parts: &[&[u8]], sync: bool) -> Result<(), String> {
    write_file(path, parts, sync)
        .map_err(|e| format!("cannot write the checkpoint {}: {e}", path.display()))
}

/// Writes `bytes` to `path` atomically (a reader sees the old file or the new one).
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), String> {
    write_file(path, &[bytes], false).map_err(|e| format!("cannot write {}: {e}", path.display()))
}

/// Writes every part, in order, with as few system calls as the kernel allows.
fn write_all_parts(f: &mut std::fs::File, parts: &[&[u8]]) -> std::io::Result<()> {
    let mut slices: Vec<std::io::IoSlice> =
        parts.iter().map(|p| std::io::IoSlice::new(p)).collect();
    let mut rest = &mut slices[..];
    while !rest.is_empty() {
        match f.write_vectored(rest) {
            Ok(0) => return Err(std::io::ErrorKind::WriteZero.into()),
            Ok(n) => std::io::IoSlice::advance_slices(&mut rest, n),
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(e) => return Err(e),
        }
    }
    Ok(())
}

fn write_file(path: &Path, parts: &[&[u8]], sync: bool) -> std::io::Result<()> {
    let dir = path
        .parent()
        .filter(|d| !d.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    std::fs::create_dir_all(dir)?;
    let mut tmp = path.as_os_str().to_owned();
    tmp.push(".tmp");
    let tmp = std::path::PathBuf::from(tmp);
    let mut f = std::fs::File::create(&tmp)?;
    write_all_parts(&mut f, parts)?;
    if sync {
        f.sync_all()?;
    }
    std::fs::rename(&tmp, path)
}

/// Reads a checkpoint; None if there is none. A file that does not parse is an error naming
/// the file and the field.
pub fn load<T: DeserializeOwned>(path: &Path) -> Result<Option<T>, String> {
    let Some(text) = read(path)? else {
        return Ok(None);
    };
    let de = &mut serde_json::Deserializer::from_slice(&text);
    serde_path_to_error::deserialize(de)
        .map(Some)
        .map_err(|e| field_error(path, e.path(), e.inner()))
}

/// `value` in MessagePack, the binary form of a checkpoint (an agent host's: its agents' in
/// one file, written at every iteration; JSON's decimal text of every float was most of a
/// host's work). Structs are maps with their field names, as in JSON.
pub fn to_msgpack<T: Serialize>(value: &T) -> Result<Vec<u8>, String> {
    let mut bytes = Vec::new();
    to_msgpack_into(&mut bytes, value)?;
    Ok(bytes)
}

/// `to_msgpack` into `bytes` (cleared first): a buffer that held the last encoding of the
/// same state needs no growing and copying on the way.
pub fn to_msgpack_into<T: Serialize>(bytes: &mut Vec<u8>, value: &T) -> Result<(), String> {
    bytes.clear();
    rmp_serde::encode::write_named(bytes, value).map_err(|e| e.to_string())
}

/// Appends the parts, one after the other as they lie (each agent's update), to the checkpoint
/// at `path` (with `sync`, on disk before it returns). A process killed during the write
/// leaves a prefix of them at the end of the file, which `load_msgpack_stream` recognises as a
/// cut-short tail.
pub fn append_parts(path: &Path, parts: &[&[u8]], sync: bool) -> Result<(), String> {
    let append = || -> std::io::Result<()> {
        let mut f = std::fs::OpenOptions::new().append(true).open(path)?;
        write_all_parts(&mut f, parts)?;
        if sync {
            f.sync_data()?;
        }
        Ok(())
    };
    append().map_err(|e| format!("cannot append to the checkpoint {}: {e}", path.display()))
}

/// A checkpoint written as a stream of MessagePack values: a `H` (written atomically), then
/// the `U`s appended since (`append_parts`), in order.
pub struct Stream<H, U> {
    pub head: H,
    pub updates: Vec<U>,
    /// Where a last value cut short by a crash during its append begins (it is ignored: what
    /// it held was not yet durable, so nothing of it had left the process).
    pub torn_at: Option<u64>,
}

/// Reads a `Stream` checkpoint: None if there is none. A value that does not parse is an
/// error naming the file, the value and the field, except a last value that ends before its
/// bytes do (the write a crash interrupted), reported in `torn_at`.
pub fn load_msgpack_stream<H: DeserializeOwned, U: DeserializeOwned>(
    path: &Path,
) -> Result<Option<Stream<H, U>>, String> {
    let Some(bytes) = read(path)? else {
        return Ok(None);
    };
    let len = bytes.len() as u64;
    let mut cursor = std::io::Cursor::new(&bytes[..]);
    let mut de = rmp_serde::Deserializer::new(&mut cursor);
    let head: H = serde_path_to_error::deserialize(&mut de)
        .map_err(|e| field_error(path, e.path(), e.inner()))?;
    let mut stream = Stream {
        head,
        updates: Vec::new(),
        torn_at: None,
    };
    while cursor.position() < len {
        let at = cursor.position();
        let mut de = rmp_serde::Deserializer::new(&mut cursor);
        match serde_path_to_error::deserialize::<_, U>(&mut de) {
            Ok(u) => stream.updates.push(u),
            Err(e) if ends_early(e.inner()) => {
                stream.torn_at = Some(at);
                break;
            }
            Err(e) => {
                let n = stream.updates.len() + 1;
                return Err(format!(
                    "checkpoint {}: update {n} (byte {at}): field `{}`: {}",
                    path.display(),
                    e.path(),
                    e.inner()
                ));
            }
        }
    }
    Ok(Some(stream))
}

/// The value ran into the end of the bytes (MessagePack values carry their lengths, so a
/// value cut short always does).
fn ends_early(e: &rmp_serde::decode::Error) -> bool {
    use rmp_serde::decode::Error::{InvalidDataRead, InvalidMarkerRead};
    matches!(e, InvalidMarkerRead(io) | InvalidDataRead(io) if io.kind() == std::io::ErrorKind::UnexpectedEof)
}

fn read(path: &Path) -> Result<Option<Vec<u8>>, String> {
    match std::fs::read(path) {
        Ok(t) => Ok(Some(t)),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
        Err(e) => Err(format!(
            "cannot read the checkpoint {}: {e}",
            path.display()
        )),
    }
}

fn field_error(
    path: &Path,
    field: &serde_path_to_error::Path,
    e: &dyn std::fmt::Display,
) -> String {
    format!("checkpoint {}: field `{field}`: {e}", path.display())
}

/// Removes a checkpoint after a clean end (a missing file is fine).
pub fn remove(path: &Path) -> Result<(), String> {
    match std::fs::remove_file(path) {
        Err(e) if e.kind() != std::io::ErrorKind::NotFound => Err(format!(
            "cannot remove the checkpoint {}: {e}",
            path.display()
        )),
        _ => Ok(()),
    }
}
