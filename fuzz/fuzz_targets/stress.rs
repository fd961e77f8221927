#![no_main]
//! `stress.csv` against a valid 3-grain fabric.
use grainforce::fabric::tables::read_stress;
use grainforce_fuzz::*;
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    static FABRIC: std::sync::OnceLock<grainforce::fabric::Fabric> = std::sync::OnceLock::new();
    let f = FABRIC.get_or_init(fabric);
    let p = write("stress.csv", data);
    check("stress.csv", read_stress(&p, f, &si()));
});
