//! The physically admissible estimator by ADMM over grains (consensus ADMM): no factorisation and
//! no global solve, so that one iteration costs a few dense products per grain.
//!
//! The problem is [`super::admm`]'s: `min ½‖W_s(K_s x − b_s)‖² + ½τ‖x‖²` subject to
//! `K_e x = b_e` and every contact force in its cone. Each *node* (a grain, or a boundary with a
//! known total) keeps its own copy `y_p` of the unknowns its rows touch; a contact's unknowns are
//! shared by its two grains (or its grain and its boundary's node). The problem is then
//!
//! `min Σ_p [½‖A_p y_p − c_p‖² + ι{E_p y_p = e_p}] + Σ_c [½τ‖z_c‖² + ι_𝒦(z_c)]`  s.t. `y_p = z` on
//! the unknowns of `p`,
//!
//! with `A_p, c_p` the node's weighted stress rows (Eq. 5 of Andrade & Avila 2011) or boundary
//! totals and `E_p, e_p` its force and moment balance (Eqs. 1–2; METHOD.md, "The 12 equations of
//! grain p"). With penalty `ρ`, relaxation
//! `α` and scaled duals `u_p`, one iteration is (Boyd et al. 2011, §7.1):
//! 1. per node, `y_p ← argmin ½‖A_p y − c_p‖² + ½ρ‖y − z + u_p‖²` over `E_p y = e_p`: a small
//!    dense problem whose solution is affine in `z − u_p` (`y = g_p + ρ G_p (z − u_p)`, with
//!    `G_p = Z(ZᵀA_pᵀA_pZ + ρI)⁻¹Zᵀ` over an orthonormal basis `Z` of the null space of `E_p`),
//!    so every grain is in balance with its own copy at every iterate;
//! 2. per contact, `z_c ← Π_𝒦(ρ Σ_p (ŷ_p + u_p) / (ρ n_c + τ))` with `ŷ = α y + (1 − α) z` and
//!    `n_c` copies: the closed-form projection onto the contact's cone (a circular cone of
//!    half-angle `atan μ` about the compressive normal; a half-space without friction; a ray when
//!    frictionless; `λ ≤ 0` on a smooth boundary);
//! 3. `u_p ← u_p + ŷ_p − z`.
//!
//! At convergence the copies agree, so `z` keeps every cone exactly and balances every grain to
//! the primal residual: `K_e z − b_e = E_p (z − y_p)` grain by grain. It stops when the primal
//! residual `‖y − z‖∞` and the dual residual `ρ‖z_k − z_{k−1}‖∞` are below `ε_abs + ε_rel·scale`;
//! `ρ` is rebalanced from their ratio (the per-node matrices are rebuilt, in parallel). [`solve`]
//! then balances the answer exactly ([`super::polish`]): the smallest correction along each
//! contact's admissible moves, so that every grain is in balance to round-off and every cone holds.
//!
//! Applies when every contact's unknowns are its Cartesian components (or a smooth boundary's
//! normal magnitude) with no prescribed part, or it has none (every component prescribed to
//! zero, an open contact): then each cone is closed-form in the unknowns. Otherwise [`prepare`]
//! returns `None` and [`super::admm`] (the projector ADMM) is used.
//!
//! Internal order: nodes follow the Morton (Z-order) curve of their grains' centroids and contacts
//! their earliest grain, so that what a node gathers and what it shares with its neighbours are
//! near in memory whatever the order of the input (CT labels, generated packings); the answer is
//! returned in the system's order. At 10⁵ grains in a random order this made an iteration 1.4×
//! faster (docs/benchmarks.md, "Session 12").
//!
//! Plain, its iteration count grows with the packing's diameter (information crosses one contact
//! per iteration) and with how loosely the grains are held (contacts prescribed open). Anderson
//! acceleration between rounds of steps ([`Consensus::solve`]) removes most of those slow
//! packing-wide modes: 6–10× fewer iterations on 10³–10⁴ grains (docs/benchmarks.md,
//! "Session 7").

use nalgebra::{DMatrix, DVector};
use rayon::prelude::*;

use super::admm::{AdmmOutput, AdmmParams};
use super::sparse::{occurrences, Csr};
use super::SolveError;
use crate::assemble::{RowKind, System, UnknownKind};
use crate::fabric::{Dim, Fabric, Partner};

/// A contact's admissible set in its own unknowns (closed-form projections).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ContactCone {
    /// No unknowns.
    Empty,
    /// Smooth boundary: the normal magnitude `λ ≤ 0` (compression).
    NonPositive,
    /// Coulomb: `|f − (f·a)a| ≤ μ f·a`, `a = −n` the compressive normal (unit, first `dim` entries).
    Circular {
        /// Compressive normal.
        a: [f64; 3],
        /// Friction coefficient.
        mu: f64,
    },
    /// No tension: `f·a ≥ 0`.
    HalfSpace {
        /// Compressive normal.
        a: [f64; 3],
    },
    /// Frictionless: `f = λa`, `λ ≥ 0`.
    Ray {
        /// Compressive normal.
        a: [f64; 3],
    },
}

impl ContactCone {
    /// Projects `v` (the contact's unknowns) onto the set, in place.
    pub fn project(&self, v: &mut [f64]) {
        match *self {
            ContactCone::Empty => {}
            ContactCone::NonPositive => v[0] = v[0].min(0.0),
            ContactCone::HalfSpace { a } => {
                let s = dotn(&a, v);
                if s < 0.0 {
                    v.iter_mut().zip(a).for_each(|(x, a)| *x -= s * a);
                }
            }
            ContactCone::Ray { a } => {
                let s = dotn(&a, v).max(0.0);
                v.iter_mut().zip(a).for_each(|(x, a)| *x = s * a);
            }
            ContactCone::Circular { a, mu } => {
                let s = dotn(&a, v);
                let mut t = [0.0; 3];
                for (k, x) in v.iter().enumerate() {
                    t[k] = x - s * a[k];
                }
                let tn = t.iter().map(|x| x * x).sum::<f64>().sqrt();
                if tn <= mu * s {
                    // inside
                } else if mu * tn <= -s {
                    // in the polar cone: the apex is nearest
                    v.iter_mut().for_each(|x| *x = 0.0);
                } else {
                    // onto the generator through t: ((s + μ|t|)/(1 + μ²)) (a + μ t/|t|)
                    let c = (s + mu * tn) / (1.0 + mu * mu);
                    for (k, x) in v.iter_mut().enumerate() {
                        *x = c * (a[k] + mu * t[k] / tn);
                    }
                }
            }
        }
    }
}

