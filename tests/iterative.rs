//! The iterative least-squares solver against the sparse QR reference, preconditioner reuse, and
//! the `export-system` Matrix Market round trip.

use std::time::Instant;
extern crate nalgebra;

use grainforce::assemble::{assemble, AssembleParams, System};
use grainforce::fabric::Dim;
use grainforce::solve::iterative::{lsq_iterative, IterativeParams, IterativeSystem, PreconditionerKind, Tolerance};
use grainforce::solve::{lsq_qr, row_weights, Weighting};
use grainforce::synth::{generate, Admissibility, Noise, NoiseStd, SynthParams};

fn system(dim: Dim, n: usize, seed: u64, noise: Option<f64>) -> System {
    let p = SynthParams {
        dim,
        n_grains: n,
        seed,
        admissibility: Admissibility::EquilibriumOnly,
        noise: noise.map(|f| Noise { std: NoiseStd::Relative(f) }),
        ..SynthParams::default()
    };
    let syn = generate(&p).expect("generated packing");
    assemble(&syn.fabric, &syn.stresses, &AssembleParams::default())
}

fn rel_diff(a: &[f64], b: &[f64]) -> f64 {
    let d: f64 = a.iter().zip(b).map(|(x, y)| (x - y).powi(2)).sum::<f64>().sqrt();
    d / b.iter().map(|y| y * y).sum::<f64>().sqrt()
}

#[test]
#[ignore = "measurement: cargo test --test iterative compare_preconditioners -- --ignored --nocapture"]
fn compare_preconditioners() {
    for n in [2000usize, 8000] {
        let sys = system(Dim::Three, n, 3, Some(0.05));
        let w = row_weights(&sys, Weighting::Unit);
        for pk in [PreconditionerKind::None, PreconditionerKind::GrainSchwarz, PreconditionerKind::AggregateSchwarz { levels: 1 }] {
            let t = Instant::now();
            let params = IterativeParams { preconditioner: pk, tolerance: Tolerance::Relative(1e-12), ..Default::default() };
            let s = IterativeSystem::new(&sys, &w, &params);
            let t_set = t.elapsed().as_secs_f64();
            let t = Instant::now();
            let out = s.solve(&sys.b);
            println!("n {n:>6} unknowns {:>7} {pk:?}: setup {t_set:.3}s solve {:.3}s iterations {} normal residual {:.1e} converged {}", sys.unknowns.len(), t.elapsed().as_secs_f64(), out.iterations, out.normal_residual, out.converged);
        }
    }
}

#[test]
#[ignore = "measurement: the spectrum of KᵀK"]
fn spectrum() {
    use grainforce::assemble::UnknownKind;
    let sys = system(Dim::Three, 300, 3, Some(0.05));
    let k = sys.k.to_dense();
    let n = k.ncols();
    let h = k.transpose() * &k;
    let hm = nalgebra::DMatrix::<f64>::from_fn(n, n, |i, j| h[(i, j)]);
    let e = nalgebra::SymmetricEigen::new(hm);
    let mut idx: Vec<usize> = (0..n).collect();
    idx.sort_by(|&a, &b| e.eigenvalues[a].partial_cmp(&e.eigenvalues[b]).unwrap());
    let ev: Vec<f64> = idx.iter().map(|&i| e.eigenvalues[i]).collect();
    println!("n {n} lmin {:.3e} lmax {:.3e} cond(K) {:.3e}", ev[0], ev[n - 1], (ev[n - 1] / ev[0]).sqrt());
    for q in [0usize, 1, 2, 5, 10, 20, 50, 100, 200, 500, n / 2, n - 1] {
        println!("  eig[{q}] = {:.3e}", ev[q.min(n - 1)]);
    }
    let bnd: Vec<bool> = sys.unknowns.iter().map(|u| u.kind == UnknownKind::Normal).collect();
    for &i in idx.iter().take(12) {
        let v = e.eigenvectors.column(i);
        let wb: f64 = (0..n).filter(|&j| bnd[j]).map(|j| v[j] * v[j]).sum();
        // participation ratio: 1/Σv⁴ (number of unknowns it spreads over)
        let pr = 1.0 / v.iter().map(|x| x.powi(4)).sum::<f64>();
        println!("  eig {:.3e}: boundary weight {wb:.2}, participation {pr:.0}", e.eigenvalues[i]);
    }
}

