#![no_main]
//! `contacts.csv` alone, then against valid grains (references, ids, normals, boundaries).
use grainforce::fabric::tables::{read_contacts, read_increment};
use grainforce::fabric::Dim;
use grainforce_fuzz::*;
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let p = write("contacts.csv", data);
    check("contacts.csv", read_contacts(&p, Dim::Three, &si()));
    check("contacts.csv", read_contacts(&p, Dim::Two, &si()));
    let g = write("valid_grains.csv", b"grain,x,y,z,volume\n1,0,0,0,1\n2,1,0,0,1\n3,0,1,0,2\n");
    check("contacts.csv", read_increment(&g, &p, None, boundaries(), std::path::Path::new("b.toml"), Dim::Three, &si()));
});
