//! Generated packings with exactly known, statically admissible force networks.
//!
//! [`generate`] builds a random polydisperse packing of discs (2D) or spheres (3D) in a box with
//! smooth rigid walls, detects the contacts geometrically, finds a force network that balances
//! every grain exactly and carries a chosen boundary stress, and computes the grain stresses that
//! Eq. 5 of the paper gives, `V_p σ̄_p = Σ_α s_pα sym(f_α ⊗ l_pα)`. Optional Gaussian noise and
//! corrupted grains turn these into test data for the solver. Everything is deterministic from
//! [`SynthParams::seed`] (ChaCha streams, one per purpose, and order-fixed reductions, so the
//! output does not depend on the number of threads).
//!
//! [`square_lattice_2d`] and [`simple_cubic_3d`] give lattices whose forces are known in closed
//! form (the paper's example 5.2 geometry and its 3D analogue).
//!
//! Steps of [`generate`]:
//! 1. radii uniform in `[r_min, r_max]`, `r_max/r_min` = [`SynthParams::polydispersity`], mean
//!    [`SynthParams::mean_radius`]; a cubic (square) box for the packing fraction
//!    [`SynthParams::packing_fraction`] (above jamming), random centres (a packing whose cone
//!    program is infeasible is redrawn from the next stream, up to [`MAX_ATTEMPTS`] times);
//! 2. relaxation of the harmonic overlap energy `½ Σ δ²` (grain–grain and grain–wall overlaps)
//!    with FIRE and Verlet neighbour lists built from a cell list (O(N) per step), until the net
//!    forces are below 1e-7 mean radii of overlap or [`SynthParams::relax_iterations`] is
//!    reached; for frictionless exact networks the box's aspect ratio first follows the wall
//!    pressures (at fixed volume) towards the ratios of σ, since a frictionless packing prepared
//!    isotropically often cannot carry an anisotropic stress at all;
//! 3. contacts: pairs with `|c_b − c_a| < (r_a + r_b)(1 + gap_tol)`, grains closer than
//!    `r (1 + gap_tol)` to a wall; grain–grain contact point on the centre line at
//!    `r_a/(r_a + r_b)` of the distance, normal from a to b; wall contacts on the wall plane with
//!    the wall's outward normal;
//! 4. forces ([`Admissibility`]): a mean-field guess `f_α = σ · n_α · A_α`, with `A_α` the grain
//!    surface per contact, made exactly admissible by a second-order cone program (clarabel) or
//!    only projected onto the equilibrium constraints; in both cases the final forces are the
//!    minimal-norm correction onto the equilibrium constraints (force and moment balance of every
//!    grain, wall totals `σ · n_w · A_w`): `Δx = K_Fᵀ y` with `K_F K_Fᵀ y = r`, solved by
//!    row-scaled CGLS with iterative refinement to round-off (matrix-free, O(nnz K) per
//!    iteration: no factorisation, so it scales to 10⁶ grains). In the exact case contacts at the
//!    cone's apex are fixed at zero, and the cones are checked again after the projection.
//!
//! The projection uses CGLS rather than a sparse Cholesky factorisation of `K Kᵀ` (faer) because
//! `K Kᵀ` is singular (a grain with one contact has 6 rows and 3 unknowns; rattlers have empty
//! rows) and its fill-in grows fast for 3D packings; CGLS needs neither a regularisation nor
//! memory beyond `K`.

mod lattice;
mod network;
mod pack;
mod perturb;

pub use lattice::{simple_cubic_3d, square_lattice_2d};
pub use perturb::{perturb_stresses, CorruptCount, Corruption, CorruptionMode, Noise, NoiseStd};

use crate::error::InputError;
use crate::fabric::{Boundary, ContactId, ContactRecord, Dim, Fabric, FabricSources, Grain, GrainId, GrainStresses, PartnerRef};
use crate::tensor::{sym, Mat3, Stress, Vec3};

/// How the force network is made admissible.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Admissibility {
    /// Second-order cone program (clarabel): every grain–grain contact compressive and inside the
    /// cone `|ft| ≤ μ' fn` with `μ' = cone_margin · μ` (normal forces only when μ = 0), every wall
    /// contact compressive, every grain in equilibrium, wall totals `σ · n · A`. Exact, but costs
    /// an interior-point solve: meant for up to ~10⁴ grains.
    Exact,
    /// The mean-field guess projected onto the equilibrium constraints only: every grain exactly in
    /// force and moment balance and the wall totals exact, but **not guaranteed compressive nor
    /// inside the friction cone** (a few contacts may pull). Linear cost: for benchmark sizes.
    EquilibriumOnly,
}