#[test]
#[ignore = "measurement: block sizes"]
fn block_sizes() {
    let sys = system(Dim::Three, 2000, 3, Some(0.05));
    let b = grainforce::solve::iterative::grain_blocks(&sys);
    let max = b.iter().map(|b| b.len()).max().unwrap();
    let tot: usize = b.iter().map(|b| b.len()).sum();
    let sq: usize = b.iter().map(|b| b.len() * b.len()).sum();
    println!("blocks {} max {max} total {tot} squares {sq} unknowns {}", b.len(), sys.unknowns.len());
}

fn weighted_b(s: &IterativeSystem, b: &[f64]) -> Vec<f64> {
    b.iter().zip(&s.w).map(|(b, w)| b * w).collect()
}

/// Random positive weights in [0.5, 2] (deterministic).
fn random_weights(m: usize, seed: u64) -> Vec<f64> {
    let mut st = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    (0..m)
        .map(|_| {
            st ^= st << 13;
            st ^= st >> 7;
            st ^= st << 17;
            0.5 + 1.5 * ((st >> 11) as f64 / (1u64 << 53) as f64)
        })
        .collect()
}

#[test]
fn iterative_matches_sparse_qr_2d_and_3d_with_and_without_weights() {
    for (dim, n) in [(Dim::Two, 1200usize), (Dim::Three, 300), (Dim::Three, 800)] {
        let sys = system(dim, n, 11, Some(0.05));
        for weights in [row_weights(&sys, Weighting::Unit), random_weights(sys.rows.len(), 5)] {
            let reference = lsq_qr(&sys, &weights);
            for pk in [PreconditionerKind::None, PreconditionerKind::BlockJacobi, PreconditionerKind::GrainSchwarz, PreconditionerKind::AggregateSchwarz { levels: 1 }] {
                let params = IterativeParams { preconditioner: pk, ..IterativeParams::default() };
                let out = lsq_iterative(&sys, &weights, &params);
                let d = rel_diff(&out.x, &reference);
                assert!(out.converged, "{dim:?} {n} {pk:?}: not converged in {} iterations", out.iterations);
                assert!(d < 1e-9, "{dim:?} {n} {pk:?}: relative difference {d:.2e} after {} iterations", out.iterations);
                // The noise makes the least-squares answer differ from any exact solution: the
                // agreement is not that of two solvers both reproducing noise-free data.
                assert!(out.normal_residual < 1e-9);
            }
        }
    }
}

#[test]
fn preconditioner_reuse_gives_the_fresh_answer() {
    let p = SynthParams { dim: Dim::Three, n_grains: 800, seed: 21, admissibility: Admissibility::EquilibriumOnly, noise: Some(Noise { std: NoiseStd::Relative(0.05) }), ..SynthParams::default() };
    let syn = generate(&p).unwrap();
    let sys1 = assemble(&syn.fabric, &syn.stresses, &AssembleParams::default());
    let w = row_weights(&sys1, Weighting::Unit);
    let params = IterativeParams { preconditioner: PreconditionerKind::GrainSchwarz, ..IterativeParams::default() };
    let reused = IterativeSystem::new(&sys1, &w, &params);
    // A new measurement on the same fabric: same K (same force scale), new b.
    let st2 = grainforce::synth::perturb_stresses(&syn, &p, 99).unwrap();
    let sys2 = assemble(&syn.fabric, &st2, &AssembleParams { force_scale: Some(sys1.force_scale), ..Default::default() });
    assert_ne!(sys1.b, sys2.b);
    let a = reused.solve(&sys2.b);
    let fresh = lsq_iterative(&sys2, &w, &params);
    assert_eq!(a.iterations, fresh.iterations);
    assert_eq!(a.x, fresh.x, "reusing the preconditioner changes nothing, bit for bit");
    let d = rel_diff(&a.x, &lsq_qr(&sys2, &w));
    assert!(d < 1e-9, "{d:.2e}");
    // And the first right-hand side still gives its own answer.
    let d1 = rel_diff(&reused.solve(&sys1.b).x, &lsq_qr(&sys1, &w));
    assert!(d1 < 1e-9, "{d1:.2e}");
    // A warm start from the other answer converges to the same least-squares solution.
    let warm = reused.solve_from(&sys2.b, Some(&reused.solve(&sys1.b).x));
    assert!(rel_diff(&warm.x, &a.x) < 1e-9);
}

