//! Force-network statistics that the granular-physics literature reports.
//!
//! For contact α with unit normal n (from a to b; the branch direction where a grain–grain contact
//! has none) and force f on a: normal force `f_n = −f·n` (positive in compression), tangential
//! force `f_t = |f + f_n n|`. Normal-force statistics use the compressive (`f_n > 0`)
//! grain–grain contacts.
//! - Coordination number `Z = (2 N_gg + N_gb) / N_p` (every contact, boundary contacts counted
//!   once, for their grain).
//! - Without rattlers: a contact is force-carrying if `f_n > tol · ⟨|f_n|⟩`; grains with fewer than
//!   `N_sd + 1` force-carrying contacts are rattlers and are removed, repeatedly (removing one can
//!   make a neighbour a rattler); `Z_m` is the mean number of force-carrying contacts of the
//!   remaining grains with remaining partners or walls.
//! - Fabric tensor `φ = (1/N) Σ n ⊗ n` over the grain–grain contacts (trace 1).
//! - `f̃ = f_n / ⟨f_n⟩` and the exponential tail `P(f̃) ∝ exp(−β f̃)` for `f̃ > 1`, fitted by maximum
//!   likelihood of the exponential shifted to 1: `β = 1 / (⟨f̃ | f̃ > 1⟩ − 1)` (exact for such data).
//! - Strong network: `f_n > ⟨f_n⟩` (Radjai et al. 1998), weak the rest; the fraction of the mean
//!   stress it carries: `Σ_strong (−f·d) / Σ (−f·d)` over grain–grain contacts, d the branch
//!   vector `c_b − c_a` (`−f·d` is minus the trace of the contact's Eq. 13 term `sym(f ⊗ d)`).
//! - Mobilised friction `m = f_t / f_n`: its mean, and the fraction of contacts with
//!   `m ≥ near · μ` (sliding or about to slide) when μ is given.

use crate::fabric::{Fabric, Partner};
use crate::tensor::{Mat3, Vec3};

/// Options of [`network_stats`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NetworkOptions {
    /// Coulomb coefficient μ for the fraction of contacts near sliding.
    pub friction: Option<f64>,
    /// A contact counts as sliding when `f_t / f_n ≥ near · μ`.
    pub near: f64,
    /// A contact carries force when `f_n > tol · ⟨|f_n|⟩` (for the rattlers).
    pub tol: f64,
}

impl Default for NetworkOptions {
    fn default() -> Self {
        NetworkOptions { friction: None, near: 0.95, tol: 1e-6 }
    }
}

/// The statistics of one force network (module docs).
#[derive(Debug, Clone, PartialEq)]
pub struct NetworkStats {
    /// `Z` over all grains.
    pub coordination: f64,
    /// `Z_m` without rattlers.
    pub coordination_no_rattlers: f64,
    /// Number of rattlers.
    pub rattlers: usize,
    /// Fabric tensor of the grain–grain contact normals.
    pub fabric: Mat3,
    /// Mean normal force over compressive grain–grain contacts, N.
    pub mean_normal_force: f64,
    /// Exponential tail decay rate β of `f_n / ⟨f_n⟩` (NaN if no contact above the mean).
    pub tail_decay: f64,
    /// Contacts with `f_n > ⟨f_n⟩`.
    pub strong: usize,
    /// Compressive grain–grain contacts with `f_n ≤ ⟨f_n⟩`.
    pub weak: usize,
    /// Fraction of the mean stress carried by the strong contacts.
    pub strong_stress_fraction: f64,
    /// Mean of `f_t / f_n`.
    pub mobilised_friction: f64,
    /// `Σ f_t / Σ f_n`: the mobilised friction weighted by normal force, which a contact with
    /// `f_n ≈ 0` (and a large ratio under least squares) does not dominate.
    pub mobilised_friction_weighted: f64,
    /// Fraction of contacts with `f_t / f_n ≥ near · μ` (NaN without μ).
    pub sliding_fraction: f64,
}

/// One scalar for a results file: name, value, units, long name.
#[derive(Debug, Clone, PartialEq)]
pub struct NetworkScalar {
    /// Variable name.
    pub name: &'static str,
    /// Value.
    pub value: f64,
    /// Units (UDUNITS; "1" for dimensionless).
    pub units: &'static str,
    /// `long_name` attribute.
    pub long_name: &'static str,
}