/// Parameters of [`generate`]. `Default` gives a 3D packing of 500 glass-bead-like spheres
/// (mean radius 0.5 mm, size ratio 2) under `diag(−1e5, −1.6e5, −1e5)` Pa with μ = 0.5.
#[derive(Debug, Clone, PartialEq)]
pub struct SynthParams {
    /// 2D (discs) or 3D (spheres).
    pub dim: Dim,
    /// Number of grains (≥ 2).
    pub n_grains: usize,
    /// Seed of every random draw.
    pub seed: u64,
    /// Radius ratio `r_max / r_min` (≥ 1); radii are uniform between them.
    pub polydispersity: f64,
    /// Mean radius, m.
    pub mean_radius: f64,
    /// Out-of-plane thickness of the discs in 2D, m (ignored in 3D).
    pub thickness: f64,
    /// Friction coefficient μ of the cone the network must lie in; 0 = frictionless (normal
    /// forces only).
    pub friction: f64,
    /// The boundary stress σ (Pa, tension positive). The walls are smooth, so it must be diagonal
    /// in the box axes; `Exact` needs it compressive (negative diagonal). In 2D its z row and
    /// column are ignored.
    pub boundary_stress: Mat3,
    /// Exact (SOCP) or equilibrium-only forces.
    pub admissibility: Admissibility,
    /// Gaussian noise on the grain stresses, if any.
    pub noise: Option<Noise>,
    /// Corrupted grains, if any.
    pub corrupt: Option<Corruption>,
    /// Solid fraction of the box before relaxation; `None` = 0.65 (3D) or 0.85 (2D), slightly above
    /// jamming so that the relaxed packing keeps small overlaps.
    pub packing_fraction: Option<f64>,
    /// Relative gap below which two grains (or a grain and a wall) are in contact:
    /// `d < (r_a + r_b)(1 + gap_tol)`.
    pub gap_tol: f64,
    /// Maximum FIRE steps of the relaxation.
    pub relax_iterations: usize,
    /// `μ' / μ`: the SOCP keeps tangential forces inside the cone of `μ' = cone_margin · μ`, so
    /// noise-free recovery does not sit on the true cone's boundary.
    pub cone_margin: f64,
}

impl Default for SynthParams {
    fn default() -> Self {
        SynthParams {
            dim: Dim::Three,
            n_grains: 500,
            seed: 1,
            polydispersity: 2.0,
            mean_radius: 0.5e-3,
            thickness: 1.0e-3,
            friction: 0.5,
            boundary_stress: Mat3::from_diagonal(&Vec3::new(-1e5, -1.6e5, -1e5)),
            admissibility: Admissibility::Exact,
            noise: None,
            corrupt: None,
            packing_fraction: None,
            gap_tol: 1e-3,
            relax_iterations: 20_000,
            cone_margin: 0.8,
        }
    }
}

/// A generated increment with its truth.
#[derive(Debug, Clone)]
pub struct Synthetic {
    /// Grains (ids 1..), contacts (ids 0..), walls `xmin xmax ymin ymax (zmin zmax)`, each wall
    /// with its `total_force` (sum of the true forces of its contacts) and `area`.
    pub fabric: Fabric,
    /// True force on `grain_a` of each contact, N (z = 0 in 2D).
    pub true_forces: Vec<Vec3>,
    /// Grain stresses from the true forces by Eq. 5, Pa, per grain.
    pub true_stress: Vec<Stress>,
    /// The stresses given to the solver: the true ones with noise and corruption applied; `std`
    /// is the noise standard deviation where noise was added.
    pub stresses: GrainStresses,
    /// Indices (into `fabric.grains`) of the corrupted grains, ascending.
    pub corrupted: Vec<usize>,
    /// Lower corner of the box (the wall planes), m.
    pub box_lo: Vec3,
    /// Upper corner of the box, m.
    pub box_hi: Vec3,
    /// Box volume, m³ (2D: area × thickness).
    pub volume: f64,
}

