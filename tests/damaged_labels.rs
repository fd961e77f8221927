//! Damaged HDF5 label volumes: `grainforce fabric` (and a campaign's increment) fails with exit 2
//! and a message naming the file, and never panics, crashes or hangs (`fabric::volume::source::
//! guard_h5`, `crate::probe`).
//!
//! `tests/data/damaged-labels/sound.h5` is a 24³ volume of 27 balls (uint16, `/labels`, chunks of
//! 4 z-slices; written by h5py). The damaged copies are made from it by the byte edits below,
//! found by random byte flips (docs/robustness.md, "Session 21"): read in-process, the first makes
//! the reader allocate from a damaged shape (8e18 bytes: an abort), the second makes it abort on
//! a damaged chunk size, and the third makes libhdf5 read for 20 s or more.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::time::{Duration, Instant};

/// Name, (offset, new byte) edits of `sound.h5`, and what the error must say.
const DAMAGED: [(&str, &[(usize, u8)], &str); 3] = [
    ("shape", &[(854, 164)], "dataset shape (z, y, x) = [24, 24, 46161896180547608] is not a label volume's"),
    ("sigabrt", &[(851, 9), (1703, 202)], "damaged file: the HDF5 library crashed reading it, signal 6 (SIGABRT); restore it from a copy"),
    ("slow", &[(19776, 40), (850, 55), (2090, 122)], "damaged file: the HDF5 library did not finish reading it in 1.0 s"),
];

fn sound() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/damaged-labels/sound.h5")
}

fn fabric(dir: &Path, labels: &str) -> Output {
    Command::new(env!("CARGO_BIN_EXE_grainforce"))
        .current_dir(dir)
        .env("GRAINFORCE_PROBE_TIMEOUT", "1")
        .args(["fabric", labels, "--dataset", "/labels", "--voxel-size", "10um", "--output", "out"])
        .output()
        .unwrap()
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

#[test]
fn the_sound_volume_reads() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::copy(sound(), dir.path().join("sound.h5")).unwrap();
    let o = fabric(dir.path(), "sound.h5");
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    assert!(String::from_utf8_lossy(&o.stdout).contains("27 grains"), "{}", String::from_utf8_lossy(&o.stdout));
}

#[test]
fn a_damaged_volume_is_an_error_naming_it_not_a_crash_or_a_hang() {
    let bytes = std::fs::read(sound()).unwrap();
    let dir = tempfile::tempdir().unwrap();
    for (name, edits, says) in DAMAGED {
        let mut b = bytes.clone();
        for &(at, v) in edits {
            assert_ne!(b[at], v, "{name}: the edit at {at} changes the byte");
            b[at] = v;
        }
        let file = format!("{name}.h5");
        std::fs::write(dir.path().join(&file), b).unwrap();
        if name == "sigabrt" {
            // The reproducer still crashes an unguarded read (the child's own, in-process).
            let o = Command::new(env!("CARGO_BIN_EXE_grainforce")).current_dir(dir.path()).args(["probe-labels", "--dataset", "/labels", "--", &file]).output().unwrap();
            assert_eq!(o.status.code(), None, "{name}: an unguarded read is killed by a signal: {}", stderr(&o));
        }
        let t0 = Instant::now();
        let o = fabric(dir.path(), &file);
        let err = stderr(&o);
        assert_eq!(o.status.code(), Some(2), "{name}: {err}");
        assert!(err.contains(&format!("error: {file}: column '/labels': ")) && err.contains(says), "{name}: {err}");
        assert!(!err.contains("panicked"), "{name}: {err}");
        assert!(t0.elapsed() < Duration::from_secs(15), "{name}: {:?}", t0.elapsed());
        assert!(!dir.path().join("out").exists(), "{name}: no output");
    }
}
