//! Fabric from labelled X-ray CT volumes (TIFF and HDF5): grains, contacts, normals, platens.
//!
//! Input: a 3D image in which each grain is a distinct positive integer label and 0 is the pore
//! space, stored `(z, y, x)` with x varying fastest (as tifffile, h5py and SPAM store arrays):
//! a multi-page TIFF (page `k` = z-slice `k`; 8/16/32-bit, any compression the `tiff` crate reads)
//! or a rank-3 HDF5 dataset (chunked and compressed included). Voxel `(k, j, i)` has its centre
//! at `origin + h (i, j, k)`, `h` the (cubic) voxel size.
//!
//! The volume is streamed twice, slab by slab ([`scan`]): nothing larger than a few z-slices and
//! per-label sums is held. From the sums:
//!
//! - per grain `p` with voxel set `Ω_p` of `N_p` voxels: volume `V_p = N_p h³`, centroid
//!   `x̄_p = origin + h Σ_{v∈Ω_p} (i, j, k) / N_p`, bounding box, equivalent radius
//!   `R_p = (3 V_p / 4π)^{1/3}`, and the second moment `M_p = ∫ (x − x̄)⊗(x − x̄) dV` (each voxel a
//!   cube: `M_p = h⁵ (Σ (v − v̄)⊗(v − v̄) + N_p/12 𝟙)`), whose eigenvectors are the principal axes;
//! - per contact (labels `a`, `b` sharing `F_ab` voxel faces): the contact point, the centroid of
//!   the shared faces; the normal (see [`normal_from_balls`]); the area (see [`contact_area`]):
//!   `A = (F_ab − π R*) h² / ‖n‖₁`, the face count over `‖n‖₁` (exact for a planar staircase)
//!   less the ring of faces that curved surfaces closer than a voxel add; and a quality
//!   `plane_fit`;
//! - grains touching a face of the imaged domain: a contact with the named boundary if that face
//!   is declared one (`domain_boundaries`), otherwise the grain is *cut* by the field of view;
//! - grains touching a platen label (`platen_labels`): a contact with the named boundary.

pub mod phantom;
pub mod scan;
pub mod source;
pub mod stream;

use std::fmt;
use std::path::{Path, PathBuf};
use std::str::FromStr;

use crate::error::{InputError, InputErrorKind};
use hdf5_metno as hdf5;
use crate::fabric::{Boundary, ContactId, ContactRecord, Dim, Fabric, FabricSources, Grain, GrainId, PartnerRef};
use crate::output::atomic::{finish_atomic, temp_path_for, write_atomic, WriteError};
use crate::tensor::{Mat3, Vec3};

use scan::{Ball, BallSums, Pass1};
use source::{FileKind, H5Reader, Label, LabelType, LabelVolume, MemReader, SliceReader, TiffReader};
use stream::StreamReader;

/// A face of the imaged domain (the box of voxel centres, extended by half a voxel).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Face {
    /// `i = 0`, outward normal −x.
    XMin,
    /// `i = nx − 1`, outward normal +x.
    XMax,
    /// `j = 0`, outward normal −y.
    YMin,
    /// `j = ny − 1`, outward normal +y.
    YMax,
    /// `k = 0` (first TIFF page), outward normal −z.
    ZMin,
    /// `k = nz − 1` (last TIFF page), outward normal +z.
    ZMax,
}

impl Face {
    /// All six, in the order `xmin xmax ymin ymax zmin zmax`.
    pub const ALL: [Face; 6] = [Face::XMin, Face::XMax, Face::YMin, Face::YMax, Face::ZMin, Face::ZMax];

    /// Index 0..6 in [`Face::ALL`].
    pub fn index(self) -> usize {
        self as usize
    }

    /// The outward unit normal of the face (from the grains into the wall).
    pub fn normal(self) -> Vec3 {
        let s = if self.index() % 2 == 0 { -1.0 } else { 1.0 };
        let mut n = Vec3::zeros();
        n[self.index() / 2] = s;
        n
    }

    /// `xmin`, …, `zmax`.
    pub fn name(self) -> &'static str {
        ["xmin", "xmax", "ymin", "ymax", "zmin", "zmax"][self.index()]
    }
}

impl fmt::Display for Face {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Face {
    type Err = String;
    fn from_str(s: &str) -> Result<Face, String> {
        Face::ALL
            .iter()
            .copied()
            .find(|f| f.name().eq_ignore_ascii_case(s.trim()))
            .ok_or_else(|| format!("unknown face '{s}': expected one of xmin, xmax, ymin, ymax, zmin, zmax"))
    }
}

/// Options of the extraction. `voxel_size` is required (there is no default size).
#[derive(Debug, Clone, PartialEq)]
pub struct VolumeParams {
    /// Edge of a (cubic) voxel, m.
    pub voxel_size: f64,
    /// Position (m) of the centre of voxel `(0, 0, 0)`.
    pub origin: Vec3,
    /// Path of the label dataset inside an HDF5 file (e.g. `/labels`); ignored for TIFF.
    pub dataset: Option<String>,
    /// Contacts sharing fewer voxel faces than this are dropped as segmentation noise.
    pub min_area_voxels: u64,
    /// Labels that are platens or walls, not grains, and the boundary each one is.
    pub platen_labels: Vec<(u32, String)>,
    /// Faces of the imaged domain that are boundaries (e.g. the image is cropped at a platen).
    /// Grains touching any other face are cut by the field of view.
    pub domain_boundaries: Vec<(Face, String)>,
    /// Leave grains cut by the field of view (and their contacts) out of the fabric.
    pub exclude_cut: bool,
    /// Radius of the ball used for the normal, as a fraction of the smaller grain's equivalent
    /// radius ([`normal_from_balls`]).
    pub normal_ball: f64,
    /// Smallest ball radius, voxels.
    pub normal_ball_min_voxels: f64,
    /// z-slices per slab (the unit of parallel work; two slabs are held at once).
    pub slab: usize,
    /// Remove the curvature ring from contact areas ([`contact_area`]): right for smooth convex
    /// grains (beads, rounded sand), wrong for flat faces in contact. On by default.
    pub area_curvature_correction: bool,
}

impl VolumeParams {
    /// Defaults with the given voxel size (m).
    pub fn new(voxel_size: f64) -> Self {
        VolumeParams {
            voxel_size,
            origin: Vec3::zeros(),
            dataset: None,
            min_area_voxels: 0,
            platen_labels: Vec::new(),
            domain_boundaries: Vec::new(),
            exclude_cut: false,
            normal_ball: 0.75,
            normal_ball_min_voxels: 3.0,
            slab: 16,
            area_curvature_correction: true,
        }
    }

