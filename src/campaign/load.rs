//! Loading one increment of a manifest: its fabric, and its grain stresses from a stress table or
//! from a 3DXRD grain file matched to the CT grains.
//!
//! For a strain file ([`StressSpec::Strain`]) the steps are: read it with
//! [`crate::strain::read_strain`] and the manifest's quality filters; compute each grain's stress
//! with the material in the diffraction sample frame ([`crate::strain::stress_table`]); map the
//! grain positions into the CT frame with the frame transform (given, or fitted with
//! [`fit_transform_global`] / [`fit_transform`]) and pair them one-to-one with the CT grains
//! ([`match_grains`]); rotate each paired stress into the CT frame,
//!
//! ```text
//! σ_ct = R σ_dif Rᵀ
//! ```
//!
//! which is the stress Hooke's law gives for the strain and orientation rotated into the CT frame
//! (`ε_ct = R ε_dif Rᵀ`, `U_ct = R U_dif`: `U_ct C:(U_ctᵀ ε_ct U_ct) U_ctᵀ = R σ_dif Rᵀ`). A CT grain
//! without a partner keeps its equilibrium rows and has no stress rows.

use std::path::Path;

use crate::error::{InputError, InputErrorKind};
use crate::fabric::tables::TableCache;
use crate::fabric::{h5tables, tables, Dim, Fabric, GrainId, GrainStresses};
use crate::output::netcdf::ContactKey;
use crate::strain::matching::{
    fit_transform, fit_transform_global, match_grains, FitReport, FrameTransformSpec, MatchPoint, MatchReport, RigidTransform, Side,
};
use crate::strain::{stress_table, QualityFilter, ReadOptions, StrainFormat};
use crate::tensor::{sym, Mat3, Stress};

use super::manifest::{FabricSpec, IncrementSpec, Manifest, StressSpec};

/// An increment's inputs, loaded and validated.
#[derive(Debug, Clone)]
pub struct LoadedIncrement {
    /// The increment's id.
    pub id: i64,
    /// The fabric, with the manifest's boundaries (their `total_force` from `boundary_force`).
    pub fabric: Fabric,
    /// The measured stresses, aligned with `fabric.grains`, Pa, CT frame.
    pub stresses: GrainStresses,
    /// What was read and how it was matched.
    pub report: LoadReport,
}

/// What loading an increment found.
#[derive(Debug, Clone, Default)]
pub struct LoadReport {
    /// Where the stresses came from, for messages ("stress table …", "hexrd strain file …").
    pub stress_source: String,
    /// Diffraction grains accepted by the quality filters (strain files only).
    pub diffraction_grains: usize,
    /// Diffraction grains rejected by the quality filters: `(id, reason)`.
    pub rejected: Vec<(i64, String)>,
    /// The matching of diffraction to CT grains (strain files only).
    pub matching: Option<MatchingOutcome>,
    /// The grains cut by the field of view (ids), where the fabric says: a labelled volume, or
    /// a fabric table with a `cut` column (`grainforce fabric` writes one); `None` otherwise.
    pub cut_grains: Option<Vec<i64>>,
}

/// How diffraction grains were paired with CT grains.
#[derive(Debug, Clone)]
pub struct MatchingOutcome {
    /// The transform used, diffraction → CT.
    pub transform: RigidTransform,
    /// The fit that estimated it, where `frame_transform = "fit"`.
    pub fit: Option<FitReport>,
    /// Paired by id (a strain table without positions) rather than by position.
    pub by_id: bool,
    /// The matcher's report (indices into the CT grains and the accepted diffraction grains with
    /// a position).
    pub report: MatchReport,
    /// Number of pairs.
    pub pairs: usize,
    /// CT grains left without a measurement.
    pub unmatched_ct: Vec<GrainId>,
    /// Diffraction grains without a CT partner (their stress is not used).
    pub unmatched_dif: Vec<i64>,
    /// Diffraction grains without a position (cannot be matched).
    pub no_position: Vec<i64>,
    /// Ambiguous matches, described ("diffraction grain 12: CT grains 40 (3.1e-5 m), 41 (3.5e-5 m)").
    pub ambiguous: Vec<String>,
}

