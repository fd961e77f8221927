//! Assembly of the GEM system `K f = b` (Eqs. 6–10 of the paper), sparse and scaled.
//!
//! For every grain p with at least one contact, in this order (grain-major rows):
//! - force balance `Σ_α s_pα f_α = 0` (Eq. 1; N_sd rows),
//! - moment balance `Σ_α s_pα l_pα × f_α = 0` (Eq. 2; 3 rows in 3D, 1 in 2D),
//! - average stress `Σ_α s_pα sym(f_α ⊗ l_pα) = V_p σ̄_p` (Eq. 5; 6 rows `xx yy zz yz xz xy` in 3D,
//!   3 rows `xx yy xy` in 2D), only where the grain's stress was measured,
//!
//! with `s_pα = +1` if p is `grain_a`, −1 if it is `grain_b` (Newton's third law), and lever arms
//! `l_pα = x_α − c_p` relative to the centroid (METHOD.md: the same equations as the paper's absolute
//! positions when force balance holds, but independent of the origin and better scaled). A boundary
//! whose total force is known adds its balance `Σ_{α∈B} f_α = F_B` (one row on a smooth boundary:
//! the normal component; N_sd rows on a rough one).
//!
//! Unknowns are contact-major: N_sd components per grain–grain or rough-boundary contact, one scalar
//! λ per smooth-boundary contact (`f = λ n_B`), less the prescribed components (the paper's set η_g),
//! whose contribution moves to the right-hand side (Eq. 8).
//!
//! Scaling: unknowns are in units of a typical force `F`; the rows of grain p are divided by `F`
//! (force rows) or `F L_p` (moment and stress rows), `L_p` the grain's mean lever arm. Every entry is
//! then O(1). [`System::forces`] maps a scaled solution back to newtons.

use faer::sparse::{SparseColMat, SymbolicSparseColMat};

use crate::fabric::{Dim, Fabric, GrainStresses, Partner};
use crate::tensor::Vec3;

/// What a row of the system expresses.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum RowKind {
    /// Force balance of a grain, component 0..N_sd.
    Force(u8),
    /// Moment balance of a grain about its centroid: component x, y, z (2D: only z, as 2).
    Moment(u8),
    /// Average-stress identity, Voigt component index 0..6 (`xx yy zz yz xz xy`; 2D uses 0, 1, 5).
    Stress(u8),
    /// Known total force of a boundary: component 0..N_sd, or 3 for the normal component of a
    /// smooth boundary.
    BoundaryTotal(u8),
}

impl RowKind {
    /// Whether this is a grain's force or moment balance: physics, which the hard-equilibrium
    /// estimators enforce exactly. Stress rows and known boundary totals are measurements (a load
    /// cell has errors too, and the totals of all walls are redundant with the grains' balances:
    /// as hard constraints they would be slightly inconsistent), so they enter the misfit.
    pub fn is_equilibrium(self) -> bool {
        matches!(self, RowKind::Force(_) | RowKind::Moment(_))
    }
}

/// One row: its kind and the grain (or boundary) it belongs to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct RowInfo {
    /// What it expresses.
    pub kind: RowKind,
    /// The grain (dense index), or the boundary for [`RowKind::BoundaryTotal`].
    pub owner: usize,
}

/// What an unknown is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum UnknownKind {
    /// Cartesian component 0..N_sd of the force on `grain_a`.
    Component(u8),
    /// Signed magnitude λ along the outward normal of a smooth boundary (`f = λ n_B`, λ < 0 in
    /// compression).
    Normal,
}

/// One unknown: its contact and kind.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Unknown {
    /// Dense contact index.
    pub contact: usize,
    /// What it is.
    pub kind: UnknownKind,
}

/// Structural counts of a system (Sect. 3 of the paper).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Counts {
    /// `N_sd`.
    pub dim: usize,
    /// Grains, `N_p`.
    pub grains: usize,
    /// Grains with no contact (rattlers): they contribute no rows.
    pub rattlers: usize,
    /// Grains with a measured stress.
    pub measured: usize,
    /// Contacts, `N_c` (grain–grain and boundary).
    pub contacts: usize,
    /// Grain–grain contacts.
    pub grain_contacts: usize,
    /// Boundary contacts.
    pub boundary_contacts: usize,
    /// Prescribed force components (moved to the right-hand side).
    pub prescribed: usize,
    /// Unknowns, `N_u`.
    pub unknowns: usize,
    /// Equations (rows).
    pub equations: usize,
    /// Force and moment balance rows among them.
    pub equilibrium_rows: usize,
}

