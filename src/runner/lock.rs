//! Per-cell locks in a results folder, so that processes sharing the folder (a second `run`
//! of the same spec, Slurm tasks, shards) compute every cell once.
//!
//! The lock of a cell is `locks/<cell>.lock`, holding the process id, host and start time of
//! the process computing it. It appears atomically and complete (written to a temporary file,
//! then hard-linked to its name, which fails when the name exists) and is removed when the
//! cell is done or its computation fails. A lock whose process is gone (same host, process id
//! not alive: `kill -9`, a crash) is stale and taken over; taking over is serialised by an
//! `flock` on `locks/.takeover` (released by the kernel whatever ends its holder), so two
//! processes never both take one stale lock. A lock of another host cannot be checked and
//! counts as held; if that process is gone, delete the file.

use anyhow::Context;
use serde::{Deserialize, Serialize};
use std::os::fd::AsRawFd;
use std::path::{Path, PathBuf};

/// Folder of the lock files inside a results folder.
pub const LOCK_DIR: &str = "locks";

/// The lock file of cell `stem` in results folder `dir`.
pub fn lock_path(dir: &Path, stem: &str) -> PathBuf {
    dir.join(LOCK_DIR).join(format!("{stem}.lock"))
}

/// Who holds a lock.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Holder {
    /// Process id.
    pub pid: u32,
    /// Host name.
    pub host: String,
    /// When it took the lock (Unix seconds).
    pub started_unix: u64,
}

impl Holder {
    fn me() -> Self {
        Holder { pid: std::process::id(), host: crate::common::hostname(), started_unix: now() }
    }

    /// Whether the holder still runs; a holder on another host is taken to run.
    fn alive(&self) -> bool {
        if self.host != crate::common::hostname() {
            return true;
        }
        let Ok(pid) = libc::pid_t::try_from(self.pid) else { return false };
        // Signal 0 checks existence; EPERM means it exists under another user.
        pid > 0
            && (unsafe { libc::kill(pid, 0) } == 0
                || std::io::Error::last_os_error().raw_os_error() == Some(libc::EPERM))
    }
}

impl std::fmt::Display for Holder {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "process {} on {} (for {} s)", self.pid, self.host, now().saturating_sub(self.started_unix))
    }
}

fn now() -> u64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_secs())
}

/// A held lock; dropping it removes the file.
#[derive(Debug)]
pub struct CellLock {
    path: PathBuf,
}

impl Drop for CellLock {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.path);
    }
}

/// What [`try_lock`] found.
#[derive(Debug)]
pub enum Lock {
    /// This process holds the lock now (the previous holder, if any, was gone).
    Mine(CellLock),
    /// A live process holds it.
    Held(Holder),
}

/// Takes the lock at `path` unless a live process holds it.
pub fn try_lock(path: &Path) -> anyhow::Result<Lock> {
    loop {
        if let Some(lock) = create(path)? {
            return Ok(Lock::Mine(lock));
        }
        match read(path)? {
            Some(h) if h.alive() => return Ok(Lock::Held(h)),
            Some(_) => remove_stale(path)?,
            None => {} // released meanwhile
        }
    }
}

/// How often [`wait_then`] looks at a held lock.
const POLL: std::time::Duration = std::time::Duration::from_millis(500);

/// Runs `work` holding the lock at `path`; returns the holder instead, running nothing, when
/// a live process holds it.
pub fn run_locked(path: &Path, work: impl FnOnce() -> anyhow::Result<()>) -> anyhow::Result<Option<Holder>> {
    match try_lock(path)? {
        Lock::Mine(_lock) => work().map(|()| None),
        Lock::Held(h) => Ok(Some(h)),
    }
}

/// Waits until no live process holds the lock at `path`, then runs `work` holding it.
pub fn wait_then(path: &Path, work: impl FnOnce() -> anyhow::Result<()>) -> anyhow::Result<()> {
    loop {
        if let Lock::Mine(_lock) = try_lock(path)? {
            return work();
        }
        std::thread::sleep(POLL);
    }
}