/// Name, units (UDUNITS; "1" for dimensionless) and `long_name` of every scalar of
/// [`NetworkStats::scalars`], in its order: what a results file declares before any increment is
/// solved.
pub const NETWORK_SCALARS: [(&str, &str, &str); 17] = [
    ("coordination_number", "1", "mean number of contacts per grain"),
    ("coordination_number_no_rattlers", "1", "mean number of force-carrying contacts per grain, rattlers removed"),
    ("rattlers", "1", "number of grains with fewer than N_sd + 1 force-carrying contacts"),
    ("fabric_xx", "1", "fabric tensor of contact normals, xx"),
    ("fabric_yy", "1", "fabric tensor of contact normals, yy"),
    ("fabric_zz", "1", "fabric tensor of contact normals, zz"),
    ("fabric_yz", "1", "fabric tensor of contact normals, yz"),
    ("fabric_xz", "1", "fabric tensor of contact normals, xz"),
    ("fabric_xy", "1", "fabric tensor of contact normals, xy"),
    ("mean_normal_force", "N", "mean normal force of compressive grain-grain contacts"),
    ("normal_force_tail_decay", "1", "decay rate of the exponential tail of normal force over its mean"),
    ("strong_contacts", "1", "contacts with normal force above the mean"),
    ("weak_contacts", "1", "compressive contacts with normal force at most the mean"),
    ("strong_stress_fraction", "1", "fraction of the mean stress carried by the strong network"),
    ("mobilised_friction", "1", "mean of tangential over normal force"),
    ("mobilised_friction_weighted", "1", "sum of tangential over sum of normal force (normal-force weighted mobilised friction)"),
    ("sliding_fraction", "1", "fraction of contacts with tangential over normal force near the friction coefficient"),
];

impl NetworkStats {
    /// Every statistic as a scalar, for per-increment variables (names, units and long names
    /// from [`NETWORK_SCALARS`]).
    pub fn scalars(&self) -> Vec<NetworkScalar> {
        let f = &self.fabric;
        let values = [
            self.coordination,
            self.coordination_no_rattlers,
            self.rattlers as f64,
            f[(0, 0)],
            f[(1, 1)],
            f[(2, 2)],
            f[(1, 2)],
            f[(0, 2)],
            f[(0, 1)],
            self.mean_normal_force,
            self.tail_decay,
            self.strong as f64,
            self.weak as f64,
            self.strong_stress_fraction,
            self.mobilised_friction,
            self.mobilised_friction_weighted,
            self.sliding_fraction,
        ];
        NETWORK_SCALARS.iter().zip(values).map(|(&(name, units, long_name), value)| NetworkScalar { name, value, units, long_name }).collect()
    }
}

