//! [`merge`]: joins the part files of a sharded run into the file a single run gives.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use super::{read_results, IncrementRecord, NetcdfError, ResultsFile};

/// Reads the part files and joins them: the union of grains and contacts, the increments sorted
/// by id. An increment present in several parts must be identical in content there (e.g. a part
/// re-run with `--resume`), otherwise it is an error naming both files. The parts must agree on the
/// spatial dimension and on every global attribute but `history`; the merged `history` is the
/// distinct histories of the parts, in the order given, one per line (the caller may add its own
/// command line).
///
/// `write_results` on the result gives a file identical in content (all variables, and all
/// attributes but `history`) to the one a single run over all increments writes.
pub fn merge(parts: &[PathBuf]) -> Result<ResultsFile, NetcdfError> {
    let Some(first_path) = parts.first() else {
        return Err(NetcdfError::Invalid {
            path: PathBuf::from(crate::error::GENERATED),
            message: "no part files to merge".into(),
        });
    };
    let mut out = read_results(first_path)?;
    let mut histories: Vec<String> = vec![out.meta.history.clone()];
    let mut by_id: BTreeMap<i64, (IncrementRecord, &Path)> = BTreeMap::new();
    for inc in std::mem::take(&mut out.increments) {
        by_id.insert(inc.id, (inc, first_path.as_path()));
    }
    for path in &parts[1..] {
        let part = read_results(path)?;
        let conflict = |message: String| NetcdfError::Merge {
            path: path.clone(),
            message,
        };
        if part.dim != out.dim {
            return Err(conflict(format!(
                "spatial dimension {} but {} has {}",
                part.dim,
                first_path.display(),
                out.dim
            )));
        }
        let (a, b) = (&out.meta, &part.meta);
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
        out.grain_ids.extend_from_slice(&part.grain_ids);
        out.contacts.extend(part.contacts.iter().cloned());
        for inc in part.increments {
            match by_id.get(&inc.id) {
                Some((earlier, from)) => {
                    if !earlier.content_eq(&inc, out.dim) {
                        return Err(conflict(format!(
                            "increment {} differs from the one in {}",
                            inc.id,
                            from.display()
                        )));
                    }
                }
                None => {
                    by_id.insert(inc.id, (inc, path.as_path()));
                }
            }
        }
    }
    out.meta.history = histories.join("\n");
    out.increments = by_id.into_values().map(|(inc, _)| inc).collect();
    out.normalise()?;
    Ok(out)
}