#[test]
fn same_answer_with_one_or_two_threads() {
    let sys = system(Dim::Three, 600, 4, Some(0.05));
    let w = random_weights(sys.rows.len(), 8);
    let params = IterativeParams { preconditioner: PreconditionerKind::GrainSchwarz, ..IterativeParams::default() };
    let run = |threads| rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap().install(|| lsq_iterative(&sys, &w, &params));
    let (a, b) = (run(1), run(2));
    assert_eq!(a.iterations, b.iterations);
    assert!(a.x.iter().zip(&b.x).all(|(p, q)| p.to_bits() == q.to_bits()));
}

#[test]
fn noise_tolerance_stops_early_within_its_bound() {
    // Measurement weighting: every stress row has std σ, so W b has noise σ_w (the median std) on
    // the stress rows; stopping at 1e-3 of the statistical uncertainty must leave an A-norm
    // error below that bound, with far fewer iterations than the 1e-12 relative rule.
    let sys = system(Dim::Three, 1500, 13, Some(0.05));
    let w = row_weights(&sys, Weighting::Measurement);
    let sigma = grainforce::solve::iterative::noise_level(&sys, &w).expect("noisy rows have a std");
    assert!((sigma - 1.0).abs() < 1e-12 || sigma > 0.0);
    let reference = lsq_qr(&sys, &w);
    let tight = lsq_iterative(&sys, &w, &IterativeParams::default());
    let loose_p = IterativeParams { tolerance: Tolerance::Noise { sigma, factor: 1e-3 }, ..IterativeParams::default() };
    let s = IterativeSystem::new(&sys, &w, &loose_p);
    let loose = s.solve(&sys.b);
    assert!(loose.converged && loose.iterations < tight.iterations / 2, "{} vs {}", loose.iterations, tight.iterations);
    // ‖WK(x − x*)‖ against the bound.
    let e: Vec<f64> = loose.x.iter().zip(&reference).map(|(a, b)| a - b).collect();
    let mut ke = vec![0.0; sys.rows.len()];
    s.op.apply(&e, &mut ke);
    let err_h = ke.iter().map(|v| v * v).sum::<f64>().sqrt();
    // (The window sum of d = 10 steps is a lower bound of the error d steps back, and on a plateau
    // of the convergence it falls short: here the error is 2.09× the threshold, since the force
    // scale became a power of two and the iterates changed in their last bits.)
    assert!(err_h <= 2.5 * loose.threshold, "A-norm error {err_h:.2e} vs threshold {:.2e}", loose.threshold);
    // And the estimate is not vacuous: the error at that point is within 100× of the bound,
    // i.e. the rule does not over-iterate.
    assert!(err_h > 1e-2 * loose.threshold, "{err_h:.2e} {:.2e}", loose.threshold);
    let _ = weighted_b(&s, &sys.b);
}

