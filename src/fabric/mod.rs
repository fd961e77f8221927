//! The fabric of one load increment: grains, contacts and the boundaries they touch.
//!
//! This module owns the data model the solver works on, its validation, and the readers that
//! produce it: CSV tables ([`tables`]) and, for labelled X-ray CT volumes, [`volume`].
//!
//! Conventions (stated once, kept everywhere): SI units; a contact joins `grain_a` and `grain_b`
//! (another grain or a named [`Boundary`]); its optional unit normal points from `grain_a` to
//! `grain_b` (for a boundary contact: from the grain into the wall, i.e. along the boundary's
//! outward normal). Label ids ([`GrainId`]) are kept apart from dense indices (`usize`).

pub mod h5tables;
pub mod tables;
pub mod volume;

use std::collections::HashMap;
use std::fmt;

use crate::error::{InputError, InputErrorKind};
use crate::tensor::{Stress, Vec3};

/// A grain's id: its label in the CT image (or its number in a generated packing).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct GrainId(pub i64);

impl fmt::Display for GrainId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}", self.0)
    }
}

/// A contact's id, as given in the contacts table.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct ContactId(pub i64);

impl fmt::Display for ContactId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}", self.0)
    }
}

/// Number of spatial dimensions, `N_sd`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Dim {
    /// Plane problems: positions (x, y), stresses (xx, yy, xy); volumes are area × thickness.
    Two,
    /// Full 3D.
    Three,
}

impl Dim {
    /// `N_sd`: 2 or 3.
    pub fn n(self) -> usize {
        match self {
            Dim::Two => 2,
            Dim::Three => 3,
        }
    }
    /// From 2 or 3.
    pub fn from_n(n: usize) -> Option<Dim> {
        match n {
            2 => Some(Dim::Two),
            3 => Some(Dim::Three),
            _ => None,
        }
    }
    /// Equations per grain, `N_sd (N_sd + 1)`: 6 in 2D, 12 in 3D (Sect. 2 of the paper).
    pub fn rows_per_grain(self) -> usize {
        let n = self.n();
        n * (n + 1)
    }
}

/// One grain: its id, centroid (m) and volume (m³; in 2D area × out-of-plane thickness).
#[derive(Debug, Clone, PartialEq)]
pub struct Grain {
    /// The grain's label.
    pub id: GrainId,
    /// Centroid, m (z = 0 in 2D).
    pub centroid: Vec3,
    /// Volume, m³.
    pub volume: f64,
}

/// A named boundary of the specimen (a platen, a wall): the grains touching it receive reactions.
#[derive(Debug, Clone, PartialEq)]
pub struct Boundary {
    /// Its name, as used in the contacts table's `grain_b` column.
    pub name: String,
    /// Outward unit normal (from the grains into the wall).
    pub normal: Vec3,
    /// A smooth boundary transmits only a force along its normal: one unknown per contact.
    pub smooth: bool,
    /// The known total force the boundary applies to the grains (N), e.g. from a load cell.
    pub total_force: Option<Vec3>,
    /// Its area (m²), where known.
    pub area: Option<f64>,
}

/// What is on the other side of a contact.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Partner {
    /// Another grain, by dense index into [`Fabric::grains`].
    Grain(usize),
    /// A boundary, by dense index into [`Fabric::boundaries`].
    Boundary(usize),
}

/// One contact point between `grain_a` and its partner.
#[derive(Debug, Clone, PartialEq)]
pub struct Contact {
    /// The contact's id.
    pub id: ContactId,
    /// Dense index of `grain_a`.
    pub a: usize,
    /// `grain_b` or the boundary.
    pub b: Partner,
    /// Contact point, m.
    pub point: Vec3,
    /// Unit normal from `grain_a` towards `grain_b` (needed for `fn`/`ft` and the conic solve).
    pub normal: Option<Vec3>,
    /// Contact area, m², where known (from the CT interface).
    pub area: Option<f64>,
    /// Prescribed components of the force on `grain_a` (N), the paper's set η_g; `None` = unknown.
    pub prescribed: [Option<f64>; 3],
}

