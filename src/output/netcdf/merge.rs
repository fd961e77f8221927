//! [`MergePlan`] and [`merge`]: join the part files of a sharded run into the file a single run
//! gives.
//!
//! [`MergePlan::new`] reads only each part's metadata, ids and keys, checks that the parts agree,
//! and compares the increments found in several parts one pair at a time; [`MergePlan::write`]
//! then streams the increments into the output with [`write_results_from`], so that a merge holds
//! one increment in memory, not the campaign. [`merge`] gives the merged value in memory instead.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use super::read::{read_increment, read_index};
use super::stream::{write_results_from, IncrementSource, StreamedFile};
use super::{NetcdfError, ResultsFile, ResultsMeta};

/// What a merge of part files will write: the merged metadata and, for every increment, the part
/// it is read from.
#[derive(Debug, Clone)]
pub struct MergePlan {
    /// The metadata of the parts, `history` being their distinct histories in the order given,
    /// one per line (the caller may add its own command line before writing).
    pub meta: ResultsMeta,
    /// The spatial dimension of the parts.
    pub dim: usize,
    /// One source per increment, by increasing id; an increment in several parts is read from the
    /// first part (in the order given) that holds it.
    pub sources: Vec<IncrementSource>,
}

impl MergePlan {
    /// Reads the parts' metadata, ids and keys and checks that they can be merged: the parts must
    /// agree on the spatial dimension and on every global attribute but `history`, and an
    /// increment present in several parts must be identical in content there (e.g. a part re-run
    /// with `--resume`), otherwise it is an error naming both files. Such increments are read and
    /// compared one pair at a time.
    pub fn new(parts: &[PathBuf]) -> Result<MergePlan, NetcdfError> {
        let Some(first_path) = parts.first() else {
            return Err(NetcdfError::Invalid {
                path: PathBuf::from(crate::error::GENERATED),
                message: "no part files to merge".into(),
            });
        };
        let first = read_index(first_path)?;
        let mut histories: Vec<String> = vec![first.meta.history.clone()];
        let mut by_id: BTreeMap<i64, IncrementSource> = BTreeMap::new();
        let mut meta = first.meta.clone();
        for (i, path) in parts.iter().enumerate() {
            let part = if i == 0 {
                first.clone()
            } else {
                read_index(path)?
            };
            let conflict = |message: String| NetcdfError::Merge {
                path: path.clone(),
                message,
            };
            if part.dim != first.dim {
                return Err(conflict(format!(
                    "spatial dimension {} but {} has {}",
                    part.dim,
                    first_path.display(),
                    first.dim
                )));
            }
            let (a, b) = (&first.meta, &part.meta);
            let fields: [(&str, bool); 8] = [
                ("title", a.title == b.title),
                ("campaign", a.campaign == b.campaign),
                ("source", a.source == b.source),
                ("sign_conventions", a.conventions == b.conventions),
                (
                    "solver settings (solver_* attributes)",
                    a.solver_settings == b.solver_settings,
                ),
                ("grain_flagged:flag_rule", a.flag_rule == b.flag_rule),
                (
                    "status:flag_values/flag_meanings",
                    a.status_meanings == b.status_meanings,
                ),
                ("extra variables", a.extra_variables == b.extra_variables),
            ];
            if let Some((what, _)) = fields.iter().find(|(_, same)| !same) {
                return Err(conflict(format!("its {what} differ from those of {}: parts of one campaign must come from one configuration", first_path.display())));
            }
            if !histories.contains(&b.history) {
                histories.push(b.history.clone());
            }
            for (position, &id) in part.increment_ids.iter().enumerate() {
                match by_id.get(&id) {
                    Some(earlier) => {
                        let x = read_increment(&earlier.path, earlier.position)?;
                        let y = read_increment(path, position)?;
                        if !x.content_eq(&y, first.dim) {
                            return Err(conflict(format!(
                                "increment {id} differs from the one in {}",
                                earlier.path.display()
                            )));
                        }
                    }
                    None => {
                        by_id.insert(
                            id,
                            IncrementSource {
                                id,
                                path: path.clone(),
                                position,
                            },
                        );
                    }
                }
            }
        }
        meta.history = histories.join("\n");
        Ok(MergePlan {
            meta,
            dim: first.dim,
            sources: by_id.into_values().collect(),
        })
    }

    /// The merged increment ids, increasing.
    pub fn increment_ids(&self) -> Vec<i64> {
        self.sources.iter().map(|s| s.id).collect()
    }

    /// Writes the merged file to `output` (atomically), one increment in memory at a time. The
    /// file is identical in content (all variables, and all attributes but `history`) to the one
    /// a single run over all increments writes.
    pub fn write(&self, output: &Path) -> Result<StreamedFile, NetcdfError> {
        write_results_from(output, &self.meta, self.dim, &self.sources)
    }
}

/// Reads the part files and joins them in memory: the union of grains and contacts, the
/// increments sorted by id, checked as [`MergePlan::new`] does. `write_results` on the result
/// gives the file that [`MergePlan::write`] writes (identical in content to a single run's but for
/// `history`). For large campaigns use [`MergePlan`], which never holds them whole.
pub fn merge(parts: &[PathBuf]) -> Result<ResultsFile, NetcdfError> {
    let plan = MergePlan::new(parts)?;
    let mut increments = Vec::with_capacity(plan.sources.len());
    for s in &plan.sources {
        increments.push(read_increment(&s.path, s.position)?);
    }
    let mut out = ResultsFile::from_increments(plan.meta, plan.dim, increments)?;
    // Every increment of every part is taken: the union is that of the parts' coordinates.
    for p in parts {
        let ix = read_index(p)?;
        out.grain_ids.extend(ix.grain_ids);
        out.contacts.extend(ix.contacts);
    }
    out.normalise()?;
    Ok(out)
}
