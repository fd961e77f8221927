//! `grainforce check campaign.toml`: validate a campaign without solving.
//!
//! [`check`] reads the manifest (an error there is returned: exit code 2), then loads every
//! increment ([`super::load::load_increment`]), collecting each increment's error instead of
//! stopping at the first, and counts what the solve would see: grains, contacts, measured grains,
//! `N_c / N_p` against the uniqueness bound `N_sd + 1`, rattlers, grains with too few contacts,
//! and the matching statistics. [`CheckReport::render`] prints it; [`CheckReport::exit_code`] is
//! 0 when every increment loaded, 1 otherwise.

use std::fmt::Write;
use std::path::{Path, PathBuf};

use crate::assemble::{assemble, AssembleParams, Counts};
use crate::error::InputError;
use crate::fabric::{Dim, GrainId};
use crate::tensor::asymmetry;

use super::load::{load_increment, LoadReport};
use super::manifest::Manifest;

/// What kind of warning.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum WarningKind {
    /// Grains without any contact.
    Rattlers,
    /// Grains with contacts, but fewer than `N_sd + 1`.
    FewContacts,
    /// `N_c / N_p` above `N_sd + 1`: more unknowns than the count allows for uniqueness.
    OverBound,
    /// Measured stresses whose asymmetry exceeds the tolerance.
    Asymmetric,
    /// Diffraction grains without a CT partner.
    UnmatchedDiffraction,
    /// CT grains without a measurement.
    UnmeasuredCt,
    /// Ambiguous matches.
    Ambiguous,
    /// Diffraction grains rejected by the quality filters.
    Rejected,
    /// No grain is measured.
    NothingMeasured,
    /// No volume given and none can be estimated from the boundaries.
    NoVolume,
    /// Contacts whose point is far from where the grains' equivalent spheres meet, for both
    /// grains ([`misplaced_contact_points`]).
    ContactPointFar,
    /// Contacts on a smooth boundary whose prescribed force is not along the boundary's normal
    /// ([`tangential_on_smooth`]).
    TangentialOnSmooth,
}

/// A warning with the number of items it concerns.
#[derive(Debug, Clone, PartialEq)]
pub struct Warning {
    /// Its kind.
    pub kind: WarningKind,
    /// How many grains (or increments) it concerns.
    pub count: usize,
    /// What it means.
    pub message: String,
}

impl Warning {
    /// As printed: the count and what it counts ("3 grains with fewer than …"), or the message
    /// alone for a warning about the increment as a whole (no volume, nothing measured, the
    /// uniqueness bound).
    pub fn render(&self) -> String {
        match self.kind {
            WarningKind::NoVolume | WarningKind::NothingMeasured | WarningKind::OverBound => self.message.clone(),
            _ => format!("{} {}", self.count, self.message),
        }
    }
}