fn dotn(a: &[f64; 3], v: &[f64]) -> f64 {
    v.iter().zip(a).map(|(x, a)| x * a).sum()
}

/// The closed-form cone of every contact, or `None` if some contact's unknowns are not its plain
/// Cartesian components (prescribed parts) or lack a normal.
pub fn contact_cones(sys: &System, fabric: &Fabric, friction: Option<f64>) -> Result<Option<Vec<ContactCone>>, SolveError> {
    let nd = match sys.dim {
        Dim::Three => 3,
        Dim::Two => 2,
    };
    let fs = sys.force_scale;
    let mut cones = Vec::with_capacity(fabric.contacts.len());
    let mut missing = Vec::new();
    for (ci, c) in fabric.contacts.iter().enumerate() {
        let (first, nu) = sys.contact_unknowns[ci];
        if nu == 0 {
            cones.push(ContactCone::Empty);
            continue;
        }
        if sys.prescribed_force[ci].norm() != 0.0 {
            return Ok(None);
        }
        if nu == 1 && sys.unknowns[first].kind == UnknownKind::Normal {
            cones.push(ContactCone::NonPositive);
            continue;
        }
        if nu as usize != nd {
            return Ok(None);
        }
        for k in 0..nd {
            let d = sys.directions[first + k] / fs;
            let plain = sys.unknowns[first + k].kind == UnknownKind::Component(k as u8) && (0..3).all(|i| (d[i] - if i == k { 1.0 } else { 0.0 }).abs() <= 1e-14);
            if !plain {
                return Ok(None);
            }
        }
        let mut a = [0.0; 3];
        if let Some(n) = fabric.normal(c) {
            for k in 0..nd {
                a[k] = -n[k];
            }
        }
        let an = a.iter().map(|x| x * x).sum::<f64>().sqrt();
        if !(an > 0.0) {
            missing.push(ci);
            cones.push(ContactCone::Empty);
            continue;
        }
        a.iter_mut().for_each(|x| *x /= an);
        cones.push(match friction {
            None => ContactCone::HalfSpace { a },
            Some(mu) if mu == 0.0 => ContactCone::Ray { a },
            Some(mu) => ContactCone::Circular { a, mu },
        });
    }
    if let Some(&first) = missing.first() {
        return Err(SolveError::MissingNormals { method: "conic".into(), n: missing.len(), first: fabric.describe_contact(first) });
    }
    Ok(Some(cones))
}

/// One node's local problem, in the low-rank form of its update. With `Q` an orthonormal basis of
/// the range of `E_pᵀ`, `Z` one of its complement (the null space of `E_p`), `W = ZZᵀA_pᵀ`,
/// `B = A_pZ` and `S = (ρI + BBᵀ)⁻¹`, Woodbury's identity gives
/// `ρ G v = v − Q(Qᵀv) − W S Wᵀv` and `g = y₀ + ρ⁻¹ W (d − S BBᵀ d)` with `d = c − A_p y₀`:
/// O(n·(rank + rows)) per update, not O(n²).
struct Node {
    /// Unknowns of the node's copy (internal order), its slots `slot..slot + cols.len()`.
    cols: Vec<usize>,
    slot: usize,
    /// `[Q | W]` row by row (`n × WIDTH`, zero-padded): `Q` is `n × r`, `W` is `n × m`.
    qw: Vec<f64>,
    r: usize,
    m: usize,
    /// `BBᵀ = A_pW` and `S`, `m × m`.
    bbt: DMatrix<f64>,
    s: DMatrix<f64>,
    /// `d = c − A_p y₀`, `y₀ = E_p⁺ e_p` and `g`.
    d: DVector<f64>,
    y0: Vec<f64>,
    g: Vec<f64>,
}

impl Node {
    fn rebuild(&mut self, rho: f64) {
        let m = self.m;
        let mut a = self.bbt.clone();
        for i in 0..m {
            a[(i, i)] += rho;
        }
        // SPD for ρ > 0.
        self.s = a.cholesky().map(|c| c.inverse()).unwrap_or_else(|| DMatrix::zeros(m, m));
        let t = &self.d - &self.s * (&self.bbt * &self.d);
        let n = self.cols.len();
        self.g.copy_from_slice(&self.y0);
        for (i, gi) in self.g.iter_mut().enumerate().take(n) {
            let row = &self.qw[i * WIDTH + self.r..i * WIDTH + self.r + m];
            *gi += row.iter().zip(t.iter()).map(|(w, t)| w * t).sum::<f64>() / rho;
        }
    }

    /// `y ← g + ρ G v`, the node's minimiser for `v = z − u` (over the node's slots): with the
    /// rows `[Q | W]_i` stored together (`WIDTH` wide, zero-padded), one pass for the `r + m`
    /// products and one for `y = g + v − [Q | W] [Qᵀv ; S Wᵀv]`.
    fn update(&self, v: &[f64], y: &mut [f64]) {
        let mut c = [0.0f64; WIDTH];
        for (row, vi) in self.qw.chunks_exact(WIDTH).zip(v) {
            for k in 0..WIDTH {
                c[k] += row[k] * vi;
            }
        }
        let mut sc = [0.0f64; WIDTH];
        sc[..self.r].copy_from_slice(&c[..self.r]);
        for k in 0..self.m {
            sc[self.r + k] = (0..self.m).map(|l| self.s[(k, l)] * c[self.r + l]).sum();
        }
        for (((yi, row), vi), gi) in y.iter_mut().zip(self.qw.chunks_exact(WIDTH)).zip(v).zip(&self.g) {
            // A tree of partial sums: a running sum would chain 12 dependent additions per slot
            // (measured 1.6× slower per iteration at 10k grains).
            let p: [f64; WIDTH] = std::array::from_fn(|k| row[k] * sc[k]);
            let t = ((p[0] + p[1]) + (p[2] + p[3])) + ((p[4] + p[5]) + (p[6] + p[7])) + ((p[8] + p[9]) + (p[10] + p[11]));
            *yi = gi + vi - t;
        }
    }
}

