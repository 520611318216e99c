//! Files every stage writes: hashes, atomic writes (never a half-written file) and the
//! error of a file that does not read back.

use sha2::{Digest, Sha256};
use std::io::Write;
use std::path::{Path, PathBuf};

/// SHA-256 of `bytes`, lower-case hex.
pub fn sha256_hex(bytes: &[u8]) -> String {
    let d = Sha256::digest(bytes);
    d.iter().map(|b| format!("{b:02x}")).collect()
}

/// Writes `bytes` to `path` so that readers see the old file or the whole new one, never a
/// part: a temporary file in the same folder, fsync, rename, fsync of the folder.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    let dir = path.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
    std::fs::create_dir_all(dir)?;
    let name = path.file_name().and_then(|n| n.to_str()).unwrap_or("file");
    let tmp = temp_path(dir, name);
    let result = (|| {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
        std::fs::rename(&tmp, path)?;
        if let Ok(d) = std::fs::File::open(dir) {
            let _ = d.sync_all();
        }
        Ok(())
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result
}

/// This machine's host name (empty when it cannot be read).
pub fn hostname() -> String {
    std::fs::read_to_string("/proc/sys/kernel/hostname")
        .ok()
        .or_else(|| std::env::var("HOSTNAME").ok())
        .map(|h| h.trim().to_string())
        .unwrap_or_default()
}

/// A temporary file name in `dir` for writing `name`, unique across the hosts, processes and
/// threads that may write into one shared folder (Slurm tasks on several nodes):
/// `.<name>.<host>.<pid>.<n>.tmp`.
pub fn temp_path(dir: &Path, name: &str) -> PathBuf {
    use std::sync::atomic::{AtomicU64, Ordering};
    static COUNTER: AtomicU64 = AtomicU64::new(0);
    let host: String = hostname().chars().filter(|c| c.is_ascii_alphanumeric() || *c == '-').collect();
    let n = COUNTER.fetch_add(1, Ordering::Relaxed);
    dir.join(format!(".{name}.{host}.{}.{n}.tmp", std::process::id()))
}

/// A file that could not be read back: which file, what it should have been, and why not.
#[derive(Debug)]
pub struct DamagedFile {
    /// The file.
    pub path: PathBuf,
    /// What it holds, e.g. `checkpoint` or `result record`.
    pub what: &'static str,
    /// The reader's error.
    pub cause: String,
}

impl std::fmt::Display for DamagedFile {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}: damaged or unreadable {} ({})", self.path.display(), self.what, self.cause)
    }
}

impl std::error::Error for DamagedFile {}

/// A [`DamagedFile`] error for `path`, holding `what`, from the reader's error `cause`.
pub fn damaged(path: &Path, what: &'static str, cause: impl std::fmt::Display) -> anyhow::Error {
    anyhow::Error::new(DamagedFile { path: path.to_path_buf(), what, cause: format!("{cause:#}") })
}

/// Whether a [`DamagedFile`] is somewhere in the error's chain.
pub fn is_damaged(e: &anyhow::Error) -> bool {
    e.chain().any(|c| c.is::<DamagedFile>())
}