/// An error at `key` of increment `inc` in the manifest.
fn at_key(m: &Manifest, inc: &IncrementSpec, kind: InputErrorKind, key: &str, msg: String) -> InputError {
    let e = InputError::new(kind, &m.path, format!("increment {}: {msg}", inc.id)).in_column(key);
    match inc.line_of(key) {
        Some(l) => e.at_line(l),
        None => e,
    }
}

/// A missing input file is reported at the manifest line that names it.
fn need_file(m: &Manifest, inc: &IncrementSpec, key: &str, path: &Path) -> Result<(), InputError> {
    if path.is_file() {
        return Ok(());
    }
    let what = if path.exists() { "is not a file" } else { "does not exist" };
    Err(at_key(m, inc, InputErrorKind::Io, key, format!("{key} file {} {what}", path.display())))
}

/// Loads the fabric and stresses of `inc` (no solve).
pub fn load_increment(m: &Manifest, inc: &IncrementSpec) -> Result<LoadedIncrement, InputError> {
    load_increment_cached(m, inc, &TableCache::disabled())
}

/// [`load_increment`], the fabric tables parsed through `cache`: the same result.
pub fn load_increment_cached(m: &Manifest, inc: &IncrementSpec, cache: &TableCache) -> Result<LoadedIncrement, InputError> {
    // The manifest's boundaries, with this increment's known totals.
    let mut boundaries = m.boundaries.clone();
    for (name, f) in &inc.boundary_force {
        let b = boundaries.iter_mut().find(|b| &b.name == name).ok_or_else(|| {
            at_key(m, inc, InputErrorKind::Reference, "boundary_force", format!("boundary_force names '{name}', which is not a declared [[boundary]]"))
        })?;
        b.total_force = Some(*f);
    }
    let (fabric, cut_grains) = load_fabric(m, inc, boundaries, cache)?;
    if let Some((i, j)) = fabric.duplicate_pair() {
        // The results file keys a contact by its pair: a second contact of a pair has no place.
        let file = match &inc.fabric {
            FabricSpec::Tables { contacts, .. } => contacts.clone(),
            FabricSpec::Hdf5 { path } => path.clone(),
            _ => m.path.clone(),
        };
        // The second contact's line in a contacts table (read again: this is the error path).
        let line = match &inc.fabric {
            FabricSpec::Tables { contacts, .. } => crate::fabric::tables::read_contacts(contacts, m.dim, &m.units)
                .ok()
                .and_then(|rows| rows.into_iter().find(|r| r.id == fabric.contacts[j].id))
                .and_then(|r| r.line),
            _ => None,
        };
        let err = InputError::new(
            InputErrorKind::Duplicate,
            &file,
            format!(
                "increment {}: {} and {} join the same pair (either way round): a campaign's results file keys a contact by its pair, so it takes one contact per pair; give one row at the mean point with the summed area (grainforce solve takes both, into forces.csv by contact id)",
                inc.id,
                fabric.describe_contact(i),
                fabric.describe_contact(j)
            ),
        )
        .in_column("grain_b");
        return Err(match line {
            Some(l) => err.at_line(l),
            None => err,
        });
    }
    let mut report = LoadReport { cut_grains, ..LoadReport::default() };
    let stresses = match &inc.stress {
        StressSpec::None => {
            report.stress_source = "none".into();
            GrainStresses::none(fabric.grains.len())
        }
        StressSpec::Table(p) => {
            need_file(m, inc, "stress", p)?;
            report.stress_source = format!("stress table {}", p.display());
            if h5tables::is_h5(p) {
                h5tables::read_h5_stress(p, &fabric, &m.units)?
            } else {
                tables::read_stress(p, &fabric, &m.units)?
            }
        }
        StressSpec::Strain { path, format, strain_std } => {
            need_file(m, inc, "strain", path)?;
            report.stress_source = format!("{format} strain file {}", path.display());
            strains_to_stresses(m, inc, &fabric, path, *format, *strain_std, &mut report)?
        }
    };
    Ok(LoadedIncrement { id: inc.id, fabric, stresses, report })
}

