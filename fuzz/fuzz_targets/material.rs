#![no_main]
//! `material.toml`, in memory; a material that reads is also used (stress of a strained grain).
use grainforce::constitutive::Material;
use grainforce::tensor::Mat3;
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else { return };
    let p = std::path::Path::new("material.toml");
    match Material::from_toml(p, text) {
        Ok(m) => {
            let _ = m.stress(&(Mat3::identity() * 1e-3), Some(&Mat3::identity()));
            let _ = m.stress_std(1e-4);
        }
        Err(e) => assert!(e.to_string().contains("material.toml"), "{e}"),
    }
});