    /// Checks the options; errors name `file`, the volume they apply to.
    pub fn validate(&self, file: &Path) -> Result<(), InputError> {
        let e = |col: &str, msg: String| InputError::new(InputErrorKind::Value, file, msg).in_column(col);
        if !(self.voxel_size.is_finite() && self.voxel_size > 0.0) {
            return Err(InputError::new(
                InputErrorKind::Unit,
                file,
                format!(
                    "voxel size {}: give the voxel size of the labelled volume with its unit (--voxel-size 6.5um, or voxel_size in the manifest)",
                    if self.voxel_size == 0.0 { "is zero".to_string() } else if self.voxel_size.is_nan() { "is missing".to_string() } else { format!("{} m is not a positive length", self.voxel_size) }
                ),
            )
            .in_column("voxel_size"));
        }
        if !self.origin.iter().all(|v| v.is_finite()) {
            return Err(e("origin", "origin is not finite".into()));
        }
        if !(self.normal_ball.is_finite() && self.normal_ball > 0.0 && self.normal_ball_min_voxels.is_finite() && self.normal_ball_min_voxels >= 1.0) {
            return Err(e("normal_ball", format!("normal ball {} (min {} voxels) must be positive", self.normal_ball, self.normal_ball_min_voxels)));
        }
        let mut names: Vec<&str> = Vec::new();
        for (l, name) in &self.platen_labels {
            if *l == 0 {
                return Err(e("platen_labels", format!("platen '{name}' is given label 0, which is the pore space")));
            }
            if self.platen_labels.iter().filter(|(m, _)| m == l).count() > 1 {
                return Err(e("platen_labels", format!("label {l} is given to more than one platen")));
            }
            names.push(name);
        }
        for (f, name) in &self.domain_boundaries {
            if self.domain_boundaries.iter().filter(|(g, _)| g == f).count() > 1 {
                return Err(e("boundary", format!("face {f} is named twice")));
            }
            names.push(name);
        }
        for n in names {
            if n.is_empty() || n.parse::<i64>().is_ok() {
                return Err(e("boundary", format!("boundary name '{n}' must be a non-empty name that is not a number")));
            }
        }
        Ok(())
    }
}

/// An error of the extraction: bad input (naming the file) or an output that could not be written.
#[derive(Debug, thiserror::Error)]
pub enum VolumeError {
    /// Bad input: file, dataset or options.
    #[error(transparent)]
    Input(#[from] InputError),
    /// An output file could not be written.
    #[error(transparent)]
    Write(#[from] WriteError),
}

/// One grain of a labelled volume.
#[derive(Debug, Clone, PartialEq)]
pub struct VolumeGrain {
    /// Its label.
    pub label: u32,
    /// Number of voxels `N_p`.
    pub voxels: u64,
    /// `V_p = N_p h³`, m³.
    pub volume: f64,
    /// Centroid, m.
    pub centroid: Vec3,
    /// Equivalent radius `(3 V_p / 4π)^{1/3}`, m.
    pub radius: f64,
    /// Bounding box, voxel indices `(i, j, k)`, inclusive.
    pub bbox_min: [usize; 3],
    /// Bounding box, inclusive upper corner.
    pub bbox_max: [usize; 3],
    /// Second moment about the centroid `M = ∫ (x − x̄)⊗(x − x̄) dV`, m⁵.
    pub second_moment: Mat3,
    /// The faces of the imaged domain it touches that are not declared boundaries.
    pub cut_faces: Vec<Face>,
}

impl VolumeGrain {
    /// Whether the field of view cuts the grain (it touches an undeclared domain face): its
    /// balance is incomplete.
    pub fn cut(&self) -> bool {
        !self.cut_faces.is_empty()
    }

    /// The bounding box in metres, `(lower, upper)` corners: the outer faces of the grain's
    /// extreme voxels (`origin + h (i_min − ½, j_min − ½, k_min − ½)` to
    /// `origin + h (i_max + ½, …)`), so that a one-voxel grain's box is that voxel, not a point.
    pub fn bounding_box(&self, voxel_size: f64, origin: Vec3) -> (Vec3, Vec3) {
        let at = |v: [usize; 3], d: f64| origin + Vec3::new(v[0] as f64 + d, v[1] as f64 + d, v[2] as f64 + d) * voxel_size;
        (at(self.bbox_min, -0.5), at(self.bbox_max, 0.5))
    }

    /// Principal moments of inertia (unit density, m⁵) `I = tr(M) 𝟙 − M`, ascending, and their
    /// axes (columns).
    pub fn principal_axes(&self) -> ([f64; 3], Mat3) {
        let m = &self.second_moment;
        let i = Mat3::identity() * m.trace() - m;
        crate::tensor::principal(&i)
    }
}

/// What a volume contact joins `grain_a` to.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum VolumePartner {
    /// Another grain, by label.
    Grain(u32),
    /// A named boundary (a platen label or a domain face).
    Boundary(String),
}

/// One contact of a labelled volume.
#[derive(Debug, Clone, PartialEq)]
pub struct VolumeContact {
    /// Id: contacts numbered from 0 in order of `(grain_a, grain_b)`, grain partners first.
    pub id: ContactId,
    /// Label of `grain_a` (the smaller label of a grain pair).
    pub grain_a: u32,
    /// The partner.
    pub partner: VolumePartner,
    /// Number of shared voxel faces.
    pub faces: u64,
    /// Contact area, m²: [`contact_area`] times `h²` (`(faces − π R*) h² / ‖n‖₁`, or
    /// `faces h² / ‖n‖₁` without the curvature correction).
    pub area: f64,
    /// Contact point (centroid of the shared faces), m.
    pub point: Vec3,
    /// Unit normal from `grain_a` to its partner.
    pub normal: Vec3,
    /// The normal from the shared faces alone (normalised sum of their oriented normals); poor
    /// for small contacts, kept for comparison. Zero for a domain face.
    pub interface_normal: Vec3,
    /// Angle (degrees) between the normals estimated from each side separately; small = well
    /// determined. 0 for a domain face (its normal is exact).
    pub plane_fit: f64,
}

/// Counts of what the extraction left out, for the report.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct VolumeInfo {
    /// Contacts dropped for having fewer than `min_area_voxels` faces.
    pub small_contacts_dropped: usize,
    /// Grains left out because they are cut (with `exclude_cut`).
    pub cut_grains_excluded: usize,
    /// Contacts left out with those grains.
    pub cut_contacts_excluded: usize,
    /// Cut grains kept (flagged).
    pub cut_grains: usize,
    /// Platen labels found in the volume.
    pub platens_found: Vec<u32>,
}

/// The fabric extracted from a labelled volume, in SI units.
#[derive(Debug, Clone, PartialEq)]
pub struct VolumeFabric {
    /// The volume file.
    pub source: PathBuf,
    /// The HDF5 dataset, if any.
    pub dataset: Option<String>,
    /// `[nz, ny, nx]`.
    pub shape: [usize; 3],
    /// The options used.
    pub params: VolumeParams,
    /// Grains, sorted by label.
    pub grains: Vec<VolumeGrain>,
    /// Contacts, sorted as their ids.
    pub contacts: Vec<VolumeContact>,
    /// What was left out.
    pub info: VolumeInfo,
}

/// Reads the labelled volume `path` (TIFF or HDF5, recognised by its signature) and extracts its
/// fabric. `progress(done, total)` is called after each slab (two passes: `total = 2 nz`).
pub fn extract_fabric(path: &Path, params: &VolumeParams, progress: &dyn Fn(usize, usize)) -> Result<VolumeFabric, VolumeError> {
    params.validate(path)?;
    match source::sniff(path)? {
        FileKind::Tiff => {
            if let Some(name) = &params.dataset {
                // Silently reading the TIFF would hide a mix-up of files.
                return Err(InputError::new(
                    InputErrorKind::Format,
                    path,
                    format!("a TIFF file, which has no datasets, but the dataset '{name}' was asked for: the dataset (--dataset, the manifest's labels_dataset) is for HDF5 label volumes; remove it, or give the HDF5 file"),
                )
                .into());
            }
            let (shape, ty) = source::probe_tiff(path)?;
            match ty {
                LabelType::U8 => run(&mut TiffReader::<u8>::open(path, shape)?, params, progress),
                LabelType::U16 => run(&mut TiffReader::<u16>::open(path, shape)?, params, progress),
                LabelType::U32 => run(&mut TiffReader::<u32>::open(path, shape)?, params, progress),
            }
        }
        FileKind::Hdf5 => {
            let name = params.dataset.as_deref().ok_or_else(|| {
                InputError::new(InputErrorKind::Format, path, "an HDF5 file: give the path of the label dataset inside it with --dataset (e.g. /labels)")
            })?;
            // Where the executable can be re-invoked, libhdf5 reads the file in a child process
            // only, which streams the slices here (`stream`: a damaged file then cannot crash
            // this process); otherwise (the library on its own, GRAINFORCE_NO_PROBE) here.
            if let Some(opened) = stream::open(path, name) {
                let (opened, header) = opened?;
                return match header.1 {
                    LabelType::U8 => run(&mut StreamReader::<u8>::new(path, name, opened, header), params, progress),
                    LabelType::U16 => run(&mut StreamReader::<u16>::new(path, name, opened, header), params, progress),
                    LabelType::U32 => run(&mut StreamReader::<u32>::new(path, name, opened, header), params, progress),
                };
            }
            let (ds, shape, td, ty) = source::probe_h5(path, name)?;
            match ty {
                LabelType::U8 => run(&mut H5Reader::<u8>::new(path, name, ds, shape, td), params, progress),
                LabelType::U16 => run(&mut H5Reader::<u16>::new(path, name, ds, shape, td), params, progress),
                LabelType::U32 => run(&mut H5Reader::<u32>::new(path, name, ds, shape, td), params, progress),
            }
        }
    }
}

/// As [`extract_fabric`], for a volume in memory (`name` stands for its file in messages and
/// provenance).
pub fn extract_fabric_from_volume<T: Label>(vol: &LabelVolume<T>, name: &Path, params: &VolumeParams, progress: &dyn Fn(usize, usize)) -> Result<VolumeFabric, VolumeError> {
    params.validate(name)?;
    run(&mut MemReader::new(vol, name), params, progress)
}

fn run<T: Label>(reader: &mut dyn SliceReader<T>, params: &VolumeParams, progress: &dyn Fn(usize, usize)) -> Result<VolumeFabric, VolumeError> {
    let shape = reader.shape();
    let file = reader.file().to_path_buf();
    let nz = shape[0];
    if shape.contains(&0) {
        return Err(InputError::new(InputErrorKind::Format, &file, format!("the volume is empty (shape z, y, x = {shape:?})")).into());
    }
    if shape.iter().any(|&n| n as u64 >= (1 << 31)) {
        return Err(InputError::new(InputErrorKind::Format, &file, format!("the volume is too large along one axis (shape {shape:?})")).into());
    }
    let p1 = scan::scan_pass1(reader, params.slab, &mut |d| progress(d, 2 * nz))?;
    let plan = Plan::new(&p1, shape, params);
    reader.rewind()?;
    let sums = scan::scan_pass2(reader, &plan.balls, params.slab, &mut |d| progress(nz + d, 2 * nz))?;
    Ok(plan.finish(&p1, &sums, file, shape, params))
}

/// A grain–grain or grain–platen contact found in pass 1, before its normal is known.
struct PairContact {
    a: u32,
    b: u32,
    sums: scan::PairSums,
}

struct Plan {
    pairs: Vec<PairContact>,
    balls: Vec<Ball>,
    dropped: usize,
}

/// Equivalent radius in voxels of `n` voxels, `(3n/4π)^{1/3}`.
fn eq_radius(n: u64) -> f64 {
    (3.0 * n as f64 / (4.0 * std::f64::consts::PI)).cbrt()
}

impl Plan {
    fn new(p1: &Pass1, _shape: [usize; 3], params: &VolumeParams) -> Plan {
        let mut keys: Vec<u64> = p1.pairs.keys().copied().collect();
        keys.sort_unstable();
        let platen = |l: u32| params.platen_labels.iter().any(|(p, _)| *p == l);
        let mut pairs = Vec::new();
        let mut balls = Vec::new();
        let mut dropped = 0;
        for key in keys {
            let (a, b) = ((key >> 32) as u32, key as u32);
            if platen(a) && platen(b) {
                continue;
            }
            let s = p1.pairs[&key];
            if s.n < params.min_area_voxels {
                dropped += 1;
                continue;
            }
            let na = if platen(a) { u64::MAX } else { p1.grains[&a].n };
            let nb = if platen(b) { u64::MAX } else { p1.grains[&b].n };
            let r = (params.normal_ball * eq_radius(na.min(nb))).max(params.normal_ball_min_voxels);
            let c = [0, 1, 2].map(|d| s.s2[d] as f64 / (2.0 * s.n as f64));
            balls.push(Ball { centre: c, radius: r, labels: [a, b] });
            pairs.push(PairContact { a, b, sums: s });
        }
        Plan { pairs, balls, dropped }
    }