impl Fabric {
    /// The first pair of contacts (indices, in order) that join the same two grains (either way
    /// round) or the same grain and boundary, if any. A fabric may hold such a pair (non-convex
    /// grains touching at two places: two forces, both determined where the points differ); a
    /// results file, which keys a contact by its pair, cannot.
    pub fn duplicate_pair(&self) -> Option<(usize, usize)> {
        let mut seen: HashMap<(usize, Partner), usize> = HashMap::with_capacity(self.contacts.len());
        for (i, c) in self.contacts.iter().enumerate() {
            let key = match c.b {
                Partner::Grain(b) => (c.a.min(b), Partner::Grain(c.a.max(b))),
                Partner::Boundary(k) => (c.a, Partner::Boundary(k)),
            };
            if let Some(first) = seen.insert(key, i) {
                return Some((first, i));
            }
        }
        None
    }
}

impl Contact {
    /// Whether any component of the force is prescribed.
    pub fn has_prescribed(&self) -> bool {
        self.prescribed.iter().any(Option::is_some)
    }
}

/// A contact as read from a table, with ids not yet resolved.
#[derive(Debug, Clone, PartialEq)]
pub struct ContactRecord {
    /// The contact's id.
    pub id: ContactId,
    /// `grain_a`.
    pub grain_a: GrainId,
    /// `grain_b`: a grain id or a boundary name.
    pub grain_b: PartnerRef,
    /// Contact point, m.
    pub point: Vec3,
    /// Unit normal from a to b, if given.
    pub normal: Option<Vec3>,
    /// Area, m², if given.
    pub area: Option<f64>,
    /// Prescribed force components on `grain_a`, N.
    pub prescribed: [Option<f64>; 3],
    /// The line it came from (1-based), for messages.
    pub line: Option<usize>,
}

/// `grain_b` of a contact before resolution.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub enum PartnerRef {
    /// A grain id.
    Grain(GrainId),
    /// A boundary name.
    Boundary(String),
}

/// Tolerance on |n| − 1 above which a normal is rejected rather than renormalised.
pub const NORMAL_TOLERANCE: f64 = 1e-3;

/// Largest |coordinate| (m) accepted for a centroid or contact point. A specimen 10⁶ km across is
/// a unit error or corruption, and coordinates near f64::MAX overflow when the solver squares
/// them (the normal matrix KᵀK becomes infinite and its factorisation panicked).
pub const MAX_COORDINATE: f64 = 1e9;

/// Largest accepted grain volume, m³ (a cube of [`MAX_COORDINATE`]); like the coordinate bound it
/// catches a wrong unit and keeps every product of the assembly finite.
pub const MAX_VOLUME: f64 = MAX_COORDINATE * MAX_COORDINATE * MAX_COORDINATE;

/// Largest accepted magnitude of a stress component, Pa (10¹⁵ Pa, four orders beyond any
/// material's strength): a larger value is a wrong unit or a damaged file, and squared in the
/// normal equations it would overflow (a stress of 10¹⁷⁰ Pa gave infinite forces).
pub const MAX_STRESS: f64 = 1e15;

/// Largest accepted magnitude of a prescribed or boundary-total force component, N.
pub const MAX_FORCE: f64 = 1e30;

/// The fabric of one increment, validated: ids unique, references resolved, volumes positive,
/// normals unit.
#[derive(Debug, Clone, PartialEq)]
pub struct Fabric {
    /// 2D or 3D.
    pub dim: Dim,
    /// Grains, in input order.
    pub grains: Vec<Grain>,
    /// Contacts, in input order.
    pub contacts: Vec<Contact>,
    /// Boundaries, in declaration order.
    pub boundaries: Vec<Boundary>,
    grain_index: HashMap<GrainId, usize>,
}

/// The 1-based line, in the TOML file `file`, of `key` (or, where the block does not set it, of
/// its `name`) in its `k`-th `[[boundary]]` block, the declaration of boundary `name`; `None`
/// where `file` cannot be read or that block is not this boundary's.
fn boundary_line(file: &std::path::Path, k: usize, name: &str, key: Option<&str>) -> Option<usize> {
    let text = std::fs::read_to_string(file).ok()?;
    let name_line = tables::boundary_key_line(&text, k, "name")?;
    let value = text.lines().nth(name_line - 1)?.split_once('=')?.1.split('#').next()?.trim();
    if value.trim_matches(|c| c == '"' || c == '\'') != name {
        return None;
    }
    key.and_then(|key| tables::boundary_key_line(&text, k, key)).or(Some(name_line))
}