/// Width of a node's `[Q | W]` rows: the rank of a grain's balance rows plus its measurement rows
/// (at most 6 + 6 in 3D; a boundary has at most 4 total rows and no balance rows).
const WIDTH: usize = 12;

/// The prepared consensus problem: nodes, slots and the per-contact cones.
pub struct Consensus {
    nodes: Vec<Node>,
    /// Node chunks `(first node, first slot)`, for parallel loops over disjoint slot ranges.
    chunks: Vec<(usize, usize)>,
    /// Global unknown of each slot.
    slot_col: Vec<usize>,
    /// Per unknown, its slots (CSR).
    col_ptr: Vec<usize>,
    col_slots: Vec<usize>,
    /// Every contact's cone, in the system's order...
    cones: Vec<ContactCone>,
    /// ...and in the internal order.
    int_cones: Vec<ContactCone>,
    /// Per contact in the internal order, its first (internal) unknown and their count.
    contact_unknowns: Vec<(usize, u8)>,
    /// Internal unknown `k` is the system's unknown `perm[k]`.
    perm: Vec<usize>,
    /// Contact chunks `(first contact, first unknown)`.
    cchunks: Vec<(usize, usize)>,
    n: usize,
    /// The objective's curvature scale (median diagonal of `K_sᵀW_s²K_s`).
    hbar: f64,
    /// `‖K_sᵀW_s²b_s‖∞`: a fixed scale of the dual residual.
    q_inf: f64,
}

const NODE_CHUNK: usize = 256;
const CONTACT_CHUNK: usize = 1024;

/// Builds the nodes' local problems, or `None` when the cones are not closed-form in the unknowns
/// (see the module doc).
pub fn prepare(sys: &System, fabric: &Fabric, w: &[f64], friction: Option<f64>) -> Result<Option<Consensus>, SolveError> {
    let Some(cones) = contact_cones(sys, fabric, friction)? else { return Ok(None) };
    let n = sys.unknowns.len();
    let csr = Csr::from_csc(sys.k.as_ref());
    // Group rows by node: grains (force, moment, stress rows) and boundaries with known totals.
    // Nodes in the Morton order of their grains' centroids (boundaries last), so that a node's
    // neighbours, and the unknowns it shares with them, are close in memory.
    let ngr = sys.grain_row.len();
    let rank = morton_ranks(fabric, ngr);
    let mut keyed: Vec<(usize, usize)> = (0..sys.rows.len())
        .map(|i| {
            let r = sys.rows[i];
            let key = match r.kind {
                RowKind::BoundaryTotal(_) => ngr + r.owner,
                _ => rank[r.owner],
            };
            (key, i)
        })
        .collect();
    keyed.sort_unstable();
    let mut groups: Vec<Vec<usize>> = Vec::new();
    let mut last = usize::MAX;
    for &(key, i) in &keyed {
        if key != last {
            groups.push(Vec::new());
            last = key;
        }
        groups.last_mut().expect("pushed").push(i);
    }
    // The misfit's gradient at zero, K_sᵀW_s²b_s, and its curvature diag(K_sᵀW_s²K_s).
    let (mut q, mut diag) = (vec![0.0; n], vec![0.0; n]);
    for (i, r) in sys.rows.iter().enumerate() {
        if !r.kind.is_equilibrium() {
            for p in csr.row_ptr[i]..csr.row_ptr[i + 1] {
                let a = csr.val[p] * w[i];
                q[csr.col[p]] += a * w[i] * sys.b[i];
                diag[csr.col[p]] += a * a;
            }
        }
    }
    let q_inf = q.iter().fold(0.0f64, |m, v| m.max(v.abs()));
    let mut d: Vec<f64> = diag.into_iter().filter(|d| *d > 0.0).collect();
    let hbar = if d.is_empty() {
        1.0
    } else {
        let k = d.len() / 2;
        *d.select_nth_unstable_by(k, f64::total_cmp).1
    };
    let mut nodes: Vec<Node> = groups
        .par_iter()
        .map(|rows| {
            let mut cols: Vec<usize> = rows.iter().flat_map(|&i| csr.col[csr.row_ptr[i]..csr.row_ptr[i + 1]].iter().copied()).collect();
            cols.sort_unstable();
            cols.dedup();
            let nl = cols.len();
            if nl == 0 {
                // Every force on it is prescribed (to zero): nothing to update.
                return Ok(None);
            }
            let local_of = |j: usize| cols.binary_search(&j).expect("a column of the node's rows");
            let (eq, ms): (Vec<usize>, Vec<usize>) = rows.iter().partition(|&&i| sys.rows[i].kind.is_equilibrium());
            let mut a = DMatrix::zeros(ms.len(), nl);
            let mut c = DVector::zeros(ms.len());
            for (r, &i) in ms.iter().enumerate() {
                for p in csr.row_ptr[i]..csr.row_ptr[i + 1] {
                    a[(r, local_of(csr.col[p]))] = csr.val[p] * w[i];
                }
                c[r] = sys.b[i] * w[i];
            }
            let (q, r, y0) = if eq.is_empty() {
                (DMatrix::zeros(nl, 0), 0, DVector::zeros(nl))
            } else {
                let mut e = DMatrix::zeros(eq.len(), nl);
                let mut be = DVector::zeros(eq.len());
                for (r, &i) in eq.iter().enumerate() {
                    for p in csr.row_ptr[i]..csr.row_ptr[i + 1] {
                        e[(r, local_of(csr.col[p]))] = csr.val[p];
                    }
                    be[r] = sys.b[i];
                }
                let (q, y0) = balance_basis(&e, &be).ok_or_else(|| SolveError::Conic {
                    status: format!("the SVD of a node's {} × {nl} balance rows did not converge", eq.len()),
                    hint: ": use --conic-solver clarabel".into(),
                })?;
                let r = q.ncols();
                (q, r, y0)
            };
            // W = (I − QQᵀ)A_pᵀ, BBᵀ = A_p W, d = c − A_p y₀.
            let at = a.transpose();
            let wm = &at - &q * (q.transpose() * &at);
            let bbt = &a * &wm;
            let d = &c - &a * &y0;
            let m = ms.len();
            if r + m > WIDTH {
                return Err(SolveError::Conic { status: format!("a node has {r} balance and {m} measurement rows (at most {WIDTH} in all)"), hint: ": use --conic-solver clarabel".into() });
            }
            let mut qw = vec![0.0; nl * WIDTH];
            for i in 0..nl {
                for k in 0..r {
                    qw[i * WIDTH + k] = q[(i, k)];
                }
                for k in 0..m {
                    qw[i * WIDTH + r + k] = wm[(i, k)];
                }
            }
            Ok(Some(Node { slot: 0, qw, r, m, s: DMatrix::zeros(m, m), bbt, d, g: vec![0.0; nl], y0: y0.as_slice().to_vec(), cols }))
        })
        .collect::<Result<Vec<Option<Node>>, SolveError>>()?
        .into_iter()
        .flatten()
        .collect();
    let mut slot = 0;
    let mut chunks = Vec::new();
    for (i, node) in nodes.iter_mut().enumerate() {
        if i % NODE_CHUNK == 0 {
            chunks.push((i, slot));
        }
        node.slot = slot;
        slot += node.cols.len();
    }
    chunks.push((nodes.len(), slot));
    // Contacts (and their unknowns, which the iteration indexes as `internal[j]`) by the earliest
    // of their grains in the nodes' order.
    let nc = sys.contact_unknowns.len();
    let mut corder: Vec<usize> = (0..nc).collect();
    if fabric.contacts.len() == nc {
        let key = |ci: usize| {
            let c = &fabric.contacts[ci];
            let ra = rank.get(c.a).copied().unwrap_or(usize::MAX);
            match c.b {
                Partner::Grain(b) => ra.min(rank.get(b).copied().unwrap_or(usize::MAX)),
                Partner::Boundary(_) => ra,
            }
        };
        corder.sort_by_key(|&ci| (key(ci), ci));
    }
    let mut perm = Vec::with_capacity(n);
    let mut contact_unknowns = Vec::with_capacity(nc);
    let mut int_cones = Vec::with_capacity(nc);
    for &ci in &corder {
        let (f, nu) = sys.contact_unknowns[ci];
        contact_unknowns.push((perm.len(), nu));
        perm.extend(f..f + nu as usize);
        int_cones.push(cones[ci]);
    }
    if perm.len() != n {
        return Err(SolveError::Conic { status: format!("{} unknowns, of which {} belong to contacts", n, perm.len()), hint: ": use --conic-solver clarabel".into() });
    }
    let mut internal = vec![0usize; n];
    for (k, &j) in perm.iter().enumerate() {
        internal[j] = k;
    }
    for nd in &mut nodes {
        nd.cols.iter_mut().for_each(|j| *j = internal[*j]);
    }
    let slot_col: Vec<usize> = nodes.iter().flat_map(|nd| nd.cols.iter().copied()).collect();
    let (col_ptr, col_slots) = occurrences(&slot_col, n);
    let mut cchunks = Vec::new();
    for (ci, &(f, _)) in contact_unknowns.iter().enumerate() {
        if ci % CONTACT_CHUNK == 0 {
            cchunks.push((ci, f));
        }
    }
    cchunks.push((nc, n));
    Ok(Some(Consensus { nodes, chunks, slot_col, col_ptr, col_slots, cones, int_cones, contact_unknowns, perm, cchunks, n, hbar, q_inf }))
}