    fn finish(self, p1: &Pass1, sums: &[BallSums], source: PathBuf, shape: [usize; 3], params: &VolumeParams) -> VolumeFabric {
        let h = params.voxel_size;
        let pos = |v: [f64; 3]| params.origin + Vec3::new(v[0], v[1], v[2]) * h;
        let platen_name = |l: u32| params.platen_labels.iter().find(|(p, _)| *p == l).map(|(_, n)| n.clone());
        let face_name = |f: Face| params.domain_boundaries.iter().find(|(g, _)| *g == f).map(|(_, n)| n.clone());
        let mut info = VolumeInfo { small_contacts_dropped: self.dropped, ..Default::default() };

        // Grains.
        let mut labels: Vec<u32> = p1.grains.keys().copied().collect();
        labels.sort_unstable();
        let mut grains = Vec::new();
        let mut boundary_contacts: Vec<(u32, usize, VolumeContact)> = Vec::new();
        let bnames: Vec<String> = params.platen_labels.iter().map(|(_, n)| n.clone()).chain(params.domain_boundaries.iter().map(|(_, n)| n.clone())).collect();
        let bindex = |n: &str| bnames.iter().position(|m| m == n).unwrap_or(usize::MAX);
        for &l in &labels {
            let g = &p1.grains[&l];
            if platen_name(l).is_some() {
                info.platens_found.push(l);
                continue;
            }
            let n = g.n as f64;
            let mean = [0, 1, 2].map(|d| g.s[d] as f64 / n);
            // Central second moments, exact in integers: n Σ x_a x_b − Σ x_a Σ x_b.
            let c = |ab: usize, a: usize, b: usize| -> f64 { ((g.n as i128) * (g.ss[ab] as i128) - (g.s[a] as i128) * (g.s[b] as i128)) as f64 / n };
            let (cxx, cyy, czz, cyz, cxz, cxy) = (c(0, 0, 0), c(1, 1, 1), c(2, 2, 2), c(3, 1, 2), c(4, 0, 2), c(5, 0, 1));
            let m = (Mat3::new(cxx, cxy, cxz, cxy, cyy, cyz, cxz, cyz, czz) + Mat3::identity() * (n / 12.0)) * h.powi(5);
            let mut cut_faces = Vec::new();
            for f in Face::ALL {
                let Some(fs) = p1.faces.get(&(((l as u64) << 3) | f.index() as u64)) else { continue };
                match face_name(f) {
                    Some(name) => {
                        let pt = pos([0, 1, 2].map(|d| fs.s2[d] as f64 / (2.0 * fs.n as f64)));
                        let vc = VolumeContact {
                            id: ContactId(0),
                            grain_a: l,
                            partner: VolumePartner::Boundary(name.clone()),
                            faces: fs.n,
                            // The grain's voxels against a flat face: R* = R_p, ‖n‖₁ = 1.
                            area: contact_area(fs.n, eq_radius(g.n), 1.0, params.area_curvature_correction) * h * h,
                            point: pt,
                            normal: f.normal(),
                            interface_normal: Vec3::zeros(),
                            plane_fit: 0.0,
                        };
                        if fs.n >= params.min_area_voxels {
                            boundary_contacts.push((l, bindex(&name), vc));
                        } else {
                            info.small_contacts_dropped += 1;
                        }
                    }
                    None => cut_faces.push(f),
                }
            }
            grains.push(VolumeGrain {
                label: l,
                voxels: g.n,
                volume: n * h * h * h,
                centroid: pos(mean),
                radius: eq_radius(g.n) * h,
                bbox_min: g.min.map(|v| v as usize),
                bbox_max: g.max.map(|v| v as usize),
                second_moment: m,
                cut_faces,
            });
        }

        // Grain–grain and grain–platen contacts.
        let mut grain_contacts: Vec<(u32, u32, VolumeContact)> = Vec::new();
        for (pc, bs) in self.pairs.iter().zip(sums) {
            let s = &pc.sums;
            let centre = [0, 1, 2].map(|d| s.s2[d] as f64 / (2.0 * s.n as f64));
            let o = Vec3::new(s.o[0] as f64, s.o[1] as f64, s.o[2] as f64);
            let iface = if o.norm() > 0.0 { o.normalize() } else { Vec3::zeros() };
            let est = normal_from_balls(bs, centre).unwrap_or(NormalEstimate { normal: iface, plane_fit: 180.0 });
            let mut n = if est.normal.norm() > 0.0 { est.normal } else { iface };
            if n.norm() == 0.0 {
                n = Vec3::z(); // unreachable for a real interface: its faces have a net orientation or the balls differ
            }
            // Radii of curvature at the contact: the equivalent radii (a platen is flat).
            let radius = |l: u32| if platen_name(l).is_some() { f64::INFINITY } else { eq_radius(p1.grains[&l].n) };
            let rstar = 1.0 / (1.0 / radius(pc.a) + 1.0 / radius(pc.b));
            let area = contact_area(s.n, rstar, n.abs().sum(), params.area_curvature_correction) * h * h;
            let mut vc = VolumeContact {
                id: ContactId(0),
                grain_a: pc.a,
                partner: VolumePartner::Grain(pc.b),
                faces: s.n,
                area,
                point: pos(centre),
                normal: n,
                interface_normal: iface,
                plane_fit: est.plane_fit,
            };
            if let Some(name) = platen_name(pc.b) {
                vc.partner = VolumePartner::Boundary(name.clone());
                boundary_contacts.push((pc.a, bindex(&name), vc));
            } else if let Some(name) = platen_name(pc.a) {
                vc.grain_a = pc.b;
                vc.partner = VolumePartner::Boundary(name.clone());
                vc.normal = -vc.normal;
                vc.interface_normal = -vc.interface_normal;
                boundary_contacts.push((pc.b, bindex(&name), vc));
            } else {
                grain_contacts.push((pc.a, pc.b, vc));
            }
        }

        // Cut grains.
        let cut: std::collections::HashSet<u32> = grains.iter().filter(|g| g.cut()).map(|g| g.label).collect();
        if params.exclude_cut {
            info.cut_grains_excluded = cut.len();
            grains.retain(|g| !g.cut());
            let before = grain_contacts.len() + boundary_contacts.len();
            grain_contacts.retain(|(a, b, _)| !cut.contains(a) && !cut.contains(b));
            boundary_contacts.retain(|(a, _, _)| !cut.contains(a));
            info.cut_contacts_excluded = before - grain_contacts.len() - boundary_contacts.len();
        } else {
            info.cut_grains = cut.len();
        }

        // Deterministic ids: grain pairs by (a, b), then boundary contacts by (grain, boundary).
        grain_contacts.sort_by_key(|(a, b, _)| (*a, *b));
        boundary_contacts.sort_by_key(|(a, bi, _)| (*a, *bi));
        let contacts: Vec<VolumeContact> = grain_contacts
            .into_iter()
            .map(|t| t.2)
            .chain(boundary_contacts.into_iter().map(|t| t.2))
            .enumerate()
            .map(|(i, mut c)| {
                c.id = ContactId(i as i64);
                c
            })
            .collect();
        VolumeFabric { source, dataset: params.dataset.clone(), shape, params: params.clone(), grains, contacts, info }
    }
}

/// Contact area in voxel faces (multiply by `h²`) from `faces` shared voxel faces, the reduced
/// radius of curvature `r_star = (1/R_a + 1/R_b)⁻¹` (voxels; `R_b = ∞` for a flat platen or a
/// domain face) and `‖n‖₁ = |n_x| + |n_y| + |n_z|` of the normal:
/// `A = max(F − π R*, 0) / ‖n‖₁` (without the correction `F / ‖n‖₁`).
///
/// A staircase approximating a plane of unit normal `n` has `‖n‖₁` faces per unit area (its
/// faces of axis `e` are the plane's projection on `e`, `|n_e|` per unit area), so `F / ‖n‖₁` is
/// exact for a planar interface. Between curved surfaces it is biased high: where the gap `g`
/// between the two surfaces is less than a voxel, a face of axis `e` straddling the interface
/// still has both its voxel centres inside their grains with probability `1 − g/|n_e|` (the
/// face's offset from the interface is uniform over the `|n_e|` the two centres span). With the
/// gap around a contact of reduced radius `R*`, `g(ρ) = (ρ² − ρ₀²)/(2R*)` at distance `ρ` from
/// the axis outside the contact disc of radius `ρ₀`, the ring adds
/// `Σ_e |n_e| ∫ (1 − g/|n_e|)⁺ 2πρ dρ = Σ_e 2πR* |n_e|²/2 = π R*` faces, whatever the overlap
/// and orientation. Subtracting them removes most of the bias on voxelised spheres (mean error
/// of two spheres overlapping by a tenth of a radius: +28 % → −8 % at 10 voxels per radius, +19 %
/// → −4 % at 16; a sphere against a domain face: +33 % → −4 % at 16). What remains is of higher
/// order: against a flat face the exact ring is `π (R − t − ¼)` for an overlap `t`, a little less
/// than `π R`. Single contacts scatter by ~10 % around that (the grid's aliasing of a disc of
/// ~100 faces; all or nothing for an interface normal to a grid axis).
///
/// The equivalent radius stands for the radius of curvature, which is right for spheres and
/// roughly right for rounded grains; for flat faces in contact (cuboids, crushed grains) there is
/// no ring and the correction removes area that is real: turn it off
/// ([`VolumeParams::area_curvature_correction`]). A contact of fewer than `π R*` faces,
/// consistent with two grains that only touch, gets area 0.
pub fn contact_area(faces: u64, r_star: f64, norm1: f64, correct: bool) -> f64 {
    let f = faces as f64;
    let f = if correct && r_star.is_finite() { (f - std::f64::consts::PI * r_star).max(0.0) } else { f };
    f / norm1
}

/// A contact normal and how well it is determined.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NormalEstimate {
    /// Unit normal from the first label to the second.
    pub normal: Vec3,
    /// Angle (degrees) between the one-sided estimates `p − m_a` and `m_b − p`.
    pub plane_fit: f64,
}

