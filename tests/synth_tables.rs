//! A generated increment written with the fabric tables and read back is the same increment:
//! what `grainforce synth -o DIR` followed by a solve relies on.

use grainforce::fabric::tables::{read_boundaries, read_increment, write_boundaries, write_contacts, write_grains, write_stress};
use grainforce::fabric::Dim;
use grainforce::synth::{generate, Admissibility, Noise, NoiseStd, SynthParams};
use grainforce::tensor::{Mat3, Vec3};
use grainforce::units::InputUnits;

fn round_trip(dim: Dim) {
    let stress = match dim {
        Dim::Two => Mat3::from_diagonal(&Vec3::new(-1e5, -1.6e5, 0.0)),
        Dim::Three => Mat3::from_diagonal(&Vec3::new(-1e5, -1.6e5, -1e5)),
    };
    let p = SynthParams {
        dim,
        n_grains: 80,
        boundary_stress: stress,
        admissibility: Admissibility::Exact,
        noise: Some(Noise { std: NoiseStd::Absolute(100.0) }),
        ..Default::default()
    };
    let s = generate(&p).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let (g, c, st, b) = (dir.path().join("grains.csv"), dir.path().join("contacts.csv"), dir.path().join("stress.csv"), dir.path().join("boundaries.toml"));
    write_grains(&g, &s.fabric, "synthetic").unwrap();
    write_contacts(&c, &s.fabric, "synthetic").unwrap();
    write_stress(&st, &s.fabric, &s.stresses, "synthetic").unwrap();
    write_boundaries(&b, &s.fabric, "synthetic").unwrap();
    let units = InputUnits::default();
    let bounds = read_boundaries(&b, dim, &units).unwrap();
    let (fabric, stresses) = read_increment(&g, &c, Some(&st), bounds, &b, dim, &units).unwrap();
    assert_eq!(fabric.grains, s.fabric.grains);
    assert_eq!(fabric.boundaries, s.fabric.boundaries);
    assert_eq!(fabric.contacts.len(), s.fabric.contacts.len());
    for (a, b) in fabric.contacts.iter().zip(&s.fabric.contacts) {
        assert_eq!((a.id, a.a, a.b, a.point), (b.id, b.a, b.b, b.point));
        assert!((a.normal.unwrap() - b.normal.unwrap()).norm() < 1e-15);
    }
    assert_eq!(stresses, s.stresses);
}

#[test]
fn tables_round_trip_2d() {
    round_trip(Dim::Two);
}

#[test]
fn tables_round_trip_3d() {
    round_trip(Dim::Three);
}