/// An orthonormal basis `Q` of the range of `Eᵀ` (the right singular vectors of `E` with
/// `σ > 1e-10 σ_max`, so that a grain with one or two contacts, whose balance rows are dependent,
/// is handled exactly) and the minimum-norm solution `y₀ = E⁺e = Σ_k v_k (u_k·e)/σ_k`; `None` if
/// the SVD does not converge.
///
/// faer's SVD, not nalgebra's: on grain balance matrices nalgebra's (0.34, dynamic size) returned
/// wrong singular values with right vectors in about 1 of 160, so that `E y₀` missed `e` by up
/// to 7e-5 (dimforge/nalgebra#1172; `balance_basis_is_exact_on_grain_balance_rows` is that case).
/// The grains' loads `e` are zero today (no body forces), so `y₀ = 0` whatever the SVD; the
/// copies would balance the wrong loads as soon as they are not.
fn balance_basis(e: &DMatrix<f64>, be: &DVector<f64>) -> Option<(DMatrix<f64>, DVector<f64>)> {
    let (me, nl) = e.shape();
    let svd = faer::Mat::<f64>::from_fn(me, nl, |i, j| e[(i, j)]).thin_svd().ok()?;
    let s = svd.S().column_vector();
    let smax = (0..s.nrows()).fold(0.0f64, |m, k| m.max(s[k]));
    let (y0, keep) = super::dense::svd_solve(&svd, be.as_slice(), 1e-10 * smax.max(f64::MIN_POSITIVE));
    let v = svd.V();
    let q = DMatrix::from_fn(nl, keep.len(), |j, c| v[(j, keep[c])]);
    Some((q, DVector::from_vec(y0)))
}