impl Fabric {
    /// Builds and validates a fabric. `grain_lines`/contact `line`s and `source` only serve the
    /// error messages (the file the records came from).
    pub fn new(
        dim: Dim,
        grains: Vec<Grain>,
        contacts: Vec<ContactRecord>,
        boundaries: Vec<Boundary>,
        sources: &FabricSources,
    ) -> Result<Fabric, InputError> {
        let gfile = &sources.grains;
        let cfile = &sources.contacts;
        let bfile = &sources.boundaries;
        let mut grain_index = HashMap::with_capacity(grains.len());
        for (i, g) in grains.iter().enumerate() {
            let line = sources.grain_lines.get(i).copied();
            let err = |kind, col: &str, msg: String| {
                let e = InputError::new(kind, gfile, msg).in_column(col);
                match line {
                    Some(l) => e.at_line(l),
                    None => e,
                }
            };
            if let Some(prev) = grain_index.insert(g.id, i) {
                // A table without lines (HDF5): the rows, counted from 0 as in h5py.
                let prev_line = match (sources.grain_lines.get(prev), line) {
                    (Some(l), _) => format!(" (first on line {l})"),
                    (None, None) => format!(" (rows {prev} and {i} of the table, from 0)"),
                    (None, Some(_)) => String::new(),
                };
                return Err(err(InputErrorKind::Duplicate, "grain", format!("grain {} appears twice{prev_line}: grain ids must be unique", g.id)));
            }
            if g.id.0 < 0 {
                return Err(err(InputErrorKind::Value, "grain", format!("grain id {} is negative: ids are CT labels (≥ 0)", g.id)));
            }
            if !(g.volume.is_finite() && g.volume > 0.0) {
                return Err(err(InputErrorKind::Physics, "volume", format!("grain {} has volume {:e} m³: volumes must be positive and finite", g.id, g.volume)));
            }
            if g.volume > MAX_VOLUME {
                return Err(err(InputErrorKind::Physics, "volume", format!("grain {} has volume {:e} m³, beyond {MAX_VOLUME:e} m³: check the length unit", g.id, g.volume)));
            }
            if !g.centroid.iter().all(|v| v.is_finite()) {
                return Err(err(InputErrorKind::Value, "x", format!("grain {} has a non-finite centroid", g.id)));
            }
            if let Some(k) = g.centroid.iter().position(|v| v.abs() > MAX_COORDINATE) {
                return Err(err(
                    InputErrorKind::Physics,
                    ["x", "y", "z"][k],
                    format!("grain {} has a centroid coordinate of {:e} m, beyond ±{MAX_COORDINATE:e} m: check the length unit", g.id, g.centroid[k]),
                ));
            }
            if dim == Dim::Two && g.centroid.z != 0.0 {
                return Err(err(InputErrorKind::Value, "z", format!("grain {} has z = {} in a 2D fabric", g.id, g.centroid.z)));
            }
        }
        let mut names = HashMap::new();
        let mut bounds = boundaries;
        for (i, b) in bounds.iter_mut().enumerate() {
            // The line: of the key in the boundary's `[[boundary]]` block (the i-th: boundaries
            // are in declaration order) where the file is TOML (boundaries.toml, a manifest),
            // found only on error.
            let e = |kind, msg: String| {
                let key = ["normal", "total_force", "area"].into_iter().find(|k| msg.starts_with(k));
                let err = InputError::new(kind, bfile, msg).in_column(format!("boundary '{}'", b.name));
                match boundary_line(bfile, i, &b.name, key) {
                    Some(l) => err.at_line(l),
                    None => err,
                }
            };
            if b.name.is_empty() {
                return Err(InputError::new(InputErrorKind::Value, bfile, "a boundary has an empty name"));
            }
            if b.name.parse::<i64>().is_ok() {
                return Err(e(InputErrorKind::Value, "a boundary name must not be a number (it would read as a grain id)".into()));
            }
            if names.insert(b.name.clone(), i).is_some() {
                return Err(e(InputErrorKind::Duplicate, format!("boundary '{}' is declared twice", b.name)));
            }
            let n = b.normal.norm();
            if !n.is_finite() || (n - 1.0).abs() > NORMAL_TOLERANCE {
                return Err(e(InputErrorKind::Physics, format!("normal has length {n}: give the outward unit normal")));
            }
            b.normal /= n;
            if dim == Dim::Two && b.normal.z != 0.0 {
                return Err(e(InputErrorKind::Value, "normal has a z component in a 2D campaign".into()));
            }
            if let Some(f) = b.total_force {
                if !f.iter().all(|v| v.is_finite()) {
                    return Err(e(InputErrorKind::Value, "total_force is not finite".into()));
                }
                if f.iter().any(|v| v.abs() > MAX_FORCE) {
                    return Err(e(InputErrorKind::Physics, format!("total_force has a component beyond ±{MAX_FORCE:e} N: check the force unit")));
                }
            }
            if let Some(a) = b.area {
                if !(a.is_finite() && a > 0.0) {
                    return Err(e(InputErrorKind::Physics, format!("area {a} m² must be positive")));
                }
            }
        }
        let mut seen = HashMap::with_capacity(contacts.len());
        let mut out = Vec::with_capacity(contacts.len());
        let mut seen_row: HashMap<ContactId, usize> = HashMap::new();
        for (row, c) in contacts.into_iter().enumerate() {
            let err = |kind, col: &str, msg: String| {
                let e = InputError::new(kind, cfile, msg).in_column(col);
                match c.line {
                    Some(l) => e.at_line(l),
                    None => e,
                }
            };
            let prev_row = seen_row.insert(c.id, row);
            if let Some(prev) = seen.insert(c.id, c.line) {
                let prev = match (prev, prev_row) {
                    (Some(l), _) => format!(" (first on line {l})"),
                    (None, Some(r)) if c.line.is_none() => format!(" (rows {r} and {row} of the table, from 0)"),
                    _ => String::new(),
                };
                return Err(err(InputErrorKind::Duplicate, "contact", format!("contact {} appears twice{prev}: contact ids must be unique", c.id)));
            }
            let a = *grain_index.get(&c.grain_a).ok_or_else(|| {
                err(InputErrorKind::Reference, "grain_a", format!("contact {} names grain {} which is not in the grains table {}", c.id, c.grain_a, gfile.display()))
            })?;
            let b = match &c.grain_b {
                PartnerRef::Grain(gb) => {
                    let b = *grain_index.get(gb).ok_or_else(|| {
                        err(InputErrorKind::Reference, "grain_b", format!("contact {} names grain {} which is not in the grains table {}", c.id, gb, gfile.display()))
                    })?;
                    if b == a {
                        return Err(err(InputErrorKind::Reference, "grain_b", format!("contact {} joins grain {} with itself", c.id, gb)));
                    }
                    Partner::Grain(b)
                }
                PartnerRef::Boundary(name) => {
                    let known: Vec<&str> = bounds.iter().map(|b| b.name.as_str()).collect();
                    Partner::Boundary(*names.get(name).ok_or_else(|| {
                        err(
                            InputErrorKind::Reference,
                            "grain_b",
                            format!(
                                "contact {} names boundary '{}' which is not declared (declared: {}); declare it in the boundaries file or manifest",
                                c.id,
                                name,
                                if known.is_empty() { "none".to_string() } else { known.join(", ") }
                            ),
                        )
                    })?)
                }
            };
            if !c.point.iter().all(|v| v.is_finite()) {
                return Err(err(InputErrorKind::Value, "x", format!("contact {} has a non-finite contact point", c.id)));
            }
            if let Some(k) = c.point.iter().position(|v| v.abs() > MAX_COORDINATE) {
                return Err(err(
                    InputErrorKind::Physics,
                    ["x", "y", "z"][k],
                    format!("contact {} has a point coordinate of {:e} m, beyond ±{MAX_COORDINATE:e} m: check the length unit", c.id, c.point[k]),
                ));
            }
            if dim == Dim::Two && c.point.z != 0.0 {
                return Err(err(InputErrorKind::Value, "z", format!("contact {} has z = {} in a 2D fabric", c.id, c.point.z)));
            }
            let normal = match c.normal {
                None => None,
                Some(n) => {
                    let len = n.norm();
                    if !len.is_finite() || (len - 1.0).abs() > NORMAL_TOLERANCE {
                        return Err(err(InputErrorKind::Physics, "nx", format!("contact {} has a normal of length {len}: normals must be unit vectors from grain_a to grain_b", c.id)));
                    }
                    if dim == Dim::Two && n.z != 0.0 {
                        return Err(err(InputErrorKind::Value, "nz", format!("contact {} has a normal with a z component in a 2D fabric", c.id)));
                    }
                    Some(n / len)
                }
            };
            if let Some(ar) = c.area {
                if !(ar.is_finite() && ar >= 0.0) {
                    return Err(err(InputErrorKind::Physics, "area", format!("contact {} has area {ar} m²: areas must be ≥ 0", c.id)));
                }
            }
            for (k, p) in c.prescribed.iter().enumerate() {
                if let Some(v) = p {
                    if !v.is_finite() {
                        return Err(err(InputErrorKind::Value, ["fx", "fy", "fz"][k], format!("contact {} has a non-finite prescribed force", c.id)));
                    }
                    if v.abs() > MAX_FORCE {
                        return Err(err(InputErrorKind::Physics, ["fx", "fy", "fz"][k], format!("contact {} prescribes {v:e} N, beyond ±{MAX_FORCE:e} N: check the force unit", c.id)));
                    }
                }
            }
            if dim == Dim::Two && c.prescribed[2].is_some_and(|v| v != 0.0) {
                return Err(err(InputErrorKind::Value, "fz", format!("contact {} prescribes fz in a 2D fabric", c.id)));
            }
            let mut prescribed = c.prescribed;
            if dim == Dim::Two {
                prescribed[2] = None;
            }
            if let Partner::Boundary(bi) = b {
                let bd = &bounds[bi];
                if bd.smooth && prescribed[..dim.n()].iter().any(Option::is_some) && !prescribed[..dim.n()].iter().all(Option::is_some) {
                    return Err(err(
                        InputErrorKind::Value,
                        "fx",
                        format!("contact {} on smooth boundary '{}' prescribes only some force components: on a smooth boundary give all of fx, fy(, fz) or none", c.id, bd.name),
                    ));
                }
            }
            out.push(Contact { id: c.id, a, b, point: c.point, normal, area: c.area, prescribed });
        }
        Ok(Fabric { dim, grains, contacts: out, boundaries: bounds, grain_index })
    }

