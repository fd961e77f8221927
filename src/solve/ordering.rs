//! Fill-reducing ordering of the normal matrix by geometric nested dissection.
//!
//! Two unknowns are coupled in `KᵀW²K` when their contacts share a grain (or a boundary with a
//! total row). The contact network is a 3D mesh-like graph, for which minimum-degree orderings
//! (AMD) give much more fill than nested dissection, and grains have positions, so the
//! separators can be found geometrically ([`contact_order`]). Every sparse Cholesky
//! factorisation of a normal matrix takes the smaller factor of this order and AMD
//! ([`super::sparse::Factor::analyse_best`]). On random 3D packings (`grainforce bench
//! --orderings`) the factor has 0.95, 0.92, 0.70 and 0.51 of AMD's non-zeros at 10³, 2·10³,
//! 10⁴ and 10⁵ grains, and the numeric factorisation at 10⁴ grains takes 6.9 s instead of 15.2 s
//! (docs/benchmarks.md, "Session 23").
//!
//! A first version split the *contacts* at the median and put every contact of a straddling
//! grain on one side into the separator: those separators are too thick (3.2× AMD's fill at 10⁴
//! grains). Splitting the grains instead makes the separator the contacts between the halves.

use crate::fabric::{Fabric, Partner};
use crate::tensor::Vec3;

/// Below this many contacts a part is ordered as it is.
const LEAF: usize = 48;

/// The contacts in nested-dissection order by grains (the fill-reducing order of every sparse
/// factorisation of a normal matrix, [`crate::assemble::System::fill_permutation`]): split the
/// grains at the median of their longest extent; the contacts between the two halves are the
/// separator, ordered after both halves (a contact's unknowns are coupled in `KᵀW²K` only to
/// those of contacts sharing one of its grains, so nothing couples the halves but it); recurse to
/// parts of at most [`LEAF`] contacts. The contacts with a boundary that has a total row (`totalled(b)`) come last: that
/// row couples all of them. Other boundary contacts belong to their grain.
/// `live(c)`: contact `c` has unknowns (the others are left out). O(N log N).
///
/// Also, per grain, where its part of the dissection begins ([`FillOrder::grain_start`]): a
/// grain's balance rows couple only its own contacts, which a measured grain's stress rows couple
/// already, so in a KKT system its multipliers are eliminated first there, without fill.
pub fn contact_order(fabric: &Fabric, live: impl Fn(usize) -> bool, totalled: impl Fn(usize) -> bool) -> FillOrder {
    let nc = fabric.contacts.len();
    let last = |c: usize| matches!(fabric.contacts[c].b, Partner::Boundary(b) if totalled(b));
    let grains: Vec<usize> = (0..fabric.grains.len()).collect();
    let inner: Vec<usize> = (0..nc).filter(|&c| live(c) && !last(c)).collect();
    let mut order = Vec::with_capacity(nc);
    let mut part = vec![0u32; fabric.grains.len()];
    let mut next = 1u32;
    let mut grain_start = vec![0u32; fabric.grains.len()];
    split_grains(grains, inner, fabric, &mut part, &mut next, &mut order, &mut grain_start);
    order.extend((0..nc).filter(|&c| live(c) && last(c)));
    FillOrder { contacts: order.into_iter().map(|c| c as u32).collect(), grain_start }
}

/// A fill-reducing order of a system's contacts ([`contact_order`]).
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct FillOrder {
    /// The contacts with unknowns, in elimination order.
    pub contacts: Vec<u32>,
    /// Per grain, the number of contacts of [`FillOrder::contacts`] ordered before the
    /// dissection's part (leaf) that holds the grain.
    pub grain_start: Vec<u32>,
}