/// The rank of each of the first `ngr` grains in the Morton (Z-order) curve of their centroids
/// (21 bits per axis over the packing's bounding box; ties by index): neighbours in space are
/// mostly near in the order. The identity if the fabric's grains are not the system's.
fn morton_ranks(fabric: &Fabric, ngr: usize) -> Vec<usize> {
    if fabric.grains.len() != ngr {
        return (0..ngr).collect();
    }
    let (mut lo, mut hi) = ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]);
    for g in &fabric.grains {
        for k in 0..3 {
            lo[k] = lo[k].min(g.centroid[k]);
            hi[k] = hi[k].max(g.centroid[k]);
        }
    }
    const CELLS: f64 = ((1u64 << 21) - 1) as f64;
    let code = |p: &crate::tensor::Vec3| -> u64 {
        let mut c = 0u64;
        for k in 0..3 {
            let t = ((p[k] - lo[k]) / (hi[k] - lo[k])).clamp(0.0, 1.0);
            // NaN (a flat axis, as in 2D: 0/0) maps to cell 0.
            let q = if t.is_finite() { (t * CELLS) as u64 } else { 0 };
            for b in 0..21 {
                c |= ((q >> b) & 1) << (3 * b + k);
            }
        }
        c
    };
    let mut order: Vec<(u64, usize)> = fabric.grains.iter().enumerate().map(|(i, g)| (code(&g.centroid), i)).collect();
    order.sort_unstable();
    let mut rank = vec![0; ngr];
    for (r, &(_, i)) in order.iter().enumerate() {
        rank[i] = r;
    }
    rank
}

/// Splits `v` at the offsets of `chunks` (`(first item, first offset)` pairs, closed by the end):
/// the slot ranges of the node chunks, or the unknown ranges of the contact chunks.
fn split_chunks<'a>(v: &'a mut [f64], chunks: &[(usize, usize)]) -> Vec<&'a mut [f64]> {
    let mut out = Vec::with_capacity(chunks.len());
    let mut rest = v;
    for win in chunks.windows(2) {
        let (a, b) = std::mem::take(&mut rest).split_at_mut(win[1].1 - win[0].1);
        out.push(a);
        rest = b;
    }
    out
}

/// What one ADMM step measured.
#[derive(Debug, Clone, Copy)]
struct StepStats {
    r_prim: f64,
    r_dual: f64,
    p_scale: f64,
    d_scale: f64,
}

impl Consensus {
    /// Every contact's cone, by contact.
    pub fn cones(&self) -> &[ContactCone] {
        &self.cones
    }

    /// An unknown vector from the internal order to the system's.
    fn to_system(&self, z: &[f64]) -> Vec<f64> {
        let mut x = vec![0.0; self.n];
        for (k, &j) in self.perm.iter().enumerate() {
            x[j] = z[k];
        }
        x
    }

    fn rebuild(&mut self, rho: f64) {
        self.nodes.par_iter_mut().for_each(|nd| nd.rebuild(rho));
    }

    /// `z = Π_𝒦(ρ Σ w / (ρ n + τ))`, contact by contact (the consensus and cone step).
    fn project_consensus(&self, w: &[f64], z: &mut [f64], rho: f64, tikhonov: f64) {
        let parts = split_chunks(z, &self.cchunks);
        let (cch, cu, cones, cp, cs) = (&self.cchunks, &self.contact_unknowns, &self.int_cones, &self.col_ptr, &self.col_slots);
        parts.into_par_iter().enumerate().for_each(|(k, zc)| {
            let (c0, f0) = cch[k];
            let c1 = cch[k + 1].0;
            for c in c0..c1 {
                let (f, nu) = cu[c];
                let nu = nu as usize;
                let seg = &mut zc[f - f0..f - f0 + nu];
                for (i, zi) in seg.iter_mut().enumerate() {
                    let j = f + i;
                    let (s0, s1) = (cp[j], cp[j + 1]);
                    let sum: f64 = cs[s0..s1].iter().map(|&s| w[s]).sum();
                    *zi = rho * sum / (rho * (s1 - s0) as f64 + tikhonov).max(f64::MIN_POSITIVE);
                }
                cones[c].project(seg);
            }
        });
    }

    /// One ADMM step in the Douglas–Rachford form. The state is `w = ŷ + u` per slot (what the
    /// consensus step averages): `z = Π(avg w)` and `u = w − z` follow from it, then the local
    /// updates `y = argmin(… z − u)` and `w' = w + α(y − z)`.
    fn step(&self, w: &[f64], w_out: &mut [f64], z: &mut [f64], z_prev: &[f64], rho: f64, alpha: f64, tikhonov: f64) -> StepStats {
        self.project_consensus(w, z, rho, tikhonov);
        let ws = split_chunks(w_out, &self.chunks);
        let (nodes, chunks, z) = (&self.nodes, &self.chunks, &*z);
        let (rp, ymax, umax, dz) = ws
            .into_par_iter()
            .enumerate()
            .map(|(ci, wc)| {
                let (n0, s0) = chunks[ci];
                let n1 = chunks[ci + 1].0;
                let (mut v, mut y) = (Vec::new(), Vec::new());
                let (mut rp, mut ym, mut um, mut dz) = (0.0f64, 0.0f64, 0.0f64, 0.0f64);
                for nd in &nodes[n0..n1] {
                    let nl = nd.cols.len();
                    let win = &w[nd.slot..nd.slot + nl];
                    v.clear();
                    v.extend(nd.cols.iter().zip(win).map(|(&j, wi)| 2.0 * z[j] - wi));
                    y.resize(nl, 0.0);
                    nd.update(&v, &mut y);
                    let off = nd.slot - s0;
                    for (i, &j) in nd.cols.iter().enumerate() {
                        let (yi, zj) = (y[i], z[j]);
                        wc[off + i] = win[i] + alpha * (yi - zj);
                        rp = rp.max((yi - zj).abs());
                        ym = ym.max(yi.abs());
                        um = um.max((win[i] - zj).abs());
                        dz = dz.max((zj - z_prev[j]).abs());
                    }
                }
                (rp, ym, um, dz)
            })
            .reduce(|| (0.0, 0.0, 0.0, 0.0), |a, b| (a.0.max(b.0), a.1.max(b.1), a.2.max(b.2), a.3.max(b.3)));
        let zmax = z.par_iter().map(|a| a.abs()).reduce(|| 0.0, f64::max);
        StepStats { r_prim: rp, r_dual: rho * dz, p_scale: ymax.max(zmax).max(f64::MIN_POSITIVE), d_scale: self.q_inf.max(rho * umax).max(f64::MIN_POSITIVE) }
    }