/// The grain ids and contact keys that the records of `incs` will hold if they load and solve:
/// the union over their fabrics, each distinct fabric read once (through `cache`, where the
/// increments will find it again). A fabric that cannot be read adds nothing (its increments
/// will fail and hold nothing). `None` where a fabric is a labelled volume: segmenting it twice
/// would cost more than knowing the union early saves.
pub fn expected_keys(m: &Manifest, incs: &[&IncrementSpec], cache: &TableCache) -> Option<(Vec<i64>, Vec<ContactKey>)> {
    let mut distinct: Vec<&IncrementSpec> = Vec::new();
    for inc in incs {
        match &inc.fabric {
            FabricSpec::Volume { .. } => return None,
            f => {
                if !distinct.iter().any(|d| &d.fabric == f) {
                    distinct.push(inc);
                }
            }
        }
    }
    let mut grains: Vec<i64> = Vec::new();
    let mut contacts: Vec<ContactKey> = Vec::new();
    for inc in distinct {
        // The keys do not depend on the boundaries' totals: the declared boundaries will do.
        if let Ok((f, _)) = load_fabric(m, inc, m.boundaries.clone(), cache) {
            grains.extend(f.grains.iter().map(|g| g.id.0));
            contacts.extend(f.contacts.iter().map(|c| ContactKey::of(&f, c)));
            grains.sort_unstable();
            grains.dedup();
            contacts.sort();
            contacts.dedup();
        }
    }
    Some((grains, contacts))
}

/// The fabric of `inc` with `boundaries`, and the ids of its grains cut by the field of view
/// where the fabric's source says ([`LoadReport::cut_grains`]).
fn load_fabric(m: &Manifest, inc: &IncrementSpec, boundaries: Vec<crate::fabric::Boundary>, cache: &TableCache) -> Result<(Fabric, Option<Vec<i64>>), InputError> {
    Ok(match &inc.fabric {
        FabricSpec::Tables { grains, contacts } => {
            need_file(m, inc, "grains", grains)?;
            need_file(m, inc, "contacts", contacts)?;
            let f = cache.fabric(grains, contacts, boundaries, &m.path, m.dim, &m.units)?;
            (f, cache.cut_grains(grains, m.dim, &m.units)?)
        }
        FabricSpec::Hdf5 { path } => {
            need_file(m, inc, "fabric", path)?;
            (h5tables::read_h5_fabric(path, m.dim, &m.units, boundaries, &m.path)?, h5tables::read_h5_cut(path)?)
        }
        FabricSpec::Volume { labels, dataset, voxel_size, origin, area_correction, platens, min_area, exclude_cut } => {
            need_file(m, inc, "labels", labels)?;
            let mut p = crate::fabric::volume::VolumeParams::new(*voxel_size);
            p.origin = *origin;
            p.dataset = dataset.clone();
            p.area_curvature_correction = *area_correction;
            p.exclude_cut = *exclude_cut;
            p.platen_labels = platens.clone();
            if let Some(a) = min_area {
                p.min_area_voxels = min_area_faces(*a, *voxel_size);
            }
            // Each declared boundary with an axis-aligned outward normal is that face of the imaged
            // domain (outward −x: xmin, …): the grains touching the face touch the boundary. A
            // boundary given as a platen label is that label only: a grain touching the face
            // beside the platen is cut by the field of view.
            for b in boundaries.iter().filter(|b| !platens.iter().any(|(_, n)| *n == b.name)) {
                let face = ["xmin", "xmax", "ymin", "ymax", "zmin", "zmax"].iter().enumerate().find(|(k, _)| {
                    let mut n = crate::tensor::Vec3::zeros();
                    n[k / 2] = if k % 2 == 0 { -1.0 } else { 1.0 };
                    (b.normal - n).norm() < 1e-9
                });
                if let Some((_, name)) = face {
                    let f: crate::fabric::volume::Face = name.parse().expect("a face name");
                    p.domain_boundaries.push((f, b.name.clone()));
                }
            }
            let vf = crate::fabric::volume::extract_fabric(labels, &p, &|_, _| {}).map_err(|e| match e {
                crate::fabric::volume::VolumeError::Input(e) => e,
                crate::fabric::volume::VolumeError::Write(w) => InputError::new(InputErrorKind::Io, labels, w.to_string()),
            })?;
            // A platen label that is not in the volume is a mistake (a wrong label, or the wrong
            // volume): its boundary would silently get no contacts.
            let absent: Vec<String> = platens.iter().filter(|(l, _)| !vf.info.platens_found.contains(l)).map(|(l, n)| format!("{l} ('{n}')")).collect();
            if !absent.is_empty() {
                return Err(at_key(
                    m,
                    inc,
                    InputErrorKind::Reference,
                    "platens",
                    format!(
                        "platen label{} {} not in the labelled volume {}: give the platen's label in this segmentation, or remove it from platens",
                        if absent.len() > 1 { "s" } else { "" },
                        if absent.len() > 1 { format!("{} are", absent.join(", ")) } else { format!("{} is", absent[0]) },
                        labels.display()
                    ),
                ));
            }
            let cut = vf.grains.iter().filter(|g| g.cut()).map(|g| g.label as i64).collect();
            (vf.to_fabric(m.dim, boundaries)?, Some(cut))
        }
    })
}