/// Why a synthetic packing could not be made.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SynthError {
    /// A parameter is out of range.
    #[error("synth parameter '{name}': {message}")]
    Param {
        /// The parameter.
        name: &'static str,
        /// What is wrong.
        message: String,
    },
    /// No force network satisfies the constraints (or the solver failed to find one).
    #[error("no admissible force network: {0}")]
    Infeasible(String),
    /// The generated records did not validate as a fabric (a bug).
    #[error("generated fabric is invalid: {0}")]
    Fabric(#[from] InputError),
}

fn param(name: &'static str, message: impl Into<String>) -> SynthError {
    SynthError::Param { name, message: message.into() }
}

/// A contact before it becomes a fabric record: dense indices, point, unit normal from a to b.
#[derive(Debug, Clone, Copy)]
pub(crate) struct GeoContact {
    pub a: usize,
    /// The other grain, or the wall (index into the wall list).
    pub b: Side,
    pub point: Vec3,
    pub normal: Vec3,
}

/// The partner of a [`GeoContact`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Side {
    Grain(usize),
    Wall(usize),
}

/// A wall of the box: name, outward normal, area.
#[derive(Debug, Clone)]
pub(crate) struct Wall {
    pub name: &'static str,
    pub normal: Vec3,
    pub area: f64,
}

/// The walls of the box `[lo, hi]`, in the order `xmin xmax ymin ymax (zmin zmax)`.
pub(crate) fn box_walls(dim: Dim, lo: &Vec3, hi: &Vec3, thickness: f64) -> Vec<Wall> {
    let names = [["xmin", "xmax"], ["ymin", "ymax"], ["zmin", "zmax"]];
    let l = hi - lo;
    let mut out = Vec::new();
    for axis in 0..dim.n() {
        let area = match dim {
            Dim::Two => l[1 - axis] * thickness,
            Dim::Three => l[(axis + 1) % 3] * l[(axis + 2) % 3],
        };
        for (k, upper) in [false, true].into_iter().enumerate() {
            let mut n = Vec3::zeros();
            n[axis] = if upper { 1.0 } else { -1.0 };
            out.push(Wall { name: names[axis][k], normal: n, area });
        }
    }
    out
}

/// Generates a random packing with a known admissible force network (see the module docs).
pub fn generate(p: &SynthParams) -> Result<Synthetic, SynthError> {
    validate(p)?;
    let p = &SynthParams { boundary_stress: plane_stress(p.dim, &p.boundary_stress), ..p.clone() };
    let nd = p.dim.n();
    // A small packing may be unable to carry σ inside the cone (e.g. frictionless under a large
    // stress ratio): then a new packing is drawn from the next stream of the same seed, so the
    // output stays a function of the seed.
    let mut last = None;
    for attempt in 0..MAX_ATTEMPTS {
        let packing = pack::pack(p, attempt)?;
        let contacts = pack::detect_contacts(p.dim, &packing, p.gap_tol);
        let walls = box_walls(p.dim, &packing.lo, &packing.hi, p.thickness);
        match network::forces(p, &packing, &contacts, &walls) {
            Ok(forces) => {
                let volumes: Vec<f64> = packing.radii.iter().map(|&r| grain_volume(p.dim, r, p.thickness)).collect();
                let mut syn = assemble(p.dim, &packing.centres, &volumes, &contacts, &walls, forces, packing.lo, packing.hi, p.thickness)?;
                perturb::apply(p, &mut syn, nd)?;
                return Ok(syn);
            }
            Err(SynthError::Infeasible(msg)) => last = Some(msg),
            Err(e) => return Err(e),
        }
    }
    Err(SynthError::Infeasible(format!("{} (after {MAX_ATTEMPTS} packings)", last.unwrap_or_default())))
}

