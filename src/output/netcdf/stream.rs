//! [`write_results_from`]: a results file assembled from increments held in other results files
//! (the checkpoints of `grainforce run`, the parts of `grainforce merge`), with one increment in
//! memory at a time.
//!
//! Two passes over the sources: the first reads only their ids and keys (and, for a source of
//! which only some increments are taken, those increments' `grain_present`/`contact_present`
//! slices) to build the union of grains and contacts; the second reads each increment's slice,
//! scatters it into the union's indices and writes it as one slice of the `increment` dimension
//! ([`Writer::put_increment`](super::write::Writer), the code [`write_results`](super::write_results)
//! uses too), then drops it. Memory is the size of the unions plus one increment, whatever the
//! number of increments; the file is identical in content to the one `write_results` writes for
//! the same increments held in memory.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use ::netcdf::File;

use super::read::{open, Reader};
use super::write::{validate_increment, validate_layout, write_atomically, Layout};
use super::{invalid, ContactKey, IncrementRecord, NetcdfError, ResultsMeta};

/// One increment to copy into a streamed results file, and where it is read from.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct IncrementSource {
    /// The increment's id (checked against the file).
    pub id: i64,
    /// The results file holding it.
    pub path: PathBuf,
    /// Its position along that file's `increment` dimension
    /// ([`ResultsIndex::position`](super::ResultsIndex::position)).
    pub position: usize,
}

/// What [`write_results_from`] wrote.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct StreamedFile {
    /// The increment ids, in the file's order (increasing).
    pub increment_ids: Vec<i64>,
    /// Length of the `grain` dimension (the union).
    pub grains: usize,
    /// Length of the `contact` dimension (the union).
    pub contacts: usize,
}

/// A source file opened for reading, with what every read of an increment needs.
struct Open {
    path: PathBuf,
    file: File,
    meta: ResultsMeta,
    dim: usize,
    grain_ids: Vec<i64>,
    contacts: Vec<ContactKey>,
    ids: Vec<i64>,
}

impl Open {
    fn new(path: &Path) -> Result<Open, NetcdfError> {
        let file = open(path)?;
        let r = Reader { path, file: &file };
        let (meta, dim) = r.meta()?;
        let (grain_ids, contacts) = r.keys()?;
        let ids = r.increment_ids()?;
        Ok(Open {
            path: path.to_path_buf(),
            file,
            meta,
            dim,
            grain_ids,
            contacts,
            ids,
        })
    }

    fn reader(&self) -> Reader<'_> {
        Reader {
            path: &self.path,
            file: &self.file,
        }
    }

    /// The record at `position`, checked to be increment `id`.
    fn increment(&self, id: i64, position: usize) -> Result<IncrementRecord, NetcdfError> {
        let rec = self.reader().one(
            &self.meta,
            self.dim,
            &self.grain_ids,
            &self.contacts,
            &self.ids,
            position,
        )?;
        if rec.id != id {
            return Err(NetcdfError::Layout {
                path: self.path.clone(),
                variable: Some("increment".into()),
                message: format!(
                    "expected increment {id} at position {position}, found {}",
                    rec.id
                ),
            });
        }
        Ok(rec)
    }
}

/// Reads the increments of `sources`, one at a time, into a new results file at `path` with the
/// metadata `meta` and spatial dimension `dim`, atomically (a temporary file renamed into place;
/// on any error `path` is untouched). The increments are written by increasing id whatever the
/// order of `sources`; an id given twice is an error. The grains and contacts are the union over
/// the increments taken: the `grain`/`contact` coordinates of a source whose every increment is
/// taken, the grains and contacts present in the increments taken from the others.
///
/// A source may be `path` itself (`--resume` from an existing output): it is read before the new
/// file replaces it.
pub fn write_results_from(
    path: &Path,
    meta: &ResultsMeta,
    dim: usize,
    sources: &[IncrementSource],
) -> Result<StreamedFile, NetcdfError> {
    let mut order: Vec<&IncrementSource> = sources.iter().collect();
    order.sort_by_key(|s| s.id);
    if let Some(w) = order.windows(2).find(|w| w[0].id == w[1].id) {
        return Err(invalid(
            path,
            format!(
                "increment {} given twice ({} and {})",
                w[0].id,
                w[0].path.display(),
                w[1].path.display()
            ),
        ));
    }
    let _serialised = super::library_lock();
    super::quiet_hdf5();
    // Each chunk is touched once: no cache worth the memory (dropped before the lock).
    let _cache = super::SmallChunkCache::new();

    // Pass 1: the unions, from ids and keys (and presence flags) only.
    let mut taken: BTreeMap<&Path, Vec<usize>> = BTreeMap::new();
    for s in &order {
        taken.entry(s.path.as_path()).or_default().push(s.position);
    }
    let mut grain_ids: Vec<i64> = Vec::new();
    let mut contacts: Vec<ContactKey> = Vec::new();
    for (src, positions) in &taken {
        let file = open(src)?;
        let r = Reader { path: src, file: &file };
        let (_, d) = r.meta()?;
        if d != dim {
            return Err(NetcdfError::Merge {
                path: src.to_path_buf(),
                message: format!("spatial dimension {d}, the file being written is {dim}D"),
            });
        }
        let (g, c) = r.keys()?;
        let n = r.increment_ids()?.len();
        if let Some(&p) = positions.iter().find(|&&p| p >= n) {
            return Err(NetcdfError::Layout {
                path: src.to_path_buf(),
                variable: Some("increment".into()),
                message: format!("no increment at position {p}: the file holds {n}"),
            });
        }
        if positions.len() == n {
            grain_ids.extend_from_slice(&g);
            contacts.extend(c);
        } else {
            // Only some increments are taken: their keys only (the file's coordinates may hold
            // grains and contacts of increments not taken, which a run over the others lacks).
            for &p in positions {
                let (gp, cp) = r.presence(p..p + 1)?;
                grain_ids.extend(g.iter().zip(&gp).filter(|(_, &x)| x == 1).map(|(id, _)| *id));
                contacts.extend(
                    c.iter()
                        .zip(&cp)
                        .filter(|(_, &x)| x == 1)
                        .map(|(k, _)| k.clone()),
                );
            }
        }
        grain_ids.sort_unstable();
        grain_ids.dedup();
        contacts.sort();
        contacts.dedup();
    }
    let layout = Layout {
        meta,
        dim,
        grain_ids: &grain_ids,
        contacts: &contacts,
    };
    validate_layout(path, &layout)?;
    let gi: HashMap<i64, usize> = grain_ids.iter().enumerate().map(|(i, &g)| (g, i)).collect();
    let ci: HashMap<&ContactKey, usize> = contacts.iter().enumerate().map(|(i, c)| (c, i)).collect();

    // Pass 2: one increment at a time. The last source stays open: a part holding several
    // increments in a row is opened once.
    write_atomically(path, &layout, |w| {
        let mut current: Option<Open> = None;
        for (k, s) in order.iter().enumerate() {
            if current.as_ref().is_none_or(|o| o.path != s.path) {
                // Close the previous source before opening the next.
                drop(current.take());
                current = Some(Open::new(&s.path)?);
            }
            let src = current.as_ref().expect("opened above");
            let rec = src.increment(s.id, s.position)?;
            validate_increment(path, meta, &rec, &gi, &ci)?;
            w.put_increment(k, &rec, &gi, &ci)?;
        }
        Ok(())
    })?;
    Ok(StreamedFile {
        increment_ids: order.iter().map(|s| s.id).collect(),
        grains: grain_ids.len(),
        contacts: contacts.len(),
    })
}
