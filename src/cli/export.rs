//! `grainforce export-system`: the weighted, scaled least-squares system `min ‖WK x − Wb‖` as
//! Matrix Market files, for comparisons with other solvers (`benches/compare.py`):
//! `K.mtx` (`WK`, coordinate real general), `b.mtx` (`Wb`), `w.mtx` (the row weights `W`),
//! `rows.csv` and `unknowns.csv` (what each row and column is) and, unless `--no-solution`,
//! `x.mtx` (grainforce's iterative answer, scaled unknowns), all written atomically into `-o DIR`.

use std::io::{self, BufRead, Write};
use std::path::{Path, PathBuf};
use std::time::Instant;

use faer::sparse::{SparseColMat, SparseColMatRef, Triplet};

use super::{CliError, ExportArgs, EXIT_OK};
use crate::assemble::{assemble, AssembleParams, System};
use crate::campaign::increment::{read_inputs, IncrementInputs};
use crate::error::{InputError, InputErrorKind};
use crate::fabric::Dim;
use crate::output::atomic::write_atomic;
use crate::solve::iterative::{IterativeParams, IterativeSystem};
use crate::solve::{row_weights, Weighting};
use crate::synth::{generate, perturb_stresses, simple_cubic_3d, Admissibility, Noise, NoiseStd, SynthParams};

/// Writes a sparse matrix as Matrix Market `coordinate real general` (1-based, column order).
pub fn write_mtx_sparse(w: &mut dyn Write, a: SparseColMatRef<'_, usize, f64>, comment: &str) -> io::Result<()> {
    let (cp, ri, v) = (a.symbolic().col_ptr(), a.symbolic().row_idx(), a.val());
    writeln!(w, "%%MatrixMarket matrix coordinate real general")?;
    for l in comment.lines() {
        writeln!(w, "% {l}")?;
    }
    writeln!(w, "{} {} {}", a.nrows(), a.ncols(), v.len())?;
    for j in 0..a.ncols() {
        for p in cp[j]..cp[j + 1] {
            // `{:e}` prints the shortest representation that round-trips exactly.
            writeln!(w, "{} {} {:e}", ri[p] + 1, j + 1, v[p])?;
        }
    }
    Ok(())
}

/// Writes a vector as a Matrix Market `array real general` n×1 matrix.
pub fn write_mtx_vector(w: &mut dyn Write, x: &[f64], comment: &str) -> io::Result<()> {
    writeln!(w, "%%MatrixMarket matrix array real general")?;
    for l in comment.lines() {
        writeln!(w, "% {l}")?;
    }
    writeln!(w, "{} 1", x.len())?;
    for v in x {
        writeln!(w, "{v:e}")?;
    }
    Ok(())
}

/// A Matrix Market file read back: a sparse matrix (coordinate) or a dense column-major array.
#[derive(Debug, Clone)]
pub enum Mtx {
    /// `coordinate real general`.
    Sparse(SparseColMat<usize, f64>),
    /// `array real general`: rows, columns, column-major values.
    Dense(usize, usize, Vec<f64>),
}

