#![no_main]
//! HEXRD `grains.out`, in every strain measure.
use grainforce::constitutive::StrainMeasure;
use grainforce::strain::{read_hexrd, ReadOptions};
use grainforce_fuzz::*;
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let p = write("grains.out", data);
    for m in [StrainMeasure::Biot, StrainMeasure::Log, StrainMeasure::GreenLagrange] {
        check("grains.out", read_hexrd(&p, &ReadOptions { strain_measure: m, ..strain_options() }));
    }
});