    /// Solves; `tikhonov` τ. `ρ` starts at the objective's curvature scale.
    ///
    /// The ADMM steps are grouped in rounds of `anderson_round`; between rounds, Anderson
    /// acceleration (type II, memory `anderson_memory`, 0 = off; Walker & Ni 2011, with the
    /// safeguard of SCS 3, O'Donoghue 2021) extrapolates the state `w` from the last rounds'
    /// residuals `G(w) − w`, `G` being a round of steps. Near the solution the active set has
    /// settled and a round is an affine map whose slowest modes (packing-wide ones) the
    /// extrapolation removes; accelerating the round rather than each step costs a round's fraction
    /// of the vector work. A jump whose next residual is larger than the residual it started from
    /// is undone, and the memory cleared; so is the memory whenever `ρ` changes (the map changes
    /// with it). Memory: `2·anderson_memory + 4` vectors of the slots.
    ///
    /// [`solve`] then balances the answer exactly ([`super::polish::balance`]).
    pub fn solve(mut self, tikhonov: f64, params: &AdmmParams) -> AdmmOutput {
        let (n, ns) = (self.n, self.slot_col.len());
        let hbar = self.hbar;
        let mut rho = hbar;
        let (rho_min, rho_max) = (1e-6 * hbar, 1e6 * hbar);
        self.rebuild(rho);
        let alpha = params.relaxation;
        let (memory, round) = (params.anderson_memory, params.anderson_round.max(1));
        let mut w = vec![0.0; ns];
        let mut w_next = vec![0.0; ns];
        let mut z = vec![0.0; n];
        let mut z_prev = vec![0.0; n];
        let (mut r_prim, mut r_dual) = (f64::INFINITY, f64::INFINITY);
        let (mut prim_tol, mut dual_tol) = (f64::INFINITY, f64::INFINITY);
        let mut since_adapt = 0;
        let mut aa = Anderson::new(ns, memory);
        let mut w_start = vec![0.0; if memory > 0 { ns } else { 0 }];
        let mut k = 0;
        while k < params.max_iterations {
            if memory > 0 {
                w_start.copy_from_slice(&w);
            }
            let mut rho_changed = false;
            for _ in 0..round {
                k += 1;
                std::mem::swap(&mut z, &mut z_prev);
                let st = self.step(&w, &mut w_next, &mut z, &z_prev, rho, alpha, tikhonov);
                std::mem::swap(&mut w, &mut w_next);
                r_prim = st.r_prim;
                r_dual = st.r_dual;
                if !r_prim.is_finite() || !r_dual.is_finite() {
                    return AdmmOutput { x: self.to_system(&z), iterations: k, inner_iterations: 0, primal_residual: r_prim, dual_residual: r_dual, rho, converged: false, balance: None };
                }
                prim_tol = params.eps_abs + params.eps_rel * st.p_scale;
                dual_tol = params.eps_abs + params.eps_rel * st.d_scale;
                if r_prim <= prim_tol && r_dual <= dual_tol {
                    return AdmmOutput { x: self.to_system(&z), iterations: k, inner_iterations: 0, primal_residual: r_prim, dual_residual: r_dual, rho, converged: true, balance: None };
                }
                // Rebalance ρ from the ratio of the relative residuals (as OSQP). The scaled duals
                // u = w − z scale by ρ/ρ': w ← z' + (w − z')ρ/ρ', with z' the state's own consensus.
                since_adapt += 1;
                if since_adapt >= params.adapt_every {
                    let ratio = ((r_prim / st.p_scale) / (r_dual / st.d_scale).max(f64::MIN_POSITIVE)).sqrt();
                    if ratio.is_finite() && !(0.2..=5.0).contains(&ratio) {
                        let new = (rho * ratio).clamp(rho_min, rho_max);
                        // z_prev is scratch here: the next step overwrites it.
                        self.project_consensus(&w, &mut z_prev, rho, tikhonov);
                        let f = rho / new;
                        let zc = &z_prev;
                        w.par_iter_mut().zip(&self.slot_col).for_each(|(wi, &j)| *wi = zc[j] + (*wi - zc[j]) * f);
                        rho = new;
                        self.rebuild(rho);
                        since_adapt = 0;
                        rho_changed = true;
                    }
                }
                if k >= params.max_iterations {
                    break;
                }
            }
            super::progress::report(super::progress::SolveProgress::Admm { iterations: k, max_iterations: params.max_iterations, primal: r_prim / prim_tol, dual: r_dual / dual_tol });
            if memory == 0 {
                continue;
            }
            if rho_changed {
                aa.clear();
                continue;
            }
            // w = G(w_start): extrapolate, or undo the last jump.
            aa.next(&w_start, &mut w);
        }
        AdmmOutput { x: self.to_system(&z), iterations: params.max_iterations, inner_iterations: 0, primal_residual: r_prim, dual_residual: r_dual, rho, converged: false, balance: None }
    }
}

/// Anderson acceleration (type II) of a fixed-point map `G`, with a safeguard.
struct Anderson {
    m: usize,
    /// Ring buffers of `Δw` and `Δf` columns, and their count and next slot.
    dw: Vec<Vec<f64>>,
    df: Vec<Vec<f64>>,
    len: usize,
    head: usize,
    /// `ΔFᵀΔF` over the ring slots.
    gram: DMatrix<f64>,
    /// The previous point and its residual.
    w_prev: Vec<f64>,
    f_prev: Vec<f64>,
    have_prev: bool,
    /// After a jump: the plain image `G(w)` it replaced and `‖G(w) − w‖`.
    pending: Option<(Vec<f64>, f64)>,
    f: Vec<f64>,
}

impl Anderson {
    fn new(ns: usize, m: usize) -> Anderson {
        // No acceleration, no vectors.
        let len = if m > 0 { ns } else { 0 };
        Anderson { m, dw: Vec::new(), df: Vec::new(), len: 0, head: 0, gram: DMatrix::zeros(m, m), w_prev: vec![0.0; len], f_prev: vec![0.0; len], have_prev: false, pending: None, f: vec![0.0; len] }
    }

    fn clear(&mut self) {
        self.len = 0;
        self.head = 0;
        self.have_prev = false;
        self.pending = None;
    }