/// Reads a Matrix Market `coordinate real general` or `array real general` file. Malformed input
/// is an [`InputError`] naming the file and the line.
pub fn read_mtx(path: &Path) -> Result<Mtx, InputError> {
    let f = std::fs::File::open(path).map_err(|e| InputError::io(path, &e))?;
    let mut lines = io::BufReader::new(f).lines().enumerate();
    let err = |kind, line: usize, msg: String| InputError::new(kind, path, msg).at_line(line);
    let (_, header) = lines.next().ok_or_else(|| InputError::new(InputErrorKind::Format, path, "empty file: expected a '%%MatrixMarket matrix …' header"))?;
    let header = header.map_err(|e| InputError::io(path, &e))?;
    let h: Vec<String> = header.split_whitespace().map(str::to_ascii_lowercase).collect();
    let sparse = match h.iter().map(String::as_str).collect::<Vec<_>>().as_slice() {
        ["%%matrixmarket", "matrix", "coordinate", "real", "general"] => true,
        ["%%matrixmarket", "matrix", "array", "real", "general"] => false,
        _ => return Err(err(InputErrorKind::Format, 1, format!("expected '%%MatrixMarket matrix coordinate|array real general', found '{header}'"))),
    };
    let mut size: Option<Vec<usize>> = None;
    let mut trip = Vec::new();
    let mut dense = Vec::new();
    for (i, line) in lines {
        let ln = i + 1;
        let line = line.map_err(|e| InputError::io(path, &e))?;
        let t = line.trim();
        if t.is_empty() || t.starts_with('%') {
            continue;
        }
        let fields: Vec<&str> = t.split_whitespace().collect();
        match &size {
            None => {
                let want = if sparse { 3 } else { 2 };
                if fields.len() != want {
                    return Err(err(InputErrorKind::Format, ln, format!("expected the size line ({}), found '{t}'", if sparse { "rows columns entries" } else { "rows columns" })));
                }
                let v: Result<Vec<usize>, _> = fields.iter().map(|s| s.parse::<usize>()).collect();
                size = Some(v.map_err(|_| err(InputErrorKind::Value, ln, format!("expected non-negative integers in the size line, found '{t}'")))?);
            }
            Some(sz) => {
                if sparse {
                    if fields.len() != 3 {
                        return Err(err(InputErrorKind::Format, ln, format!("expected 'row column value', found '{t}'")));
                    }
                    let (r, c) = match (fields[0].parse::<usize>(), fields[1].parse::<usize>()) {
                        (Ok(r), Ok(c)) if (1..=sz[0]).contains(&r) && (1..=sz[1]).contains(&c) => (r, c),
                        _ => return Err(err(InputErrorKind::Value, ln, format!("expected 1-based indices within {}×{}, found '{} {}'", sz[0], sz[1], fields[0], fields[1]))),
                    };
                    let v = parse_value(fields[2]).ok_or_else(|| err(InputErrorKind::Value, ln, format!("expected a finite number, found '{}'", fields[2])))?;
                    trip.push(Triplet::new(r - 1, c - 1, v));
                } else {
                    if fields.len() != 1 {
                        return Err(err(InputErrorKind::Format, ln, format!("expected one value per line, found '{t}'")));
                    }
                    dense.push(parse_value(fields[0]).ok_or_else(|| err(InputErrorKind::Value, ln, format!("expected a finite number, found '{}'", fields[0])))?);
                }
            }
        }
    }
    let sz = size.ok_or_else(|| InputError::new(InputErrorKind::Format, path, "no size line after the header"))?;
    if sparse {
        if trip.len() != sz[2] {
            return Err(InputError::new(InputErrorKind::Format, path, format!("the size line declares {} entries, found {}", sz[2], trip.len())));
        }
        let a = SparseColMat::try_new_from_triplets(sz[0], sz[1], &trip).map_err(|e| InputError::new(InputErrorKind::Format, path, format!("invalid matrix: {e:?}")))?;
        Ok(Mtx::Sparse(a))
    } else {
        if dense.len() != sz[0] * sz[1] {
            return Err(InputError::new(InputErrorKind::Format, path, format!("the size line declares {}×{} values, found {}", sz[0], sz[1], dense.len())));
        }
        Ok(Mtx::Dense(sz[0], sz[1], dense))
    }
}

fn parse_value(s: &str) -> Option<f64> {
    s.parse::<f64>().ok().filter(|v| v.is_finite())
}

/// What each row of `K.mtx` is (0-based `row`): `kind` (`force`, `moment`, `stress`,
/// `boundary_total`), `component` (force and moment: 0..3 for x y z; stress: the Voigt index
/// `xx yy zz yz xz xy`; a boundary total: 0..3, or 3 for a smooth boundary's normal component) and
/// `owner` (the grain's dense index, or the boundary's). Lets another solver, or a preconditioner
/// prototype, group the rows by grain.
pub fn write_rows_csv(w: &mut dyn Write, sys: &System) -> io::Result<()> {
    use crate::assemble::RowKind;
    writeln!(w, "row,kind,component,owner")?;
    for (i, r) in sys.rows.iter().enumerate() {
        let (kind, c) = match r.kind {
            RowKind::Force(c) => ("force", c),
            RowKind::Moment(c) => ("moment", c),
            RowKind::Stress(c) => ("stress", c),
            RowKind::BoundaryTotal(c) => ("boundary_total", c),
        };
        writeln!(w, "{i},{kind},{c},{}", r.owner)?;
    }
    Ok(())
}

/// What each column of `K.mtx` is (0-based `column`): its dense `contact` index and `kind`
/// (`x`, `y`, `z`: a Cartesian component of the force on `grain_a`; `normal`: the signed magnitude
/// along a smooth boundary's outward normal).
pub fn write_unknowns_csv(w: &mut dyn Write, sys: &System) -> io::Result<()> {
    use crate::assemble::UnknownKind;
    writeln!(w, "column,contact,kind")?;
    for (j, u) in sys.unknowns.iter().enumerate() {
        let kind = match u.kind {
            UnknownKind::Component(c) => ["x", "y", "z"][c as usize % 3],
            UnknownKind::Normal => "normal",
        };
        writeln!(w, "{j},{},{kind}", u.contact)?;
    }
    Ok(())
}