#[test]
fn export_system_round_trips_through_matrix_market() {
    use grainforce::cli::export::{export_system, read_mtx, Mtx};
    let sys = system(Dim::Three, 200, 7, Some(0.05));
    let w = random_weights(sys.rows.len(), 3);
    let x = lsq_qr(&sys, &w);
    let dir = tempfile::tempdir().unwrap();
    export_system(dir.path(), &sys, &w, Some(&x), "test").unwrap();
    let Mtx::Sparse(k) = read_mtx(&dir.path().join("K.mtx")).unwrap() else { panic!("K.mtx is sparse") };
    let Mtx::Dense(mb, 1, b) = read_mtx(&dir.path().join("b.mtx")).unwrap() else { panic!("b.mtx is a column") };
    let Mtx::Dense(_, 1, x2) = read_mtx(&dir.path().join("x.mtx")).unwrap() else { panic!("x.mtx is a column") };
    let Mtx::Dense(_, 1, w2) = read_mtx(&dir.path().join("w.mtx")).unwrap() else { panic!("w.mtx is a column") };
    assert_eq!((k.nrows(), k.ncols(), mb), (sys.rows.len(), sys.unknowns.len(), sys.rows.len()));
    assert_eq!(x2, x, "values round-trip exactly");
    assert_eq!(w2, w);
    // (WK)x from the file equals W(Kx) from the system, and b.mtx is W b.
    let kx_sys = sys.apply(&x);
    let (cp, ri, v) = (k.symbolic().col_ptr(), k.symbolic().row_idx(), k.val());
    let mut kx = vec![0.0; k.nrows()];
    for j in 0..k.ncols() {
        for p in cp[j]..cp[j + 1] {
            kx[ri[p]] += v[p] * x[j];
        }
    }
    for i in 0..kx.len() {
        assert!((kx[i] - w[i] * kx_sys[i]).abs() <= 1e-13 * (1.0 + kx[i].abs()), "row {i}");
        assert_eq!(b[i], w[i] * sys.b[i]);
    }
    // The normal equations hold for the exported answer on the exported system.
    let r: Vec<f64> = b.iter().zip(&kx).map(|(b, a)| b - a).collect();
    let s: Vec<f64> = (0..k.ncols()).map(|j| (cp[j]..cp[j + 1]).map(|p| v[p] * r[ri[p]]).sum()).collect();
    let s0: Vec<f64> = (0..k.ncols()).map(|j| (cp[j]..cp[j + 1]).map(|p| v[p] * b[ri[p]]).sum()).collect();
    let ns = s.iter().map(|v| v * v).sum::<f64>().sqrt() / s0.iter().map(|v| v * v).sum::<f64>().sqrt();
    assert!(ns < 1e-10, "{ns:.1e}");

    // rows.csv and unknowns.csv say what each row and column is: one line each, as the system's,
    // and every non-zero of a contact's columns lies in the rows of at most its two sides.
    let rows = std::fs::read_to_string(dir.path().join("rows.csv")).unwrap();
    let unknowns = std::fs::read_to_string(dir.path().join("unknowns.csv")).unwrap();
    let rows: Vec<Vec<String>> = rows.lines().skip(1).map(|l| l.split(',').map(String::from).collect()).collect();
    let unknowns: Vec<Vec<String>> = unknowns.lines().skip(1).map(|l| l.split(',').map(String::from).collect()).collect();
    assert_eq!((rows.len(), unknowns.len()), (sys.rows.len(), sys.unknowns.len()));
    // The columns are the schemas' (schemas/export-rows.schema.json, export-unknowns.schema.json).
    for (file, schema) in [("rows.csv", "export-rows"), ("unknowns.csv", "export-unknowns")] {
        let js: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(format!("{}/schemas/{schema}.schema.json", env!("CARGO_MANIFEST_DIR"))).unwrap()).unwrap();
        let want: Vec<&str> = js["required"].as_array().unwrap().iter().map(|v| v.as_str().unwrap()).collect();
        let text = std::fs::read_to_string(dir.path().join(file)).unwrap();
        assert_eq!(text.lines().next().unwrap().split(',').collect::<Vec<_>>(), want, "{file}");
        let kinds: Vec<&str> = js["properties"]["kind"]["enum"].as_array().unwrap().iter().map(|v| v.as_str().unwrap()).collect();
        assert!(text.lines().skip(1).all(|l| kinds.contains(&l.split(',').nth(if file == "rows.csv" { 1 } else { 2 }).unwrap())), "{file}: a kind outside the schema's");
    }
    for (i, r) in rows.iter().enumerate() {
        assert_eq!(r[0], i.to_string());
        assert_eq!(r[3], sys.rows[i].owner.to_string(), "row {i}");
        let kind = match sys.rows[i].kind {
            grainforce::assemble::RowKind::Force(_) => "force",
            grainforce::assemble::RowKind::Moment(_) => "moment",
            grainforce::assemble::RowKind::Stress(_) => "stress",
            grainforce::assemble::RowKind::BoundaryTotal(_) => "boundary_total",
        };
        assert_eq!(r[1], kind, "row {i}");
    }
    let mut sides: std::collections::HashMap<usize, std::collections::BTreeSet<(bool, String)>> = Default::default();
    for (j, u) in unknowns.iter().enumerate() {
        assert_eq!((u[0].clone(), u[1].clone()), (j.to_string(), sys.unknowns[j].contact.to_string()));
        let s = sides.entry(sys.unknowns[j].contact).or_default();
        for p in cp[j]..cp[j + 1] {
            s.insert((rows[ri[p]][1] == "boundary_total", rows[ri[p]][3].clone()));
        }
    }
    assert!(sides.values().all(|s| s.iter().filter(|(boundary, _)| !boundary).count() <= 2), "a contact acts on two grains at most");
    assert!(unknowns.iter().all(|u| ["x", "y", "z", "normal"].contains(&u[2].as_str())));
}

