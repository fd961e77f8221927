#![no_main]
//! `grains.csv` alone (3D and 2D), then with valid contacts through the fabric validation.
use grainforce::fabric::tables::{read_grains, read_increment};
use grainforce::fabric::Dim;
use grainforce_fuzz::*;
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let p = write("grains.csv", data);
    check("grains.csv", read_grains(&p, Dim::Three, &si()));
    check("grains.csv", read_grains(&p, Dim::Two, &si()));
    let c = write("valid_contacts.csv", b"contact,grain_a,grain_b,x,y,z\n1,1,2,0.5,0,0\n2,1,top,0,0.5,0\n");
    let r = read_increment(&p, &c, None, boundaries(), std::path::Path::new("b.toml"), Dim::Three, &si());
    if let Err(e) = r {
        let m = e.to_string();
        assert!(m.contains("grains.csv"), "{m}");
    }
});
