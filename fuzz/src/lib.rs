//! Shared by the fuzz targets: each writes the fuzzer's bytes to a file named as the reader
//! expects (the readers take paths; the file name appears in every message) and checks that an
//! error names that file. A panic, or an error without the file, is a crash for libFuzzer.

use std::path::{Path, PathBuf};

use grainforce::constitutive::UnitCell;
use grainforce::error::InputError;
use grainforce::fabric::tables::read_increment;
use grainforce::fabric::{Boundary, Dim, Fabric};
use grainforce::strain::ReadOptions;
use grainforce::tensor::Vec3;
use grainforce::units::{InputUnits, LengthUnit};

/// A scratch directory kept for the whole fuzzing run (one per process).
pub fn scratch() -> &'static Path {
    static DIR: std::sync::OnceLock<tempfile::TempDir> = std::sync::OnceLock::new();
    DIR.get_or_init(|| tempfile::tempdir().expect("temp dir")).path()
}

/// Writes `data` to `name` in the scratch directory.
pub fn write(name: &str, data: &[u8]) -> PathBuf {
    let p = scratch().join(name);
    std::fs::write(&p, data).expect("write scratch file");
    p
}

/// Asserts that an error names `name` (the file the reader was given).
pub fn check<T>(name: &str, r: Result<T, InputError>) {
    if let Err(e) = r {
        let msg = e.to_string();
        assert!(msg.contains(name), "error does not name {name}: {msg}");
    }
}

/// SI units.
pub fn si() -> InputUnits {
    InputUnits::default()
}

/// The boundary `top` the fuzzed contacts may name.
pub fn boundaries() -> Vec<Boundary> {
    vec![Boundary { name: "top".into(), normal: Vec3::y(), smooth: true, total_force: None, area: None }]
}

/// A valid 3-grain fabric, for the stress reader.
pub fn fabric() -> Fabric {
    let g = write("valid_grains.csv", b"grain,x,y,z,volume\n1,0,0,0,1\n2,1,0,0,1\n3,0,1,0,2\n");
    let c = write("valid_contacts.csv", b"contact,grain_a,grain_b,x,y,z\n1,1,2,0.5,0,0\n2,1,3,0,0.5,0\n3,3,top,0,1.5,0\n");
    read_increment(&g, &c, None, boundaries(), Path::new("b.toml"), Dim::Three, &si()).expect("valid fabric").0
}

/// Options for the diffraction readers: µm and a cubic reference cell.
pub fn strain_options() -> ReadOptions {
    ReadOptions {
        length_unit: Some(LengthUnit::Um),
        reference_cell: Some(UnitCell([5.77, 5.77, 5.77, 90.0, 90.0, 90.0])),
        ..ReadOptions::default()
    }
}
