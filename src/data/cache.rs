//! The on-disk cache of preprocessed trials, keyed by the data hash and every preprocessing
//! option that changes a [`Trial`].
//!
//! File layout (all integers little-endian): the magic `TBCACHE` + format version byte, the
//! key (u64 length + UTF-8), the payload (u64 length + bytes), then the SHA-256 of the
//! payload. The payload holds the notes and the trials, numbers as raw little-endian f32 /
//! f64. A file whose magic, key, lengths or checksum do not match is treated as corrupt.

use super::{Trial, TrialMeta, Truncation};
use crate::spec::{Angles, PreprocessSpec};
use anyhow::{anyhow, bail, Context, Result};
use sha2::{Digest, Sha256};
use std::io::Write;
use std::path::{Path, PathBuf};

/// Magic bytes and format version at the start of every cache file. Version 2: the notes no
/// longer hold one line per aligned trial (those come from the trials themselves).
const MAGIC: &[u8; 8] = b"TBCACHE\x02";

/// The cache key: SHA-256 (hex) of the data hash, the sensor and the preprocessing options
/// that affect trials (offset, angles, smoothing and, when smoothing, its window).
pub fn cache_key(data_hash: &str, sensor: u8, p: &PreprocessSpec) -> String {
    let angles = match p.angles {
        Angles::Wrapped => "wrapped",
        Angles::Unwrapped => "unwrapped",
        Angles::Sincos => "sincos",
    };
    let window = if p.smoothing { p.smoothing_window } else { 0 };
    let text = format!(
        "format={};data={data_hash};sensor={sensor};offset={};angles={angles};smoothing={};window={window}",
        MAGIC[7], p.offset, p.smoothing
    );
    crate::common::sha256_hex(text.as_bytes())
}

/// The cache file for `key` in `dir`.
pub fn cache_path(dir: &Path, key: &str) -> PathBuf {
    dir.join(format!("flat-{key}.bin"))
}

/// Reads cached trials and notes. `Ok(None)` when there is no file; an error (to report,
/// then rebuild) when the file is unreadable or corrupt.
pub fn read_cache(path: &Path, key: &str) -> Result<Option<(Vec<Trial>, Vec<String>)>> {
    let bytes = match std::fs::read(path) {
        Ok(b) => b,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(e) => return Err(e).with_context(|| format!("{}: cannot read", path.display())),
    };
    decode_file(&bytes, key).map(Some).with_context(|| format!("{}: corrupt cache", path.display()))
}

/// Writes the cache file atomically: a temporary file in the same folder, fsync, rename.
pub fn write_cache(path: &Path, key: &str, trials: &[Trial], notes: &[String]) -> Result<()> {
    let dir = path.parent().unwrap_or(Path::new("."));
    std::fs::create_dir_all(dir).with_context(|| format!("{}: cannot create", dir.display()))?;
    let name = path.file_name().and_then(|n| n.to_str()).unwrap_or("cache");
    let tmp = crate::common::temp_path(dir, name);
    let result = write_synced(&tmp, &encode_file(key, trials, notes))
        .and_then(|()| std::fs::rename(&tmp, path).map_err(anyhow::Error::from));
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result.with_context(|| format!("{}: cannot write cache", path.display()))?;
    // Persist the rename too, where the platform allows syncing a folder.
    if let Ok(d) = std::fs::File::open(dir) {
        let _ = d.sync_all();
    }
    Ok(())
}

fn write_synced(path: &Path, bytes: &[u8]) -> Result<()> {
    let mut f = std::fs::File::create(path)?;
    f.write_all(bytes)?;
    f.sync_all()?;
    Ok(())
}

fn encode_file(key: &str, trials: &[Trial], notes: &[String]) -> Vec<u8> {
    let mut payload = Enc::default();
    payload.u64(notes.len() as u64);
    for n in notes {
        payload.str(n);
    }
    payload.u64(trials.len() as u64);
    for t in trials {
        payload.trial(t);
    }
    let mut out = Enc::default();
    out.0.extend_from_slice(MAGIC);
    out.str(key);
    out.u64(payload.0.len() as u64);
    out.0.extend_from_slice(&payload.0);
    out.0.extend_from_slice(Sha256::digest(&payload.0).as_slice());
    out.0
}

fn decode_file(bytes: &[u8], key: &str) -> Result<(Vec<Trial>, Vec<String>)> {
    let mut d = Dec(bytes);
    if d.take(MAGIC.len())? != MAGIC {
        bail!("not a cache file of this format");
    }
    if d.str()? != key {
        bail!("key mismatch");
    }
    let len = d.len()?;
    let payload = d.take(len)?;
    if d.take(32)? != Sha256::digest(payload).as_slice() || !d.0.is_empty() {
        bail!("checksum mismatch");
    }
    let mut p = Dec(payload);
    let notes = (0..p.len()?).map(|_| p.str()).collect::<Result<Vec<_>>>()?;
    let trials = (0..p.len()?).map(|_| p.trial()).collect::<Result<Vec<_>>>()?;
    if !p.0.is_empty() {
        bail!("trailing bytes in the payload");
    }
    Ok((trials, notes))
}