    /// Given `w0` and `g = G(w0)` (in `g`), replaces `g` with the next iterate.
    fn next(&mut self, w0: &[f64], g: &mut Vec<f64>) {
        use super::iterative::{dot, CHUNK};
        let f = &mut self.f;
        f.par_iter_mut().zip(g.par_iter()).zip(w0.par_iter()).for_each(|((fi, gi), wi)| *fi = gi - wi);
        let fnorm = dot(f, f).sqrt();
        if let Some((g_plain, f_before)) = self.pending.take() {
            if fnorm > f_before {
                // The jump made things worse: continue from the plain image instead.
                *g = g_plain;
                self.clear();
                return;
            }
        }
        if self.have_prev {
            // New columns Δw = w0 − w_prev, Δf = f − f_prev in the ring's head slot.
            let s = self.head;
            if self.dw.len() < self.m {
                self.dw.push(vec![0.0; w0.len()]);
                self.df.push(vec![0.0; w0.len()]);
            }
            let (dw, df) = (&mut self.dw[s], &mut self.df[s]);
            dw.par_iter_mut().zip(w0.par_iter()).zip(self.w_prev.par_iter()).for_each(|((d, a), b)| *d = a - b);
            df.par_iter_mut().zip(f.par_iter()).zip(self.f_prev.par_iter()).for_each(|((d, a), b)| *d = a - b);
            self.head = (s + 1) % self.m;
            self.len = (self.len + 1).min(self.m);
            for t in 0..self.len {
                let v = dot(&self.df[s], &self.df[t]);
                self.gram[(s, t)] = v;
                self.gram[(t, s)] = v;
            }
        }
        self.w_prev.copy_from_slice(w0);
        self.f_prev.copy_from_slice(f);
        self.have_prev = true;
        if self.len == 0 {
            return;
        }
        // γ = argmin ‖f − ΔF γ‖ (normal equations, lightly regularised).
        let l = self.len;
        let mut a = self.gram.view((0, 0), (l, l)).into_owned();
        let tr = (0..l).map(|i| a[(i, i)]).sum::<f64>();
        for i in 0..l {
            a[(i, i)] += 1e-10 * tr.max(f64::MIN_POSITIVE);
        }
        let rhs = DVector::from_iterator(l, (0..l).map(|t| dot(&self.df[t], f)));
        let Some(ch) = a.cholesky() else { return };
        let gamma = ch.solve(&rhs);
        if !gamma.iter().all(|x| x.is_finite()) {
            return;
        }
        self.pending = Some((g.clone(), fnorm));
        // w_new = g − Σ_t γ_t (Δw_t + Δf_t).
        let (dw, df) = (&self.dw, &self.df);
        g.par_chunks_mut(CHUNK).enumerate().for_each(|(c, gc)| {
            let o = c * CHUNK;
            for t in 0..l {
                let (a, b) = (&dw[t][o..o + gc.len()], &df[t][o..o + gc.len()]);
                let gt = gamma[t];
                gc.iter_mut().zip(a).zip(b).for_each(|((x, p), q)| *x -= gt * (p + q));
            }
        });
    }
}

/// The ADMM over grains' defaults, from the projector ADMM's: one decade tighter, because its dual
/// residual (the change of the consensus) is a weaker measure of optimality than the projector's
/// stationarity (with it both reach 1e-4 of the largest force on exact networks); and ten times
/// the iterations, which cost ~10² times fewer operations each.
pub fn default_params() -> AdmmParams {
    let ap = AdmmParams::default();
    AdmmParams { eps_rel: 0.1 * ap.eps_rel, max_iterations: 10 * ap.max_iterations, ..ap }
}

