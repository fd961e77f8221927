//! Timing of the generator at benchmark sizes (ignored by default; run in release):
//! `cargo test --release --test synth_bench -- --ignored --nocapture`.

use grainforce::fabric::Dim;
use grainforce::synth::{generate, Admissibility, SynthParams};

fn run(dim: Dim, n: usize, adm: Admissibility) {
    let t = std::time::Instant::now();
    let p = SynthParams { dim, n_grains: n, admissibility: adm, ..Default::default() };
    let s = generate(&p).expect("generation");
    let z = s.fabric.contacts_per_grain();
    let zm = z.iter().sum::<usize>() as f64 / n as f64;
    let tensile = s.fabric.contacts.iter().zip(&s.true_forces).filter(|(c, f)| f.dot(&s.fabric.normal(c).unwrap()) > 0.0).count();
    let rattlers = z.iter().filter(|&&z| z == 0).count();
    eprintln!(
        "{dim:?} N = {n} {adm:?}: {} contacts ({:.2} per grain, Z = {zm:.2}, {rattlers} rattlers, {tensile} tensile), {:.1} s",
        s.fabric.contacts.len(),
        s.fabric.contacts.len() as f64 / n as f64,
        t.elapsed().as_secs_f64()
    );
}

#[test]
#[ignore]
fn time_3d_10k_equilibrium_only() {
    run(Dim::Three, 10_000, Admissibility::EquilibriumOnly);
}

#[test]
#[ignore]
fn time_3d_10k_exact() {
    run(Dim::Three, 10_000, Admissibility::Exact);
}

#[test]
#[ignore]
fn time_3d_100k_equilibrium_only() {
    run(Dim::Three, 100_000, Admissibility::EquilibriumOnly);
}

#[test]
#[ignore]
fn time_2d_10k_exact() {
    run(Dim::Two, 10_000, Admissibility::Exact);
}

#[test]
#[ignore]
fn time_3d_1m_equilibrium_only() {
    run(Dim::Three, 1_000_000, Admissibility::EquilibriumOnly);
}
