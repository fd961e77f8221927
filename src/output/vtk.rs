//! VTK XML files of the force network of every increment, and a `.pvd` collection (time series)
//! that ParaView opens.
//!
//! Each increment is one file, `increment_ID.vtp` (PolyData, the default) or `increment_ID.vtu`
//! (UnstructuredGrid, for readers such as Python's `meshio` that do not read PolyData); both hold
//! the same data:
//! - points: the grain centroids, in the order of the increment's grains, then one point per
//!   boundary contact at its contact point (and, should a contact name a grain absent from the
//!   increment, a point at its contact point for that end). Point data: `grain_id` (−1 for the
//!   contact points), `volume` \[m³\], `misfit` \[1\], `flagged` (1 flagged as mis-measured, 0 not,
//!   −1 not assessed or not a grain), `stress_measured` and `stress_reconstructed` (9 components,
//!   row-major `xx xy xz yx yy yz zx zy zz`, Pa, tension positive), and every per-grain extra
//!   variable of the file by its name;
//! - cells: one line per contact present, from the centroid of grain_a to that of grain_b (or to
//!   the contact point of a boundary contact). Cell data: `normal_force` [N, compression
//!   positive], `tangential_force` \[N\], `force` (3, N, on grain_a), `force_std` (3, N),
//!   `grain_a`, `grain_b` (−1 for a boundary contact), `area` \[m²\], and every per-contact extra
//!   variable.
//!
//! Values that are unknown are NaN. Arrays are written inline as base64 of little-endian bytes
//! preceded by a `UInt32` byte count (VTK's `format="binary"`), which keeps NaN exact (ASCII NaN is
//! not read back by every VTK version). `forces.pvd` lists the files with `timestep` = the
//! increment id.

use std::path::{Path, PathBuf};

use crate::output::atomic::{write_atomic, WriteError};
use crate::output::netcdf::{ExtraKind, IncrementRecord, ResultsFile};

/// The kind of VTK XML dataset written per increment.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum VtkFormat {
    /// `.vtp` PolyData: points and lines.
    #[default]
    PolyData,
    /// `.vtu` UnstructuredGrid with `VTK_LINE` cells: the same content, for readers of
    /// unstructured grids only.
    UnstructuredGrid,
}

impl VtkFormat {
    /// The file extension, without the dot.
    pub fn extension(self) -> &'static str {
        match self {
            VtkFormat::PolyData => "vtp",
            VtkFormat::UnstructuredGrid => "vtu",
        }
    }
}

/// What [`export_vtk`] wrote.
#[derive(Debug, Clone)]
pub struct VtkOutput {
    /// One file per increment, in increment order.
    pub files: Vec<PathBuf>,
    /// The `.pvd` collection.
    pub collection: PathBuf,
}