/// One level of [`contact_order`]: `set` the part's grains, `contacts` its contacts (both grains
/// in `set`); `part` marks each grain's side (fresh marks from `next` at every level).
fn split_grains(set: Vec<usize>, contacts: Vec<usize>, fabric: &Fabric, part: &mut [u32], next: &mut u32, order: &mut Vec<usize>, grain_start: &mut [u32]) {
    if contacts.len() <= LEAF || set.len() < 4 {
        for g in set {
            grain_start[g] = order.len() as u32;
        }
        order.extend(contacts);
        return;
    }
    let pos = |g: usize| fabric.grains[g].centroid;
    let mut lo = Vec3::repeat(f64::INFINITY);
    let mut hi = Vec3::repeat(f64::NEG_INFINITY);
    for &g in &set {
        lo = lo.inf(&pos(g));
        hi = hi.sup(&pos(g));
    }
    let axis = (hi - lo).imax();
    let mut keyed: Vec<(f64, usize)> = set.iter().map(|&g| (pos(g)[axis], g)).collect();
    let mid = keyed.len() / 2;
    keyed.select_nth_unstable_by(mid, |a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
    let (l, r) = (*next, *next + 1);
    *next += 2;
    let left: Vec<usize> = keyed[..mid].iter().map(|k| k.1).collect();
    let right: Vec<usize> = keyed[mid..].iter().map(|k| k.1).collect();
    for &g in &left {
        part[g] = l;
    }
    for &g in &right {
        part[g] = r;
    }
    let (mut cl, mut cr, mut sep) = (Vec::new(), Vec::new(), Vec::new());
    for c in contacts {
        let ct = &fabric.contacts[c];
        let b = match ct.b {
            Partner::Grain(b) => b,
            Partner::Boundary(_) => ct.a,
        };
        match (part[ct.a] == l, part[b] == l) {
            (true, true) => cl.push(c),
            (false, false) => cr.push(c),
            _ => sep.push(c),
        }
    }
    split_grains(left, cl, fabric, part, next, order, grain_start);
    split_grains(right, cr, fabric, part, next, order, grain_start);
    order.extend(sep);
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::assemble::{assemble, AssembleParams};
    use crate::solve::sparse::{from_columns, normal_upper, Factor};
    use crate::solve::{lsq_qr, row_weights, weighted, NormalSystem, Weighting};
    use crate::synth::{generate, Admissibility, Noise, NoiseStd, Synthetic, SynthParams};

    fn packing(n: usize) -> Synthetic {
        let p = SynthParams { dim: crate::fabric::Dim::Three, n_grains: n, seed: 4, admissibility: Admissibility::EquilibriumOnly, noise: Some(Noise { std: NoiseStd::Relative(0.05) }), ..SynthParams::default() };
        generate(&p).unwrap()
    }

    /// Every contact with unknowns once, and the contacts of totalled boundaries last (that the
    /// separators separate shows in the fill, below).
    #[test]
    fn the_order_is_a_permutation_with_totalled_boundaries_last() {
        let syn = packing(600);
        let sys = assemble(&syn.fabric, &syn.stresses, &AssembleParams::default());
        let order = &sys.fill_order.contacts;
        let mut seen = vec![false; syn.fabric.contacts.len()];
        for &c in order.iter() {
            assert!(!seen[c as usize], "contact {c} twice");
            seen[c as usize] = true;
        }
        for (c, s) in seen.iter().enumerate() {
            assert_eq!(*s, sys.contact_unknowns[c].1 > 0, "contact {c}");
        }
        let first_wall = order.iter().position(|&c| matches!(syn.fabric.contacts[c as usize].b, Partner::Boundary(_))).unwrap();
        assert!(order[first_wall..].iter().all(|&c| matches!(syn.fabric.contacts[c as usize].b, Partner::Boundary(_))), "wall contacts after the grains' (every wall has a total row)");
        let perm = sys.fill_permutation();
        let mut by_unknown = perm.clone();
        by_unknown.sort_unstable();
        assert_eq!(by_unknown, (0..sys.unknowns.len()).collect::<Vec<_>>());
        // Without total rows the wall contacts stay with their grains.
        let grains_only = contact_order(&syn.fabric, |c| sys.contact_unknowns[c].1 > 0, |_| false).contacts;
        assert_eq!(grains_only.len(), order.len());
        assert!(!grains_only[first_wall..].iter().all(|&c| matches!(syn.fabric.contacts[c as usize].b, Partner::Boundary(_))));
    }

    /// On a 3D packing the dissection has less fill than AMD, `analyse_best` takes it, and the
    /// least squares through it is the sparse QR's answer.
    #[test]
    fn nested_dissection_beats_amd_on_a_packing_and_gives_the_qr_answer() {
        let syn = packing(1500);
        let sys = assemble(&syn.fabric, &syn.stresses, &AssembleParams::default());
        let w = row_weights(&sys, Weighting::Measurement);
        let h = normal_upper(weighted(&sys, &w).as_ref(), None, 0.0);
        let perm = sys.fill_permutation();
        let amd = Factor::analyse(h.as_ref(), None).len_val();
        let nd = Factor::analyse(h.as_ref(), Some(&perm)).len_val();
        assert!((nd as f64) < 0.97 * amd as f64, "nested dissection {nd} against AMD {amd}");
        assert_eq!(Factor::analyse_best(h.as_ref(), Some(&perm)).len_val(), nd);
        let ns = NormalSystem::new(&sys, &w);
        assert_eq!(ns.factor.as_ref().unwrap().symbolic().len_val(), nd);
        let (x, _) = ns.solve(&sys.b).unwrap();
        let q = lsq_qr(&sys, &w);
        let d = x.iter().zip(&q).map(|(a, b)| (a - b) * (a - b)).sum::<f64>().sqrt() / q.iter().map(|v| v * v).sum::<f64>().sqrt();
        assert!(d < 1e-9, "{d}");
    }

    /// The KKT order of the equilibrium estimator: a permutation of unknowns and multipliers,
    /// with less fill than AMD on a 3D packing, and the estimator through it is the limit of
    /// least squares with the balance rows weighted ever more (sparse QR).
    #[test]
    fn the_kkt_order_beats_amd_and_the_equilibrium_estimator_keeps_its_answer() {
        use crate::solve::{equilibrium, kkt_upper, sparse::select_rows};
        let syn = packing(2000);
        let sys = assemble(&syn.fabric, &syn.stresses, &AssembleParams::default());
        let w = row_weights(&sys, Weighting::Measurement);
        let (eq_rows, st_rows) = sys.split_rows();
        let n = sys.unknowns.len();
        let perm = sys.kkt_permutation(&eq_rows);
        let mut sorted = perm.clone();
        sorted.sort_unstable();
        assert_eq!(sorted, (0..n + eq_rows.len()).collect::<Vec<_>>());
        let hs = normal_upper(select_rows(sys.k.as_ref(), &st_rows, Some(&w)).as_ref(), None, 0.0);
        let kkt = kkt_upper(&hs, &select_rows(sys.k.as_ref(), &eq_rows, None), 1.0, 1.0);
        let amd = Factor::analyse(kkt.as_ref(), None).len_val();
        let nd = Factor::analyse(kkt.as_ref(), Some(&perm)).len_val();
        assert!((nd as f64) < 0.95 * amd as f64, "nested dissection {nd} against AMD {amd}");
        let (x, _) = equilibrium(&sys, &w).unwrap();
        let off = |weight: f64| {
            let heavy: Vec<f64> = (0..sys.rows.len()).map(|i| if sys.rows[i].kind.is_equilibrium() { weight } else { w[i] }).collect();
            let q = lsq_qr(&sys, &heavy);
            x.iter().zip(&q).map(|(a, b)| (a - b) * (a - b)).sum::<f64>().sqrt() / q.iter().map(|v| v * v).sum::<f64>().sqrt()
        };
        // The penalty's error falls with the weight (as 1/weight² until the QR's round-off:
        // 2.5e-5, then 2.6e-7 on 2,500 grains; 9.2e-9, then 3.3e-10 on these 2,000).
        let (d4, d5) = (off(1e4), off(1e5));
        assert!(d5 < 1e-6 && d5 < d4 / 10.0, "{d4} {d5}");
    }

    /// A bad offered order loses to AMD: a tridiagonal matrix, ordered by the bit reversal of its
    /// indices (AMD keeps the fill at zero).
    #[test]
    fn analyse_best_keeps_amd_where_the_offered_order_is_worse() {
        let n = 256;
        let h = from_columns(n, n, (0..n).map(|j| if j == 0 { vec![(0, 4.0)] } else { vec![(j - 1, -1.0), (j, 4.0)] }).collect());
        let bad: Vec<usize> = (0..n).map(|i| (i as u8).reverse_bits() as usize).collect();
        let amd = Factor::analyse(h.as_ref(), None).len_val();
        assert!(Factor::analyse(h.as_ref(), Some(&bad)).len_val() > amd);
        assert_eq!(Factor::analyse_best(h.as_ref(), Some(&bad)).len_val(), amd);
        let f = Factor::llt_best(h.as_ref(), Some(&bad)).unwrap();
        let mut x = vec![1.0; n];
        f.solve_in_place(&mut x);
        // H x = 1: the middle rows of the answer are 1/2.
        assert!((x[n / 2] - 0.5).abs() < 1e-12, "{}", x[n / 2]);
    }
}