/// Solves the conic problem by ADMM over grains, then balances a converged answer exactly
/// ([`super::polish::balance`], reported in [`AdmmOutput::balance`]); `None` when some contact's
/// cone is not closed-form in its unknowns (use [`super::admm::solve`]).
pub fn solve(sys: &System, fabric: &Fabric, w: &[f64], friction: Option<f64>, tikhonov: f64, params: &AdmmParams) -> Result<Option<AdmmOutput>, SolveError> {
    let Some(c) = prepare(sys, fabric, w, friction)? else { return Ok(None) };
    let cones = c.cones.clone();
    let mut out = c.solve(tikhonov, params);
    if out.converged {
        out.balance = Some(super::polish::balance(sys, &cones, &mut out.x));
    }
    Ok(Some(out))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn inside(c: &ContactCone, v: &[f64], tol: f64) -> bool {
        match *c {
            ContactCone::Empty => true,
            ContactCone::NonPositive => v[0] <= tol,
            ContactCone::HalfSpace { a } => dotn(&a, v) >= -tol,
            ContactCone::Ray { a } => {
                let s = dotn(&a, v);
                s >= -tol && v.iter().zip(a).all(|(x, a)| (x - s * a).abs() <= tol)
            }
            ContactCone::Circular { a, mu } => {
                let s = dotn(&a, v);
                let t: f64 = v.iter().zip(a).map(|(x, a)| (x - s * a).powi(2)).sum::<f64>().sqrt();
                t <= mu * s + tol
            }
        }
    }

    /// A grain's balance rows `[I …; [r]ₓ …]` for 1–10 contacts (dependent rows for one or two):
    /// the basis is orthonormal and spans `Eᵀ`, and `E y₀ = e` exactly for consistent loads.
    /// nalgebra's SVD failed the last check on 1,218 of 200,000 such matrices (7e-5).
    #[test]
    fn balance_basis_is_exact_on_grain_balance_rows() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand::rngs::StdRng::seed_from_u64(3);
        let mut worst: f64 = 0.0;
        for t in 0..20_000 {
            let k = 1 + t % 10;
            let mut e = DMatrix::zeros(6, 3 * k);
            for c in 0..k {
                let r = nalgebra::Vector3::new(rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0)).normalize() * 0.5;
                let x = r.cross_matrix();
                for i in 0..3 {
                    e[(i, 3 * c + i)] = 1.0;
                    for j in 0..3 {
                        e[(3 + i, 3 * c + j)] = x[(i, j)];
                    }
                }
            }
            let be = &e * DVector::from_fn(3 * k, |_, _| rng.random_range(-1.0..1.0));
            let (q, y0) = balance_basis(&e, &be).expect("converges");
            let rank = if k == 1 { 3 } else if k == 2 { 5 } else { 6 };
            assert_eq!(q.ncols(), rank, "{k} contacts");
            let orth = (q.transpose() * &q - DMatrix::identity(rank, rank)).amax();
            let span = (&e - &e * &q * q.transpose()).amax();
            let bal = (&e * &y0 - &be).amax() / be.amax();
            worst = worst.max(orth).max(span).max(bal);
        }
        assert!(worst < 1e-12, "{worst:e}");
    }

    /// Anderson acceleration of an affine contraction `G(w) = Mw + c` with eigenvalues up to
    /// 0.999: the plain iteration needs ~10⁴ steps for 1e-7, the accelerated one (memory ≥ the
    /// dimension, so it acts as GMRES) reaches the exact fixed point `(I − M)⁻¹c` in a few.
    #[test]
    fn anderson_finds_the_fixed_point_of_an_affine_map() {
        let lam = [0.999, 0.99, 0.95, 0.9, 0.5, 0.3, -0.4, 0.0];
        let c = [1.0, -2.0, 0.5, 3.0, 1.0, -1.0, 2.0, 0.25];
        let g = |w: &[f64]| -> Vec<f64> { w.iter().zip(lam.iter().zip(&c)).map(|(x, (l, c))| l * x + c).collect() };
        let exact: Vec<f64> = lam.iter().zip(&c).map(|(l, c)| c / (1.0 - l)).collect();
        let err = |w: &[f64]| w.iter().zip(&exact).map(|(a, b)| (a - b).abs()).fold(0.0, f64::max);
        let mut aa = Anderson::new(8, 10);
        let mut w = vec![0.0; 8];
        let mut steps = 0;
        while err(&w) > 1e-7 && steps < 50 {
            let mut next = g(&w);
            aa.next(&w, &mut next);
            w = next;
            steps += 1;
        }
        assert!(err(&w) <= 1e-7, "error {:.2e} after {steps} steps", err(&w));
        assert!(steps <= 15, "{steps} steps");
        // The plain iteration is still far off after as many steps.
        let mut p = vec![0.0; 8];
        for _ in 0..steps {
            p = g(&p);
        }
        assert!(err(&p) > 100.0, "plain error {:.2e}", err(&p));
    }

    /// A jump whose residual is larger than the residual it started from is undone: the next
    /// iterate is the plain image the jump replaced, and the memory starts again.
    #[test]
    fn anderson_undoes_a_jump_that_made_things_worse() {
        let mut aa = Anderson::new(2, 5);
        let (w0, w1) = (vec![0.0, 0.0], vec![1.0, 0.0]);
        let mut g0 = vec![1.0, 0.0];
        aa.next(&w0, &mut g0);
        assert_eq!(g0, vec![1.0, 0.0], "no history: the plain image");
        let mut g1 = vec![1.5, 0.0];
        aa.next(&w1, &mut g1);
        assert!(aa.pending.is_some(), "a jump was made");
        let (plain, before) = aa.pending.clone().unwrap();
        assert_eq!(plain, vec![1.5, 0.0]);
        assert!((before - 0.5).abs() < 1e-15);
        // From the jump's point, a residual of 1 > 0.5.
        let w2 = g1.clone();
        let mut g2 = vec![w2[0] + 1.0, w2[1]];
        aa.next(&w2, &mut g2);
        assert_eq!(g2, plain);
        assert!(aa.pending.is_none() && aa.len == 0 && !aa.have_prev);
    }

    /// The projection of a closed convex cone is characterised by: `p ∈ K`, `v − p ⊥ p`, and
    /// `(v − p)·q ≤ 0` for every `q ∈ K` (the residual lies in the polar cone).
    #[test]
    fn cone_projections_are_the_nearest_points() {
        let mut state = 0x9e3779b97f4a7c15u64;
        let mut rnd = move || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            (state >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0
        };
        let n = {
            let v = [0.3, -0.8, 0.52];
            let l = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2] as f64).sqrt();
            [v[0] / l, v[1] / l, v[2] / l]
        };
        let cones = [ContactCone::Circular { a: n, mu: 0.5 }, ContactCone::Circular { a: n, mu: 2.0 }, ContactCone::HalfSpace { a: n }, ContactCone::Ray { a: n }, ContactCone::Circular { a: [0.6, 0.8, 0.0], mu: 0.3 }];
        for c in &cones {
            let dim = if matches!(c, ContactCone::Circular { a, .. } if a[2] == 0.0) { 2 } else { 3 };
            let mut samples: Vec<Vec<f64>> = Vec::new();
            for _ in 0..400 {
                let mut q: Vec<f64> = (0..dim).map(|_| rnd()).collect();
                c.project(&mut q);
                samples.push(q);
            }
            for _ in 0..400 {
                let v: Vec<f64> = (0..dim).map(|_| 3.0 * rnd()).collect();
                let mut p = v.clone();
                c.project(&mut p);
                assert!(inside(c, &p, 1e-12), "{c:?}: {p:?} outside");
                let r: Vec<f64> = v.iter().zip(&p).map(|(a, b)| a - b).collect();
                let rp: f64 = r.iter().zip(&p).map(|(a, b)| a * b).sum();
                assert!(rp.abs() < 1e-12, "{c:?}: residual not orthogonal ({rp:e})");
                for q in &samples {
                    let rq: f64 = r.iter().zip(q).map(|(a, b)| a * b).sum();
                    assert!(rq <= 1e-12, "{c:?}: residual not in the polar cone ({rq:e})");
                }
                // Idempotent.
                let mut pp = p.clone();
                c.project(&mut pp);
                assert!(pp.iter().zip(&p).all(|(a, b)| (a - b).abs() <= 1e-15));
            }
        }
        let mut v = [2.0];
        ContactCone::NonPositive.project(&mut v);
        assert_eq!(v, [0.0]);
        let mut v = [-2.0];
        ContactCone::NonPositive.project(&mut v);
        assert_eq!(v, [-2.0]);
    }
}
