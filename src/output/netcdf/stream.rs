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

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use ::netcdf::{File, FileMut};

use super::guard::contained;
use super::read::{open, Reader};
use super::write::{
    create, locate_increment, validate_layout, write_atomically, Form, Layout, Writer,
};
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
        let (meta, dim, grain_ids, contacts, ids) = contained(path, || {
            let (meta, dim) = r.meta()?;
            let (grain_ids, contacts) = r.keys()?;
            Ok((meta, dim, grain_ids, contacts, r.increment_ids()?))
        })?;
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
        let rec = contained(&self.path, || {
            self.reader().one(
                &self.meta,
                self.dim,
                &self.grain_ids,
                &self.contacts,
                &self.ids,
                position,
            )
        })?;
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

/// The `grain` and `contact` coordinates of a union: sorted, each once.
fn sort_union(grain_ids: &mut Vec<i64>, contacts: &mut Vec<ContactKey>) {
    grain_ids.sort_unstable();
    grain_ids.dedup();
    contacts.sort();
    contacts.dedup();
    super::one_way(contacts);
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
    // The child-process check of every source, in parallel and before the library lock (the
    // children need none); the opens below find them checked.
    let mut paths: Vec<&Path> = order.iter().map(|s| s.path.as_path()).collect();
    paths.sort_unstable();
    paths.dedup();
    super::guard::probe_files(&paths)?;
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
        contained(src, || {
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
            Ok(())
        })?;
    }
    sort_union(&mut grain_ids, &mut contacts);
    let layout = Layout {
        meta,
        dim,
        grain_ids: &grain_ids,
        contacts: &contacts,
    };
    validate_layout(path, &layout)?;

    // Pass 2: one increment at a time. The last source stays open: a part holding several
    // increments in a row is opened once.
    write_atomically(path, &layout, Form::Full, |w| {
        let mut current: Option<Open> = None;
        for (k, s) in order.iter().enumerate() {
            if current.as_ref().is_none_or(|o| o.path != s.path) {
                // Close the previous source before opening the next.
                drop(current.take());
                current = Some(Open::new(&s.path)?);
            }
            let src = current.as_ref().expect("opened above");
            let rec = src.increment(s.id, s.position)?;
            let at = locate_increment(path, meta, &rec, &grain_ids, &contacts)?;
            w.put_increment(k, &rec, &at)?;
        }
        Ok(())
    })?;
    Ok(StreamedFile {
        increment_ids: order.iter().map(|s| s.id).collect(),
        grains: grain_ids.len(),
        contacts: contacts.len(),
    })
}

/// A results file written while a run computes, one increment at a time as each is done (in
/// increasing id order), so that writing the output overlaps the computation instead of
/// following it.
///
/// The layout (the `grain` and `contact` coordinates) is fixed when the file is created, before
/// the increments are known: the caller gives the union it expects (e.g. of the fabrics of the
/// increments to run). The file is what [`write_results_from`] writes for the same increments if
/// and only if that union is exactly the union of the increments written: every increment must
/// fit in it ([`LiveResults::fits`]), and every grain and contact of it must be present in at
/// least one increment ([`LiveResults::exact`]); [`LiveResults::finish`] checks both and puts
/// the file in place only then. Otherwise the caller drops it (the temporary is removed) and
/// writes the output another way.
///
/// Every call takes the netCDF module's library lock for its own duration only, so other files
/// (the checkpoints) are written between them.
pub struct LiveResults {
    path: PathBuf,
    tmp: PathBuf,
    meta: ResultsMeta,
    dim: usize,
    grain_ids: Vec<i64>,
    contacts: Vec<ContactKey>,
    file: Option<FileMut>,
    ids: Vec<i64>,
    seen_grains: Vec<bool>,
    seen_contacts: Vec<bool>,
}