/// A loading sequence on one packing: the packing of [`generate`] (drawn with the first load),
/// and for each load of `loads` (boundary stress tensors, Pa) the force network that carries it,
/// with the noise and corruption of `p` drawn from the stream `p.seed + k` for load `k`. The
/// fabric is the same in every element; only forces and stresses change. A packing that cannot
/// carry one of the loads inside the cone is replaced by the next stream's, for all loads.
pub fn generate_loads(p: &SynthParams, loads: &[Mat3]) -> Result<Vec<Synthetic>, SynthError> {
    let Some(first) = loads.first() else {
        return Ok(Vec::new());
    };
    validate(p)?;
    let nd = p.dim.n();
    let mut last = None;
    'attempt: for attempt in 0..MAX_ATTEMPTS {
        let p0 = SynthParams { boundary_stress: plane_stress(p.dim, first), ..p.clone() };
        let packing = pack::pack(&p0, attempt)?;
        let contacts = pack::detect_contacts(p.dim, &packing, p.gap_tol);
        let walls = box_walls(p.dim, &packing.lo, &packing.hi, p.thickness);
        let volumes: Vec<f64> = packing.radii.iter().map(|&r| grain_volume(p.dim, r, p.thickness)).collect();
        // The loads are independent given the packing: in parallel.
        use rayon::prelude::*;
        let results: Vec<Result<Synthetic, SynthError>> = loads
            .par_iter()
            .enumerate()
            .map(|(k, load)| {
                let pk = SynthParams { boundary_stress: plane_stress(p.dim, load), seed: p.seed.wrapping_add(k as u64), ..p.clone() };
                let forces = network::forces(&pk, &packing, &contacts, &walls)?;
                let mut syn = assemble(p.dim, &packing.centres, &volumes, &contacts, &walls, forces, packing.lo, packing.hi, p.thickness)?;
                perturb::apply(&pk, &mut syn, nd)?;
                Ok(syn)
            })
            .collect();
        let mut out = Vec::with_capacity(loads.len());
        for r in results {
            match r {
                Ok(syn) => out.push(syn),
                Err(SynthError::Infeasible(msg)) => {
                    last = Some(msg);
                    continue 'attempt;
                }
                Err(e) => return Err(e),
            }
        }
        return Ok(out);
    }
    Err(SynthError::Infeasible(format!("{} (after {MAX_ATTEMPTS} packings)", last.unwrap_or_default())))
}

/// Packings drawn before [`generate`] gives up on an infeasible cone program.
pub const MAX_ATTEMPTS: u64 = 6;

fn validate(p: &SynthParams) -> Result<(), SynthError> {
    if p.n_grains < 2 {
        return Err(param("n_grains", format!("{} grains: need at least 2", p.n_grains)));
    }
    if !(p.polydispersity.is_finite() && p.polydispersity >= 1.0) {
        return Err(param("polydispersity", format!("{} must be ≥ 1 (r_max / r_min)", p.polydispersity)));
    }
    if !(p.mean_radius.is_finite() && p.mean_radius > 0.0) {
        return Err(param("mean_radius", format!("{} m must be positive", p.mean_radius)));
    }
    if p.dim == Dim::Two && !(p.thickness.is_finite() && p.thickness > 0.0) {
        return Err(param("thickness", format!("{} m must be positive in 2D", p.thickness)));
    }
    if !(p.friction.is_finite() && p.friction >= 0.0) {
        return Err(param("friction", format!("μ = {} must be ≥ 0", p.friction)));
    }
    if !(p.cone_margin > 0.0 && p.cone_margin <= 1.0) {
        return Err(param("cone_margin", format!("{} must be in (0, 1]", p.cone_margin)));
    }
    if !(p.gap_tol.is_finite() && p.gap_tol >= 0.0) {
        return Err(param("gap_tol", format!("{} must be ≥ 0", p.gap_tol)));
    }
    if let Some(phi) = p.packing_fraction {
        if !(phi > 0.0 && phi < 1.0) {
            return Err(param("packing_fraction", format!("{phi} must be in (0, 1)")));
        }
    }
    let s = &plane_stress(p.dim, &p.boundary_stress);
    if !s.iter().all(|v| v.is_finite()) {
        return Err(param("boundary_stress", "has a non-finite component"));
    }
    let nd = p.dim.n();
    let scale = s.amax();
    for i in 0..3 {
        for j in 0..3 {
            if i != j && s[(i, j)].abs() > 1e-12 * scale {
                return Err(param("boundary_stress", format!("has a shear component σ_{}{} = {} Pa: smooth walls carry normal stresses only, give a diagonal stress", i + 1, j + 1, s[(i, j)])));
            }
        }
    }
    for i in 0..nd {
        if p.admissibility == Admissibility::Exact && !(s[(i, i)] < 0.0) {
            return Err(param("boundary_stress", format!("σ_{0}{0} = {1} Pa: an exact (compressive) network needs compressive (negative) normal stresses on every wall", i + 1, s[(i, i)])));
        }
    }
    if scale == 0.0 {
        return Err(param("boundary_stress", "is zero: give the stress the walls carry"));
    }
    Ok(())
}

