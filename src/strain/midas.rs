//! MIDAS `Grains.csv` (FF-HEDM `ProcessGrains` output).
//!
//! Tab separated (with a trailing tab), `%` header lines, the last of which names the columns
//! (`%GrainID O11 … O33 X Y Z a b c alpha beta gamma … Confidence eFab11 … eKen11 … eKen33 …`).
//! Columns are found by name. Orientation `O` (row-major, crystal → lab); positions in µm;
//! strains × 10⁶. The strain used is `eKen` (Kenesei's definition, lab frame); `eFab` is not in the
//! lab frame and is not used.

use std::collections::HashMap;
use std::path::Path;

use super::{integer, number, DiffractionGrain, Quality, ReadOptions};
use crate::error::{InputError, InputErrorKind};
use crate::tensor::{sym, Mat3, Vec3};

const O: [&str; 9] = ["O11", "O12", "O13", "O21", "O22", "O23", "O31", "O32", "O33"];
const E: [&str; 9] = ["eKen11", "eKen12", "eKen13", "eKen21", "eKen22", "eKen23", "eKen31", "eKen32", "eKen33"];

/// Reads MIDAS `Grains.csv`. Positions µm → m and strains × 10⁻⁶ regardless of `options`
/// (MIDAS fixes both); the orientation's crystal frame is MIDAS's own and is taken to be the
/// material's ([`DiffractionGrain::frame`] = `None`). Quality: `Confidence` as completeness.
pub fn read_midas(path: &Path, _options: &ReadOptions) -> Result<Vec<DiffractionGrain>, InputError> {
    let text = std::fs::read_to_string(path).map_err(|e| InputError::io(path, &e))?;
    let fmt = |line: usize, msg: String| InputError::new(InputErrorKind::Format, path, msg).at_line(line);
    let mut header: Option<(HashMap<String, usize>, usize, usize)> = None; // columns, count, line
    let mut last_pct: Option<(usize, &str)> = None;
    let mut out = Vec::new();
    let mut seen: HashMap<i64, usize> = HashMap::new();
    for (i, raw) in text.lines().enumerate() {
        let line = i + 1;
        let t = raw.trim_end_matches(['\r', '\n']);
        if t.trim().is_empty() {
            continue;
        }
        if let Some(h) = t.strip_prefix('%') {
            if !out.is_empty() {
                return Err(fmt(line, "a '%' header line after the data rows".into()));
            }
            last_pct = Some((line, h));
            continue;
        }
        if header.is_none() {
            let (hline, h) = last_pct.ok_or_else(|| {
                fmt(line, "missing header: MIDAS Grains.csv starts with '%' lines, the last naming the columns (%GrainID O11 …)".into())
            })?;
            let names: Vec<&str> = h.split('\t').map(str::trim).filter(|s| !s.is_empty()).collect();
            // Columns by name, in any order (MIDAS writes GrainID first).
            if !names.contains(&"GrainID") {
                return Err(fmt(hline, format!("the last '%' header line must name the columns, GrainID among them, found '{}'", h.trim())));
            }
            let map: HashMap<String, usize> = names.iter().enumerate().map(|(k, n)| (n.to_string(), k)).collect();
            let missing: Vec<&str> =
                ["GrainID", "X", "Y", "Z"].iter().chain(O.iter()).chain(E.iter()).copied().filter(|c| !map.contains_key(*c)).collect();
            if !missing.is_empty() {
                return Err(fmt(hline, format!("missing column{} {}", if missing.len() > 1 { "s" } else { "" }, missing.join(", "))));
            }
            header = Some((map, names.len(), hline));
        }
        let (cols, n, _) = header.as_ref().expect("set above");
        let mut fields: Vec<&str> = t.split('\t').map(str::trim).collect();
        while fields.last().is_some_and(|f| f.is_empty()) {
            fields.pop(); // the trailing tab
        }
        if fields.len() != *n {
            return Err(fmt(line, format!("{} fields where the header has {}", fields.len(), n)));
        }
        let get = |c: &str| number(path, line, c, fields[cols[c]]);
        let id = integer(path, line, "GrainID", fields[cols["GrainID"]])?;
        if let Some(prev) = seen.insert(id, line) {
            return Err(InputError::new(InputErrorKind::Duplicate, path, format!("grain {id} appears twice (first on line {prev})"))
                .at_line(line)
                .in_column("GrainID"));
        }
        let mut o = [0.0; 9];
        let mut e = [0.0; 9];
        for k in 0..9 {
            o[k] = get(O[k])?;
            e[k] = get(E[k])?;
        }
        let u = Mat3::from_row_slice(&o);
        let dev = (u.transpose() * u - Mat3::identity()).amax();
        if dev > 1e-4 || u.determinant() < 0.0 {
            return Err(InputError::new(
                InputErrorKind::Physics,
                path,
                format!("grain {id}: O11..O33 is not a rotation (‖OᵀO − I‖ = {dev:.2e}, det = {:.6})", u.determinant()),
            )
            .at_line(line)
            .in_column("O11"));
        }
        let strain = sym(&Mat3::from_row_slice(&e)) * 1e-6;
        // GrainRadius, µm as X, Y, Z; 0 or negative where MIDAS did not estimate it.
        let size = match cols.get("GrainRadius") {
            Some(&k) => Some(number(path, line, "GrainRadius", fields[k])? * 1e-6).filter(|r| *r > 0.0),
            None => None,
        };
        let completeness = match cols.get("Confidence") {
            Some(&k) => Some(number(path, line, "Confidence", fields[k])?),
            None => None,
        };
        out.push(DiffractionGrain {
            id,
            position: Vec3::new(get("X")?, get("Y")?, get("Z")?) * 1e-6,
            position_known: true,
            size,
            strain,
            orientation: Some(super::nearest_rotation(&u)),
            frame: None,
            strain_std: None,
            quality: Quality { completeness, chi2: None, npks: None },
            line,
        });
    }
    if out.is_empty() {
        return Err(InputError::new(InputErrorKind::Format, path, "no grain rows: is this a MIDAS Grains.csv file?"));
    }
    Ok(out)
}