impl LiveResults {
    /// Creates the file at the temporary path `tmp` (renamed to `path` by [`Self::finish`]), with
    /// the metadata `meta`, the spatial dimension `dim` and the union `grain_ids`, `contacts`
    /// (sorted and deduplicated here). `tmp` must be on the file system of `path`.
    pub fn create(
        path: &Path,
        tmp: &Path,
        meta: &ResultsMeta,
        dim: usize,
        mut grain_ids: Vec<i64>,
        mut contacts: Vec<ContactKey>,
    ) -> Result<LiveResults, NetcdfError> {
        sort_union(&mut grain_ids, &mut contacts);
        let layout = Layout {
            meta,
            dim,
            grain_ids: &grain_ids,
            contacts: &contacts,
        };
        validate_layout(path, &layout)?;
        let _serialised = super::library_lock();
        super::quiet_hdf5();
        // Each chunk is written once: as in the streamed write.
        let _cache = super::SmallChunkCache::new();
        let _ = std::fs::remove_file(tmp);
        let file = match create(tmp, &layout, Form::Full) {
            Ok(w) => w.into_file(),
            Err(e) => {
                let e = super::explain_write_failure(e, tmp);
                let _ = std::fs::remove_file(tmp);
                return Err(e);
            }
        };
        Ok(LiveResults {
            path: path.to_path_buf(),
            tmp: tmp.to_path_buf(),
            meta: meta.clone(),
            dim,
            seen_grains: vec![false; grain_ids.len()],
            seen_contacts: vec![false; contacts.len()],
            grain_ids,
            contacts,
            file: Some(file),
            ids: Vec::new(),
        })
    }

    /// Whether `rec` can be written next: its id is above those written, it is valid for the
    /// file's declarations, and its grains and contacts are all in the file's union.
    pub fn fits(&self, rec: &IncrementRecord) -> bool {
        self.file.is_some()
            && self.ids.last().is_none_or(|&last| rec.id > last)
            && locate_increment(&self.path, &self.meta, rec, &self.grain_ids, &self.contacts).is_ok()
    }

    /// The ids written so far, in order.
    pub fn written(&self) -> &[i64] {
        &self.ids
    }

    /// Writes `rec` as the next increment. An increment that does not [fit](Self::fits) is an
    /// error (and nothing is written).
    pub fn put(&mut self, rec: &IncrementRecord) -> Result<(), NetcdfError> {
        if let Some(&last) = self.ids.last() {
            if rec.id <= last {
                return Err(invalid(
                    &self.path,
                    format!("increment {} written after increment {last}", rec.id),
                ));
            }
        }
        let at = locate_increment(&self.path, &self.meta, rec, &self.grain_ids, &self.contacts)?;
        let Some(file) = self.file.take() else {
            return Err(invalid(&self.path, "the file was closed after an earlier error"));
        };
        let _serialised = super::library_lock();
        super::quiet_hdf5();
        let mut w = Writer::of_file(
            &self.tmp,
            file,
            &self.meta,
            self.dim,
            self.grain_ids.len(),
            self.contacts.len(),
        );
        let res = w.put_increment(self.ids.len(), rec, &at);
        let file = w.into_file();
        match res {
            Ok(()) => {
                self.file = Some(file);
                self.ids.push(rec.id);
                for &p in &at.grains {
                    self.seen_grains[p] = true;
                }
                for &p in &at.contacts {
                    self.seen_contacts[p] = true;
                }
                Ok(())
            }
            Err(e) => {
                // A half-written slice: the file is given up.
                drop(file);
                let e = super::explain_write_failure(e, &self.tmp);
                let _ = std::fs::remove_file(&self.tmp);
                Err(e)
            }
        }
    }

    /// Every grain and contact of the union is present in an increment written: the file is the
    /// one [`write_results_from`] writes for these increments.
    pub fn exact(&self) -> bool {
        self.seen_grains.iter().all(|&s| s) && self.seen_contacts.iter().all(|&s| s)
    }

    /// Closes the file and renames it to the output path, if it is [exact](Self::exact);
    /// otherwise removes it and gives `None`.
    pub fn finish(mut self) -> Result<Option<StreamedFile>, NetcdfError> {
        let Some(file) = self.file.take() else {
            return Ok(None);
        };
        if !self.exact() {
            let _serialised = super::library_lock();
            drop(file);
            let _ = std::fs::remove_file(&self.tmp);
            return Ok(None);
        }
        let closed = {
            let _serialised = super::library_lock();
            super::quiet_hdf5();
            super::write::nc(&self.path, file.close(), || "close".into())
        };
        if let Err(e) = closed {
            let e = super::explain_write_failure(e, &self.tmp);
            let _ = std::fs::remove_file(&self.tmp);
            return Err(e);
        }
        crate::output::atomic::finish_atomic(&self.tmp, &self.path)?;
        super::guard::trust(&self.path);
        Ok(Some(StreamedFile {
            increment_ids: std::mem::take(&mut self.ids),
            grains: self.grain_ids.len(),
            contacts: self.contacts.len(),
        }))
    }
}

impl Drop for LiveResults {
    /// A file not finished is removed.
    fn drop(&mut self) {
        if let Some(file) = self.file.take() {
            let _serialised = super::library_lock();
            drop(file);
            let _ = std::fs::remove_file(&self.tmp);
        }
    }
}