/// In 2D only the in-plane components of σ act (the z row and column are dropped).
fn plane_stress(dim: Dim, s: &Mat3) -> Mat3 {
    let mut s = *s;
    if dim == Dim::Two {
        for k in 0..3 {
            s[(2, k)] = 0.0;
            s[(k, 2)] = 0.0;
        }
    }
    s
}

/// Grain volume: `4/3 π r³` (3D) or `π r² t` (2D).
pub(crate) fn grain_volume(dim: Dim, r: f64, thickness: f64) -> f64 {
    match dim {
        Dim::Two => std::f64::consts::PI * r * r * thickness,
        Dim::Three => 4.0 / 3.0 * std::f64::consts::PI * r * r * r,
    }
}

/// Eq. 5 of the paper: `σ̄_p = (1/V_p) Σ_α s_pα sym(f_α ⊗ l_pα)`, `l_pα = x_α − c_p`, with
/// `f_α` the force on `grain_a` (so grain b receives `−f_α`).
pub(crate) fn grain_stresses(centres: &[Vec3], volumes: &[f64], contacts: &[GeoContact], forces: &[Vec3]) -> Vec<Stress> {
    let mut m = vec![Mat3::zeros(); centres.len()];
    for (c, f) in contacts.iter().zip(forces) {
        m[c.a] += f * (c.point - centres[c.a]).transpose();
        if let Side::Grain(b) = c.b {
            m[b] -= f * (c.point - centres[b]).transpose();
        }
    }
    m.iter().zip(volumes).map(|(m, v)| Stress(sym(m) / *v)).collect()
}

/// Builds the [`Synthetic`] of a geometry and its true forces (no noise): fabric records, wall
/// totals, Eq. 5 stresses.
#[allow(clippy::too_many_arguments)]
pub(crate) fn assemble(
    dim: Dim,
    centres: &[Vec3],
    volumes: &[f64],
    contacts: &[GeoContact],
    walls: &[Wall],
    forces: Vec<Vec3>,
    lo: Vec3,
    hi: Vec3,
    thickness: f64,
) -> Result<Synthetic, SynthError> {
    let grains: Vec<Grain> = centres
        .iter()
        .zip(volumes)
        .enumerate()
        .map(|(i, (c, v))| Grain { id: GrainId(i as i64 + 1), centroid: *c, volume: *v })
        .collect();
    let mut totals = vec![Vec3::zeros(); walls.len()];
    let records: Vec<ContactRecord> = contacts
        .iter()
        .zip(&forces)
        .enumerate()
        .map(|(k, (c, f))| {
            let grain_b = match c.b {
                Side::Grain(b) => PartnerRef::Grain(GrainId(b as i64 + 1)),
                Side::Wall(w) => {
                    totals[w] += f;
                    PartnerRef::Boundary(walls[w].name.to_string())
                }
            };
            ContactRecord {
                id: ContactId(k as i64),
                grain_a: GrainId(c.a as i64 + 1),
                grain_b,
                point: c.point,
                normal: Some(c.normal),
                area: None,
                prescribed: [None; 3],
                line: None,
            }
        })
        .collect();
    let boundaries: Vec<Boundary> = walls
        .iter()
        .zip(&totals)
        .map(|(w, t)| Boundary { name: w.name.to_string(), normal: w.normal, smooth: true, total_force: Some(*t), area: Some(w.area) })
        .collect();
    let true_stress = grain_stresses(centres, volumes, contacts, &forces);
    let fabric = Fabric::new(dim, grains, records, boundaries, &FabricSources::generated())?;
    let l = hi - lo;
    let volume = match dim {
        Dim::Two => l.x * l.y * thickness,
        Dim::Three => l.x * l.y * l.z,
    };
    Ok(Synthetic {
        fabric,
        true_forces: forces,
        stresses: GrainStresses::from_stresses(true_stress.clone()),
        true_stress,
        corrupted: Vec::new(),
        box_lo: lo,
        box_hi: hi,
        volume,
    })
}

#[cfg(test)]
mod tests;
