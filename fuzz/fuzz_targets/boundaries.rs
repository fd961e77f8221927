#![no_main]
//! `boundaries.toml` (3D and 2D), then validated with a fabric.
use grainforce::fabric::tables::{read_boundaries, read_increment};
use grainforce::fabric::Dim;
use grainforce_fuzz::*;
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let p = write("boundaries.toml", data);
    check("boundaries.toml", read_boundaries(&p, Dim::Two, &si()));
    if let Ok(b) = read_boundaries(&p, Dim::Three, &si()) {
        let g = write("valid_grains.csv", b"grain,x,y,z,volume\n1,0,0,0,1\n");
        let c = write("valid_contacts.csv", b"contact,grain_a,grain_b,x,y,z\n");
        check("boundaries.toml", read_increment(&g, &c, None, b, &p, Dim::Three, &si()));
    }
});