impl Counts {
    /// `N_c / N_p`.
    pub fn contacts_per_grain(&self) -> f64 {
        self.contacts as f64 / self.grains.max(1) as f64
    }
    /// The paper's bound on `N_c / N_p` for more equations than unknowns: `N_sd + 1`.
    pub fn bound(&self) -> f64 {
        (self.dim + 1) as f64
    }
    /// Whether the necessary condition for uniqueness holds (unknowns ≤ equations).
    pub fn determined_by_count(&self) -> bool {
        self.unknowns <= self.equations
    }
}

/// Assembly options.
#[derive(Debug, Clone, Copy, Default)]
pub struct AssembleParams {
    /// Force scale `F` in N; `None` = from the data (median of `‖σ_p‖ V_p / L_p`, rounded to a
    /// power of two).
    pub force_scale: Option<f64>,
    /// [`System::weight_std`] (scaled units of a system with the same force scale); `None` = the
    /// median measured row std. A re-solve of the same fabric that drops some grains' stresses
    /// keeps the first solve's, so that every row it keeps has the same weight.
    pub weight_std: Option<f64>,
}

/// The assembled, scaled system.
#[derive(Debug, Clone)]
pub struct System {
    /// 2D or 3D.
    pub dim: Dim,
    /// `K`, scaled: rows divided by [`System::row_scale`], unknowns in units of [`System::force_scale`].
    pub k: SparseColMat<usize, f64>,
    /// `b`, scaled like the rows.
    pub b: Vec<f64>,
    /// Row descriptions.
    pub rows: Vec<RowInfo>,
    /// Unknown descriptions (contact-major).
    pub unknowns: Vec<Unknown>,
    /// Physical row = scaled row × `row_scale` (N for force rows, N·m for moment and stress rows).
    pub row_scale: Vec<f64>,
    /// Standard deviation of each row's right-hand side in scaled units, where measured (stress rows
    /// of grains with a `std`).
    pub row_std: Vec<Option<f64>>,
    /// Per grain, the shape of its stress-noise covariance where its components are correlated
    /// ([`GrainStresses::noise_shape`]; empty if no grain has one): the fit statistics'
    /// `Cov(σ_p) = std_p² · shape`.
    pub noise_shape: Vec<Option<Box<crate::fabric::NoiseShape>>>,
    /// `F`, N.
    pub force_scale: f64,
    /// The row std that weighs 1 under [`crate::solve::Weighting::Measurement`] (scaled units):
    /// the median of [`System::row_std`] unless [`AssembleParams::weight_std`] set it; `None` if
    /// no row has a std.
    pub weight_std: Option<f64>,
    /// First unknown of each contact and how many it has (0 if fully prescribed).
    pub contact_unknowns: Vec<(usize, u8)>,
    /// The direction each unknown acts along, in N per scaled unit (unit vector × `F`).
    pub directions: Vec<Vec3>,
    /// The prescribed part of each contact force (N).
    pub prescribed_force: Vec<Vec3>,
    /// Mean lever arm `L_p` of each grain (m; 0 for rattlers).
    pub lever: Vec<f64>,
    /// First row of each grain's block (`usize::MAX` for rattlers).
    pub grain_row: Vec<usize>,
    /// Structural counts.
    pub counts: Counts,
    /// The contacts with unknowns in a fill-reducing order for sparse factorisations (nested
    /// dissection by grains, [`crate::solve::ordering::contact_order`]);
    /// [`System::fill_permutation`] and [`System::kkt_permutation`] give it by unknown.
    pub fill_order: std::sync::Arc<crate::solve::ordering::FillOrder>,
}