/// The contact normal from the two grains' voxels around the contact.
///
/// With `B` the ball of radius `r` about the contact point `p` (voxel centres `|v − p| ≤ r`) and
/// `m_a`, `m_b` the centroids of the voxels of grain a and of grain b inside it,
/// `n = (m_b − m_a) / |m_b − m_a|`. For two smooth grains whose surfaces near `p` are symmetric
/// about the normal line through `p` (spheres of any radii, flat faces) `m_a` and `m_b` both lie
/// on that line, so the estimate is exact in the continuum limit; voxelisation enters only
/// through a volume average over `~r³` voxels, not through the few faces of a small interface.
/// `plane_fit` is the angle between the one-sided estimates `p − m_a` and `m_b − p`.
/// Returns `None` if either grain has no voxel in the ball.
pub fn normal_from_balls(b: &BallSums, p: [f64; 3]) -> Option<NormalEstimate> {
    if b.n[0] == 0 || b.n[1] == 0 {
        return None;
    }
    let m = |s: usize| Vec3::new(b.s[s][0] as f64, b.s[s][1] as f64, b.s[s][2] as f64) / b.n[s] as f64;
    let (ma, mb) = (m(0), m(1));
    let pv = Vec3::new(p[0], p[1], p[2]);
    let d = mb - ma;
    if d.norm() == 0.0 {
        return None;
    }
    let (na, nb) = (pv - ma, mb - pv);
    let plane_fit = if na.norm() > 0.0 && nb.norm() > 0.0 { na.normalize().dot(&nb.normalize()).clamp(-1.0, 1.0).acos().to_degrees() } else { 180.0 };
    Some(NormalEstimate { normal: d.normalize(), plane_fit })
}

