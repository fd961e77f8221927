//! Damaged HDF5 inputs — label volumes, fabric tables — are errors that name the file, and never
//! panics, crashes or hangs (`crate::probe`, `fabric::volume::stream`); in a campaign
//! such an increment fails and the others go on.
//!
//! `tests/data/damaged-hdf5/labels.h5` is a 24³ volume of 27 balls (uint16, `/labels`, chunks of
//! 4 z-slices; written by h5py), `labels-gzip.h5` the same volume gzip-compressed, `fabric.h5` its fabric as HDF5 tables (`grainforce fabric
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

/// `grainforce fabric` of `labels` read in this process only (`GRAINFORCE_NO_PROBE`), into `out`.
fn fabric_in_process(dir: &Path, labels: &str, out: &str) -> Output {
    Command::new(env!("CARGO_BIN_EXE_grainforce"))
        .current_dir(dir)
        .env("GRAINFORCE_NO_PROBE", "1")
        .args(["fabric", labels, "--dataset", "/labels", "--voxel-size", "10um", "--output", out])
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
    // Its slices came from the child process (`fabric::volume::stream`); read in this process
    // instead, the fabric is the same to the byte.
    let o = fabric_in_process(dir.path(), "labels.h5", "in-process");
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    for f in ["grains.csv", "contacts.csv"] {
        let (a, b) = (std::fs::read(dir.path().join("out").join(f)).unwrap(), std::fs::read(dir.path().join("in-process").join(f)).unwrap());
        assert!(a == b && a.len() > 100, "{f} differs between the streamed and the in-process read");
    }
    // A clean error of the reader in the child is reported as the same error.
    let missing = |no_probe: bool| {
        let mut c = Command::new(env!("CARGO_BIN_EXE_grainforce"));
        if no_probe {
            c.env("GRAINFORCE_NO_PROBE", "1");
        }
        c.current_dir(dir.path()).args(["fabric", "labels.h5", "--dataset", "/nope", "--voxel-size", "10um", "--output", "none"]).output().unwrap()
    };
    let (streamed, here) = (missing(false), missing(true));
    assert_eq!((streamed.status.code(), here.status.code()), (Some(2), Some(2)));
    assert_eq!(stderr(&streamed), stderr(&here));
    assert!(stderr(&here).contains("labels.h5: column '/nope': no dataset '/nope' in the file"), "{}", stderr(&here));
}

#[test]
fn a_damaged_volume_is_an_error_naming_it_not_a_crash_or_a_hang() {
    let dir = tempfile::tempdir().unwrap();
    for (name, edits, says) in DAMAGED {
        let file = format!("{name}.h5");
        edited("labels.h5", edits, &dir.path().join(&file));
        if name == "sigabrt" {
            // The reproducer still crashes an unguarded read.
            let o = fabric_in_process(dir.path(), &file, "out");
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

/// `labels-gzip.h5` edited so that libhdf5, decoding a damaged chunk, writes past its buffer: it
/// kills a read in grainforce's own process (SIGSEGV), but not the child that reads the volume
/// and sends its slices (`fabric::volume::stream`), where it did before the slices were streamed
/// (the child then only read the file through, and the extraction's own read crashed).
const OVERFLOW: Edits = &[(2221, 73), (516, 48), (1476, 77)];

#[test]
fn a_volume_whose_damage_overflows_a_buffer_is_read_in_a_child_only() {
    let dir = tempfile::tempdir().unwrap();
    edited("labels-gzip.h5", OVERFLOW, &dir.path().join("overflow.h5"));
    let o = fabric_in_process(dir.path(), "overflow.h5", "in-process");
    assert_eq!(o.status.code(), None, "an in-process read is killed by a signal: {}", stderr(&o));
    let o = fabric(dir.path(), "overflow.h5");
    // The child survives its overflow and sends what libhdf5 decoded (h5py reads the same
    // labels), or fails cleanly: either way this process is not killed.
    assert!(matches!(o.status.code(), Some(0) | Some(2)), "{:?}: {}", o.status, stderr(&o));
    assert!(!stderr(&o).contains("panicked"), "{}", stderr(&o));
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
