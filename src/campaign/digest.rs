//! What an increment's results were computed from, in one string (the results file's
//! `input_digest`), so that `run --resume` reuses an increment only if its inputs are unchanged.
//!
//! The digest has four parts, each the first 128 bits of a BLAKE3 hash, in hex:
//! `grainforce-input-1 settings:… fabric:… stress:… increment:…`:
//! - `settings`: the manifest's campaign-wide inputs that shape every increment's numbers (the
//!   dimension, the declared units, `[material]`, the `[[boundary]]` tables, `[quality]`,
//!   `[matching]`, `strain_std`, `thickness` and `[diagnostics] symmetry_tolerance`);
//! - `fabric`: the increment's fabric source with the *contents* of its files (tables, HDF5 file
//!   or labelled volume), not their paths, so that a campaign directory moved elsewhere still
//!   resumes;
//! - `stress`: the same for its stress or strain file (and the increment's own `strain_std`);
//! - `increment`: the rest of the increment's entry (volume, applied load and stress, boundary
//!   forces, frame transform).
//!
//! The solver settings and the flag rule are not in it: they are the file's global attributes,
//! which `--resume` already compares (a mismatch refuses the file). The manifest lines of the
//! keys are not in it either (editing a comment does not recompute anything). The parts are
//! hashes of the resolved values' debug form, so another grainforce build may write them
//! differently: that can only make `--resume` compute an increment again, never reuse a wrong one.

use std::collections::HashMap;
use std::fmt::Write as _;
use std::io::Read;
use std::path::{Path, PathBuf};
use std::sync::Mutex;

use super::manifest::{FabricSpec, IncrementSpec, Manifest, StressSpec};

/// The digest's first word: the scheme's version.
pub const DIGEST_VERSION: &str = "grainforce-input-1";

/// The digest's parts, in order, with what each covers (for messages).
pub const DIGEST_PARTS: [(&str, &str); 4] = [
    ("settings", "the manifest's campaign-wide settings (units, material, boundaries, quality, matching)"),
    ("fabric", "its fabric"),
    ("stress", "its stress or strain input"),
    ("increment", "its entry in the manifest (volume, applied load or stress, boundary forces, frame transform)"),
];

/// A file that could not be read to hash it.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{}: cannot read it to check it for changes: {reason}", path.display())]
pub struct DigestError {
    /// The file.
    pub path: PathBuf,
    /// The system's reason.
    pub reason: String,
}

/// The content hash of each file read so far (a campaign's increments often share a fabric).
#[derive(Debug, Default)]
pub struct FileHashes {
    known: Mutex<HashMap<PathBuf, Result<String, DigestError>>>,
}

impl FileHashes {
    /// No file hashed yet.
    pub fn new() -> Self {
        Self::default()
    }

    /// `blake3:<hex> <size> bytes` of the file's contents.
    fn of(&self, path: &Path) -> Result<String, DigestError> {
        if let Some(h) = self.known.lock().unwrap_or_else(|p| p.into_inner()).get(path) {
            return h.clone();
        }
        let h = hash_file(path);
        self.known.lock().unwrap_or_else(|p| p.into_inner()).insert(path.to_path_buf(), h.clone());
        h
    }
}

fn hash_file(path: &Path) -> Result<String, DigestError> {
    let err = |e: std::io::Error| DigestError { path: path.to_path_buf(), reason: e.to_string() };
    let mut f = std::fs::File::open(path).map_err(err)?;
    let mut h = blake3::Hasher::new();
    let mut buf = vec![0u8; 1 << 20];
    let mut size = 0u64;
    loop {
        let n = f.read(&mut buf).map_err(err)?;
        if n == 0 {
            break;
        }
        size += n as u64;
        h.update(&buf[..n]);
    }
    Ok(format!("blake3:{} {size} bytes", h.finalize().to_hex()))
}

/// 128 bits of BLAKE3 of `text`, in hex.
fn short(text: &str) -> String {
    let h = blake3::hash(text.as_bytes());
    h.as_bytes()[..16].iter().fold(String::with_capacity(32), |mut s, b| {
        let _ = write!(s, "{b:02x}");
        s
    })
}