impl VolumeFabric {
    /// The boundary names the contacts use, in declaration order (platens, then domain faces).
    pub fn boundary_names(&self) -> Vec<String> {
        let mut out: Vec<String> = Vec::new();
        for n in self.params.platen_labels.iter().map(|(_, n)| n).chain(self.params.domain_boundaries.iter().map(|(_, n)| n)) {
            if !out.contains(n) {
                out.push(n.clone());
            }
        }
        out
    }

    /// The boundaries this fabric implies, for a caller without a manifest: each domain face
    /// with its outward normal; a platen label with the mean normal of its contacts (area
    /// weighted). All rough, no known total force.
    pub fn implied_boundaries(&self) -> Vec<Boundary> {
        self.boundary_names()
            .into_iter()
            .filter_map(|name| {
                let face = self.params.domain_boundaries.iter().find(|(_, n)| *n == name).map(|(f, _)| *f);
                let normal = match face {
                    Some(f) => f.normal(),
                    None => {
                        let s: Vec3 = self.contacts.iter().filter(|c| c.partner == VolumePartner::Boundary(name.clone())).map(|c| c.normal * c.area).sum();
                        if s.norm() == 0.0 {
                            return None;
                        }
                        s.normalize()
                    }
                };
                Some(Boundary { name, normal, smooth: false, total_force: None, area: None })
            })
            .collect()
    }

