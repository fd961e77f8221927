#![no_main]
//! ImageD11 `.map`/`.ubi` text, polar (Biot) and QR (small) strains.
use grainforce::constitutive::StrainMeasure;
use grainforce::strain::{read_imaged11_map, ReadOptions};
use grainforce_fuzz::*;
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let p = write("grains.map", data);
    for m in [StrainMeasure::Biot, StrainMeasure::Small] {
        check("grains.map", read_imaged11_map(&p, &ReadOptions { strain_measure: m, ..strain_options() }));
    }
});