    /// Dense index of a grain id.
    pub fn grain_index(&self, id: GrainId) -> Option<usize> {
        self.grain_index.get(&id).copied()
    }

    /// The unit normal of contact `c` from a to b: the given one, or for a boundary contact
    /// without one, the boundary's outward normal. On a smooth boundary it is always the
    /// boundary's: its force is `λ n_B` (METHOD.md), so the image's estimate of the contact
    /// normal (a few degrees off) would make `fn` too small and `ft` spuriously non-zero.
    pub fn normal(&self, c: &Contact) -> Option<Vec3> {
        match c.b {
            Partner::Boundary(bi) if self.boundaries[bi].smooth => Some(self.boundaries[bi].normal),
            Partner::Boundary(bi) => c.normal.or(Some(self.boundaries[bi].normal)),
            Partner::Grain(_) => c.normal,
        }
    }

    /// `grain_b` of a contact as users name it: the grain id or the boundary name.
    pub fn partner_name(&self, c: &Contact) -> String {
        match c.b {
            Partner::Grain(b) => self.grains[b].id.to_string(),
            Partner::Boundary(bi) => self.boundaries[bi].name.clone(),
        }
    }

    /// "contact 17 (grain 412 – grain 977)", for messages.
    pub fn describe_contact(&self, ci: usize) -> String {
        let c = &self.contacts[ci];
        let b = match c.b {
            Partner::Grain(b) => format!("grain {}", self.grains[b].id),
            Partner::Boundary(bi) => format!("boundary '{}'", self.boundaries[bi].name),
        };
        format!("contact {} (grain {} – {})", c.id, self.grains[c.a].id, b)
    }