/// The face-count threshold (`VolumeParams::min_area_voxels`) of a manifest's `min_area`
/// (m²) at voxel size `h` (m): a contact is kept when its shared faces × h² ≥ `min_area`. The
/// ratio is rounded up after allowing for its last bits (`4 h²` must give 4, not 5).
pub fn min_area_faces(min_area: f64, h: f64) -> u64 {
    let f = min_area / (h * h);
    let n = f.round();
    if (f - n).abs() <= 1e-9 * n.max(1.0) {
        n as u64
    } else {
        f.ceil() as u64
    }
}

/// The campaign's quality filters restricted to what `format` can give (HEXRD: completeness and
/// χ²; ImageD11: npks; MIDAS: completeness as `Confidence`; tables: none), so that one `[quality]`
/// table serves a campaign mixing formats. A file of a format that can give a quantity but does
/// not is still an error ([`crate::strain::apply_filter`]).
pub fn filter_for(format: StrainFormat, q: &QualityFilter) -> QualityFilter {
    match format {
        StrainFormat::Hexrd => QualityFilter { min_npks: None, ..*q },
        StrainFormat::Imaged11 => QualityFilter { min_npks: q.min_npks, ..QualityFilter::default() },
        StrainFormat::Midas => QualityFilter { min_completeness: q.min_completeness, ..QualityFilter::default() },
        StrainFormat::Table => QualityFilter::default(),
    }
}