    /// The provenance header written with the tables.
    pub fn provenance(&self) -> String {
        let p = &self.params;
        let mut s = String::new();
        s += &format!("grainforce {} fabric from a labelled volume\n", env!("CARGO_PKG_VERSION"));
        s += &format!("source: {}{}\n", self.source.display(), self.dataset.as_ref().map(|d| format!(" dataset {d}")).unwrap_or_default());
        s += &format!("shape (z, y, x): {} {} {}; axes: x = fastest-varying index (i), y = j, z = k (page)\n", self.shape[0], self.shape[1], self.shape[2]);
        s += &format!("voxel_size: {:e} m; origin (centre of voxel 0,0,0): {:e} {:e} {:e} m\n", p.voxel_size, p.origin.x, p.origin.y, p.origin.z);
        s += &format!("min_area_voxels: {}; normal_ball: {} x smaller equivalent radius (min {} voxels); exclude_cut: {}\n", p.min_area_voxels, p.normal_ball, p.normal_ball_min_voxels, p.exclude_cut);
        s += &format!(
            "area: {}\n",
            if p.area_curvature_correction { "(faces - pi R*) h^2 / |n|_1, R* = (1/R_a + 1/R_b)^-1 from the equivalent radii (curvature ring removed)" } else { "faces h^2 / |n|_1 (no curvature correction)" }
        );
        for (l, n) in &p.platen_labels {
            s += &format!("platen label {l} = boundary '{n}'\n");
        }
        for (f, n) in &p.domain_boundaries {
            s += &format!("domain face {f} = boundary '{n}'\n");
        }
        s += &format!(
            "{} grains ({} cut, {} cut excluded), {} contacts ({} below min area dropped, {} excluded with cut grains)\n",
            self.grains.len(),
            self.info.cut_grains,
            self.info.cut_grains_excluded,
            self.contacts.len(),
            self.info.small_contacts_dropped,
            self.info.cut_contacts_excluded
        );
        s += "plane_fit: angle (degrees) between the normals estimated from each grain's side; large = poorly determined";
        s
    }