/// The digest of increment `spec` of `m`: see the module's doc. An error names the first input
/// file that cannot be read.
pub fn input_digest(m: &Manifest, spec: &IncrementSpec, files: &FileHashes) -> Result<String, DigestError> {
    let settings = format!(
        "dim {:?}\nunits {:?}\nmaterial {:?}\nboundaries {:?}\nquality {:?}\nmatching {:?}\nstrain_std {:?}\nthickness {:?}\nsymmetry_tolerance {:?}",
        m.dim, m.units, m.material, m.boundaries, m.quality, m.matching, m.strain_std, m.thickness, m.diagnostics.symmetry_tolerance
    );
    // The specs with each path replaced by its file's contents hash.
    let content = |p: &PathBuf| files.of(p).map(PathBuf::from);
    let fabric = match &spec.fabric {
        FabricSpec::Tables { grains, contacts } => FabricSpec::Tables { grains: content(grains)?, contacts: content(contacts)? },
        FabricSpec::Hdf5 { path } => FabricSpec::Hdf5 { path: content(path)? },
        FabricSpec::Volume { labels, dataset, voxel_size, origin, area_correction, platens, min_area, exclude_cut } => FabricSpec::Volume {
            labels: content(labels)?,
            dataset: dataset.clone(),
            voxel_size: *voxel_size,
            origin: *origin,
            area_correction: *area_correction,
            platens: platens.clone(),
            min_area: *min_area,
            exclude_cut: *exclude_cut,
        },
    };
    let stress = match &spec.stress {
        StressSpec::None => StressSpec::None,
        StressSpec::Table(p) => StressSpec::Table(content(p)?),
        StressSpec::Strain { path, format, strain_std } => StressSpec::Strain { path: content(path)?, format: *format, strain_std: *strain_std },
    };
    let rest = format!(
        "id {}\nvolume {:?}\napplied_load {:?}\napplied_stress {:?}\nboundary_force {:?}\nframe_transform {:?}",
        spec.id, spec.volume, spec.applied_load, spec.applied_stress, spec.boundary_force, spec.frame_transform
    );
    Ok(format!(
        "{DIGEST_VERSION} settings:{} fabric:{} stress:{} increment:{}",
        short(&settings),
        short(&format!("{fabric:?}")),
        short(&format!("{stress:?}")),
        short(&rest)
    ))
}

/// What differs between two digests, in words (`None` if they are equal): the parts that
/// changed, or that one of them is empty or of another scheme.
pub fn changes(before: &str, now: &str) -> Option<String> {
    if before == now {
        return None;
    }
    let parts = |d: &str| -> Option<Vec<(String, String)>> {
        let mut w = d.split_whitespace();
        if w.next()? != DIGEST_VERSION {
            return None;
        }
        w.map(|p| p.split_once(':').map(|(k, v)| (k.to_string(), v.to_string()))).collect()
    };
    if before.is_empty() {
        return Some("it was written without a record of its inputs (by an earlier grainforce), so they cannot be checked".into());
    }
    match (parts(before), parts(now)) {
        (Some(a), Some(b)) if a.len() == b.len() && a.iter().zip(&b).all(|(x, y)| x.0 == y.0) => {
            let what: Vec<&str> = a
                .iter()
                .zip(&b)
                .filter(|(x, y)| x.1 != y.1)
                .filter_map(|(x, _)| DIGEST_PARTS.iter().find(|(k, _)| *k == x.0).map(|(_, d)| *d))
                .collect();
            Some(format!("{} changed since it was computed", what.join(", ")))
        }
        _ => Some("its record of its inputs is of another grainforce version, so they cannot be checked".into()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn changes_names_the_parts_that_differ() {
        let d = |s: &str, f: &str| format!("{DIGEST_VERSION} settings:{s} fabric:{f} stress:00 increment:00");
        assert_eq!(changes(&d("a", "b"), &d("a", "b")), None);
        let c = changes(&d("a", "b"), &d("a", "c")).unwrap();
        assert_eq!(c, "its fabric changed since it was computed");
        let c = changes(&d("a", "b"), &d("x", "c")).unwrap();
        assert!(c.starts_with("the manifest's campaign-wide settings") && c.contains(", its fabric changed"), "{c}");
        assert!(changes("", &d("a", "b")).unwrap().contains("without a record"));
        assert!(changes("grainforce-input-0 settings:a", &d("a", "b")).unwrap().contains("another grainforce version"));
    }

    #[test]
    fn a_file_is_hashed_by_its_contents() {
        let dir = tempfile::tempdir().unwrap();
        let (a, b) = (dir.path().join("a.csv"), dir.path().join("b.csv"));
        std::fs::write(&a, "id,x\n1,2\n").unwrap();
        std::fs::write(&b, "id,x\n1,2\n").unwrap();
        let h = FileHashes::new();
        let ha = h.of(&a).unwrap();
        assert_eq!(ha, h.of(&b).unwrap(), "same contents, same hash, whatever the name");
        assert!(ha.starts_with("blake3:") && ha.ends_with(" 9 bytes"), "{ha}");
        std::fs::write(&b, "id,x\n1,3\n").unwrap();
        assert_ne!(ha, FileHashes::new().of(&b).unwrap());
        let e = h.of(&dir.path().join("missing.csv")).unwrap_err();
        assert!(e.to_string().contains("missing.csv: cannot read it"), "{e}");
    }
}