/// The holder written in `path`; `None` when the file is gone.
fn read(path: &Path) -> anyhow::Result<Option<Holder>> {
    match std::fs::read_to_string(path) {
        Ok(text) => serde_json::from_str(&text).map(Some).with_context(|| {
            format!("{}: not a cell lock (expected JSON with pid, host, started_unix); delete it if no run is computing this cell", path.display())
        }),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
        Err(e) => Err(e).with_context(|| format!("reading {}", path.display())),
    }
}

/// Creates the lock file, complete, unless it exists.
fn create(path: &Path) -> anyhow::Result<Option<CellLock>> {
    let dir = path.parent().expect("a lock file in a folder");
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let name = path.file_name().and_then(|n| n.to_str()).unwrap_or("cell.lock");
    let tmp = crate::common::temp_path(dir, name);
    std::fs::write(&tmp, serde_json::to_vec(&Holder::me())?).with_context(|| format!("writing {}", tmp.display()))?;
    let linked = std::fs::hard_link(&tmp, path);
    let _ = std::fs::remove_file(&tmp);
    match linked {
        Ok(()) => Ok(Some(CellLock { path: path.to_path_buf() })),
        Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => Ok(None),
        Err(e) => Err(e).with_context(|| format!("creating the lock {}", path.display())),
    }
}

/// Removes the lock at `path` if its holder is gone, under the folder's take-over `flock`
/// (checked again under it: another process may have taken the lock over meanwhile).
fn remove_stale(path: &Path) -> anyhow::Result<()> {
    let guard_path = path.with_file_name(".takeover");
    let guard = std::fs::OpenOptions::new()
        .create(true)
        .truncate(false)
        .write(true)
        .open(&guard_path)
        .with_context(|| format!("opening {}", guard_path.display()))?;
    // Blocks while another process takes a lock over (a few file operations); closing the
    // file releases it.
    if unsafe { libc::flock(guard.as_raw_fd(), libc::LOCK_EX) } != 0 {
        return Err(std::io::Error::last_os_error()).with_context(|| format!("locking {}", guard_path.display()));
    }
    if read(path)?.is_some_and(|h| !h.alive()) {
        std::fs::remove_file(path).with_context(|| format!("removing the stale lock {}", path.display()))?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write_holder(path: &Path, h: &Holder) {
        std::fs::create_dir_all(path.parent().unwrap()).unwrap();
        std::fs::write(path, serde_json::to_vec(h).unwrap()).unwrap();
    }

    #[test]
    fn a_free_cell_is_locked_once_and_unlocked_when_done() {
        let dir = tempfile::tempdir().unwrap();
        let path = lock_path(dir.path(), "mlp-seed42");
        let Lock::Mine(lock) = try_lock(&path).unwrap() else { panic!("a free cell") };
        assert_eq!(read(&path).unwrap().unwrap().pid, std::process::id());
        // This process is alive: a second attempt sees it holding the lock.
        assert!(matches!(try_lock(&path).unwrap(), Lock::Held(h) if h.pid == std::process::id()));
        drop(lock);
        assert!(!path.exists());
    }

    #[test]
    fn a_lock_of_a_dead_process_is_taken_over_and_one_of_another_host_is_not() {
        let dir = tempfile::tempdir().unwrap();
        let path = lock_path(dir.path(), "actp-seed42");
        let mut child = std::process::Command::new("true").spawn().unwrap();
        let dead = child.id();
        child.wait().unwrap();
        write_holder(&path, &Holder { pid: dead, host: crate::common::hostname(), started_unix: 1 });
        let Lock::Mine(_lock) = try_lock(&path).unwrap() else { panic!("a stale lock is taken over") };
        assert_eq!(read(&path).unwrap().unwrap().pid, std::process::id());
        let other = lock_path(dir.path(), "pmn-seed42");
        write_holder(&other, &Holder { pid: dead, host: "elsewhere".into(), started_unix: 1 });
        assert!(matches!(try_lock(&other).unwrap(), Lock::Held(h) if h.host == "elsewhere"));
        std::fs::write(&other, "junk").unwrap();
        let e = try_lock(&other).unwrap_err().to_string();
        assert!(e.contains("pmn-seed42.lock") && e.contains("not a cell lock"), "{e}");
    }
}