    /// Writes `grains.csv` (`grain,x,y,z,volume,radius,cut,voxels,xmin,ymin,zmin,xmax,ymax,zmax`)
    /// and `contacts.csv` (`contact,grain_a,grain_b,x,y,z,nx,ny,nz,area,plane_fit`) into `dir`
    /// (created if needed), in SI, both atomically (both replaced or neither), with the provenance
    /// as `#` comments.
    pub fn write_tables(&self, dir: &Path) -> Result<(), WriteError> {
        std::fs::create_dir_all(dir).map_err(|source| WriteError { path: dir.to_path_buf(), source })?;
        // The two tables belong together: both replaced, or neither.
        crate::output::atomic::all_or_none(|| self.write_tables_into(dir))
    }

    fn write_tables_into(&self, dir: &Path) -> Result<(), WriteError> {
        let head = self.provenance();
        let comment = |w: &mut dyn std::io::Write| -> std::io::Result<()> {
            for l in head.lines() {
                writeln!(w, "# {l}")?;
            }
            Ok(())
        };
        let (h, o) = (self.params.voxel_size, self.params.origin);
        write_atomic(&dir.join("grains.csv"), |w| {
            comment(w)?;
            writeln!(w, "# units: m, m^3; cut = 1 if the field of view cuts the grain; xmin..zmax: bounding box, the outer faces of the extreme voxels")?;
            writeln!(w, "grain,x,y,z,volume,radius,cut,voxels,xmin,ymin,zmin,xmax,ymax,zmax")?;
            for g in &self.grains {
                let c = g.centroid;
                let (lo, hi) = g.bounding_box(h, o);
                writeln!(
                    w,
                    "{},{:e},{:e},{:e},{:e},{:e},{},{},{:e},{:e},{:e},{:e},{:e},{:e}",
                    g.label,
                    c.x,
                    c.y,
                    c.z,
                    g.volume,
                    g.radius,
                    g.cut() as u8,
                    g.voxels,
                    lo.x,
                    lo.y,
                    lo.z,
                    hi.x,
                    hi.y,
                    hi.z
                )?;
            }
            Ok(())
        })?;
        write_atomic(&dir.join("contacts.csv"), |w| {
            comment(w)?;
            writeln!(w, "# units: m, m^2, degrees; normal from grain_a to grain_b (for a boundary: into the wall)")?;
            writeln!(w, "contact,grain_a,grain_b,x,y,z,nx,ny,nz,area,plane_fit")?;
            for c in &self.contacts {
                let b = match &c.partner {
                    VolumePartner::Grain(b) => b.to_string(),
                    VolumePartner::Boundary(n) => n.clone(),
                };
                let (p, n) = (c.point, c.normal);
                writeln!(w, "{},{},{},{:e},{:e},{:e},{},{},{},{:e},{:.3}", c.id, c.grain_a, b, p.x, p.y, p.z, n.x, n.y, n.z, c.area, c.plane_fit)?;
            }
            Ok(())
        })
    }

    /// Writes one HDF5 file in the HDF5 tables layout that `fabric = "….h5"` in a manifest reads
    /// ([`crate::fabric::h5tables`]), with the volume's extra columns:
    ///
    /// ```text
    /// /          format = "grainforce-tables", version = 1, length_unit = "m"; provenance
    /// /grains/   grain, x, y, z, volume, radius, voxels, cut, xmin, ymin, zmin, xmax, ymax, zmax,
    ///            second_moment (n×3×3, m⁵)
    /// /contacts/ contact, grain_a, grain_b (−1 for a boundary), boundary (name, or empty),
    ///            x, y, z, nx, ny, nz, area, plane_fit, faces
    /// ```
    ///
    /// Every numeric dataset has a `units` attribute (`1` for ids, counts and flags). Only
    /// `length_unit` is declared at the root: the file has no stresses or forces, and a
    /// `stress_unit` would wrongly clash with a manifest's. Written atomically.
    pub fn write_h5(&self, path: &Path) -> Result<(), WriteError> {
        let tmp = temp_path_for(path);
        let res = self.write_h5_to(&tmp);
        if let Err(e) = res {
            let _ = std::fs::remove_file(&tmp);
            return Err(crate::output::atomic::hdf5_write_error(path, &e.to_string()));
        }
        finish_atomic(&tmp, path)
    }

