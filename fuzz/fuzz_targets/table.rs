#![no_main]
//! The CSV layer itself, in memory (fastest target).
use grainforce::fabric::tables::Table;
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let p = std::path::Path::new("table.csv");
    if let Ok(t) = Table::from_bytes(p, data, &["grain", "x"], &["y", "std"]) {
        for r in t.rows() {
            let _ = (r.i64("grain"), r.f64("x"), r.opt_f64("y"), r.text("std"));
        }
    } else if let Err(e) = Table::from_bytes(p, data, &["grain"], &[]) {
        assert!(e.to_string().contains("table.csv"), "{e}");
    }
});