/// The counts of one increment that loaded.
#[derive(Debug, Clone)]
pub struct IncrementStats {
    /// The structural counts of its system (as `solve` would assemble it).
    pub counts: Counts,
    /// Grains with at least one and fewer than `N_sd + 1` contacts.
    pub few_contacts: Vec<GrainId>,
    /// Ω (m³) and where it comes from, if known.
    pub volume: Option<(f64, &'static str)>,
    /// The load report (sources, rejected grains, matching).
    pub load: LoadReport,
    /// Warnings, each with its count.
    pub warnings: Vec<Warning>,
}

/// One increment's check.
#[derive(Debug, Clone)]
pub struct IncrementCheck {
    /// The increment id.
    pub id: i64,
    /// Its manifest line.
    pub line: Option<usize>,
    /// The counts, or the error that stopped its loading.
    pub result: Result<IncrementStats, InputError>,
}

/// The result of [`check`].
#[derive(Debug, Clone)]
pub struct CheckReport {
    /// The manifest file.
    pub manifest: PathBuf,
    /// The manifest, as read.
    pub campaign: Manifest,
    /// One entry per increment, in manifest order.
    pub increments: Vec<IncrementCheck>,
}

/// Reads the manifest and loads every increment without solving. An unreadable manifest is the
/// error; an increment that cannot be loaded is recorded in its [`IncrementCheck`].
pub fn check(manifest_path: &Path) -> Result<CheckReport, InputError> {
    let m = Manifest::read(manifest_path)?;
    let increments = m
        .increments
        .iter()
        .map(|inc| IncrementCheck { id: inc.id, line: inc.line, result: check_one(&m, inc) })
        .collect();
    Ok(CheckReport { manifest: manifest_path.to_path_buf(), campaign: m, increments })
}

fn check_one(m: &Manifest, inc: &super::manifest::IncrementSpec) -> Result<IncrementStats, InputError> {
    let li = load_increment(m, inc)?;
    let f = &li.fabric;
    let counts = assemble(f, &li.stresses, &AssembleParams::default()).counts;
    let need = f.dim.n() + 1;
    let per = f.contacts_per_grain();
    let few: Vec<GrainId> = per.iter().enumerate().filter(|(_, &n)| n > 0 && n < need).map(|(i, _)| f.grains[i].id).collect();
    let volume = match inc.volume {
        Some(v) => Some((v, "given")),
        None => crate::diagnostics::assembly_volume(f, m.thickness).ok().map(|v| (v, "box bounded by the boundaries")),
    };
    let w = physics_warnings(f, &li.stresses, &counts, Some(&li.report), volume.is_some(), m.diagnostics.symmetry_tolerance, m.thickness);
    Ok(IncrementStats { counts, few_contacts: few, volume, load: li.report, warnings: w })
}

impl CheckReport {
    /// Whether every increment loaded.
    pub fn all_ok(&self) -> bool {
        self.increments.iter().all(|i| i.result.is_ok())
    }

    /// The exit code of `grainforce check`: 0 when every increment loaded, 1 otherwise (2, an
    /// unreadable manifest, is [`check`] returning an error).
    pub fn exit_code(&self) -> i32 {
        if self.all_ok() {
            0
        } else {
            1
        }
    }

    /// The errors, one per failed increment.
    pub fn errors(&self) -> Vec<(i64, &InputError)> {
        self.increments.iter().filter_map(|i| i.result.as_ref().err().map(|e| (i.id, e))).collect()
    }