    /// Number of contacts of each grain (grain–grain and boundary).
    pub fn contacts_per_grain(&self) -> Vec<usize> {
        let mut n = vec![0; self.grains.len()];
        for c in &self.contacts {
            n[c.a] += 1;
            if let Partner::Grain(b) = c.b {
                n[b] += 1;
            }
        }
        n
    }

    /// A typical grain length (m): the median of `V_p^{1/N_sd}` (in 2D the volume includes the
    /// thickness, so this is only a scale, used to condition the system).
    pub fn length_scale(&self) -> f64 {
        let mut l: Vec<f64> = self.grains.iter().map(|g| g.volume.powf(1.0 / 3.0)).collect();
        median(&mut l).unwrap_or(1.0)
    }
}

/// Where the records of a fabric came from, for error messages.
#[derive(Debug, Clone, Default)]
pub struct FabricSources {
    /// The grains table.
    pub grains: std::path::PathBuf,
    /// The contacts table.
    pub contacts: std::path::PathBuf,
    /// The boundaries file (or manifest).
    pub boundaries: std::path::PathBuf,
    /// The line of each grain record (same order as the grains).
    pub grain_lines: Vec<usize>,
}

impl FabricSources {
    /// Sources for records that were generated, not read.
    pub fn generated() -> Self {
        let g = std::path::PathBuf::from(crate::error::GENERATED);
        FabricSources { grains: g.clone(), contacts: g.clone(), boundaries: g, grain_lines: Vec::new() }
    }
}