/// The statistics of the network `forces` (N, on `grain_a`, one per contact) on `fabric`.
pub fn network_stats(fabric: &Fabric, forces: &[Vec3], opts: &NetworkOptions) -> NetworkStats {
    let ng = fabric.grains.len();
    let nsd = fabric.dim.n();
    let nan = f64::NAN;
    // Normal, fn, ft of each contact.
    let geo: Vec<(Vec3, f64, f64)> = fabric
        .contacts
        .iter()
        .zip(forces)
        .map(|(c, f)| {
            let n = fabric.normal(c).unwrap_or_else(|| match c.b {
                Partner::Grain(b) => (fabric.grains[b].centroid - fabric.grains[c.a].centroid).normalize(),
                Partner::Boundary(_) => unreachable!("a boundary contact always has the boundary's normal"),
            });
            let fnn = -f.dot(&n);
            (n, fnn, (f + n * fnn).norm())
        })
        .collect();
    let coordination = if ng > 0 { fabric.contacts_per_grain().iter().sum::<usize>() as f64 / ng as f64 } else { nan };

    // Rattlers, removed repeatedly.
    let mean_abs = geo.iter().map(|g| g.1.abs()).sum::<f64>() / geo.len().max(1) as f64;
    let carrying: Vec<bool> = geo.iter().map(|g| g.1 > opts.tol * mean_abs).collect();
    let mut alive = vec![true; ng];
    let count = |alive: &[bool]| {
        let mut k = vec![0usize; ng];
        for (c, &on) in fabric.contacts.iter().zip(&carrying) {
            if !on {
                continue;
            }
            match c.b {
                Partner::Grain(b) => {
                    if alive[c.a] && alive[b] {
                        k[c.a] += 1;
                        k[b] += 1;
                    }
                }
                Partner::Boundary(_) => {
                    if alive[c.a] {
                        k[c.a] += 1;
                    }
                }
            }
        }
        k
    };
    loop {
        let k = count(&alive);
        let mut changed = false;
        for g in 0..ng {
            if alive[g] && k[g] < nsd + 1 {
                alive[g] = false;
                changed = true;
            }
        }
        if !changed {
            break;
        }
    }
    let k = count(&alive);
    let n_alive = alive.iter().filter(|&&a| a).count();
    let coordination_no_rattlers = if n_alive > 0 { (0..ng).filter(|&g| alive[g]).map(|g| k[g]).sum::<usize>() as f64 / n_alive as f64 } else { 0.0 };

    // Grain–grain contacts.
    let gg: Vec<usize> = (0..fabric.contacts.len()).filter(|&i| matches!(fabric.contacts[i].b, Partner::Grain(_))).collect();
    let mut fabric_t = Mat3::zeros();
    for &i in &gg {
        let n = geo[i].0;
        fabric_t += n * n.transpose();
    }
    if !gg.is_empty() {
        fabric_t /= gg.len() as f64;
    }
    let comp: Vec<usize> = gg.iter().copied().filter(|&i| geo[i].1 > 0.0).collect();
    let mean_fn = if comp.is_empty() { nan } else { comp.iter().map(|&i| geo[i].1).sum::<f64>() / comp.len() as f64 };
    let tail: Vec<f64> = comp.iter().map(|&i| geo[i].1 / mean_fn).filter(|&f| f > 1.0).collect();
    let tail_decay = if tail.is_empty() { nan } else { 1.0 / (tail.iter().sum::<f64>() / tail.len() as f64 - 1.0) };
    let strong = tail.len();
    let weak = comp.len() - strong;
    let (mut s_strong, mut s_all) = (0.0, 0.0);
    for &i in &gg {
        let c = &fabric.contacts[i];
        let Partner::Grain(b) = c.b else { unreachable!() };
        let d = fabric.grains[b].centroid - fabric.grains[c.a].centroid;
        let t = -forces[i].dot(&d);
        s_all += t;
        if geo[i].1 > mean_fn {
            s_strong += t;
        }
    }
    let strong_stress_fraction = if s_all != 0.0 { s_strong / s_all } else { nan };
    let ratios: Vec<f64> = comp.iter().map(|&i| geo[i].2 / geo[i].1).collect();
    let mobilised_friction = if ratios.is_empty() { nan } else { ratios.iter().sum::<f64>() / ratios.len() as f64 };
    let (sum_t, sum_n) = comp.iter().fold((0.0, 0.0), |(t, n), &i| (t + geo[i].2, n + geo[i].1));
    let mobilised_friction_weighted = if comp.is_empty() { nan } else { sum_t / sum_n };
    let sliding_fraction = match opts.friction {
        Some(mu) if !ratios.is_empty() => ratios.iter().filter(|&&m| m >= opts.near * mu).count() as f64 / ratios.len() as f64,
        _ => nan,
    };
    NetworkStats {
        coordination,
        coordination_no_rattlers,
        rattlers: ng - n_alive,
        fabric: fabric_t,
        mean_normal_force: mean_fn,
        tail_decay,
        strong,
        weak,
        strong_stress_fraction,
        mobilised_friction,
        mobilised_friction_weighted,
        sliding_fraction,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fabric::{Boundary, ContactId, ContactRecord, Dim, FabricSources, Grain, GrainId, PartnerRef};

    /// Grains A (0,0), B (2,0), C (1,2), D (5,0) touching only B, and R with no contact; walls
    /// ymin under A and B, ymax over C. Normal and tangential forces are set by hand.
    fn network(c_wall_fn: f64) -> (Fabric, Vec<Vec3>) {
        let g = |id, x, y| Grain { id: GrainId(id), centroid: Vec3::new(x, y, 0.0), volume: 1.0 };
        let grains = vec![g(1, 0.0, 0.0), g(2, 2.0, 0.0), g(3, 1.0, 2.0), g(4, 5.0, 0.0), g(5, 10.0, 10.0)];
        let s5 = 5f64.sqrt();
        // (a, b, point, normal, fn, ft)
        let spec: Vec<(i64, PartnerRef, Vec3, Vec3, f64, f64)> = vec![
            (1, PartnerRef::Grain(GrainId(2)), Vec3::new(1.0, 0.0, 0.0), Vec3::x(), 2.0, 1.0),
            (1, PartnerRef::Grain(GrainId(3)), Vec3::new(0.5, 1.0, 0.0), Vec3::new(1.0, 2.0, 0.0) / s5, 1.0, 0.5),
            (2, PartnerRef::Grain(GrainId(3)), Vec3::new(1.5, 1.0, 0.0), Vec3::new(-1.0, 2.0, 0.0) / s5, 4.0, 0.0),
            (2, PartnerRef::Grain(GrainId(4)), Vec3::new(3.5, 0.0, 0.0), Vec3::x(), 5.0, 2.5),
            (1, PartnerRef::Boundary("ymin".into()), Vec3::new(0.0, -1.0, 0.0), -Vec3::y(), 1.0, 0.0),
            (2, PartnerRef::Boundary("ymin".into()), Vec3::new(2.0, -1.0, 0.0), -Vec3::y(), 1.0, 0.0),
            (3, PartnerRef::Boundary("ymax".into()), Vec3::new(1.0, 3.0, 0.0), Vec3::y(), c_wall_fn, 0.0),
        ];
        let mut records = Vec::new();
        let mut forces = Vec::new();
        for (i, (a, b, p, n, fnn, ft)) in spec.into_iter().enumerate() {
            let t = Vec3::new(-n.y, n.x, 0.0);
            forces.push(-n * fnn + t * ft);
            records.push(ContactRecord { id: ContactId(i as i64), grain_a: GrainId(a), grain_b: b, point: p, normal: Some(n), area: None, prescribed: [None; 3], line: None });
        }
        let walls = vec![
            Boundary { name: "ymin".into(), normal: -Vec3::y(), smooth: true, total_force: None, area: None },
            Boundary { name: "ymax".into(), normal: Vec3::y(), smooth: true, total_force: None, area: None },
        ];
        (Fabric::new(Dim::Two, grains, records, walls, &FabricSources::generated()).unwrap(), forces)
    }

    #[test]
    fn hand_made_network_has_the_hand_computed_statistics() {
        let (f, forces) = network(1.0);
        let s = network_stats(&f, &forces, &NetworkOptions { friction: Some(0.5), ..Default::default() });
        // 2·4 grain–grain + 3 wall contacts over 5 grains.
        assert!((s.coordination - 11.0 / 5.0).abs() < 1e-15);
        // D (one contact) and R (none) are rattlers; A, B, C keep 3 force-carrying contacts each.
        assert_eq!(s.rattlers, 2);
        assert!((s.coordination_no_rattlers - 3.0).abs() < 1e-15);
        // φ = ¼ [2 x⊗x + ((1,2)⊗(1,2) + (−1,2)⊗(−1,2))/5] = diag(0.6, 0.4).
        let expect = Mat3::from_diagonal(&Vec3::new(0.6, 0.4, 0.0));
        assert!((s.fabric - expect).amax() < 1e-15, "{}", s.fabric);
        // fn = 2, 1, 4, 5: mean 3; f̃ above 1: 4/3, 5/3, mean 3/2, so β = 1/(3/2 − 1) = 2.
        assert!((s.mean_normal_force - 3.0).abs() < 1e-14);
        assert!((s.tail_decay - 2.0).abs() < 1e-12, "{}", s.tail_decay);
        assert_eq!((s.strong, s.weak), (2, 2));
        // −f·d = fn (n·d): 2·2, 1·√5, 4·√5, 5·3; strong: the last two.
        let r5 = 5f64.sqrt();
        assert!((s.strong_stress_fraction - (15.0 + 4.0 * r5) / (19.0 + 5.0 * r5)).abs() < 1e-14);
        // ft/fn = 0.5, 0.5, 0, 0.5: mean 0.375; 3 of 4 at ≥ 0.95 μ.
        assert!((s.mobilised_friction - 0.375).abs() < 1e-15);
        // Σ ft / Σ fn = (0.5·2 + 0.5·1 + 0 + 0.5·5) / 12 = 4/12.
        assert!((s.mobilised_friction_weighted - 1.0 / 3.0).abs() < 1e-15, "{}", s.mobilised_friction_weighted);
        assert!((s.sliding_fraction - 0.75).abs() < 1e-15);
        let names: Vec<&str> = s.scalars().iter().map(|v| v.name).collect();
        assert_eq!(names.len(), 17);
        assert!(names.contains(&"coordination_number_no_rattlers") && names.contains(&"normal_force_tail_decay"));
    }

    #[test]
    fn rattlers_cascade() {
        // C's wall contact pulls: C keeps 2 force-carrying contacts and becomes a rattler, then A
        // (AB and its wall), then B (its wall only): every grain is a rattler.
        let (f, forces) = network(-1.0);
        let s = network_stats(&f, &forces, &NetworkOptions::default());
        assert_eq!(s.rattlers, 5);
        assert_eq!(s.coordination_no_rattlers, 0.0);
        assert!(s.sliding_fraction.is_nan(), "no μ given");
    }
}
