//! The per-increment report of a results file (`grainforce report`), as text and as JSON.
//!
//! For every increment (or one): status, counts, rank, residual, ⟨σ⟩ measured (Eq. 11),
//! reconstructed (Eq. 12) and applied with their relative differences ‖a − b‖_F / ‖b‖_F, the
//! flagged grains with their misfit, every per-increment extra variable the file declares, and a
//! summary (count, mean, min, max) of every per-grain and per-contact extra variable.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use serde::Serialize;

use crate::output::netcdf::{ExtraKind, IncrementRecord, ResultsFile};
use crate::tensor::Mat3;

/// The report of a results file.
#[derive(Debug, Clone, Serialize)]
pub struct Report {
    /// The results file.
    pub file: String,
    /// Its `title`.
    pub title: String,
    /// Its `campaign`.
    pub campaign: String,
    /// 2 or 3.
    pub dim: usize,
    /// The rule by which grains are flagged (empty if the file states none).
    pub flag_rule: String,
    /// The increments reported, by increasing id.
    pub increments: Vec<IncrementReport>,
}

/// One increment of a [`Report`].
#[derive(Debug, Clone, Serialize)]
pub struct IncrementReport {
    /// The increment id.
    pub id: i64,
    /// Status code (0 ok).
    pub status: i32,
    /// The status's meaning from the file's `flag_meanings`.
    pub status_meaning: String,
    /// Why it failed, or warnings.
    pub message: String,
    /// Applied load, N.
    pub applied_load: Option<f64>,
    /// Grains.
    pub n_grains: i64,
    /// Contacts.
    pub n_contacts: i64,
    /// Scalar unknowns.
    pub n_unknowns: i64,
    /// Equations.
    pub n_equations: i64,
    /// Numerical rank of K.
    pub rank: i64,
    /// Grains flagged.
    pub n_flagged: i64,
    /// ‖W(K f − b)‖ / ‖W b‖.
    pub relative_residual: Option<f64>,
    /// Condition estimate of the row-scaled K.
    pub condition_estimate: Option<f64>,
    /// ⟨σ⟩ and the relative differences.
    pub macro_stress: MacroStress,
    /// Grains flagged as mis-measured, by id.
    pub flagged_grains: Vec<FlaggedGrain>,
    /// Whether any grain of the increment was assessed (has `flagged` set).
    pub flagging_assessed: bool,
    /// Every per-increment extra variable declared in the file, in declaration order.
    pub extra: Vec<ExtraValue>,
    /// Every per-grain and per-contact extra variable, summarised over the increment.
    pub extra_summaries: Vec<ExtraSummary>,
}

/// ⟨σ⟩ of an increment, in Voigt order (`xx yy zz yz xz xy`; 2D: `xx yy xy`), Pa.
#[derive(Debug, Clone, Serialize)]
pub struct MacroStress {
    /// Component names, e.g. `["xx", "yy", "xy"]`.
    pub components: Vec<String>,
    /// Σ V_p σ̄_p / Σ V_p (Eq. 11).
    pub measured: Vec<Option<f64>>,
    /// From the solved forces (Eq. 12).
    pub reconstructed: Vec<Option<f64>>,
    /// Applied, where known.
    pub applied: Option<Vec<Option<f64>>>,
    /// ‖reconstructed − measured‖_F / ‖measured‖_F.
    pub reconstructed_vs_measured: Option<f64>,
    /// ‖reconstructed − applied‖_F / ‖applied‖_F over the known applied components.
    pub reconstructed_vs_applied: Option<f64>,
    /// ‖measured − applied‖_F / ‖applied‖_F over the known applied components.
    pub measured_vs_applied: Option<f64>,
}

/// A flagged grain.
#[derive(Debug, Clone, Serialize)]
pub struct FlaggedGrain {
    /// The grain id.
    pub id: i64,
    /// Its misfit.
    pub misfit: Option<f64>,
}

/// The value of a per-increment extra variable.
#[derive(Debug, Clone, Serialize)]
pub struct ExtraValue {
    /// Variable name.
    pub name: String,
    /// UDUNITS units.
    pub units: String,
    /// Description.
    pub long_name: String,
    /// Value (None where NaN or absent).
    pub value: Option<f64>,
}

