#![no_main]
//! MIDAS `Grains.csv`.
use grainforce::strain::read_midas;
use grainforce_fuzz::*;
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let p = write("Grains.csv", data);
    check("Grains.csv", read_midas(&p, &strain_options()));
});