/// The measured average stress of each grain (aligned with [`Fabric::grains`]), with optional
/// standard deviations. A grain without a stress keeps its equilibrium rows and loses its stress
/// rows.
#[derive(Debug, Clone, PartialEq)]
pub struct GrainStresses {
    /// σ̄_p in Pa, or `None` where the grain has no measurement.
    pub stress: Vec<Option<Stress>>,
    /// Standard deviation of each stress component, Pa, where known.
    pub std: Vec<Option<f64>>,
    /// Where the components' errors are correlated (stresses from strains): the shape of their
    /// covariance in Voigt order (`xx yy zz yz xz xy`), normalised to trace 6, so that
    /// `Cov(σ_p) = std_p² · shape` and `std_p` stays the RMS of the components' stds. `None`
    /// (or an empty vector): independent components, each of std `std_p`. Only the fit
    /// statistics use it (χ², flags, force stds); the rows are weighted by `std_p`.
    pub noise_shape: Vec<Option<Box<NoiseShape>>>,
}

/// The shape of a grain's stress-noise covariance (see [`GrainStresses::noise_shape`]).
pub type NoiseShape = nalgebra::Matrix6<f64>;

impl GrainStresses {
    /// The noise shape of grain `p`, if its errors are correlated.
    pub fn shape(&self, p: usize) -> Option<&NoiseShape> {
        self.noise_shape.get(p).and_then(Option::as_deref)
    }
    /// No measurement for any of `n` grains.
    pub fn none(n: usize) -> Self {
        GrainStresses { stress: vec![None; n], std: vec![None; n], noise_shape: vec![None; n] }
    }
    /// Every grain measured, no uncertainties.
    pub fn from_stresses(s: Vec<Stress>) -> Self {
        let n = s.len();
        GrainStresses { stress: s.into_iter().map(Some).collect(), std: vec![None; n], noise_shape: vec![None; n] }
    }
}

/// The median of `v` (sorted in place); `None` if empty.
pub(crate) fn median(v: &mut [f64]) -> Option<f64> {
    if v.is_empty() {
        return None;
    }
    v.sort_by(f64::total_cmp);
    let n = v.len();
    Some(if n % 2 == 1 { v[n / 2] } else { 0.5 * (v[n / 2 - 1] + v[n / 2]) })
}