/// A per-grain or per-contact extra variable over one increment.
#[derive(Debug, Clone, Serialize)]
pub struct ExtraSummary {
    /// Variable name.
    pub name: String,
    /// `grain` or `contact`.
    pub kind: String,
    /// UDUNITS units.
    pub units: String,
    /// Description.
    pub long_name: String,
    /// Records with a finite value.
    pub count: usize,
    /// Their mean.
    pub mean: Option<f64>,
    /// Their minimum.
    pub min: Option<f64>,
    /// Their maximum.
    pub max: Option<f64>,
}

/// An error while building a report.
#[derive(Debug, thiserror::Error)]
pub enum ReportError {
    /// The requested increment is not in the file.
    #[error("{}: no increment {id} (the file has {available})", path.display())]
    NoIncrement {
        /// The results file.
        path: PathBuf,
        /// The increment asked for.
        id: i64,
        /// The ids the file has.
        available: String,
    },
}

fn finite(v: f64) -> Option<f64> {
    v.is_finite().then_some(v)
}

fn voigt(m: &Mat3, dim: usize) -> Vec<Option<f64>> {
    let idx: &[(usize, usize)] = if dim == 2 {
        &[(0, 0), (1, 1), (0, 1)]
    } else {
        &[(0, 0), (1, 1), (2, 2), (1, 2), (0, 2), (0, 1)]
    };
    idx.iter().map(|&(i, j)| finite(m[(i, j)])).collect()
}

/// Builds the report of `results` (read from `source`) for every increment, or only for
/// `increment`.
pub fn build_report(results: &ResultsFile, source: &Path, increment: Option<i64>) -> Result<Report, ReportError> {
    let incs: Vec<&IncrementRecord> = match increment {
        Some(id) => vec![results.increment(id).ok_or_else(|| ReportError::NoIncrement {
            path: source.to_path_buf(),
            id,
            available: if results.increments.is_empty() {
                "no increment".into()
            } else {
                format!(
                    "increments {}",
                    results.increment_ids().iter().map(|i| i.to_string()).collect::<Vec<_>>().join(", ")
                )
            },
        })?],
        None => results.increments.iter().collect(),
    };
    Ok(Report {
        file: source.display().to_string(),
        title: results.meta.title.clone(),
        campaign: results.meta.campaign.clone(),
        dim: results.dim,
        flag_rule: results.meta.flag_rule.clone(),
        increments: incs.into_iter().map(|i| increment_report(results, i)).collect(),
    })
}

fn increment_report(results: &ResultsFile, inc: &IncrementRecord) -> IncrementReport {
    let d = results.dim;
    // In 2D the z row and column are not stored (read back as 0): compare the stored block only.
    let block = |m: &Mat3| crate::diagnostics::stored_block(m, d);
    let (mea, rec) = (block(&inc.macro_stress_measured), block(&inc.macro_stress_reconstructed));
    let app = inc.macro_stress_applied.as_ref().map(block);
    let diffs = crate::diagnostics::macro_differences(&inc.macro_stress_measured, &inc.macro_stress_reconstructed, inc.macro_stress_applied.as_ref(), d);
    let macro_stress = MacroStress {
        components: if d == 2 { vec!["xx", "yy", "xy"] } else { vec!["xx", "yy", "zz", "yz", "xz", "xy"] }
            .into_iter()
            .map(String::from)
            .collect(),
        measured: voigt(&mea, d),
        reconstructed: voigt(&rec, d),
        applied: app.as_ref().map(|a| voigt(a, d)),
        reconstructed_vs_measured: diffs[0],
        reconstructed_vs_applied: diffs[1],
        measured_vs_applied: diffs[2],
    };
    let extra = results
        .meta
        .extra_variables
        .iter()
        .filter(|e| e.kind == ExtraKind::Increment)
        .map(|e| ExtraValue {
            name: e.name.clone(),
            units: e.units.clone(),
            long_name: e.long_name.clone(),
            value: inc.extra.get(&e.name).copied().and_then(finite),
        })
        .collect();
    let extra_summaries = results
        .meta
        .extra_variables
        .iter()
        .filter(|e| e.kind != ExtraKind::Increment)
        .map(|e| {
            let vals: Vec<f64> = if e.kind == ExtraKind::Grain {
                inc.grains.iter().filter_map(|g| g.extra.get(&e.name).copied()).filter(|v| v.is_finite()).collect()
            } else {
                inc.contacts.iter().filter_map(|c| c.extra.get(&e.name).copied()).filter(|v| v.is_finite()).collect()
            };
            let n = vals.len();
            ExtraSummary {
                name: e.name.clone(),
                kind: if e.kind == ExtraKind::Grain { "grain" } else { "contact" }.into(),
                units: e.units.clone(),
                long_name: e.long_name.clone(),
                count: n,
                mean: (n > 0).then(|| vals.iter().sum::<f64>() / n as f64),
                min: vals.iter().copied().reduce(f64::min),
                max: vals.iter().copied().reduce(f64::max),
            }
        })
        .collect();
    IncrementReport {
        id: inc.id,
        status: inc.status,
        status_meaning: results
            .meta
            .status_meanings
            .iter()
            .find(|(c, _)| *c == inc.status)
            .map(|(_, m)| m.clone())
            .unwrap_or_else(|| "unknown".into()),
        message: inc.message.clone(),
        applied_load: inc.applied_load.and_then(finite),
        n_grains: inc.n_grains,
        n_contacts: inc.n_contacts,
        n_unknowns: inc.n_unknowns,
        n_equations: inc.n_equations,
        rank: inc.rank,
        n_flagged: inc.n_flagged,
        relative_residual: finite(inc.relative_residual),
        condition_estimate: inc.condition_estimate.and_then(finite),
        macro_stress,
        flagged_grains: inc
            .grains
            .iter()
            .filter(|g| g.flagged == Some(true))
            .map(|g| FlaggedGrain { id: g.id, misfit: g.misfit.and_then(finite) })
            .collect(),
        flagging_assessed: inc.grains.iter().any(|g| g.flagged.is_some()),
        extra,
        extra_summaries,
    }
}

