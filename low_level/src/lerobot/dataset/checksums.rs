//! The dataset's checksum manifest, `meta/checksums.sha256`: one `sha256sum` line per file under
//! `data/` and `meta/`, so `sha256sum -c meta/checksums.sha256` in the dataset folder checks it
//! too. Parquet's own page checksums are optional and lerobot does not write them; without this
//! a flipped bit in a data file trains silently.

use std::io::Read;
use std::path::{Path, PathBuf};

use sha2::{Digest, Sha256};

use super::{DatasetError, Result};

/// Relative to the dataset's root.
pub const MANIFEST: &str = "meta/checksums.sha256";

/// What [`verify`] found.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Verified {
    /// Every listed file has its recorded hash; the count of files.
    Intact(usize),
    /// The dataset has no manifest (written elsewhere, or before manifests existed).
    NoManifest,
}

/// Hashes every file under `data/` and `meta/` (but the manifest) and writes the manifest.
/// Returns the number of files listed.
pub fn write(root: &Path) -> Result<usize> {
    let mut lines = String::new();
    let files = listed_files(root)?;
    for rel in &files {
        let hex = hash_file(&root.join(rel))?;
        lines.push_str(&format!("{hex}  {rel}\n"));
    }
    let path = root.join(MANIFEST);
    std::fs::write(&path, lines).map_err(|e| DatasetError::io(&path, e))?;
    Ok(files.len())
}

/// Checks the files against the manifest: an error names the first file that changed, went
/// missing, or is not listed.
pub fn verify(root: &Path) -> Result<Verified> {
    let path = root.join(MANIFEST);
    let text = match std::fs::read_to_string(&path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Verified::NoManifest),
        Err(e) => return Err(DatasetError::io(&path, e)),
    };
    let mut listed = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let Some((hex, rel)) = line.split_once("  ") else {
            return Err(DatasetError::Invalid(format!(
                "{}: line {} is not `<sha256>  <path>`",
                path.display(),
                i + 1
            )));
        };
        if rel.starts_with('/') || rel.split('/').any(|c| c == "..") {
            return Err(DatasetError::Invalid(format!(
                "{}: line {} names {rel:?}, outside the dataset",
                path.display(),
                i + 1
            )));
        }
        let file = root.join(rel);
        if !file.is_file() {
            return Err(DatasetError::Invalid(format!(
                "{} is listed in {MANIFEST} but missing",
                file.display()
            )));
        }
        let got = hash_file(&file)?;
        if got != hex {
            return Err(DatasetError::Invalid(format!(
                "{} changed since it was written: sha256 {got}, the manifest says {hex}",
                file.display()
            )));
        }
        listed.push(rel.to_string());
    }
    for rel in listed_files(root)? {
        if !listed.contains(&rel) {
            return Err(DatasetError::Invalid(format!(
                "{} is not in {MANIFEST}: added after the dataset was written",
                root.join(&rel).display()
            )));
        }
    }
    Ok(Verified::Intact(listed.len()))
}

fn hash_file(path: &Path) -> Result<String> {
    let mut f = std::fs::File::open(path).map_err(|e| DatasetError::io(path, e))?;
    let mut h = Sha256::new();
    let mut buf = vec![0u8; 1 << 20];
    loop {
        let n = f.read(&mut buf).map_err(|e| DatasetError::io(path, e))?;
        if n == 0 {
            break;
        }
        h.update(&buf[..n]);
    }
    Ok(h.finalize()
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect::<String>())
}

/// Files under `data/` and `meta/`, as sorted `/`-separated paths relative to `root`.
fn listed_files(root: &Path) -> Result<Vec<String>> {
    let mut out = Vec::new();
    let mut stack: Vec<PathBuf> = ["data", "meta"]
        .iter()
        .map(|d| root.join(d))
        .filter(|d| d.is_dir())
        .collect();
    while let Some(dir) = stack.pop() {
        let entries = std::fs::read_dir(&dir).map_err(|e| DatasetError::io(&dir, e))?;
        for entry in entries {
            let entry = entry.map_err(|e| DatasetError::io(&dir, e))?;
            let path = entry.path();
            let kind = entry.file_type().map_err(|e| DatasetError::io(&path, e))?;
            if kind.is_dir() {
                stack.push(path);
            } else if kind.is_file() {
                let rel = path
                    .strip_prefix(root)
                    .expect("walked from root")
                    .components()
                    .map(|c| c.as_os_str().to_string_lossy())
                    .collect::<Vec<_>>()
                    .join("/");
                if rel != MANIFEST {
                    out.push(rel);
                }
            }
        }
    }
    out.sort();
    Ok(out)
}