    /// The report as text for the terminal.
    pub fn render(&self) -> String {
        let m = &self.campaign;
        let mut s = String::new();
        let _ = writeln!(s, "campaign '{}' ({}): {}D, units {}, {}, {}", m.name, self.manifest.display(), m.dim.n(), m.units.length, m.units.stress, m.units.force);
        if let Some(mat) = &m.material {
            let what = match (mat.preset, mat.symmetry()) {
                (Some(p), _) => format!("preset {p}"),
                (None, Some(sym)) => format!("{sym} crystal ({} frame)", mat.frame),
                (None, None) => "isotropic".into(),
            };
            let _ = writeln!(s, "material: {what}");
        }
        let names: Vec<String> = m.boundaries.iter().map(|b| format!("{}{}", b.name, if b.smooth { " (smooth)" } else { "" })).collect();
        let _ = writeln!(s, "boundaries: {}", if names.is_empty() { "none".into() } else { names.join(", ") });
        let _ = writeln!(s, "solver: {}   increments: {}", m.solver.method, m.increments.len());
        let mut totals: Vec<(WarningKind, usize, usize)> = Vec::new(); // kind, increments, items
        for ic in &self.increments {
            let line = ic.line.map(|l| format!(" (line {l})")).unwrap_or_default();
            match &ic.result {
                Err(e) => {
                    let _ = writeln!(s, "\nincrement {}{line}: ERROR\n  {e}", ic.id);
                }
                Ok(st) => {
                    let c = &st.counts;
                    let _ = writeln!(s, "\nincrement {}{line}: ok", ic.id);
                    let _ = writeln!(s, "  stresses from  {}", st.load.stress_source);
                    let _ = writeln!(
                        s,
                        "  grains         {} ({} measured, {} rattlers, {} with fewer than {} contacts)",
                        c.grains,
                        c.measured,
                        c.rattlers,
                        st.few_contacts.len(),
                        c.dim + 1
                    );
                    let _ = writeln!(s, "  contacts       {} ({} grain–grain, {} boundary), {} prescribed components", c.contacts, c.grain_contacts, c.boundary_contacts, c.prescribed);
                    let _ = writeln!(
                        s,
                        "  N_c/N_p        {:.2} (uniqueness bound N_sd+1 = {}){}   unknowns {}   equations {}",
                        c.contacts_per_grain(),
                        c.bound(),
                        if c.contacts_per_grain() > c.bound() { " OVER THE BOUND" } else { "" },
                        c.unknowns,
                        c.equations
                    );
                    match st.volume {
                        Some((v, src)) => {
                            let _ = writeln!(s, "  volume Ω       {v:.4e} m³ ({src})");
                        }
                        None => {
                            let _ = writeln!(s, "  volume Ω       unknown");
                        }
                    }
                    if st.load.diffraction_grains > 0 || !st.load.rejected.is_empty() {
                        let _ = writeln!(s, "  diffraction    {} grains accepted, {} rejected by the quality filters", st.load.diffraction_grains, st.load.rejected.len());
                        for (id, why) in st.load.rejected.iter().take(10) {
                            let _ = writeln!(s, "    rejected grain {id}: {why}");
                        }
                    }
                    if let Some(mo) = &st.load.matching {
                        let how = if mo.by_id { "by id (no positions in the file)" } else { "by position" };
                        let rms = mo.report.rms_distance.map(|d| format!(", RMS distance {d:.3e} m")).unwrap_or_default();
                        let _ = writeln!(
                            s,
                            "  matching       {} pairs {how}{rms}; unmatched: {} CT, {} diffraction; {} ambiguous",
                            mo.pairs,
                            mo.unmatched_ct.len(),
                            mo.unmatched_dif.len() + mo.no_position.len(),
                            mo.ambiguous.len()
                        );
                        let t = &mo.transform;
                        let tr = t.translation;
                        let _ = writeln!(
                            s,
                            "  transform      rotation {:.4}° about [{:.4}, {:.4}, {:.4}], translation [{:.4e}, {:.4e}, {:.4e}] m{}",
                            t.rotation_angle_deg(),
                            axis(t).0,
                            axis(t).1,
                            axis(t).2,
                            tr.x,
                            tr.y,
                            tr.z,
                            mo.fit.as_ref().map(|f| format!(" (fitted: residual RMS {:.3e} m, {} inliers of {}, {} iterations)", f.residual_rms, f.inliers, f.points, f.iterations)).unwrap_or_default()
                        );
                        for a in mo.ambiguous.iter().take(10) {
                            let _ = writeln!(s, "    ambiguous {a}");
                        }
                        if !mo.unmatched_dif.is_empty() {
                            let _ = writeln!(s, "    unmatched diffraction grains: {}", list(&mo.unmatched_dif));
                        }
                        if !mo.unmatched_ct.is_empty() {
                            let ids: Vec<i64> = mo.unmatched_ct.iter().map(|g| g.0).collect();
                            let _ = writeln!(s, "    unmeasured CT grains: {}", list(&ids));
                        }
                    }
                    for w in &st.warnings {
                        let _ = writeln!(s, "  warning: {}", w.render());
                        match totals.iter_mut().find(|t| t.0 == w.kind) {
                            Some(t) => {
                                t.1 += 1;
                                t.2 += w.count;
                            }
                            None => totals.push((w.kind, 1, w.count)),
                        }
                    }
                }
            }
        }
        let failed = self.errors().len();
        let _ = writeln!(s, "\nsummary: {} increments, {} ok, {} with errors", self.increments.len(), self.increments.len() - failed, failed);
        for (kind, incs, items) in totals {
            let _ = writeln!(s, "  {kind:?}: {items} in {incs} increment{}", if incs == 1 { "" } else { "s" });
        }
        s
    }
}

fn axis(t: &crate::strain::matching::RigidTransform) -> (f64, f64, f64) {
    let v = t.rotation_vector_deg();
    let n = v.norm();
    if n == 0.0 {
        (0.0, 0.0, 1.0)
    } else {
        (v.x / n, v.y / n, v.z / n)
    }
}

fn list(ids: &[i64]) -> String {
    let mut out: Vec<String> = ids.iter().take(20).map(i64::to_string).collect();
    if ids.len() > 20 {
        out.push(format!("… ({} in all)", ids.len()));
    }
    out.join(", ")
}

/// Default tolerance of the contact-point check ([`misplaced_contact_points`]), in equivalent
/// radii: a contact point is suspect when it lies more than half a radius from where *both* of
/// its grains' equivalent spheres meet. Generated polydisperse packings (`synth`) and YADE's
/// packings put their points within a few per cent of a radius of it; irregular sand grains
/// (aspect ratios up to ~1.6) move a point by up to about half a radius for one of the two grains,
/// rarely for both; a point in the wrong units, frame or row, or on the far side of a grain, is off
/// by a radius or more.
pub const CONTACT_POINT_TOLERANCE: f64 = 0.5;

/// The equivalent-sphere radius of grain `g`: `r = (3V/4π)^{1/3}` in 3D; in 2D, where the volume
/// is area × thickness, `r = (A/π)^{1/2}` with `A = V / thickness` (`None` without a thickness, or
/// for a volume that is not positive and finite).
pub fn equivalent_radius(dim: Dim, volume: f64, thickness: Option<f64>) -> Option<f64> {
    let r = match dim {
        Dim::Three => (3.0 * volume / (4.0 * std::f64::consts::PI)).cbrt(),
        Dim::Two => (volume / (thickness? * std::f64::consts::PI)).sqrt(),
    };
    (r.is_finite() && r > 0.0).then_some(r)
}

/// The contacts (indices into `f.contacts`) whose point is far from where the equivalent spheres
/// of its grains meet, for every grain of the contact, with radii from [`equivalent_radius`].
///
/// For a grain–grain contact between `a` and `b`, with `u` the unit vector from `c_a` to `c_b`,
/// the spheres' surfaces face each other at `s_a = c_a + r_a u` and `s_b = c_b − r_b u`; the
/// contact is far when `|x − s_a| > tol · r_a` **and** `|x − s_b| > tol · r_b`. For a boundary
/// contact, `u` is the contact normal (into the boundary; the boundary's normal where the contact
/// has none) and only grain `a` is tested. Where `u` is undefined (coincident centres, no
/// normal), the distance from the sphere's surface `| |x − c| − r |` is used instead. The distance
/// from the facing point is never smaller than that from the surface, so a point far from both
/// surfaces is always caught; it also catches a point moved to the far side of a grain, which
/// is on that grain's surface but a diameter from where it touches its partner.
///
/// `None` when the radii cannot be computed (2D without a thickness).
pub fn misplaced_contact_points(f: &crate::fabric::Fabric, thickness: Option<f64>, tol: f64) -> Option<Vec<usize>> {
    if f.dim == Dim::Two && thickness.is_none() {
        return None;
    }
    let radius = |p: usize| equivalent_radius(f.dim, f.grains[p].volume, thickness);
    // Distance of `x` from grain `p`'s sphere where it faces along `u` (unit), in radii.
    let off = |p: usize, x: &crate::tensor::Vec3, u: Option<crate::tensor::Vec3>| -> Option<f64> {
        let r = radius(p)?;
        let c = f.grains[p].centroid;
        Some(match u {
            Some(u) => (x - (c + u * r)).norm() / r,
            None => ((x - c).norm() - r).abs() / r,
        })
    };
    let unit = |v: crate::tensor::Vec3| {
        let n = v.norm();
        (n > 0.0 && n.is_finite()).then(|| v / n)
    };
    let far = f
        .contacts
        .iter()
        .enumerate()
        .filter(|(_, c)| {
            let x = c.point;
            match c.b {
                crate::fabric::Partner::Grain(b) => {
                    let u = unit(f.grains[b].centroid - f.grains[c.a].centroid);
                    let fa = off(c.a, &x, u).is_some_and(|d| d > tol);
                    fa && off(b, &x, u.map(|u| -u)).is_some_and(|d| d > tol)
                }
                crate::fabric::Partner::Boundary(_) => {
                    let u = f.normal(c).and_then(unit);
                    off(c.a, &x, u).is_some_and(|d| d > tol)
                }
            }
        })
        .map(|(i, _)| i)
        .collect();
    Some(far)
}

/// The physically suspect features of an increment, each with its count (issue: warnings, not
/// silence): rattlers, grains with fewer than N_sd + 1 contacts, N_c/N_p above the uniqueness
/// bound, asymmetric measured stresses, diffraction grains without a CT partner and CT grains
/// without a measurement, ambiguous matches, rejected diffraction grains, nothing measured, no
/// volume for ⟨σ⟩, contact points far from both grains ([`misplaced_contact_points`] with
/// [`CONTACT_POINT_TOLERANCE`]; `thickness` is the out-of-plane thickness of a 2D fabric, without
/// which that check is not made in 2D). Used by `check`, `solve` and `run`.
pub fn physics_warnings(
    f: &crate::fabric::Fabric,
    stresses: &crate::fabric::GrainStresses,
    counts: &crate::assemble::Counts,
    report: Option<&super::load::LoadReport>,
    volume_known: bool,
    symmetry_tolerance: f64,
    thickness: Option<f64>,
) -> Vec<Warning> {
    let need = f.dim.n() + 1;
    let few = f.contacts_per_grain().iter().filter(|&&n| n > 0 && n < need).count();
    let mut w = Vec::new();
    let mut warn = |kind, count: usize, message: String| {
        if count > 0 {
            w.push(Warning { kind, count, message });
        }
    };
    warn(WarningKind::Rattlers, counts.rattlers, "grains without contact: they keep no equations (the network statistic `rattlers` counts also those with too few force-carrying contacts)".into());
    warn(
        WarningKind::FewContacts,
        few,
        format!("grains with fewer than N_sd + 1 = {need} contacts: their stress can only be partly carried (1 contact: zero; 2: uniaxial{})", if f.dim == Dim::Three { "; 3: planar" } else { "" }),
    );
    if counts.contacts_per_grain() > counts.bound() {
        warn(
            WarningKind::OverBound,
            1,
            format!("N_c/N_p = {}/{} = {:.4} is above the uniqueness bound N_sd + 1 = {}: the forces are not determined by the count alone", counts.contacts, counts.grains, counts.contacts_per_grain(), counts.bound()),
        );
    }
    let tol = symmetry_tolerance;
    let asym = stresses.stress.iter().flatten().filter(|s| asymmetry(&s.0) > tol).count();
    warn(WarningKind::Asymmetric, asym, format!("measured stresses asymmetric beyond {tol:e} (relative)"));
    if let Some(mo) = report.and_then(|r| r.matching.as_ref()) {
        warn(WarningKind::UnmatchedDiffraction, mo.unmatched_dif.len() + mo.no_position.len(), "diffraction grains without a CT partner (their stress is not used)".into());
        warn(WarningKind::UnmeasuredCt, mo.unmatched_ct.len(), "CT grains without a diffraction partner (equilibrium rows only)".into());
        warn(WarningKind::Ambiguous, mo.ambiguous.len(), "ambiguous matches".into());
    }
    warn(WarningKind::Rejected, report.map_or(0, |r| r.rejected.len()), "diffraction grains rejected by the quality filters".into());
    if counts.measured == 0 {
        warn(WarningKind::NothingMeasured, 1, "no grain has a measured stress: only prescribed forces and boundary totals constrain the forces".into());
    }
    if !volume_known {
        let what = if f.dim == Dim::Two && thickness.is_none() {
            "no volume given and no thickness for the 2D box bounded by the boundaries: ⟨σ⟩ (Eq. 11) cannot be computed; give the thickness (solve --thickness, the manifest's thickness) or the volume"
        } else {
            "no volume given and no box bounded by the boundaries: ⟨σ⟩ (Eq. 11) cannot be computed; give volume"
        };
        warn(WarningKind::NoVolume, 1, what.into());
    }
    if let Some(far) = misplaced_contact_points(f, thickness, CONTACT_POINT_TOLERANCE) {
        let examples: Vec<String> = far.iter().take(5).map(|&i| f.describe_contact(i)).collect();
        warn(
            WarningKind::ContactPointFar,
            far.len(),
            format!(
                "contacts whose point is more than {CONTACT_POINT_TOLERANCE} equivalent radii from where both grains' surfaces meet (e.g. {}{}): check the contact table's units, frame and grain ids; their lever arms are wrong",
                examples.join(", "),
                if far.len() > 5 { ", …" } else { "" }
            ),
        );
    }
    let slanted = tangential_on_smooth(f);
    if let Some(&(_, worst)) = slanted.iter().max_by(|a, b| a.1.total_cmp(&b.1)) {
        let examples: Vec<String> = slanted.iter().take(5).map(|&(i, _)| f.describe_contact(i)).collect();
        warn(
            WarningKind::TangentialOnSmooth,
            slanted.len(),
            format!(
                "contacts on a smooth boundary prescribe a force with a tangential part (e.g. {}{}; up to {:.1e} of the force): a smooth boundary carries normal force only, but the prescribed force is used as given; give it along the boundary's normal, or declare the boundary smooth = false",
                examples.join(", "),
                if slanted.len() > 5 { ", …" } else { "" },
                worst
            ),
        );
    }
    w
}

/// Relative tangential part `|f − (f·n)n| / |f|` above which a prescribed force on a smooth
/// boundary is reported (round-off of a force written along a tilted normal stays far below).
pub const TANGENTIAL_TOLERANCE: f64 = 1e-6;

/// The contacts on a smooth boundary whose prescribed force has a tangential part above
/// [`TANGENTIAL_TOLERANCE`] of its magnitude, with that fraction. A smooth wall's reaction is
/// `f = λ n_B` (METHOD.md); a prescribed force is moved to the right-hand side whole (Eq. 8), so
/// a tangential part is an inconsistency of the data the solve cannot remove.
pub fn tangential_on_smooth(f: &crate::fabric::Fabric) -> Vec<(usize, f64)> {
    let n = f.dim.n();
    f.contacts
        .iter()
        .enumerate()
        .filter_map(|(i, c)| {
            let crate::fabric::Partner::Boundary(bi) = c.b else { return None };
            let bd = &f.boundaries[bi];
            if !bd.smooth || !c.has_prescribed() {
                return None;
            }
            let mut v = crate::tensor::Vec3::zeros();
            for k in 0..n {
                v[k] = c.prescribed[k].unwrap_or(0.0);
            }
            let t = (v - bd.normal * v.dot(&bd.normal)).norm();
            let frac = t / v.norm().max(f64::MIN_POSITIVE);
            (t > 0.0 && frac > TANGENTIAL_TOLERANCE).then_some((i, frac))
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fabric::{Boundary, ContactId, ContactRecord, Fabric, FabricSources, Grain, PartnerRef};
    use crate::tensor::Vec3;
    use std::f64::consts::PI;

    /// Grain 1 of radius 1 at the origin, grain 2 of radius 2 at x = 3 (touching at x = 1), a wall
    /// `zmin` below grain 1 (touching at z = −1); the grain–grain contact point at `p`, the
    /// boundary one at `q`.
    fn pair(p: Vec3, q: Vec3) -> Fabric {
        let grains = vec![
            Grain { id: GrainId(1), centroid: Vec3::zeros(), volume: 4.0 / 3.0 * PI },
            Grain { id: GrainId(2), centroid: Vec3::new(3.0, 0.0, 0.0), volume: 4.0 / 3.0 * PI * 8.0 },
        ];
        let contact = |id, b, point| ContactRecord { id: ContactId(id), grain_a: GrainId(1), grain_b: b, point, normal: None, area: None, prescribed: [None; 3], line: None };
        let contacts = vec![contact(0, PartnerRef::Grain(GrainId(2)), p), contact(1, PartnerRef::Boundary("zmin".into()), q)];
        let wall = Boundary { name: "zmin".into(), normal: Vec3::new(0.0, 0.0, -1.0), smooth: true, total_force: None, area: None };
        Fabric::new(Dim::Three, grains, contacts, vec![wall], &FabricSources::generated()).unwrap()
    }

    fn far(p: Vec3, q: Vec3) -> Vec<usize> {
        misplaced_contact_points(&pair(p, q), None, CONTACT_POINT_TOLERANCE).unwrap()
    }

    #[test]
    fn equivalent_radius_of_a_sphere_and_of_a_disc() {
        assert!((equivalent_radius(Dim::Three, 4.0 / 3.0 * PI * 8.0, None).unwrap() - 2.0).abs() < 1e-15);
        // 2D: the volume is area × thickness.
        assert!((equivalent_radius(Dim::Two, PI * 4.0 * 0.01, Some(0.01)).unwrap() - 2.0).abs() < 1e-15);
        assert_eq!(equivalent_radius(Dim::Two, 1.0, None), None);
        assert_eq!(equivalent_radius(Dim::Three, -1.0, None), None);
    }

    #[test]
    fn contact_point_far_from_both_grains_is_flagged_and_only_then() {
        let wall_ok = Vec3::new(0.0, 0.0, -1.0);
        // Where the spheres touch; 0.4 r_a off along the line (b: 0.2 r_b): not flagged.
        assert!(far(Vec3::new(1.0, 0.0, 0.0), wall_ok).is_empty());
        assert!(far(Vec3::new(1.4, 0.0, 0.0), wall_ok).is_empty());
        // 0.9 off sideways: 0.9 r_a but 0.45 r_b, near grain b: not flagged.
        assert!(far(Vec3::new(1.0, 0.9, 0.0), wall_ok).is_empty());
        // 1.2 off sideways: 1.2 r_a and 0.6 r_b: flagged.
        assert_eq!(far(Vec3::new(1.0, 1.2, 0.0), wall_ok), vec![0]);
        // The far side of grain a: on its surface, but 2 r_a from where it touches b (and 1 r_b).
        assert_eq!(far(Vec3::new(-1.0, 0.0, 0.0), wall_ok), vec![0]);
        // Boundary contacts: grain a only, along the boundary's normal; 0.6 r_a off: flagged.
        assert!(far(Vec3::new(1.0, 0.0, 0.0), Vec3::new(0.0, 0.4, -1.0)).is_empty());
        assert_eq!(far(Vec3::new(1.0, 0.0, 0.0), Vec3::new(0.0, 0.0, -1.6)), vec![1]);
        assert_eq!(far(Vec3::new(1.0, 0.0, 0.0), Vec3::new(0.0, 0.0, 1.0)), vec![1]);
    }

    #[test]
    fn the_warning_counts_and_names_the_contacts() {
        let f = pair(Vec3::new(-1.0, 0.0, 0.0), Vec3::new(0.0, 0.0, 1.0));
        let stresses = crate::fabric::GrainStresses::none(2);
        let counts = assemble(&f, &stresses, &AssembleParams::default()).counts;
        let w = physics_warnings(&f, &stresses, &counts, None, true, 1e-3, None);
        let w = w.iter().find(|w| w.kind == WarningKind::ContactPointFar).expect("the warning");
        assert_eq!(w.count, 2);
        assert!(w.message.contains("contact 0 (grain 1 – grain 2)") && w.message.contains("contact 1 (grain 1 – boundary 'zmin')"), "{}", w.message);
    }

    /// A prescribed force on a smooth wall: along its normal, no warning; with a tangential
    /// part of 3/5 of it, the warning names the contact and the fraction.
    #[test]
    fn a_tangential_force_on_a_smooth_wall_is_reported() {
        let mut f = pair(Vec3::new(1.0, 0.0, 0.0), Vec3::new(0.0, 0.0, -1.0));
        f.boundaries[0].smooth = true;
        f.contacts[1].prescribed = [Some(0.0), Some(0.0), Some(5.0)];
        assert!(tangential_on_smooth(&f).is_empty());
        f.contacts[1].prescribed = [Some(3.0), Some(0.0), Some(4.0)];
        let got = tangential_on_smooth(&f);
        assert_eq!(got.len(), 1);
        assert_eq!(got[0].0, 1);
        assert!((got[0].1 - 0.6).abs() < 1e-15, "{got:?}");
        let stresses = crate::fabric::GrainStresses::none(2);
        let counts = assemble(&f, &stresses, &AssembleParams::default()).counts;
        let w = physics_warnings(&f, &stresses, &counts, None, true, 1e-3, None);
        let w = w.iter().find(|w| w.kind == WarningKind::TangentialOnSmooth).expect("the warning");
        assert_eq!(w.count, 1);
        assert!(w.message.contains("contact 1 (grain 1 – boundary 'zmin')") && w.message.contains("6.0e-1"), "{}", w.message);
        // The same wall declared rough: nothing to report.
        f.boundaries[0].smooth = false;
        assert!(tangential_on_smooth(&f).is_empty());
    }
}