#[allow(clippy::too_many_arguments)]
fn strains_to_stresses(
    m: &Manifest,
    inc: &IncrementSpec,
    fabric: &Fabric,
    path: &Path,
    format: StrainFormat,
    strain_std: Option<f64>,
    report: &mut LoadReport,
) -> Result<GrainStresses, InputError> {
    let material = m
        .material
        .as_ref()
        .ok_or_else(|| at_key(m, inc, InputErrorKind::Format, "strain", "gives strains: a [material] table is needed".into()))?;
    let options = ReadOptions {
        length_unit: Some(m.units.length),
        filter: filter_for(format, &m.quality),
        dim: if format == StrainFormat::Table { m.dim } else { Dim::Three },
        ..ReadOptions::for_material(material)
    };
    let table = stress_table(path, format, material, &options)?;
    report.diffraction_grains = table.rows.len();
    report.rejected = table.rejected.clone();

    let spec = inc.frame_transform.as_ref().or(m.matching.frame_transform.as_ref());
    let ft_key = if inc.frame_transform.is_some() { "frame_transform" } else { "strain" };
    let ft_line = if inc.frame_transform.is_some() { inc.line_of("frame_transform") } else { None };
    let merr = |e: crate::strain::matching::MatchError| {
        let mut x = e.to_input_error(&m.path, ft_line.or(inc.line_of("strain")), ft_key);
        x.message = format!("increment {}: frame transform: {}", inc.id, x.message);
        x
    };

    let ct: Vec<MatchPoint> = fabric
        .grains
        .iter()
        .map(|g| MatchPoint {
            id: g.id.0,
            position: g.centroid,
            size: (fabric.dim == Dim::Three).then(|| (3.0 * g.volume / (4.0 * std::f64::consts::PI)).cbrt()),
        })
        .collect();
    let located: Vec<usize> = (0..table.rows.len()).filter(|&i| table.rows[i].grain.position_known).collect();
    // Only a strain table's ids can be CT labels: a 3DXRD tool numbers its grains its own way
    // (ImageD11 by their order in the file), so without positions they cannot be paired at all.
    let by_id = located.is_empty() && !table.rows.is_empty();
    if by_id && format != StrainFormat::Table {
        return Err(at_key(
            m,
            inc,
            InputErrorKind::Format,
            "strain",
            format!(
                "{}: no grain in this {} file has a position{}, and 3DXRD grain ids are not CT labels: its grains are matched to CT grains by position; give the file with the grains' positions, or a strain table keyed by CT label (strain_format = \"table\", without x,y,z)",
                path.display(),
                format,
                if format == StrainFormat::Imaged11 { " (no #translation lines)" } else { "" }
            ),
        ));
    }
    // Paired by id, no row needs a position (the unpaired ones are in `unmatched_dif`).
    let no_position: Vec<i64> = if by_id { Vec::new() } else { table.rows.iter().filter(|r| !r.grain.position_known).map(|r| r.grain.id).collect() };

    let (transform, fit, match_report, dif_rows): (RigidTransform, Option<FitReport>, MatchReport, Vec<usize>) = if by_id {
        // A strain table without positions is keyed by CT label: pair by id, rotate by R (its
        // tensors are in the CT frame where no transform is given).
        let transform = match spec {
            None => RigidTransform::identity(),
            Some(FrameTransformSpec::Given(s)) => s.to_transform(m.units.length()).map_err(merr)?,
            Some(FrameTransformSpec::Fit { .. }) => {
                return Err(at_key(m, inc, InputErrorKind::Format, ft_key, "the frame transform cannot be fitted: the strain file gives no grain positions".into()));
            }
        };
        let rows: Vec<usize> = (0..table.rows.len()).collect();
        let mut r = MatchReport {
            pairs: Vec::new(),
            unmatched_ct: Vec::new(),
            unmatched_dif: Vec::new(),
            ambiguous: Vec::new(),
            rms_distance: None,
            size_rejected: 0,
            greedy_components: 0,
        };
        let mut taken = vec![false; fabric.grains.len()];
        for (di, row) in table.rows.iter().enumerate() {
            match fabric.grain_index(GrainId(row.grain.id)) {
                Some(ci) if !taken[ci] => {
                    taken[ci] = true;
                    r.pairs.push((ci, di, 0.0));
                }
                _ => r.unmatched_dif.push(di),
            }
        }
        r.pairs.sort_by_key(|p| p.0);
        r.unmatched_ct = (0..fabric.grains.len()).filter(|&i| !taken[i]).collect();
        (transform, None, r, rows)
    } else {
        // Matched by position: a tolerance and a frame transform are needed (the manifest's
        // checks leave them to here for a strain table, which may be keyed by id instead).
        if !m.matching.tolerance_given {
            return Err(at_key(m, inc, InputErrorKind::Format, "strain", "gives strains with grain positions, which are matched to CT grains by position: set [matching] tolerance (length_unit)".into()));
        }
        let spec = spec.ok_or_else(|| {
            at_key(m, inc, InputErrorKind::Format, "strain", "gives strains: set [matching] frame_transform (the diffraction → CT transform, a table with rotation and translation, or \"fit\")".into())
        })?;
        let mut dif: Vec<MatchPoint> = located.iter().map(|&i| MatchPoint { id: table.rows[i].grain.id, position: table.rows[i].grain.position, size: table.rows[i].grain.size }).collect();
        let (transform, fit) = match spec {
            FrameTransformSpec::Given(s) => (s.to_transform(m.units.length()).map_err(merr)?, None),
            FrameTransformSpec::Fit { initial } => {
                if fabric.dim == Dim::Two {
                    return Err(at_key(m, inc, InputErrorKind::Format, ft_key, "fitting the frame transform is not supported for a 2D campaign: give it".into()));
                }
                let fr = match initial {
                    Some(s) => fit_transform(&ct, &dif, &s.to_transform_or_identity(m.units.length()).map_err(merr)?, &m.matching.fit),
                    None => fit_transform_global(&ct, &dif, &m.matching.fit),
                }
                .map_err(merr)?;
                (fr.transform, Some(fr))
            }
        };
        let r = if fabric.dim == Dim::Two {
            // Map into the CT plane first and drop the out-of-plane coordinate.
            for p in &mut dif {
                p.position = transform.apply(&p.position);
                p.position.z = 0.0;
            }
            match_grains(&ct, &dif, &RigidTransform::identity(), &m.matching.params)
        } else {
            match_grains(&ct, &dif, &transform, &m.matching.params)
        };
        (transform, fit, r, located)
    };

    let default_std = strain_std.or(m.strain_std);
    let rot = transform.rotation;
    let mut out = GrainStresses::none(fabric.grains.len());
    for &(ci, di, _) in &match_report.pairs {
        let row = &table.rows[dif_rows[di]];
        let mut s: Mat3 = sym(&(rot * row.stress.0 * rot.transpose()));
        if fabric.dim == Dim::Two {
            for k in 0..3 {
                s[(2, k)] = 0.0;
                s[(k, 2)] = 0.0;
            }
        }
        if let Some(v) = s.iter().find(|v| !(v.abs() <= crate::fabric::MAX_STRESS)) {
            let e = InputError::new(
                InputErrorKind::Physics,
                path,
                format!("diffraction grain {}: its strain gives a stress component of {v:e} Pa, beyond ±{:e} Pa: check the strain values and the material's stiffness and unit", row.grain.id, crate::fabric::MAX_STRESS),
            );
            return Err(if row.grain.line > 0 { e.at_line(row.grain.line) } else { e });
        }
        out.stress[ci] = Some(Stress(s));
        // From the strain std: the stress errors' covariance in the CT frame (correlated, unequal
        // components), its RMS as the std and its shape for the fit statistics.
        // (`row.stress_std` is the same RMS in the diffraction frame.)
        if let Some(e) = row.grain.strain_std.or(default_std) {
            match material.stress_noise_covariance(row.grain.orientation.as_ref(), &rot) {
                Some(c) if c.trace() > 0.0 => {
                    let mean = c.trace() / 6.0;
                    out.std[ci] = Some(e * mean.sqrt());
                    out.noise_shape[ci] = Some(Box::new(c / mean));
                }
                _ => out.std[ci] = Some(material.stress_std(e, row.grain.orientation.as_ref())),
            }
        }
    }
    let dif_id = |di: usize| table.rows[dif_rows[di]].grain.id;
    let ambiguous = match_report
        .ambiguous
        .iter()
        .map(|a| match a.side {
            Side::Diffraction => format!(
                "diffraction grain {}: CT grains {} ({:.3e} m) and {} ({:.3e} m)",
                dif_id(a.index),
                fabric.grains[a.candidates[0].0].id,
                a.candidates[0].1,
                fabric.grains[a.candidates[1].0].id,
                a.candidates[1].1
            ),
            Side::Ct => format!(
                "CT grain {}: diffraction grains {} ({:.3e} m) and {} ({:.3e} m)",
                fabric.grains[a.index].id,
                dif_id(a.candidates[0].0),
                a.candidates[0].1,
                dif_id(a.candidates[1].0),
                a.candidates[1].1
            ),
        })
        .collect();
    report.matching = Some(MatchingOutcome {
        transform,
        fit,
        by_id,
        pairs: match_report.pairs.len(),
        unmatched_ct: match_report.unmatched_ct.iter().map(|&i| fabric.grains[i].id).collect(),
        unmatched_dif: match_report.unmatched_dif.iter().map(|&i| dif_id(i)).collect(),
        no_position,
        ambiguous,
        report: match_report,
    });
    Ok(out)
}
