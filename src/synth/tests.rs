use super::*;
use crate::fabric::Partner;

/// Largest force and moment imbalance over grains, relative to the largest contact force.
fn equilibrium_residual(s: &Synthetic) -> (f64, f64) {
    let fab = &s.fabric;
    let n = fab.grains.len();
    let mut fsum = vec![Vec3::zeros(); n];
    let mut msum = vec![Vec3::zeros(); n];
    for (c, f) in fab.contacts.iter().zip(&s.true_forces) {
        fsum[c.a] += f;
        msum[c.a] += (c.point - fab.grains[c.a].centroid).cross(f);
        if let Partner::Grain(b) = c.b {
            fsum[b] -= f;
            msum[b] -= (c.point - fab.grains[b].centroid).cross(f);
        }
    }
    let fmax = s.true_forces.iter().map(|f| f.norm()).fold(0.0, f64::max);
    let lmax = fab.grains.iter().map(|g| g.volume).fold(0.0, f64::max).cbrt();
    let rf = fsum.iter().map(|v| v.norm()).fold(0.0, f64::max) / fmax;
    let rm = msum.iter().map(|v| v.norm()).fold(0.0, f64::max) / (fmax * lmax);
    (rf, rm)
}

fn z_mean(s: &Synthetic) -> f64 {
    let z = s.fabric.contacts_per_grain();
    z.iter().sum::<usize>() as f64 / z.len() as f64
}

#[test]
fn smoke() {
    for (dim, mu, n) in [(Dim::Three, 0.5, 200), (Dim::Three, 0.0, 200), (Dim::Two, 0.5, 200), (Dim::Two, 0.0, 200)] {
        let t = std::time::Instant::now();
        let p = SynthParams { dim, friction: mu, n_grains: n, boundary_stress: if dim == Dim::Two { Mat3::from_diagonal(&Vec3::new(-1e5, -1.6e5, 0.0)) } else { SynthParams::default().boundary_stress }, ..Default::default() };
        match generate(&p) {
            Ok(s) => eprintln!("{dim:?} mu {mu}: contacts {} Z {:.2} eq {:?} t {:?}", s.fabric.contacts.len(), z_mean(&s), equilibrium_residual(&s), t.elapsed()),
            Err(e) => eprintln!("{dim:?} mu {mu}: {e} t {:?}", t.elapsed()),
        }
    }
}
