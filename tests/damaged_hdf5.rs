//! Damaged HDF5 inputs — label volumes, fabric tables — are errors that name the file, and never
//! panics, crashes or hangs (`crate::probe`, `fabric::volume::source::guard_h5`); in a campaign
//! such an increment fails and the others go on.
//!
//! `tests/data/damaged-hdf5/labels.h5` is a 24³ volume of 27 balls (uint16, `/labels`, chunks of
//! 4 z-slices; written by h5py), `fabric.h5` its fabric as HDF5 tables (`grainforce fabric
//! labels.h5 --format h5`) and `stress.csv` a stress for each of its grains. The damaged copies
//! are made by the byte edits below, found by random byte flips (docs/robustness.md, "Damaged HDF5
//! inputs"; `flip_bytes.py`).

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::time::{Duration, Instant};

/// Byte edits of a file: (offset, new byte).
type Edits = &'static [(usize, u8)];

/// Name, (offset, new byte) edits of `labels.h5`, and what the error must say. Read in-process,
/// the first makes the reader allocate from a damaged shape (8e18 bytes: an abort), the second
/// makes it abort on a damaged chunk size, and the third makes libhdf5 read for 20 s or more.
const DAMAGED: [(&str, Edits, &str); 3] = [
    ("shape", &[(854, 164)], "dataset shape (z, y, x) = [24, 24, 46161896180547608] is not a label volume's"),
    ("sigabrt", &[(851, 9), (1703, 202)], "damaged file: the HDF5 library crashed reading it, signal 6 (SIGABRT); restore it from a copy"),
    ("slow", &[(19776, 40), (850, 55), (2090, 122)], "damaged file: the HDF5 library did not finish reading it in 1.0 s"),
];

fn data(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/damaged-hdf5").join(name)
}

fn sound() -> PathBuf {
    data("labels.h5")
}

/// A copy of `data(name)` with the byte edits.
fn edited(name: &str, edits: &[(usize, u8)], to: &Path) {
    let mut b = std::fs::read(data(name)).unwrap();
    for &(at, v) in edits {
        assert_ne!(b[at], v, "{name}: the edit at {at} changes the byte");
        b[at] = v;
    }
    std::fs::write(to, b).unwrap();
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
    std::fs::copy(sound(), dir.path().join("labels.h5")).unwrap();
    let o = fabric(dir.path(), "labels.h5");
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    assert!(String::from_utf8_lossy(&o.stdout).contains("27 grains"), "{}", String::from_utf8_lossy(&o.stdout));
}

#[test]
fn a_damaged_volume_is_an_error_naming_it_not_a_crash_or_a_hang() {
    let dir = tempfile::tempdir().unwrap();
    for (name, edits, says) in DAMAGED {
        let file = format!("{name}.h5");
        edited("labels.h5", edits, &dir.path().join(&file));
        if name == "sigabrt" {
            // The reproducer still crashes an unguarded read.
            let o = Command::new(env!("CARGO_BIN_EXE_grainforce"))
                .current_dir(dir.path())
                .env("GRAINFORCE_NO_PROBE", "1")
                .args(["fabric", &file, "--dataset", "/labels", "--voxel-size", "10um", "--output", "out"])
                .output()
                .unwrap();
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

/// `fabric.h5` edited: the first makes libhdf5 dereference a bad pointer (SIGSEGV), the second
/// loop for ever (still reading after 60 s), both while the fabric tables are read in-process.
const DAMAGED_TABLES: [(&str, Edits); 2] = [("sigsegv", &[(3457, 81), (3539, 205)]), ("endless", &[(3952, 24)])];

#[test]
fn a_campaign_increment_with_damaged_fabric_tables_fails_and_the_others_finish() {
    use grainforce::output::netcdf::{read_results, status};
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    std::fs::copy(data("fabric.h5"), d.join("sound.h5")).unwrap();
    std::fs::copy(data("stress.csv"), d.join("stress.csv")).unwrap();
    let head = "[campaign]\nname = \"damaged\"\ndimensions = 3\nlength_unit = \"m\"\nstress_unit = \"Pa\"\nforce_unit = \"N\"\n";
    let inc = |id: usize, file: &str| format!("\n[[increment]]\nid = {id}\nfabric = \"{file}\"\nstress = \"stress.csv\"\nvolume = 1e-11\n");
    let mut m = format!("{head}{}", inc(0, "sound.h5"));
    for (k, (name, edits)) in DAMAGED_TABLES.iter().enumerate() {
        let file = format!("{name}.h5");
        edited("fabric.h5", edits, &d.join(&file));
        m += &inc(k + 1, &file);
    }
    std::fs::write(d.join("campaign.toml"), m).unwrap();
    // The first reproducer still crashes an unguarded read.
    std::fs::write(d.join("one.toml"), format!("{head}{}", inc(1, "sigsegv.h5"))).unwrap();
    let o = Command::new(env!("CARGO_BIN_EXE_grainforce")).current_dir(d).env("GRAINFORCE_NO_PROBE", "1").args(["check", "one.toml"]).output().unwrap();
    assert_eq!(o.status.code(), None, "an unguarded read is killed by a signal: {}", stderr(&o));

    let t0 = Instant::now();
    let o = Command::new(env!("CARGO_BIN_EXE_grainforce"))
        .current_dir(d)
        .env("GRAINFORCE_PROBE_TIMEOUT", "1")
        .args(["run", "campaign.toml", "-o", "r.nc", "-q"])
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(1), "some increments failed: {}", stderr(&o));
    assert!(t0.elapsed() < Duration::from_secs(30), "{:?}", t0.elapsed());
    let r = read_results(&d.join("r.nc")).unwrap();
    let by_id = |id: i64| r.increments.iter().find(|i| i.id == id).unwrap();
    assert_eq!(by_id(0).status, status::OK, "{}", by_id(0).message);
    for (id, says) in [(1, "sigsegv.h5: damaged file: the HDF5 library crashed reading it, signal 11 (SIGSEGV); restore it from a copy, or write it again"), (2, "endless.h5: damaged file: the HDF5 library did not finish reading it in 1.0 s")] {
        let i = by_id(id);
        assert_eq!(i.status, status::INPUT_ERROR, "increment {id}: {}", i.message);
        assert!(i.message.contains(says), "increment {id}: {}", i.message);
    }
}