/// An error while writing VTK files.
#[derive(Debug, thiserror::Error)]
pub enum VtkError {
    /// The output directory could not be created.
    #[error("cannot create the output directory {}: {source}", path.display())]
    Dir {
        /// The directory.
        path: PathBuf,
        /// The underlying error.
        #[source]
        source: std::io::Error,
    },
    /// A file could not be written.
    #[error(transparent)]
    Write(#[from] WriteError),
}

/// Writes one VTK file per increment of `results` into `out_dir` (created if needed) and the
/// collection `forces.pvd`, each atomically. Increments that were not solved are written too
/// (their forces and reconstructed stresses are NaN), so the time series has no holes.
pub fn export_vtk(results: &ResultsFile, out_dir: &Path, format: VtkFormat) -> Result<VtkOutput, VtkError> {
    std::fs::create_dir_all(out_dir).map_err(|e| VtkError::Dir {
        path: out_dir.to_path_buf(),
        source: e,
    })?;
    let mut files = Vec::new();
    let mut entries = Vec::new();
    for inc in &results.increments {
        let name = format!("increment_{}.{}", inc.id, format.extension());
        let path = out_dir.join(&name);
        let xml = increment_xml(results, inc, format);
        write_atomic(&path, |w| w.write_all(xml.as_bytes()))?;
        files.push(path);
        entries.push((inc.id, name));
    }
    let collection = out_dir.join("forces.pvd");
    let xml = collection_xml(&entries);
    write_atomic(&collection, |w| w.write_all(xml.as_bytes()))?;
    Ok(VtkOutput { files, collection })
}

/// The `.pvd` collection of `(increment id, file name)`: one `DataSet` per increment with
/// `timestep` = the id.
pub fn collection_xml(entries: &[(i64, String)]) -> String {
    let mut s = String::from("<?xml version=\"1.0\"?>\n<VTKFile type=\"Collection\" version=\"0.1\" byte_order=\"LittleEndian\">\n  <Collection>\n");
    for (id, file) in entries {
        s.push_str(&format!(
            "    <DataSet timestep=\"{id}\" group=\"\" part=\"0\" file=\"{}\"/>\n",
            xml_escape(file)
        ));
    }
    s.push_str("  </Collection>\n</VTKFile>\n");
    s
}

/// The geometry of one increment's file: point coordinates, the grain index of each point (or
/// `None` for a contact point), and the two point indices of each contact.
struct Geometry {
    points: Vec<[f64; 3]>,
    grain_of: Vec<Option<usize>>,
    lines: Vec<[i64; 2]>,
}

fn geometry(inc: &IncrementRecord) -> Geometry {
    let index: std::collections::HashMap<i64, usize> = inc.grains.iter().enumerate().map(|(k, g)| (g.id, k)).collect();
    let mut points: Vec<[f64; 3]> = inc.grains.iter().map(|g| [g.centroid.x, g.centroid.y, g.centroid.z]).collect();
    let mut grain_of: Vec<Option<usize>> = (0..inc.grains.len()).map(Some).collect();
    let mut lines = Vec::with_capacity(inc.contacts.len());
    for c in &inc.contacts {
        let mut end = |id: Option<i64>| -> i64 {
            match id.and_then(|i| index.get(&i)) {
                Some(&k) => k as i64,
                None => {
                    points.push([c.point.x, c.point.y, c.point.z]);
                    grain_of.push(None);
                    (points.len() - 1) as i64
                }
            }
        };
        let a = end(Some(c.key.grain_a));
        let b = end(c.key.grain_b);
        lines.push([a, b]);
    }
    Geometry { points, grain_of, lines }
}

/// One increment as a VTK XML document of `format` (see the module documentation).
pub fn increment_xml(results: &ResultsFile, inc: &IncrementRecord, format: VtkFormat) -> String {
    let geo = geometry(inc);
    let (np, nc) = (geo.points.len(), geo.lines.len());
    let mut s = String::new();
    let kind = match format {
        VtkFormat::PolyData => "PolyData",
        VtkFormat::UnstructuredGrid => "UnstructuredGrid",
    };
    s.push_str(&format!(
        "<?xml version=\"1.0\"?>\n<VTKFile type=\"{kind}\" version=\"1.0\" byte_order=\"LittleEndian\" header_type=\"UInt32\">\n  <{kind}>\n"
    ));
    match format {
        VtkFormat::PolyData => s.push_str(&format!(
            "    <Piece NumberOfPoints=\"{np}\" NumberOfVerts=\"0\" NumberOfLines=\"{nc}\" NumberOfStrips=\"0\" NumberOfPolys=\"0\">\n"
        )),
        VtkFormat::UnstructuredGrid => s.push_str(&format!("    <Piece NumberOfPoints=\"{np}\" NumberOfCells=\"{nc}\">\n")),
    }

    // Point data.
    s.push_str("      <PointData Scalars=\"misfit\" Tensors=\"stress_reconstructed\">\n");
    let grain = |k: usize| geo.grain_of[k].map(|g| &inc.grains[g]);
    let ids: Vec<i64> = (0..np).map(|k| grain(k).map(|g| g.id).unwrap_or(-1)).collect();
    s.push_str(&array_i64("grain_id", 1, &ids));
    let vol: Vec<f64> = (0..np).map(|k| grain(k).map(|g| g.volume).unwrap_or(f64::NAN)).collect();
    s.push_str(&array_f64("volume", 1, &vol));
    let mis: Vec<f64> = (0..np).map(|k| grain(k).and_then(|g| g.misfit).unwrap_or(f64::NAN)).collect();
    s.push_str(&array_f64("misfit", 1, &mis));
    let flg: Vec<i32> = (0..np)
        .map(|k| match grain(k).and_then(|g| g.flagged) {
            Some(true) => 1,
            Some(false) => 0,
            None => -1,
        })
        .collect();
    s.push_str(&array_i32("flagged", 1, &flg));
    for (name, get) in [
        ("stress_measured", (|g: &crate::output::netcdf::GrainRecord| g.stress_measured) as fn(&_) -> _),
        ("stress_reconstructed", |g: &crate::output::netcdf::GrainRecord| g.stress_reconstructed),
    ] {
        let mut v = Vec::with_capacity(9 * np);
        for k in 0..np {
            match grain(k).and_then(get) {
                Some(m) => {
                    for i in 0..3 {
                        for j in 0..3 {
                            v.push(m[(i, j)]);
                        }
                    }
                }
                None => v.extend([f64::NAN; 9]),
            }
        }
        s.push_str(&array_f64(name, 9, &v));
    }
    for ev in results.meta.extra_variables.iter().filter(|e| e.kind == ExtraKind::Grain) {
        let v: Vec<f64> = (0..np)
            .map(|k| grain(k).and_then(|g| g.extra.get(&ev.name).copied()).unwrap_or(f64::NAN))
            .collect();
        s.push_str(&array_f64(&ev.name, 1, &v));
    }
    s.push_str("      </PointData>\n");

    // Cell data.
    s.push_str("      <CellData Scalars=\"normal_force\" Vectors=\"force\">\n");
    let c = &inc.contacts;
    let f1 = |f: &dyn Fn(&crate::output::netcdf::ContactRecordOut) -> Option<f64>| -> Vec<f64> {
        c.iter().map(|r| f(r).unwrap_or(f64::NAN)).collect()
    };
    let f3 = |f: &dyn Fn(&crate::output::netcdf::ContactRecordOut) -> Option<crate::tensor::Vec3>| -> Vec<f64> {
        c.iter()
            .flat_map(|r| {
                let v = f(r);
                [0, 1, 2].map(|i| v.map(|v| v[i]).unwrap_or(f64::NAN))
            })
            .collect()
    };
    s.push_str(&array_f64("normal_force", 1, &f1(&|r| r.normal_force)));
    s.push_str(&array_f64("tangential_force", 1, &f1(&|r| r.tangential_force)));
    s.push_str(&array_f64("force", 3, &f3(&|r| r.force)));
    s.push_str(&array_f64("force_std", 3, &f3(&|r| r.force_std)));
    s.push_str(&array_i64("grain_a", 1, &c.iter().map(|r| r.key.grain_a).collect::<Vec<_>>()));
    s.push_str(&array_i64("grain_b", 1, &c.iter().map(|r| r.key.grain_b.unwrap_or(-1)).collect::<Vec<_>>()));
    s.push_str(&array_f64("area", 1, &f1(&|r| r.area)));
    for ev in results.meta.extra_variables.iter().filter(|e| e.kind == ExtraKind::Contact) {
        s.push_str(&array_f64(&ev.name, 1, &f1(&|r| r.extra.get(&ev.name).copied())));
    }
    s.push_str("      </CellData>\n");

    // Geometry.
    s.push_str("      <Points>\n");
    let flat: Vec<f64> = geo.points.iter().flatten().copied().collect();
    s.push_str(&array_f64("Points", 3, &flat));
    s.push_str("      </Points>\n");
    let conn: Vec<i64> = geo.lines.iter().flatten().copied().collect();
    let offsets: Vec<i64> = (1..=nc as i64).map(|k| 2 * k).collect();
    let cells_tag = match format {
        VtkFormat::PolyData => "Lines",
        VtkFormat::UnstructuredGrid => "Cells",
    };
    s.push_str(&format!("      <{cells_tag}>\n"));
    s.push_str(&array_i64("connectivity", 1, &conn));
    s.push_str(&array_i64("offsets", 1, &offsets));
    if format == VtkFormat::UnstructuredGrid {
        // VTK_LINE = 3.
        s.push_str(&data_array("types", "UInt8", 1, &vec![3u8; nc]));
    }
    s.push_str(&format!("      </{cells_tag}>\n"));
    s.push_str(&format!("    </Piece>\n  </{kind}>\n</VTKFile>\n"));
    s
}

fn array_f64(name: &str, ncomp: usize, v: &[f64]) -> String {
    let bytes: Vec<u8> = v.iter().flat_map(|x| x.to_le_bytes()).collect();
    data_array(name, "Float64", ncomp, &bytes)
}

fn array_i64(name: &str, ncomp: usize, v: &[i64]) -> String {
    let bytes: Vec<u8> = v.iter().flat_map(|x| x.to_le_bytes()).collect();
    data_array(name, "Int64", ncomp, &bytes)
}

fn array_i32(name: &str, ncomp: usize, v: &[i32]) -> String {
    let bytes: Vec<u8> = v.iter().flat_map(|x| x.to_le_bytes()).collect();
    data_array(name, "Int32", ncomp, &bytes)
}

/// A `DataArray` in VTK's inline binary form: base64 of (UInt32 byte count, little endian) followed
/// by the raw bytes, encoded as one stream (uncompressed data).
fn data_array(name: &str, ty: &str, ncomp: usize, raw: &[u8]) -> String {
    let mut buf = Vec::with_capacity(4 + raw.len());
    buf.extend_from_slice(&(raw.len() as u32).to_le_bytes());
    buf.extend_from_slice(raw);
    format!(
        "        <DataArray type=\"{ty}\" Name=\"{}\" NumberOfComponents=\"{ncomp}\" format=\"binary\">{}</DataArray>\n",
        xml_escape(name),
        base64(&buf)
    )
}

/// Standard base64 (RFC 4648, with `=` padding).
pub fn base64(bytes: &[u8]) -> String {
    const T: &[u8; 64] = b"ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/";
    let mut out = String::with_capacity(bytes.len().div_ceil(3) * 4);
    for ch in bytes.chunks(3) {
        let b = [ch[0], *ch.get(1).unwrap_or(&0), *ch.get(2).unwrap_or(&0)];
        let n = (u32::from(b[0]) << 16) | (u32::from(b[1]) << 8) | u32::from(b[2]);
        out.push(T[(n >> 18) as usize & 63] as char);
        out.push(T[(n >> 12) as usize & 63] as char);
        out.push(if ch.len() > 1 { T[(n >> 6) as usize & 63] as char } else { '=' });
        out.push(if ch.len() > 2 { T[n as usize & 63] as char } else { '=' });
    }
    out
}

fn xml_escape(s: &str) -> String {
    s.replace('&', "&amp;").replace('<', "&lt;").replace('>', "&gt;").replace('"', "&quot;")
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::output::netcdf::{ContactKey, ContactRecordOut, GrainRecord, ResultsMeta};
    use crate::tensor::Vec3;

    #[test]
    fn base64_matches_rfc4648_vectors() {
        // RFC 4648 §10.
        for (i, o) in [("", ""), ("f", "Zg=="), ("fo", "Zm8="), ("foo", "Zm9v"), ("foob", "Zm9vYg=="), ("fooba", "Zm9vYmE="), ("foobar", "Zm9vYmFy")] {
            assert_eq!(base64(i.as_bytes()), o);
        }
    }

    #[test]
    fn geometry_adds_one_point_per_boundary_contact() {
        let mut inc = IncrementRecord::new(1);
        inc.grains = vec![
            GrainRecord::new(10, Vec3::new(0.0, 0.0, 0.0), 1.0),
            GrainRecord::new(20, Vec3::new(1.0, 0.0, 0.0), 1.0),
        ];
        inc.contacts = vec![
            ContactRecordOut::new(ContactKey::grains(10, 20), Vec3::new(0.5, 0.0, 0.0), None, None, None),
            ContactRecordOut::new(ContactKey::boundary(20, "xmax"), Vec3::new(1.5, 0.0, 0.0), None, None, None),
        ];
        let g = geometry(&inc);
        assert_eq!(g.points.len(), 3);
        assert_eq!(g.lines, vec![[0, 1], [1, 2]]);
        assert_eq!(g.points[2], [1.5, 0.0, 0.0]);
        assert_eq!(g.grain_of, vec![Some(0), Some(1), None]);
        let r = ResultsFile::from_increments(ResultsMeta::new("t", "c", "h"), 3, vec![inc.clone()]).unwrap();
        let x = increment_xml(&r, &inc, VtkFormat::PolyData);
        assert!(x.contains("NumberOfPoints=\"3\"") && x.contains("NumberOfLines=\"2\""));
        // offsets 2, 4 as Int64 after a UInt32 byte count of 16.
        let mut b = 16u32.to_le_bytes().to_vec();
        b.extend(2i64.to_le_bytes());
        b.extend(4i64.to_le_bytes());
        assert!(x.contains(&base64(&b)), "{x}");
    }

    #[test]
    fn collection_lists_every_increment() {
        let x = collection_xml(&[(3, "increment_3.vtp".into()), (-1, "increment_-1.vtp".into())]);
        assert_eq!(x.matches("<DataSet ").count(), 2);
        assert!(x.contains("timestep=\"-1\""));
    }
}