impl System {
    /// [`System::fill_order`] by unknown: `perm[new] = old`, a permutation of all the unknowns.
    pub fn fill_permutation(&self) -> Vec<usize> {
        let mut perm = Vec::with_capacity(self.unknowns.len());
        for &c in self.fill_order.contacts.iter() {
            let (first, n) = self.contact_unknowns[c as usize];
            perm.extend(first..first + n as usize);
        }
        perm
    }

    /// [`System::fill_order`] for the KKT system `[[H, K_eᵀ], [K_e, ·]]` of the unknowns and the
    /// multipliers of the rows `eq_rows` (multiplier `i` of row `eq_rows[i]`, numbered after the
    /// unknowns): each grain's multipliers just before the first contact of its part of the
    /// dissection, those of other rows last. `perm[new] = old`.
    pub fn kkt_permutation(&self, eq_rows: &[usize]) -> Vec<usize> {
        let n = self.unknowns.len();
        let order = &self.fill_order;
        let ng = order.grain_start.len();
        let nc = order.contacts.len();
        // Balance rows are grains' (their owner); any other row goes last.
        let slot = |i: usize| {
            let r = self.rows[eq_rows[i]];
            if r.kind.is_equilibrium() && r.owner < ng { (order.grain_start[r.owner] as usize).min(nc) } else { nc }
        };
        // The multipliers by slot (a counting sort, stable).
        let mut at = vec![0usize; nc + 2];
        for i in 0..eq_rows.len() {
            at[slot(i) + 1] += 1;
        }
        for k in 1..at.len() {
            at[k] += at[k - 1];
        }
        let mut mult = vec![0usize; eq_rows.len()];
        for i in 0..eq_rows.len() {
            let s = slot(i);
            mult[at[s]] = n + i;
            at[s] += 1;
        }
        // `at[k]` is now the end of slot k's multipliers.
        let mut perm = Vec::with_capacity(n + eq_rows.len());
        let mut m = 0;
        for (k, &c) in order.contacts.iter().enumerate() {
            perm.extend_from_slice(&mult[m..at[k]]);
            m = at[k];
            let (first, cnt) = self.contact_unknowns[c as usize];
            perm.extend(first..first + cnt as usize);
        }
        perm.extend_from_slice(&mult[m..]);
        perm
    }

    /// The contact forces (N, on `grain_a`) for a scaled solution `x`: the prescribed parts plus
    /// the unknowns along their directions.
    pub fn forces(&self, x: &[f64]) -> Vec<Vec3> {
        self.contact_unknowns
            .iter()
            .enumerate()
            .map(|(c, &(first, n))| {
                let mut f = self.prescribed_force[c];
                for j in first..first + n as usize {
                    f += self.directions[j] * x[j];
                }
                f
            })
            .collect()
    }

    /// The scaled unknowns that reproduce contact forces `f` (N) — the inverse of
    /// [`System::forces`] on the unknown components (a smooth-boundary force is projected on its
    /// normal).
    pub fn unknowns_of(&self, f: &[Vec3]) -> Vec<f64> {
        let mut x = vec![0.0; self.unknowns.len()];
        for (c, &(first, n)) in self.contact_unknowns.iter().enumerate() {
            for j in first..first + n as usize {
                let d = self.directions[j];
                x[j] = (f[c] - self.prescribed_force[c]).dot(&d) / d.norm_squared();
            }
        }
        x
    }

    /// `K x` in scaled units.
    pub fn apply(&self, x: &[f64]) -> Vec<f64> {
        let mut y = vec![0.0; self.k.nrows()];
        let k = self.k.as_ref();
        let (cp, ri, v) = (k.symbolic().col_ptr(), k.symbolic().row_idx(), k.val());
        for j in 0..k.ncols() {
            let xj = x[j];
            if xj != 0.0 {
                for p in cp[j]..cp[j + 1] {
                    y[ri[p]] += v[p] * xj;
                }
            }
        }
        y
    }

    /// `Kᵀ y` in scaled units.
    pub fn apply_transpose(&self, y: &[f64]) -> Vec<f64> {
        let k = self.k.as_ref();
        let (cp, ri, v) = (k.symbolic().col_ptr(), k.symbolic().row_idx(), k.val());
        (0..k.ncols())
            .map(|j| (cp[j]..cp[j + 1]).map(|p| v[p] * y[ri[p]]).sum())
            .collect()
    }