/// Little-endian encoder.
#[derive(Default)]
struct Enc(Vec<u8>);

impl Enc {
    fn u8(&mut self, v: u8) {
        self.0.push(v);
    }
    fn u64(&mut self, v: u64) {
        self.0.extend_from_slice(&v.to_le_bytes());
    }
    fn f64(&mut self, v: f64) {
        self.0.extend_from_slice(&v.to_le_bytes());
    }
    fn str(&mut self, s: &str) {
        self.u64(s.len() as u64);
        self.0.extend_from_slice(s.as_bytes());
    }
    fn f32s(&mut self, v: &[f32]) {
        self.u64(v.len() as u64);
        self.0.reserve(v.len() * 4);
        for x in v {
            self.0.extend_from_slice(&x.to_le_bytes());
        }
    }
    fn trial(&mut self, t: &Trial) {
        self.str(&t.name);
        self.str(&t.folder);
        self.u64(t.meta.object_id as u64);
        self.str(&t.meta.object_class);
        self.u8(t.meta.seen as u8);
        self.u8(t.meta.dropped as u8);
        self.str(&t.meta.notes);
        self.f64(t.meta.frequency_hz);
        self.f32s(&t.tactile);
        self.f32s(&t.pose);
        self.u64(t.pose_dim as u64);
        self.u64(t.marker_z.len() as u64);
        for z in &t.marker_z {
            self.u8(z.is_some() as u8);
            self.f64(z.unwrap_or(0.0));
        }
        self.u64(t.raw_frames as u64);
        self.u8(t.truncation.is_some() as u8);
        let tr = t.truncation.unwrap_or(Truncation { tactile_rows: 0, robot_rows: 0, marker_rows: 0 });
        for v in [tr.tactile_rows, tr.robot_rows, tr.marker_rows] {
            self.u64(v as u64);
        }
    }
}

/// Little-endian decoder over the bytes not yet read.
struct Dec<'a>(&'a [u8]);

impl<'a> Dec<'a> {
    fn take(&mut self, n: usize) -> Result<&'a [u8]> {
        if n > self.0.len() {
            bail!("truncated");
        }
        let (head, rest) = self.0.split_at(n);
        self.0 = rest;
        Ok(head)
    }
    fn array<const N: usize>(&mut self) -> Result<[u8; N]> {
        let mut a = [0u8; N];
        a.copy_from_slice(self.take(N)?);
        Ok(a)
    }
    fn u8(&mut self) -> Result<u8> {
        Ok(self.take(1)?[0])
    }
    fn flag(&mut self) -> Result<bool> {
        match self.u8()? {
            0 => Ok(false),
            1 => Ok(true),
            v => bail!("bad flag byte {v}"),
        }
    }
    fn u64(&mut self) -> Result<u64> {
        Ok(u64::from_le_bytes(self.array()?))
    }
    /// A length or count: must fit in what is left of the input.
    fn len(&mut self) -> Result<usize> {
        let v = self.u64()?;
        usize::try_from(v).ok().filter(|&n| n <= self.0.len()).ok_or_else(|| anyhow!("bad length {v}"))
    }
    fn f64(&mut self) -> Result<f64> {
        Ok(f64::from_le_bytes(self.array()?))
    }
    fn str(&mut self) -> Result<String> {
        let n = self.len()?;
        Ok(std::str::from_utf8(self.take(n)?)?.to_string())
    }
    fn f32s(&mut self) -> Result<Vec<f32>> {
        let n = self.len()?;
        let bytes = self.take(n.checked_mul(4).ok_or_else(|| anyhow!("bad length"))?)?;
        Ok(bytes.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect())
    }
    fn meta(&mut self) -> Result<TrialMeta> {
        Ok(TrialMeta {
            object_id: u32::try_from(self.u64()?)?,
            object_class: self.str()?,
            seen: self.flag()?,
            dropped: self.flag()?,
            notes: self.str()?,
            frequency_hz: self.f64()?,
        })
    }
    fn trial(&mut self) -> Result<Trial> {
        let name = self.str()?;
        let folder = self.str()?;
        let meta = self.meta()?;
        let tactile = self.f32s()?;
        let pose = self.f32s()?;
        let pose_dim = usize::try_from(self.u64()?)?;
        let marker_z = (0..self.len()?)
            .map(|_| {
                let seen = self.flag()?;
                let z = self.f64()?;
                Ok(seen.then_some(z))
            })
            .collect::<Result<Vec<_>>>()?;
        let raw_frames = usize::try_from(self.u64()?)?;
        let truncated = self.flag()?;
        let rows = [self.u64()?, self.u64()?, self.u64()?].map(|v| v as usize);
        let truncation =
            truncated.then_some(Truncation { tactile_rows: rows[0], robot_rows: rows[1], marker_rows: rows[2] });
        Ok(Trial { name, folder, meta, tactile, pose, pose_dim, marker_z, raw_frames, truncation })
    }
}