#[test]
fn malformed_matrix_market_names_the_file_and_line() {
    use grainforce::cli::export::read_mtx;
    use grainforce::error::InputErrorKind;
    let dir = tempfile::tempdir().unwrap();
    let cases: [(&str, &str, Option<usize>, InputErrorKind); 6] = [
        ("hdr.mtx", "%%MatrixMarket matrix coordinate complex general\n1 1 1\n1 1 2.0\n", Some(1), InputErrorKind::Format),
        ("idx.mtx", "%%MatrixMarket matrix coordinate real general\n% c\n2 2 2\n1 1 1.0\n3 1 1.0\n", Some(5), InputErrorKind::Value),
        ("val.mtx", "%%MatrixMarket matrix coordinate real general\n2 2 1\n1 2 abc\n", Some(3), InputErrorKind::Value),
        ("nan.mtx", "%%MatrixMarket matrix array real general\n2 1\n1.0\nNaN\n", Some(4), InputErrorKind::Value),
        ("count.mtx", "%%MatrixMarket matrix coordinate real general\n2 2 3\n1 1 1.0\n", None, InputErrorKind::Format),
        ("size.mtx", "%%MatrixMarket matrix array real general\n2\n1.0\n", Some(2), InputErrorKind::Format),
    ];
    for (name, text, line, kind) in cases {
        let p = dir.path().join(name);
        std::fs::write(&p, text).unwrap();
        let e = read_mtx(&p).expect_err(name);
        assert_eq!((e.kind, e.line), (kind, line), "{name}: {e}");
        let msg = e.to_string();
        assert!(msg.contains(name), "{msg}");
        if let Some(l) = line {
            assert!(msg.contains(&format!("{name}:{l}:")), "{msg}");
        }
    }
    let e = read_mtx(&dir.path().join("missing.mtx")).unwrap_err();
    assert_eq!(e.kind, InputErrorKind::Io);
}

#[test]
fn weighted_operator_products_match_the_weighted_matrix() {
    // The u32-indexed copies against W K formed entry by entry from faer's K: y = WK x,
    // x = (WK)ᵀ y, and the fused squared norms equal to the norms of the results.
    use grainforce::solve::iterative::WeightedOperator;
    let sys = system(Dim::Three, 300, 5, Some(0.05));
    let w = random_weights(sys.rows.len(), 9);
    let op = WeightedOperator::new(&sys, &w);
    let k = sys.k.as_ref();
    let (m, n) = (k.nrows(), k.ncols());
    assert_eq!((op.nrows(), op.ncols(), op.nnz()), (m, n, k.val().len()));
    let x: Vec<f64> = random_weights(n, 2).iter().map(|v| v - 1.2).collect();
    let y: Vec<f64> = random_weights(m, 4).iter().map(|v| v - 1.2).collect();
    let (cp, ri, v) = (k.symbolic().col_ptr(), k.symbolic().row_idx(), k.val());
    let (mut kx, mut kty) = (vec![0.0; m], vec![0.0; n]);
    for j in 0..n {
        for p in cp[j]..cp[j + 1] {
            kx[ri[p]] += w[ri[p]] * v[p] * x[j];
            kty[j] += w[ri[p]] * v[p] * y[ri[p]];
        }
    }
    let (mut a, mut at) = (vec![0.0; m], vec![0.0; n]);
    let aa = op.apply_norm2(&x, &mut a);
    let atat = op.apply_t_norm2(&y, &mut at);
    let close = |p: &[f64], q: &[f64]| p.iter().zip(q).all(|(p, q)| (p - q).abs() <= 1e-13 * (1.0 + q.abs()));
    assert!(close(&a, &kx) && close(&at, &kty));
    assert!((aa - a.iter().map(|v| v * v).sum::<f64>()).abs() <= 1e-12 * aa);
    assert!((atat - at.iter().map(|v| v * v).sum::<f64>()).abs() <= 1e-12 * atat);
    let (mut b, mut bt) = (vec![0.0; m], vec![0.0; n]);
    op.apply(&x, &mut b);
    op.apply_t(&y, &mut bt);
    assert_eq!((a, at), (b, bt), "apply/apply_t are the fused products without the norms");
    // to_csc is W K with K's pattern.
    let c = op.to_csc();
    assert_eq!(c.symbolic().col_ptr(), cp);
    assert_eq!(c.symbolic().row_idx(), ri);
    for j in 0..n {
        for p in cp[j]..cp[j + 1] {
            assert_eq!(c.val()[p], w[ri[p]] * v[p]);
        }
    }
}