    /// Indices of the balance rows (enforced exactly by the constrained estimators) and of the
    /// measured rows (stresses, boundary totals).
    pub fn split_rows(&self) -> (Vec<usize>, Vec<usize>) {
        (0..self.rows.len()).partition(|&i| self.rows[i].kind.is_equilibrium())
    }
}

/// Rows of one grain block, in order: the block layout for `dim`.
fn block_layout(dim: Dim, measured: bool) -> &'static [RowKind] {
    use RowKind::*;
    match (dim, measured) {
        (Dim::Three, true) => &[Force(0), Force(1), Force(2), Moment(0), Moment(1), Moment(2), Stress(0), Stress(1), Stress(2), Stress(3), Stress(4), Stress(5)],
        (Dim::Three, false) => &[Force(0), Force(1), Force(2), Moment(0), Moment(1), Moment(2)],
        (Dim::Two, true) => &[Force(0), Force(1), Moment(2), Stress(0), Stress(1), Stress(5)],
        (Dim::Two, false) => &[Force(0), Force(1), Moment(2)],
    }
}

/// The row of a grain block for force direction `d` at lever arm `l` (unscaled): force, moment
/// `l × d` and stress `sym(d ⊗ l)` entries (METHOD.md's 12×3 block times `d`).
pub(crate) fn block_entry(kind: RowKind, l: &Vec3, d: &Vec3) -> f64 {
    match kind {
        RowKind::Force(k) => d[k as usize],
        RowKind::Moment(k) => l.cross(d)[k as usize],
        RowKind::Stress(v) => {
            let (i, j) = crate::tensor::VOIGT[v as usize];
            0.5 * (d[i] * l[j] + d[j] * l[i])
        }
        RowKind::BoundaryTotal(_) => 0.0,
    }
}

/// Whether the entry of `kind` for a force along axis `k` is structurally non-zero.
fn structural(kind: RowKind, axis: usize) -> bool {
    match kind {
        RowKind::Force(k) => k as usize == axis,
        RowKind::Moment(k) => k as usize != axis,
        RowKind::Stress(v) => {
            let (i, j) = crate::tensor::VOIGT[v as usize];
            i == axis || j == axis
        }
        RowKind::BoundaryTotal(_) => false,
    }
}

