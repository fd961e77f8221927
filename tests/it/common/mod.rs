//! Shared helpers of the integration tests.
#![allow(dead_code)]

use std::path::PathBuf;

use grainforce::fabric::{Boundary, ContactId, ContactRecord, Dim, Fabric, FabricSources, Grain, GrainId, GrainStresses, PartnerRef};
use grainforce::tensor::{Mat3, Stress, Vec3};

/// `../shared/fixtures` beside the checkout (or `$GRAINFORCE_FIXTURES`).
pub fn fixtures() -> PathBuf {
    std::env::var("GRAINFORCE_FIXTURES")
        .map(PathBuf::from)
        .unwrap_or_else(|_| PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../shared/fixtures")))
}

/// The largest contact-force error relative to the largest true force.
pub fn max_rel_error(a: &[Vec3], truth: &[Vec3]) -> f64 {
    let scale = truth.iter().map(|f| f.norm()).fold(0.0, f64::max);
    a.iter().zip(truth).map(|(x, y)| (x - y).norm()).fold(0.0, f64::max) / scale
}

/// RMS contact-force error relative to the RMS true force.
pub fn rms_rel_error(a: &[Vec3], truth: &[Vec3]) -> f64 {
    let num: f64 = a.iter().zip(truth).map(|(x, y)| (x - y).norm_squared()).sum();
    let den: f64 = truth.iter().map(|y| y.norm_squared()).sum();
    (num / den).sqrt()
}

/// A YADE state from `../shared/fixtures/dem/` (schema in its README) as a fabric with smooth
/// walls whose totals are the load-cell readings, the particles' (symmetrised) stresses, and the
/// true contact forces.
pub struct DemState {
    pub fabric: Fabric,
    pub stresses: GrainStresses,
    pub truth: Vec<Vec3>,
    pub volume: f64,
    pub boundary_stress: Mat3,
    pub particle_average_stress: Mat3,
    pub friction: f64,
}

fn v3(v: &serde_json::Value) -> Vec3 {
    Vec3::new(v[0].as_f64().unwrap(), v[1].as_f64().unwrap(), v[2].as_f64().unwrap())
}

fn m3(v: &serde_json::Value) -> Mat3 {
    Mat3::from_fn(|i, j| v[i][j].as_f64().unwrap())
}

pub fn load_dem(name: &str) -> DemState {
    let path = fixtures().join("dem").join(name);
    let d: serde_json::Value = serde_json::from_slice(&std::fs::read(&path).unwrap()).unwrap();
    let mut grains = Vec::new();
    let mut stress = Vec::new();
    for p in d["particles"].as_array().unwrap() {
        grains.push(Grain { id: GrainId(p["id"].as_i64().unwrap()), centroid: v3(&p["x"]), volume: p["volume"].as_f64().unwrap() });
        stress.push(Stress(grainforce::tensor::sym(&m3(&p["stress"]))));
    }
    let mut boundaries = Vec::new();
    for w in d["walls"].as_array().unwrap() {
        boundaries.push(Boundary {
            name: w["name"].as_str().unwrap().to_string(),
            normal: -v3(&w["plane"]["inward_normal"]),
            smooth: true,
            total_force: Some(v3(&w["force_on_assembly"])),
            area: w["area"].as_f64(),
        });
    }
    let mut contacts = Vec::new();
    let mut truth = Vec::new();
    for (i, c) in d["contacts"].as_array().unwrap().iter().enumerate() {
        let b = match c["wall"].as_str() {
            Some(w) => PartnerRef::Boundary(w.to_string()),
            None => PartnerRef::Grain(GrainId(c["id2"].as_i64().unwrap())),
        };
        contacts.push(ContactRecord {
            id: ContactId(i as i64),
            grain_a: GrainId(c["id1"].as_i64().unwrap()),
            grain_b: b,
            point: v3(&c["point"]),
            normal: Some(v3(&c["normal"])),
            area: None,
            prescribed: [None; 3],
            line: None,
        });
        truth.push(v3(&c["force_on_id1"]));
    }
    let fabric = Fabric::new(Dim::Three, grains, contacts, boundaries, &FabricSources::generated()).unwrap();
    DemState {
        fabric,
        stresses: GrainStresses::from_stresses(stress),
        truth,
        volume: d["macro"]["assembly_volume"].as_f64().unwrap(),
        boundary_stress: m3(&d["macro"]["boundary_stress_tensor_tension_positive"]),
        particle_average_stress: m3(&d["macro"]["particle_average_stress_tension_positive"]),
        friction: d["meta"]["friction"].as_f64().unwrap(),
    }
}