/// A number for a person: 4 significant digits, `n/a` for unknown.
fn g(v: Option<f64>) -> String {
    match v {
        None => "n/a".into(),
        Some(v) => {
            if v == 0.0 {
                return "0".into();
            }
            // The exponent after rounding to 4 digits (99.99996 is 100.0, not 100.00).
            let e = format!("{v:.3e}");
            let exp: i32 = e.split_once('e').and_then(|(_, x)| x.parse().ok()).unwrap_or(0);
            if (-3..5).contains(&exp) {
                let d = (3 - exp).max(0) as usize;
                format!("{v:.d$}")
            } else {
                e
            }
        }
    }
}

fn pct(v: Option<f64>) -> String {
    v.map(|v| format!("{:.3} %", 100.0 * v)).unwrap_or_else(|| "n/a".into())
}

impl Report {
    /// The report as text, one block per increment.
    pub fn render(&self) -> String {
        let mut s = String::new();
        let _ = writeln!(
            s,
            "{}: {}{}{}D, {} increment{} reported",
            self.file,
            if self.title.is_empty() { String::new() } else { format!("'{}', ", self.title) },
            if self.campaign.is_empty() { String::new() } else { format!("campaign {}, ", self.campaign) },
            self.dim,
            self.increments.len(),
            if self.increments.len() == 1 { "" } else { "s" }
        );
        let _ = writeln!(
            s,
            "flag rule: {}",
            if self.flag_rule.is_empty() { "none stated" } else { &self.flag_rule }
        );
        for r in &self.increments {
            let _ = writeln!(s);
            let _ = writeln!(s, "increment {}: {} (status {})", r.id, r.status_meaning, r.status);
            if !r.message.is_empty() {
                let _ = writeln!(s, "  message: {}", r.message);
            }
            let _ = writeln!(
                s,
                "  grains {}, contacts {}, unknowns {}, equations {}, rank {}, flagged {}",
                r.n_grains, r.n_contacts, r.n_unknowns, r.n_equations, r.rank, r.n_flagged
            );
            let _ = writeln!(
                s,
                "  relative residual {}, condition estimate {}{}",
                g(r.relative_residual),
                g(r.condition_estimate),
                r.applied_load.map(|l| format!(", applied load {} N", g(Some(l)))).unwrap_or_default()
            );
            let m = &r.macro_stress;
            let all = m.measured.iter().chain(&m.reconstructed).chain(m.applied.iter().flatten()).flatten();
            let maxabs = all.fold(0.0f64, |a, v| a.max(v.abs()));
            let (f, u) = crate::output::plot::si_scale_pub(maxabs, "Pa");
            let _ = write!(s, "  {:<25}", format!("macro stress ({u})"));
            for c in &m.components {
                let _ = write!(s, "{c:>12}");
            }
            let _ = writeln!(s);
            let mut row = |name: &str, v: &[Option<f64>]| {
                let _ = write!(s, "    {name:<23}");
                for x in v {
                    let _ = write!(s, "{:>12}", g(x.map(|x| x / f)));
                }
                let _ = writeln!(s);
            };
            row("measured (Eq. 11)", &m.measured);
            row("reconstructed (Eq. 12)", &m.reconstructed);
            match &m.applied {
                Some(a) => row("applied", a),
                None => {
                    let _ = writeln!(s, "    applied: unknown");
                }
            }
            let _ = writeln!(
                s,
                "  relative difference: reconstructed vs measured {}, reconstructed vs applied {}, measured vs applied {}",
                pct(m.reconstructed_vs_measured),
                pct(m.reconstructed_vs_applied),
                pct(m.measured_vs_applied)
            );
            if !r.flagging_assessed {
                let _ = writeln!(s, "  flagged grains: not assessed");
            } else if r.flagged_grains.is_empty() {
                let _ = writeln!(s, "  flagged grains: none");
            } else {
                let list: Vec<String> = r.flagged_grains.iter().map(|fg| format!("{} (misfit {})", fg.id, g(fg.misfit))).collect();
                let _ = writeln!(s, "  flagged grains ({}): {}", r.flagged_grains.len(), list.join(", "));
            }
            for e in &r.extra {
                let _ = writeln!(s, "  {} = {} [{}]  {}", e.name, g(e.value), e.units, e.long_name);
            }
            for e in &r.extra_summaries {
                let _ = writeln!(
                    s,
                    "  {} (per {}, {} values): mean {}, min {}, max {} [{}]  {}",
                    e.name,
                    e.kind,
                    e.count,
                    g(e.mean),
                    g(e.min),
                    g(e.max),
                    e.units,
                    e.long_name
                );
            }
        }
        s
    }