/// Assembles `K f = b` for `fabric` and the measured `stresses` (Eqs. 6–10), in O(nnz).
pub fn assemble(fabric: &Fabric, stresses: &GrainStresses, params: &AssembleParams) -> System {
    let dim = fabric.dim;
    let nsd = dim.n();
    let ng = fabric.grains.len();
    let nc = fabric.contacts.len();

    // Contacts of each grain, and lever arms.
    let mut per_grain: Vec<Vec<usize>> = vec![Vec::new(); ng];
    for (ci, c) in fabric.contacts.iter().enumerate() {
        per_grain[c.a].push(ci);
        if let Partner::Grain(b) = c.b {
            per_grain[b].push(ci);
        }
    }
    let lever: Vec<f64> = (0..ng)
        .map(|p| {
            let cs = &per_grain[p];
            if cs.is_empty() {
                return 0.0;
            }
            let s: f64 = cs.iter().map(|&ci| (fabric.contacts[ci].point - fabric.grains[p].centroid).norm()).sum();
            let m = s / cs.len() as f64;
            if m > 0.0 { m } else { fabric.grains[p].volume.powf(1.0 / 3.0) }
        })
        .collect();

    let force_scale = params.force_scale.unwrap_or_else(|| default_force_scale(fabric, stresses, &lever));

    // Rows.
    let mut rows = Vec::new();
    let mut row_scale = Vec::new();
    let mut row_std = Vec::new();
    let mut b = Vec::new();
    let mut grain_row = vec![usize::MAX; ng];
    let mut counts = Counts { dim: nsd, grains: ng, contacts: nc, ..Default::default() };
    for p in 0..ng {
        let measured = stresses.stress[p].is_some();
        if measured {
            counts.measured += 1;
        }
        if per_grain[p].is_empty() {
            counts.rattlers += 1;
            continue;
        }
        grain_row[p] = rows.len();
        let g = &fabric.grains[p];
        for &kind in block_layout(dim, measured) {
            let (scale, rhs, std) = match kind {
                RowKind::Force(_) => (force_scale, 0.0, None),
                RowKind::Moment(_) => (force_scale * lever[p], 0.0, None),
                RowKind::Stress(v) => {
                    let s = stresses.stress[p].expect("measured").voigt()[v as usize];
                    let sc = force_scale * lever[p];
                    (sc, g.volume * s, stresses.std[p].map(|sd| g.volume * sd / sc))
                }
                RowKind::BoundaryTotal(_) => unreachable!(),
            };
            rows.push(RowInfo { kind, owner: p });
            row_scale.push(scale);
            row_std.push(std);
            b.push(rhs / scale);
        }
    }
    let mut boundary_row = vec![usize::MAX; fabric.boundaries.len()];
    for (bi, bd) in fabric.boundaries.iter().enumerate() {
        let Some(total) = bd.total_force else { continue };
        boundary_row[bi] = rows.len();
        if bd.smooth {
            rows.push(RowInfo { kind: RowKind::BoundaryTotal(3), owner: bi });
            row_scale.push(force_scale);
            row_std.push(None);
            b.push(total.dot(&bd.normal) / force_scale);
        } else {
            for k in 0..nsd {
                rows.push(RowInfo { kind: RowKind::BoundaryTotal(k as u8), owner: bi });
                row_scale.push(force_scale);
                row_std.push(None);
                b.push(total[k] / force_scale);
            }
        }
    }
    counts.equations = rows.len();
    counts.equilibrium_rows = rows.iter().filter(|r| r.kind.is_equilibrium()).count();

    // Unknowns and columns, contact by contact.
    let mut unknowns = Vec::new();
    let mut directions = Vec::new();
    let mut contact_unknowns = Vec::with_capacity(nc);
    let mut prescribed_force = Vec::with_capacity(nc);
    let mut col_ptr = vec![0usize];
    let mut row_idx = Vec::new();
    let mut vals = Vec::new();
    let axes = [Vec3::x(), Vec3::y(), Vec3::z()];

    for (ci, c) in fabric.contacts.iter().enumerate() {
        let (smooth, bnormal, bidx) = match c.b {
            Partner::Boundary(bi) => {
                counts.boundary_contacts += 1;
                let bd = &fabric.boundaries[bi];
                (bd.smooth, bd.normal, Some(bi))
            }
            Partner::Grain(_) => {
                counts.grain_contacts += 1;
                (false, Vec3::zeros(), None)
            }
        };
        let mut pf = Vec3::zeros();
        for k in 0..nsd {
            if let Some(v) = c.prescribed[k] {
                pf[k] = v;
                counts.prescribed += 1;
            }
        }
        prescribed_force.push(pf);

        // Directions of this contact's unknowns, with the axes they structurally touch.
        let mut dirs: Vec<(UnknownKind, Vec3, [bool; 3])> = Vec::new();
        if smooth {
            if !c.has_prescribed() {
                let mut touch = [false; 3];
                for k in 0..nsd {
                    touch[k] = bnormal[k] != 0.0;
                }
                dirs.push((UnknownKind::Normal, bnormal, touch));
            }
        } else {
            for k in 0..nsd {
                if c.prescribed[k].is_none() {
                    let mut touch = [false; 3];
                    touch[k] = true;
                    dirs.push((UnknownKind::Component(k as u8), axes[k], touch));
                }
            }
        }
        contact_unknowns.push((unknowns.len(), dirs.len() as u8));

        // The grains this contact acts on, in row order, with their signs.
        let mut sides: Vec<(usize, f64)> = vec![(c.a, 1.0)];
        if let Partner::Grain(gb) = c.b {
            sides.push((gb, -1.0));
        }
        sides.sort_by_key(|&(p, _)| grain_row[p]);

        // Prescribed components move to the right-hand side (Eq. 8).
        if pf != Vec3::zeros() {
            for &(p, s) in &sides {
                let r0 = grain_row[p];
                let l = c.point - fabric.grains[p].centroid;
                for (off, &kind) in block_layout(dim, stresses.stress[p].is_some()).iter().enumerate() {
                    b[r0 + off] -= s * block_entry(kind, &l, &pf) / row_scale[r0 + off];
                }
            }
            if let Some(bi) = bidx {
                let r0 = boundary_row[bi];
                if r0 != usize::MAX {
                    if fabric.boundaries[bi].smooth {
                        b[r0] -= pf.dot(&bnormal) / force_scale;
                    } else {
                        for k in 0..nsd {
                            b[r0 + k] -= pf[k] / force_scale;
                        }
                    }
                }
            }
        }

        for (kind, d, touch) in dirs {
            unknowns.push(Unknown { contact: ci, kind });
            directions.push(d * force_scale);
            // Grain rows and boundary rows, in increasing row order (boundary rows come last).
            for &(p, s) in &sides {
                let r0 = grain_row[p];
                let l = c.point - fabric.grains[p].centroid;
                for (off, &rk) in block_layout(dim, stresses.stress[p].is_some()).iter().enumerate() {
                    if (0..3).any(|a| touch[a] && structural(rk, a)) {
                        row_idx.push(r0 + off);
                        vals.push(s * block_entry(rk, &l, &d) * force_scale / row_scale[r0 + off]);
                    }
                }
            }
            if let Some(bi) = bidx {
                let r0 = boundary_row[bi];
                if r0 != usize::MAX {
                    if fabric.boundaries[bi].smooth {
                        row_idx.push(r0);
                        vals.push(d.dot(&bnormal));
                    } else {
                        for k in 0..nsd {
                            if touch[k] {
                                row_idx.push(r0 + k);
                                vals.push(d[k]);
                            }
                        }
                    }
                }
            }
            col_ptr.push(row_idx.len());
        }
    }
    counts.unknowns = unknowns.len();
    let nrows = rows.len();
    let ncols = unknowns.len();
    let symbolic = SymbolicSparseColMat::new_checked(nrows, ncols, col_ptr, None, row_idx);
    let k = SparseColMat::new(symbolic, vals);
    let weight_std = params.weight_std.or_else(|| crate::fabric::median(&mut row_std.iter().flatten().copied().collect::<Vec<f64>>()));
    // A shape counts only with the std it shapes.
    let noise_shape = if stresses.noise_shape.iter().any(Option::is_some) {
        (0..ng).map(|p| if stresses.std[p].is_some() && stresses.stress[p].is_some() { stresses.noise_shape.get(p).cloned().flatten() } else { None }).collect()
    } else {
        Vec::new()
    };
    let mut totalled = vec![false; fabric.boundaries.len()];
    for r in rows.iter().filter(|r| matches!(r.kind, RowKind::BoundaryTotal(_))) {
        totalled[r.owner] = true;
    }
    let fill_order = std::sync::Arc::new(crate::solve::ordering::contact_order(fabric, |c| contact_unknowns[c].1 > 0, |b| totalled[b]));
    System {
        dim,
        k,
        b,
        rows,
        unknowns,
        row_scale,
        row_std,
        noise_shape,
        force_scale,
        weight_std,
        contact_unknowns,
        directions,
        prescribed_force,
        lever,
        grain_row,
        counts,
        fill_order,
    }
}

