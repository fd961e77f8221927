#![no_main]
//! grainforce `strain.csv` (3D and 2D) through `read_strain`, with and without a length unit.
use grainforce::fabric::Dim;
use grainforce::strain::{read_strain, read_strain_table, ReadOptions, StrainFormat};
use grainforce_fuzz::*;
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let p = write("strain.csv", data);
    check("strain.csv", read_strain_table(&p, Dim::Three, &si()));
    check("strain.csv", read_strain_table(&p, Dim::Two, &si()));
    check("strain.csv", read_strain(&p, StrainFormat::Table, &ReadOptions::default()));
});