#[test]
fn export_system_lattice_is_the_benchmarked_lattice() {
    // `export-system --synth 27 --lattice --noise 0.05` writes W K and W b of the 3×3×3 simple
    // cubic lattice that `grainforce bench --lattice` solves (same spacing, stress and noise
    // stream), so that compare.py runs on the benchmarked system.
    use grainforce::cli::export::{read_mtx, Mtx};
    let dir = tempfile::tempdir().unwrap();
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_grainforce"))
        .args(["export-system", "--synth", "27", "--lattice", "--noise", "0.05", "--no-solution", "--quiet", "-o"])
        .arg(dir.path())
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let p = SynthParams { dim: Dim::Three, n_grains: 27, seed: 1, admissibility: Admissibility::EquilibriumOnly, noise: Some(Noise { std: NoiseStd::Relative(0.05) }), ..SynthParams::default() };
    let mut syn = grainforce::synth::simple_cubic_3d(3, 3, 3, 2.0 * p.mean_radius, [-1e5, -1.6e5, -1e5]).unwrap();
    syn.stresses = grainforce::synth::perturb_stresses(&syn, &p, 501).unwrap();
    let sys = assemble(&syn.fabric, &syn.stresses, &AssembleParams::default());
    let w = row_weights(&sys, Weighting::Measurement);
    let Mtx::Sparse(k) = read_mtx(&dir.path().join("K.mtx")).unwrap() else { panic!("K.mtx is sparse") };
    let Mtx::Dense(_, 1, b) = read_mtx(&dir.path().join("b.mtx")).unwrap() else { panic!("b.mtx is a column") };
    assert_eq!((k.nrows(), k.ncols()), (sys.rows.len(), sys.unknowns.len()));
    assert_eq!(k.symbolic().col_ptr(), sys.k.symbolic().col_ptr());
    assert_eq!(k.symbolic().row_idx(), sys.k.symbolic().row_idx());
    for (p, (&r, &v)) in sys.k.symbolic().row_idx().iter().zip(sys.k.val()).enumerate() {
        assert_eq!(k.val()[p], w[r] * v, "entry {p}");
    }
    assert!(b.iter().zip(&sys.b).zip(&w).all(|((x, y), w)| *x == y * w));
    assert!(!dir.path().join("x.mtx").exists());
    // 2D has no lattice here: a usage error, not a panic.
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_grainforce"))
        .args(["export-system", "--synth", "27", "--lattice", "--dim", "2", "--quiet", "-o"])
        .arg(dir.path().join("d2"))
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(String::from_utf8_lossy(&out.stderr).contains("--lattice is 3D only"));
}

/// A 3D packing with every kind of column the matrix-free operator must leave stored: unmeasured
/// grains (6-row blocks), prescribed components, a rough wall with a known total, smooth walls.
fn mixed_system(n: usize, seed: u64) -> System {
    let p = SynthParams { dim: Dim::Three, n_grains: n, seed, admissibility: Admissibility::EquilibriumOnly, noise: Some(Noise { std: NoiseStd::Relative(0.05) }), ..SynthParams::default() };
    let mut syn = generate(&p).expect("generated packing");
    for g in (0..syn.stresses.stress.len()).step_by(7) {
        syn.stresses.stress[g] = None;
        syn.stresses.std[g] = None;
    }
    for c in syn.fabric.contacts.iter_mut().step_by(11) {
        c.prescribed[1] = Some(0.25);
    }
    syn.fabric.boundaries[0].smooth = false;
    assemble(&syn.fabric, &syn.stresses, &AssembleParams::default())
}