/// Median over measured grains of `‖σ_p‖ V_p / L_p` (the size of the forces that balance such a
/// stress); else the largest known boundary total or prescribed force; else 1 N. Rounded to the
/// nearest power of two (as LAPACK's equilibration scales by powers of the radix), so that the
/// scaling is exact: two increments with the same fabric and stds then assemble bit-identical
/// `K` and weights whatever their stresses, and share one factorisation
/// ([`crate::solve::reuse`]), and the scaled solve is exactly the unscaled one times `2⁻ᵏ`.
fn default_force_scale(fabric: &Fabric, stresses: &GrainStresses, lever: &[f64]) -> f64 {
    power_of_two(median_force(fabric, stresses, lever))
}

/// The power of two nearest to `x` (in the log), for a positive finite `x`; else 1.
fn power_of_two(x: f64) -> f64 {
    if !(x > 0.0 && x.is_finite()) {
        return 1.0;
    }
    // Within the normal range, where 2^k is exact and its reciprocal too.
    2f64.powi((x.log2().round() as i32).clamp(-1000, 1000))
}

fn median_force(fabric: &Fabric, stresses: &GrainStresses, lever: &[f64]) -> f64 {
    let mut v: Vec<f64> = (0..fabric.grains.len())
        .filter_map(|p| {
            let s = stresses.stress[p]?;
            (lever[p] > 0.0).then(|| s.norm() * fabric.grains[p].volume / lever[p])
        })
        .filter(|x| *x > 0.0 && x.is_finite())
        .collect();
    if let Some(m) = crate::fabric::median(&mut v) {
        return m;
    }
    let known = fabric
        .boundaries
        .iter()
        .filter_map(|b| b.total_force.map(|f| f.norm()))
        .chain(fabric.contacts.iter().map(|c| c.prescribed.iter().flatten().map(|x| x.abs()).fold(0.0, f64::max)))
        .fold(0.0, f64::max);
    if known > 0.0 { known } else { 1.0 }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fabric::{Boundary, ContactId, ContactRecord, FabricSources, Grain, GrainId, PartnerRef};
    use crate::tensor::{Mat3, Stress};

    /// Two grains in contact along x, one of them on a smooth wall at x = 0.
    fn two_grains() -> Fabric {
        let grains = vec![
            Grain { id: GrainId(1), centroid: Vec3::new(1.0, 0.0, 0.0), volume: 4.0 },
            Grain { id: GrainId(2), centroid: Vec3::new(3.0, 0.0, 0.0), volume: 4.0 },
        ];
        let contacts = vec![
            ContactRecord { id: ContactId(0), grain_a: GrainId(1), grain_b: PartnerRef::Grain(GrainId(2)), point: Vec3::new(2.0, 0.0, 0.0), normal: Some(Vec3::x()), area: None, prescribed: [None; 3], line: None },
            ContactRecord { id: ContactId(1), grain_a: GrainId(1), grain_b: PartnerRef::Boundary("xmin".into()), point: Vec3::new(0.0, 0.0, 0.0), normal: None, area: None, prescribed: [None; 3], line: None },
            ContactRecord { id: ContactId(2), grain_a: GrainId(2), grain_b: PartnerRef::Boundary("xmax".into()), point: Vec3::new(4.0, 0.0, 0.0), normal: None, area: None, prescribed: [Some(-2.0), Some(0.0), Some(0.0)], line: None },
        ];
        let boundaries = vec![
            Boundary { name: "xmin".into(), normal: -Vec3::x(), smooth: true, total_force: Some(Vec3::new(2.0, 0.0, 0.0)), area: None },
            Boundary { name: "xmax".into(), normal: Vec3::x(), smooth: true, total_force: None, area: None },
        ];
        Fabric::new(Dim::Three, grains, contacts, boundaries, &FabricSources::generated()).unwrap()
    }

    #[test]
    fn counts_and_exact_solution_satisfy_the_system() {
        let f = two_grains();
        // A chain compressed by 2 N: on grain 1 the wall pushes +x, grain 2 pushes −x.
        let truth = [Vec3::new(-2.0, 0.0, 0.0), Vec3::new(2.0, 0.0, 0.0), Vec3::new(-2.0, 0.0, 0.0)];
        // Eq. 5 stresses: grain 1: Σ sym(f ⊗ l) / V with l = (+1,0,0) and (−1,0,0).
        let s1 = (truth[0] * Vec3::new(1.0, 0.0, 0.0).transpose() + truth[1] * Vec3::new(-1.0, 0.0, 0.0).transpose()) / 4.0;
        let s2 = (-truth[0] * Vec3::new(-1.0, 0.0, 0.0).transpose() + truth[2] * Vec3::new(1.0, 0.0, 0.0).transpose()) / 4.0;
        let st = GrainStresses::from_stresses(vec![Stress(s1), Stress(s2)]);
        let sys = assemble(&f, &st, &AssembleParams::default());
        // 3 unknowns for the grain contact, 1 for the free smooth wall contact, 0 for the prescribed.
        assert_eq!(sys.counts.unknowns, 4);
        assert_eq!(sys.counts.equations, 2 * 12 + 1);
        assert_eq!(sys.counts.prescribed, 3);
        let x = sys.unknowns_of(&truth);
        let r: Vec<f64> = sys.apply(&x).iter().zip(&sys.b).map(|(a, b)| a - b).collect();
        assert!(r.iter().all(|v| v.abs() < 1e-14), "{r:?}");
        let back = sys.forces(&x);
        for (a, b) in back.iter().zip(&truth) {
            assert!((a - b).norm() < 1e-14);
        }
        // A wrong force does not satisfy it.
        let mut bad = truth;
        bad[0].y = 0.1;
        let x = sys.unknowns_of(&bad);
        let r: f64 = sys.apply(&x).iter().zip(&sys.b).map(|(a, b)| (a - b).abs()).sum();
        assert!(r > 1e-3);
    }

    #[test]
    fn block_matches_method_table() {
        // METHOD.md's 12×3 block for l = (l1, l2, l3), checked entry by entry.
        let l = Vec3::new(0.3, -0.7, 1.1);
        let (l1, l2, l3) = (l.x, l.y, l.z);
        let expect = [
            [1.0, 0.0, 0.0],
            [0.0, 1.0, 0.0],
            [0.0, 0.0, 1.0],
            [0.0, -l3, l2],
            [l3, 0.0, -l1],
            [-l2, l1, 0.0],
            [l1, 0.0, 0.0],
            [0.0, l2, 0.0],
            [0.0, 0.0, l3],
            [0.0, l3 / 2.0, l2 / 2.0],
            [l3 / 2.0, 0.0, l1 / 2.0],
            [l2 / 2.0, l1 / 2.0, 0.0],
        ];
        let layout = block_layout(Dim::Three, true);
        let axes = [Vec3::x(), Vec3::y(), Vec3::z()];
        for (r, &kind) in layout.iter().enumerate() {
            for a in 0..3 {
                assert_eq!(block_entry(kind, &l, &axes[a]), expect[r][a], "row {r} col {a}");
                assert_eq!(structural(kind, a), expect[r][a] != 0.0, "row {r} col {a}");
            }
        }
    }

    #[test]
    fn the_force_scale_is_a_power_of_two_and_the_scaled_system_does_not_depend_on_the_stresses() {
        // Two increments on one fabric with the same std, stresses 3.7× apart (and not
        // proportional): bit-identical K and weights, so one factorisation serves both.
        let f = two_grains();
        let s1 = Mat3::new(-2.0, 0.1, 0.0, 0.1, -0.5, 0.0, 0.0, 0.0, -0.3);
        let s2 = Mat3::new(-7.4, -0.2, 0.05, -0.2, -1.1, 0.0, 0.05, 0.0, -2.3);
        let mut a = GrainStresses::from_stresses(vec![Stress(s1), Stress(s1 * 0.9)]);
        let mut b = GrainStresses::from_stresses(vec![Stress(s2), Stress(s2 * 1.3)]);
        a.std = vec![Some(0.01), Some(0.02)];
        b.std = a.std.clone();
        let (sa, sb) = (assemble(&f, &a, &AssembleParams::default()), assemble(&f, &b, &AssembleParams::default()));
        for s in [&sa, &sb] {
            assert_eq!(s.force_scale, 2f64.powi(s.force_scale.log2().round() as i32), "{}", s.force_scale);
        }
        assert_ne!(sa.force_scale, sb.force_scale);
        let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(sa.k.val()), bits(sb.k.val()));
        let (wa, wb) = (crate::solve::row_weights(&sa, crate::solve::Weighting::Measurement), crate::solve::row_weights(&sb, crate::solve::Weighting::Measurement));
        assert_eq!(bits(&wa), bits(&wb));
        assert!(wa.iter().any(|&w| w != 1.0), "the stds weigh the rows: {wa:?}");
        assert_eq!(power_of_two(0.0), 1.0);
        assert_eq!(power_of_two(f64::NAN), 1.0);
        assert_eq!(power_of_two(3.0), 4.0);
        assert_eq!(power_of_two(2.8), 2.0);
    }
}
