//! Fill-reducing ordering of the normal matrix by geometric nested dissection.
//!
//! Two unknowns are coupled in `KᵀK` when their contacts share a grain. The contact network is
//! a 3D mesh-like graph, for which minimum-degree orderings (AMD) produce much more fill than nested
//! dissection. Contacts have positions, so the separators can be found geometrically: split the
//! contacts at the median of their longest extent; every grain with contacts on both sides
//! sends its contacts on the smaller side into the separator; order the two halves recursively,
//! then the separator. The result is a permutation of the unknowns (contacts kept together).
//!
//! Status: experimental, not used by default. On a jittered cubic lattice of 2,744 grains
//! (26k unknowns) it gave nnz(L) = 17.7 M against AMD's 13.4 M (and the inverse permutation
//! 85 M, which confirms the convention `perm[new] = old`): these separators are too thick (every
//! contact of a straddling grain). Kept for the performance work of issue 8.

use crate::assemble::System;
use crate::fabric::{Fabric, Partner};
use crate::tensor::Vec3;

/// Below this many contacts a part is ordered as it is.
const LEAF: usize = 48;

/// A nested-dissection permutation of the unknowns of `sys`: `perm[new] = old`.
pub fn nested_dissection(sys: &System, fabric: &Fabric) -> Vec<usize> {
    let nc = fabric.contacts.len();
    let pos: Vec<Vec3> = fabric.contacts.iter().map(|c| c.point).collect();
    let grains: Vec<[usize; 2]> = fabric
        .contacts
        .iter()
        .map(|c| match c.b {
            Partner::Grain(b) => [c.a, b],
            Partner::Boundary(_) => [c.a, usize::MAX],
        })
        .collect();
    let mut order = Vec::with_capacity(nc);
    let mut stamp = vec![0u32; fabric.grains.len()];
    let mut side = vec![0u8; fabric.grains.len()];
    let mut epoch = 0u32;
    let all: Vec<usize> = (0..nc).filter(|&c| sys.contact_unknowns[c].1 > 0).collect();
    dissect(all, &pos, &grains, &mut order, &mut stamp, &mut side, &mut epoch);
    let mut perm = Vec::with_capacity(sys.unknowns.len());
    for c in order {
        let (first, n) = sys.contact_unknowns[c];
        perm.extend(first..first + n as usize);
    }
    perm
}

fn dissect(set: Vec<usize>, pos: &[Vec3], grains: &[[usize; 2]], order: &mut Vec<usize>, stamp: &mut [u32], side: &mut [u8], epoch: &mut u32) {
    if set.len() <= LEAF {
        order.extend(set);
        return;
    }
    // Longest extent.
    let mut lo = Vec3::repeat(f64::INFINITY);
    let mut hi = Vec3::repeat(f64::NEG_INFINITY);
    for &c in &set {
        lo = lo.inf(&pos[c]);
        hi = hi.sup(&pos[c]);
    }
    let ext = hi - lo;
    let axis = ext.imax();
    let mut keyed: Vec<(f64, usize)> = set.iter().map(|&c| (pos[c][axis], c)).collect();
    let mid = keyed.len() / 2;
    keyed.select_nth_unstable_by(mid, |a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
    let mut left: Vec<usize> = keyed[..mid].iter().map(|k| k.1).collect();
    let mut right: Vec<usize> = keyed[mid..].iter().map(|k| k.1).collect();
    left.sort_unstable();
    right.sort_unstable();
    // Grains touched from each side (bit 1: left, bit 2: right).
    *epoch += 1;
    let e = *epoch;
    for (bit, part) in [(1u8, &left), (2u8, &right)] {
        for &c in part.iter() {
            for &g in &grains[c] {
                if g == usize::MAX {
                    continue;
                }
                if stamp[g] != e {
                    stamp[g] = e;
                    side[g] = 0;
                }
                side[g] |= bit;
            }
        }
    }
    let straddles = |c: usize, stamp: &[u32], side: &[u8]| grains[c].iter().any(|&g| g != usize::MAX && stamp[g] == e && side[g] == 3);
    // The separator: right-side contacts of straddling grains.
    let (sep, rest): (Vec<usize>, Vec<usize>) = right.into_iter().partition(|&c| straddles(c, stamp, side));
    if rest.is_empty() || left.is_empty() {
        // No progress possible (degenerate geometry): order as is.
        order.extend(left);
        order.extend(rest);
        order.extend(sep);
        return;
    }
    dissect(left, pos, grains, order, stamp, side, epoch);
    dissect(rest, pos, grains, order, stamp, side, epoch);
    order.extend(sep);
}
