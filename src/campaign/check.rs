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
    let w = physics_warnings(f, &li.stresses, &counts, Some(&li.report), volume.is_some(), m.diagnostics.symmetry_tolerance);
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
                        let _ = writeln!(s, "  warning: {} {}", w.count, w.message);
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

/// The physically suspect features of an increment, each with its count (issue: warnings, not
/// silence): rattlers, grains with fewer than N_sd + 1 contacts, N_c/N_p above the uniqueness
/// bound, asymmetric measured stresses, diffraction grains without a CT partner and CT grains
/// without a measurement, ambiguous matches, rejected diffraction grains, nothing measured, no
/// volume for ⟨σ⟩. Used by `check`, `solve` and `run`.
pub fn physics_warnings(
    f: &crate::fabric::Fabric,
    stresses: &crate::fabric::GrainStresses,
    counts: &crate::assemble::Counts,
    report: Option<&super::load::LoadReport>,
    volume_known: bool,
    symmetry_tolerance: f64,
) -> Vec<Warning> {
    let need = f.dim.n() + 1;
    let few = f.contacts_per_grain().iter().filter(|&&n| n > 0 && n < need).count();
    let mut w = Vec::new();
    let mut warn = |kind, count: usize, message: String| {
        if count > 0 {
            w.push(Warning { kind, count, message });
        }
    };
    warn(WarningKind::Rattlers, counts.rattlers, "rattlers (grains without contact): they keep no equations".into());
    warn(
        WarningKind::FewContacts,
        few,
        format!("grains with fewer than N_sd + 1 = {need} contacts: their stress can only be partly carried (1 contact: zero; 2: uniaxial{})", if f.dim == Dim::Three { "; 3: planar" } else { "" }),
    );
    if counts.contacts_per_grain() > counts.bound() {
        warn(
            WarningKind::OverBound,
            1,
            format!("N_c/N_p = {:.2} is above the uniqueness bound N_sd + 1 = {}: the forces are not determined by the count alone", counts.contacts_per_grain(), counts.bound()),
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
        warn(WarningKind::NoVolume, 1, "no volume given and no box bounded by the boundaries: ⟨σ⟩ (Eq. 11) cannot be computed; give volume".into());
    }
    w
}