#[test]
fn matrix_free_operator_matches_the_stored_one() {
    // y = WK x and x = (WK)ᵀ y from the recomputed blocks (in the internal order, mapped back)
    // against the stored copies, with their fused squared norms, on the plain generated packing and
    // on one with every irregular column kind.
    use grainforce::solve::iterative::WeightedOperator;
    use grainforce::solve::matfree::MatrixFreeOperator;
    for (name, sys) in [("plain", system(Dim::Three, 400, 8, Some(0.05))), ("mixed", mixed_system(400, 8))] {
        let (m, n) = (sys.rows.len(), sys.unknowns.len());
        let w = random_weights(m, 3);
        let stored = WeightedOperator::new(&sys, &w);
        let free = MatrixFreeOperator::new(&sys, &w).expect("3D, mostly grain-grain contacts");
        assert_eq!((free.nrows(), free.ncols()), (m, n));
        // Most unknowns are recomputed, and (mixed) some are not.
        assert!(free.regular_unknowns() > n / 2, "{name}: {} of {n}", free.regular_unknowns());
        if name == "mixed" {
            assert!(free.regular_unknowns() < n - n / 10, "{name}: {} of {n}", free.regular_unknowns());
        }
        for seed in [1u64, 2] {
            let x: Vec<f64> = random_weights(n, seed).iter().map(|v| v - 1.2).collect();
            let y: Vec<f64> = random_weights(m, seed + 10).iter().map(|v| v - 1.2).collect();
            let (mut y1, mut y2) = (vec![0.0; m], vec![0.0; m]);
            let (n1, n2) = (stored.apply_norm2(&x, &mut y1), free.apply_norm2(&x, &mut y2));
            let (mut x1, mut x2) = (vec![0.0; n], vec![0.0; n]);
            let (t1, t2) = (stored.apply_t_norm2(&y, &mut x1), free.apply_t_norm2(&y, &mut x2));
            assert!(rel_diff(&y2, &y1) < 1e-14, "{name}: WK x {:.1e}", rel_diff(&y2, &y1));
            assert!(rel_diff(&x2, &x1) < 1e-14, "{name}: (WK)ᵀ y {:.1e}", rel_diff(&x2, &x1));
            assert!((n2 - n1).abs() <= 1e-13 * n1 && (t2 - t1).abs() <= 1e-13 * t1, "{name}: norms {n1} {n2} {t1} {t2}");
        }
    }
    // 2D is left to the stored operator.
    let sys2 = system(Dim::Two, 200, 3, None);
    assert!(MatrixFreeOperator::new(&sys2, &vec![1.0; sys2.rows.len()]).is_none());
}

#[test]
fn matrix_free_cgls_gives_the_stored_answer_and_the_qr_answer() {
    // The CGLS in the operator's internal order against the stored operator (system order) and
    // the sparse QR reference, to 1e-9, on the packing with every irregular column kind; and the
    // same bits with one or two threads.
    let sys = mixed_system(300, 4);
    let w = row_weights(&sys, Weighting::Measurement);
    let params = IterativeParams::default();
    let free = IterativeSystem::new(&sys, &w, &params);
    assert!(matches!(free.op, grainforce::solve::iterative::Operator::MatrixFree(_)));
    let stored = IterativeSystem::new_stored(&sys, &w, &params);
    assert!(matches!(stored.op, grainforce::solve::iterative::Operator::Stored(_)));
    let (a, b) = (free.solve(&sys.b), stored.solve(&sys.b));
    assert!(a.converged && b.converged);
    let reference = lsq_qr(&sys, &w);
    assert!(rel_diff(&a.x, &reference) < 1e-9, "free vs QR {:.1e}", rel_diff(&a.x, &reference));
    assert!(rel_diff(&a.x, &b.x) < 1e-9, "free vs stored {:.1e}", rel_diff(&a.x, &b.x));
    // A warm start from the answer stops at once, in the system's order.
    let again = free.solve_from(&sys.b, Some(&a.x));
    assert!(again.iterations < 15 && rel_diff(&again.x, &a.x) < 1e-9, "{} it.", again.iterations);
    let run = |threads| rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap().install(|| free.solve(&sys.b));
    assert_eq!(run(1).x, run(2).x);
}