    /// The report as pretty-printed JSON (unknown numbers are `null`).
    pub fn to_json(&self) -> String {
        serde_json::to_string_pretty(self).unwrap_or_else(|e| format!("{{\"error\": \"{e}\"}}"))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::output::netcdf::{ExtraVariable, GrainRecord, ResultsMeta};
    use crate::tensor::Vec3;

    #[test]
    fn relative_differences_and_flagged_grains() {
        let mut meta = ResultsMeta::new("t", "c", "h");
        meta.extra_variables.push(ExtraVariable {
            name: "coordination_number".into(),
            kind: ExtraKind::Increment,
            units: "1".into(),
            long_name: "mean contacts per grain".into(),
        });
        let mut inc = IncrementRecord::new(4);
        inc.macro_stress_measured = Mat3::from_diagonal(&Vec3::new(-1e5, -2e5, 0.0));
        // Off by (0, 2e4): ‖·‖ = 2e4, ‖measured‖ = √5·1e5.
        inc.macro_stress_reconstructed = Mat3::from_diagonal(&Vec3::new(-1e5, -1.8e5, 0.0));
        inc.extra.insert("coordination_number".into(), 4.25);
        let mut g1 = GrainRecord::new(7, Vec3::zeros(), 1.0);
        g1.flagged = Some(true);
        g1.misfit = Some(5.5);
        let mut g2 = GrainRecord::new(8, Vec3::zeros(), 1.0);
        g2.flagged = Some(false);
        inc.grains = vec![g1, g2];
        let r = ResultsFile::from_increments(meta, 2, vec![inc]).unwrap();
        let rep = build_report(&r, Path::new("r.nc"), None).unwrap();
        let m = &rep.increments[0].macro_stress;
        let want = 2e4 / (5f64.sqrt() * 1e5);
        assert!((m.reconstructed_vs_measured.unwrap() - want).abs() < 1e-15);
        assert!(m.applied.is_none() && m.reconstructed_vs_applied.is_none());
        let text = rep.render();
        assert!(text.contains("flagged grains (1): 7 (misfit 5.500)"), "{text}");
        assert!(text.contains("coordination_number = 4.250 [1]"), "{text}");
        assert!(text.contains("macro stress (kPa)"), "{text}");
        let j: serde_json::Value = serde_json::from_str(&rep.to_json()).unwrap();
        assert_eq!(j["increments"][0]["flagged_grains"][0]["id"], 7);
        assert_eq!(j["increments"][0]["extra"][0]["value"], 4.25);
        assert!(build_report(&r, Path::new("r.nc"), Some(5)).unwrap_err().to_string().contains("r.nc: no increment 5"));
    }
}