    fn write_h5_to(&self, path: &Path) -> hdf5::Result<()> {
        use hdf5::types::VarLenUnicode;
        let f = hdf5::File::create(path)?;
        let text = |s: &str| -> hdf5::Result<VarLenUnicode> { s.parse::<VarLenUnicode>().map_err(|e| hdf5::Error::from(e.to_string().as_str())) };
        let attr_s = |loc: &hdf5::Location, name: &str, v: &str| -> hdf5::Result<()> {
            loc.new_attr::<VarLenUnicode>().shape(()).create(name)?.write_scalar(&text(v)?)
        };
        attr_s(&f, "format", crate::fabric::h5tables::FORMAT)?;
        f.new_attr::<i64>().shape(()).create("version")?.write_scalar(&1i64)?;
        attr_s(&f, "length_unit", "m")?;
        attr_s(&f, "source", &self.source.display().to_string())?;
        attr_s(&f, "dataset", self.dataset.as_deref().unwrap_or(""))?;
        attr_s(&f, "provenance", &self.provenance())?;
        f.new_attr::<f64>().shape(()).create("voxel_size_m")?.write_scalar(&self.params.voxel_size)?;
        f.new_attr::<f64>().shape([3]).create("origin_m")?.write(&[self.params.origin.x, self.params.origin.y, self.params.origin.z][..])?;
        f.new_attr::<u64>().shape([3]).create("shape_zyx")?.write(&self.shape.map(|v| v as u64)[..])?;
        f.new_attr::<u64>().shape(()).create("min_area_voxels")?.write_scalar(&self.params.min_area_voxels)?;
        fn col<T: hdf5::H5Type>(grp: &hdf5::Group, name: &str, v: &[T], units: &str) -> hdf5::Result<()> {
            let ds = grp.new_dataset_builder().with_data(v).create(name)?;
            let u = units.parse::<VarLenUnicode>().map_err(|e| hdf5::Error::from(e.to_string().as_str()))?;
            ds.new_attr::<VarLenUnicode>().shape(()).create("units")?.write_scalar(&u)
        }
        let g = f.create_group("grains")?;
        col(&g, "grain", &self.grains.iter().map(|g| g.label as i64).collect::<Vec<i64>>(), "1")?;
        for (d, name) in ["x", "y", "z"].iter().enumerate() {
            col(&g, name, &self.grains.iter().map(|g| g.centroid[d]).collect::<Vec<f64>>(), "m")?;
        }
        col(&g, "volume", &self.grains.iter().map(|g| g.volume).collect::<Vec<f64>>(), "m^3")?;
        col(&g, "radius", &self.grains.iter().map(|g| g.radius).collect::<Vec<f64>>(), "m")?;
        col(&g, "voxels", &self.grains.iter().map(|g| g.voxels).collect::<Vec<u64>>(), "1")?;
        col(&g, "cut", &self.grains.iter().map(|g| g.cut() as u8).collect::<Vec<u8>>(), "1")?;
        let boxes: Vec<(Vec3, Vec3)> = self.grains.iter().map(|g| g.bounding_box(self.params.voxel_size, self.params.origin)).collect();
        for (d, name) in ["xmin", "ymin", "zmin"].iter().enumerate() {
            col(&g, name, &boxes.iter().map(|b| b.0[d]).collect::<Vec<f64>>(), "m")?;
        }
        for (d, name) in ["xmax", "ymax", "zmax"].iter().enumerate() {
            col(&g, name, &boxes.iter().map(|b| b.1[d]).collect::<Vec<f64>>(), "m")?;
        }
        let sm: Vec<f64> = self.grains.iter().flat_map(|g| (0..9).map(move |t| g.second_moment[(t / 3, t % 3)])).collect();
        let ds = g.new_dataset::<f64>().shape((self.grains.len(), 3, 3)).create("second_moment")?;
        ds.write_raw(&sm[..])?;
        ds.new_attr::<VarLenUnicode>().shape(()).create("units")?.write_scalar(&text("m^5")?)?;
        let c = f.create_group("contacts")?;
        col(&c, "contact", &self.contacts.iter().map(|c| c.id.0).collect::<Vec<i64>>(), "1")?;
        col(&c, "grain_a", &self.contacts.iter().map(|c| c.grain_a as i64).collect::<Vec<i64>>(), "1")?;
        let gb: Vec<i64> = self
            .contacts
            .iter()
            .map(|c| match &c.partner {
                VolumePartner::Grain(b) => *b as i64,
                VolumePartner::Boundary(_) => -1,
            })
            .collect();
        col(&c, "grain_b", &gb, "1")?;
        let names: Vec<VarLenUnicode> = self
            .contacts
            .iter()
            .map(|c| match &c.partner {
                VolumePartner::Grain(_) => text(""),
                VolumePartner::Boundary(n) => text(n),
            })
            .collect::<hdf5::Result<_>>()?;
        c.new_dataset_builder().with_data(&names[..]).create("boundary")?;
        for (d, name) in ["x", "y", "z"].iter().enumerate() {
            col(&c, name, &self.contacts.iter().map(|c| c.point[d]).collect::<Vec<f64>>(), "m")?;
        }
        for (d, name) in ["nx", "ny", "nz"].iter().enumerate() {
            col(&c, name, &self.contacts.iter().map(|c| c.normal[d]).collect::<Vec<f64>>(), "1")?;
        }
        col(&c, "area", &self.contacts.iter().map(|c| c.area).collect::<Vec<f64>>(), "m^2")?;
        col(&c, "plane_fit", &self.contacts.iter().map(|c| c.plane_fit).collect::<Vec<f64>>(), "degree")?;
        col(&c, "faces", &self.contacts.iter().map(|c| c.faces).collect::<Vec<u64>>(), "1")?;
        // HDF5 writes much of the file when it is closed, and dropping a handle ignores that
        // error (a full disk would leave a truncated file, renamed into place): close it
        // explicitly, the other handles first.
        drop((g, c, ds));
        f.flush()?;
        f.close()
    }

    /// The fabric for the solver (3D only). `boundaries` must declare every boundary name the
    /// contacts use (the manifest's, or [`VolumeFabric::implied_boundaries`]); a boundary
    /// contact takes its boundary's declared outward normal. Cut grains are kept unless
    /// `exclude_cut` was set (flag them with [`VolumeGrain::cut`]).
    pub fn to_fabric(&self, dim: Dim, boundaries: Vec<Boundary>) -> Result<Fabric, InputError> {
        if dim != Dim::Three {
            return Err(InputError::new(InputErrorKind::Value, &self.source, "a labelled volume gives a 3D fabric: the campaign is 2D (dimensions = 2)"));
        }
        let grains = self.grains.iter().map(|g| Grain { id: GrainId(g.label as i64), centroid: g.centroid, volume: g.volume }).collect();
        let contacts = self
            .contacts
            .iter()
            .map(|c| {
                let (grain_b, normal) = match &c.partner {
                    VolumePartner::Grain(b) => (PartnerRef::Grain(GrainId(*b as i64)), c.normal),
                    VolumePartner::Boundary(n) => (PartnerRef::Boundary(n.clone()), boundaries.iter().find(|b| &b.name == n).map(|b| b.normal.normalize()).unwrap_or(c.normal)),
                };
                ContactRecord { id: c.id, grain_a: GrainId(c.grain_a as i64), grain_b, point: c.point, normal: Some(normal), area: Some(c.area), prescribed: [None; 3], line: None }
            })
            .collect();
        let sources = FabricSources { grains: self.source.clone(), contacts: self.source.clone(), boundaries: self.source.clone(), grain_lines: Vec::new() };
        Fabric::new(dim, grains, contacts, boundaries, &sources)
    }
}