/// Writes `K.mtx` (`WK`), `b.mtx` (`Wb`), `w.mtx`, `rows.csv`, `unknowns.csv` and, if given,
/// `x.mtx` into `dir`.
pub fn export_system(dir: &Path, sys: &System, w: &[f64], x: Option<&[f64]>, comment: &str) -> Result<(), crate::output::atomic::WriteError> {
    // By columns, as Matrix Market's coordinate format is written (the solver's own copies are
    // u32-indexed and private).
    let all: Vec<usize> = (0..sys.rows.len()).collect();
    let wk = crate::solve::sparse::select_rows(sys.k.as_ref(), &all, Some(w));
    let bw: Vec<f64> = sys.b.iter().zip(w).map(|(b, w)| b * w).collect();
    // One system: all its files replaced, or none.
    crate::output::atomic::all_or_none(|| {
        write_atomic(&dir.join("K.mtx"), |f| write_mtx_sparse(f, wk.as_ref(), &format!("{comment}\nW K: the weighted, scaled GEM matrix")))?;
        write_atomic(&dir.join("b.mtx"), |f| write_mtx_vector(f, &bw, &format!("{comment}\nW b: the weighted, scaled right-hand side")))?;
        write_atomic(&dir.join("w.mtx"), |f| write_mtx_vector(f, w, &format!("{comment}\nW: the row weights")))?;
        write_atomic(&dir.join("rows.csv"), |f| write_rows_csv(f, sys))?;
        write_atomic(&dir.join("unknowns.csv"), |f| write_unknowns_csv(f, sys))?;
        if let Some(x) = x {
            write_atomic(&dir.join("x.mtx"), |f| write_mtx_vector(f, x, &format!("{comment}\nx: grainforce's least-squares answer (scaled unknowns), preconditioned CGLS to |e|_H <= 1e-12 |Wb|")))?;
        }
        Ok(())
    })
}

pub(super) fn run(a: ExportArgs) -> Result<i32, CliError> {
    let t = Instant::now();
    let (sys, origin) = match a.synth {
        Some(n) => {
            let dim = match a.dim {
                2 => Dim::Two,
                3 => Dim::Three,
                d => return Err(CliError::usage(anyhow::anyhow!("--dim {d}: must be 2 or 3"))),
            };
            let p = SynthParams { dim, n_grains: n, seed: a.seed, admissibility: Admissibility::EquilibriumOnly, noise: a.noise.map(|f| Noise { std: NoiseStd::Relative(f) }), ..SynthParams::default() };
            if a.lattice {
                if dim != Dim::Three {
                    return Err(CliError::usage(anyhow::anyhow!("--lattice is 3D only (omit --dim or give --dim 3)")));
                }
                // The lattice of `grainforce bench --lattice`: same side, spacing, stress and
                // noise stream, so that the exported system is the one benchmarked.
                let side = ((n as f64).cbrt().round() as usize).max(1);
                let mut syn = simple_cubic_3d(side, side, side, 2.0 * p.mean_radius, [-1e5, -1.6e5, -1e5]).map_err(CliError::failed)?;
                if p.noise.is_some() {
                    syn.stresses = perturb_stresses(&syn, &p, a.seed + 500).map_err(CliError::failed)?;
                }
                let origin = format!("simple cubic lattice: {side}³ = {} grains, seed {}, noise {:?}", side * side * side, a.seed, a.noise);
                (assemble(&syn.fabric, &syn.stresses, &AssembleParams::default()), origin)
            } else {
                let syn = generate(&p).map_err(CliError::failed)?;
                (assemble(&syn.fabric, &syn.stresses, &AssembleParams::default()), format!("generated packing: {n} grains, {}D, seed {}, noise {:?}", a.dim, a.seed, a.noise))
            }
        }
        None => {
            let need = |p: &Option<PathBuf>, flag: &str| p.clone().ok_or_else(|| CliError::usage(anyhow::anyhow!("{flag} is required (or give --synth N)")));
            let inputs = IncrementInputs {
                grains: need(&a.grains, "--grains")?,
                contacts: need(&a.contacts, "--contacts")?,
                stress: Some(need(&a.stress, "--stress")?),
                boundaries: a.boundaries.clone(),
                units: a.units.resolve().map_err(CliError::usage)?,
                dim: None,
            };
            let (fabric, stresses) = read_inputs(&inputs).map_err(CliError::usage)?;
            (assemble(&fabric, &stresses, &AssembleParams::default()), format!("tables: {}", inputs.grains.display()))
        }
    };
    let t_build = t.elapsed().as_secs_f64();
    let w = row_weights(&sys, if a.unweighted { Weighting::Unit } else { Weighting::Measurement });
    std::fs::create_dir_all(&a.output).map_err(|e| CliError::failed(anyhow::anyhow!("cannot create {}: {e}", a.output.display())))?;
    let t = Instant::now();
    let x = (!a.no_solution).then(|| IterativeSystem::new(&sys, &w, &IterativeParams::default()).solve(&sys.b));
    let t_solve = t.elapsed().as_secs_f64();
    let comment = format!("grainforce {} export-system\n{}\n{origin}\n{} rows, {} unknowns", env!("CARGO_PKG_VERSION"), super::command_line(), sys.rows.len(), sys.unknowns.len());
    export_system(&a.output, &sys, &w, x.as_ref().map(|o| o.x.as_slice()), &comment).map_err(CliError::failed)?;
    if !a.quiet {
        println!("system            {} rows × {} unknowns, {} non-zeros ({origin})", sys.rows.len(), sys.unknowns.len(), sys.k.val().len());
        println!("build             {t_build:.2} s");
        if let Some(o) = &x {
            println!("solve             {t_solve:.2} s, {} CGLS iterations, normal residual {:.1e}", o.iterations, o.normal_residual);
        }
        println!("written           {}/{{K,b,w{}}}.mtx", a.output.display(), if x.is_some() { ",x" } else { "" });
    }
    Ok(EXIT_OK)
}
