//! `grainforce bench`: timings and peak memory of generation, assembly and the least-squares
//! solves on generated 3D packings (seeded), for the performance targets of issues 2 and 8. Not a
//! test: numbers depend on the machine (and on what else runs on it).
//!
//! Per size: generation, assembly, the direct path (Cholesky of `KᵀW²K`: set-up = ordering,
//! symbolic and numeric factorisation; solve = triangular solves with refinement; re-solve with a
//! new right-hand side on the same factor), the iterative path (CGLS set-up = `WK` by rows and
//! columns and the preconditioner; iterations and time stopped at 1e-3 of the noise, and to
//! `‖e‖_H ≤ 1e-12 ‖Wb‖`), peak RSS, the relative difference of each iterative answer to the direct
//! one, and the error against the generator's exact forces. At the end, the growth exponent
//! `t ∝ N^p` of each stage fitted by least squares on `log t` against `log N`.

use std::time::Instant;

use super::{BenchArgs, CliError, PreconditionerArg, EXIT_OK};
use crate::assemble::{assemble, AssembleParams};
use crate::fabric::Dim;
use crate::solve::iterative::{noise_level, IterativeParams, IterativeSystem, PreconditionerKind, Tolerance};
use crate::solve::{analyse_normal, lsq_qr, row_weights, NormalSystem, Weighting};
use crate::synth::{generate, perturb_stresses, Admissibility, Noise, NoiseStd, SynthParams};

/// Peak resident set size of this process (VmHWM), bytes.
pub fn peak_rss() -> Option<u64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb * 1024)
}

/// Resets the peak RSS counter (Linux: write 5 to clear_refs), so that each size reports its own.
fn reset_peak() {
    let _ = std::fs::write("/proc/self/clear_refs", "5");
}

fn gib(b: Option<u64>) -> String {
    b.map(|b| format!("{:.2} GiB", b as f64 / (1u64 << 30) as f64)).unwrap_or_else(|| "?".into())
}

/// Slope of the least-squares line through `(ln x, ln y)`: the exponent p of `y ∝ x^p`.
pub fn growth_exponent(points: &[(f64, f64)]) -> Option<f64> {
    let pts: Vec<(f64, f64)> = points.iter().filter(|p| p.0 > 0.0 && p.1 > 0.0).map(|p| (p.0.ln(), p.1.ln())).collect();
    if pts.len() < 2 {
        return None;
    }
    let n = pts.len() as f64;
    let (mx, my) = (pts.iter().map(|p| p.0).sum::<f64>() / n, pts.iter().map(|p| p.1).sum::<f64>() / n);
    let sxx: f64 = pts.iter().map(|p| (p.0 - mx).powi(2)).sum();
    let sxy: f64 = pts.iter().map(|p| (p.0 - mx) * (p.1 - my)).sum();
    (sxx > 0.0).then(|| sxy / sxx)
}

fn rel_diff(a: &[f64], b: &[f64]) -> f64 {
    let d: f64 = a.iter().zip(b).map(|(x, y)| (x - y).powi(2)).sum::<f64>().sqrt();
    d / b.iter().map(|y| y * y).sum::<f64>().sqrt().max(f64::MIN_POSITIVE)
}

fn opt(v: Option<f64>, prec: usize) -> String {
    v.map(|v| format!("{v:.prec$}")).unwrap_or_else(|| "-".into())
}

fn sci(v: Option<f64>) -> String {
    v.map(|v| format!("{v:.1e}")).unwrap_or_else(|| "-".into())
}

pub(super) fn run(a: BenchArgs) -> Result<i32, CliError> {
    let mut sizes = a.sizes.clone();
    if a.million {
        sizes.push(1_000_000);
    }
    if a.conic {
        return run_conic(&a, &sizes);
    }
    if a.orderings {
        return run_orderings(&a, &sizes);
    }
    let pk = match a.preconditioner {
        PreconditionerArg::None => PreconditionerKind::None,
        PreconditionerArg::Jacobi => PreconditionerKind::BlockJacobi,
        PreconditionerArg::Schwarz => PreconditionerKind::GrainSchwarz,
        PreconditionerArg::Aggregate => PreconditionerKind::AggregateSchwarz { levels: 1 },
    };
    println!(
        "grainforce bench: 3D generated {} (seed {}, noise {}), least squares; {} rayon threads; iterative preconditioner {pk:?}; CGLS operator {}",
        if a.lattice { "simple cubic lattices" } else { "random packings" },
        a.seed,
        a.noise,
        rayon::current_num_threads(),
        if a.stored_operator || pk != PreconditionerKind::None { "stored" } else { "matrix-free where regular" }
    );
    println!("times in seconds; 'it' = CGLS iterations; 'noise' = stopped at 1e-3 of the noise-induced uncertainty, 'tight' = |e|_H <= 1e-12 |Wb|; diff = relative difference to the direct answer; e2e = assembly + `solve` with the iterative backend (local rank check + CGLS to the noise)");
    println!(
        "{:>8} {:>8} {:>8} | {:>7} {:>6} | {:>7} {:>7} {:>7} | {:>6} {:>5} {:>7} {:>7} {:>8} | {:>5} {:>7} {:>8} | {:>7} | {:>9} {:>8} {:>9}",
        "grains", "contacts", "unknowns", "gen", "asm", "dir.set", "dir.sol", "dir.re", "it.set", "it", "noise", "re", "diff", "it", "tight", "diff", "e2e", "peak RSS", "cond", "err true"
    );
    let mut rows: Vec<[Option<f64>; 6]> = Vec::new();
    for &n in &sizes {
        reset_peak();
        let t = Instant::now();
        let noise = (a.noise > 0.0).then_some(Noise { std: NoiseStd::Relative(a.noise) });
        let p = SynthParams { dim: Dim::Three, n_grains: n, seed: a.seed, admissibility: Admissibility::EquilibriumOnly, noise, ..SynthParams::default() };
        let syn = if a.lattice {
            let side = ((n as f64).cbrt().round() as usize).max(1);
            let mut syn = crate::synth::simple_cubic_3d(side, side, side, 2.0 * p.mean_radius, [-1e5, -1.6e5, -1e5]).map_err(CliError::failed)?;
            if noise.is_some() {
                syn.stresses = perturb_stresses(&syn, &p, a.seed + 500).map_err(CliError::failed)?;
            }
            syn
        } else {
            generate(&p).map_err(CliError::failed)?
        };
        let t_gen = t.elapsed().as_secs_f64();
        let t = Instant::now();
        let sys = assemble(&syn.fabric, &syn.stresses, &AssembleParams::default());
        let t_asm = t.elapsed().as_secs_f64();
        let w = row_weights(&sys, Weighting::Measurement);
        // A second measurement on the same fabric, for the re-solves.
        let b2 = match noise {
            Some(_) => {
                let st2 = perturb_stresses(&syn, &p, a.seed + 1000).map_err(CliError::failed)?;
                assemble(&syn.fabric, &st2, &AssembleParams { force_scale: Some(sys.force_scale), ..Default::default() }).b
            }
            None => sys.b.iter().map(|v| v * 1.01).collect(),
        };
        // Direct path.
        let (mut t_dset, mut t_dsol, mut t_dre, mut xd, mut cond) = (None, None, None, None, None);
        if n <= a.direct_up_to {
            let t = Instant::now();
            let ns = NormalSystem::new(&sys, &w);
            t_dset = Some(t.elapsed().as_secs_f64());
            let t = Instant::now();
            xd = Some(ns.solve(&sys.b).map_err(CliError::failed)?.0);
            t_dsol = Some(t.elapsed().as_secs_f64());
            let t = Instant::now();
            ns.solve(&b2).map_err(CliError::failed)?;
            t_dre = Some(t.elapsed().as_secs_f64());
            if !a.skip_rank {
                cond = Some(analyse_normal(&sys, &ns, 1e8).condition);
            }
        }
        // Iterative path.
        let t = Instant::now();
        let ip = IterativeParams { preconditioner: pk, ..IterativeParams::default() };
        let it_sys = if a.stored_operator { IterativeSystem::new_stored(&sys, &w, &ip) } else { IterativeSystem::new(&sys, &w, &ip) };
        let t_iset = t.elapsed().as_secs_f64();
        let (mut noisy, mut t_noise, mut t_re) = (None, None, None);
        if let Some(sigma) = noise_level(&sys, &w) {
            let pn = IterativeParams { tolerance: Tolerance::Noise { sigma, factor: 1e-3 }, ..ip };
            let t = Instant::now();
            noisy = Some(it_sys.solve_with(&sys.b, &pn));
            t_noise = Some(t.elapsed().as_secs_f64());
            let t = Instant::now();
            let _ = it_sys.solve_with(&b2, &pn);
            t_re = Some(t.elapsed().as_secs_f64());
        }
        let (tight, t_tight) = if n <= a.tight_up_to {
            let t = Instant::now();
            let o = it_sys.solve_with(&sys.b, &ip);
            (Some(o), Some(t.elapsed().as_secs_f64()))
        } else {
            (None, None)
        };
        // End to end as `grainforce solve --backend iterative` does it: assembly, the local rank
        // check, CGLS to the noise.
        let t = Instant::now();
        let e2e_params = crate::solve::SolveParams { backend: crate::solve::Backend::Iterative, ..Default::default() };
        let e2e = crate::solve::solve(&sys, &syn.fabric, &e2e_params).map(|_| t.elapsed().as_secs_f64() + t_asm).ok();
        let x_best = xd.as_deref().or(tight.as_ref().map(|o| o.x.as_slice())).or(noisy.as_ref().map(|o| o.x.as_slice()));
        let err = x_best.map(|x| {
            let f = sys.forces(x);
            let scale = syn.true_forces.iter().map(|v| v.norm()).fold(0.0, f64::max);
            f.iter().zip(&syn.true_forces).map(|(a, b)| (a - b).norm()).fold(0.0, f64::max) / scale
        });
        let d_noise = noisy.as_ref().zip(xd.as_deref()).map(|(o, x)| rel_diff(&o.x, x));
        let d_tight = tight.as_ref().zip(xd.as_deref()).map(|(o, x)| rel_diff(&o.x, x));
        println!(
            "{:>8} {:>8} {:>8} | {:>7.2} {:>6.2} | {:>7} {:>7} {:>7} | {:>6.2} {:>5} {:>7} {:>7} {:>8} | {:>5} {:>7} {:>8} | {:>7} | {:>9} {:>8} {:>9}",
            n,
            syn.fabric.contacts.len(),
            sys.unknowns.len(),
            t_gen,
            t_asm,
            opt(t_dset, 2),
            opt(t_dsol, 2),
            opt(t_dre, 2),
            t_iset,
            noisy.as_ref().map_or("-".into(), |o| o.iterations.to_string()),
            opt(t_noise, 2),
            opt(t_re, 2),
            sci(d_noise),
            tight.as_ref().map_or("-".into(), |o| o.iterations.to_string()),
            opt(t_tight, 2),
            sci(d_tight),
            opt(e2e, 2),
            gib(peak_rss()),
            sci(cond),
            sci(err)
        );
        rows.push([Some(n as f64), Some(t_asm), t_dset.zip(t_dsol).map(|(a, b)| a + b), t_noise.map(|t| t + t_iset), t_tight.map(|t| t + t_iset), None]);
        if a.qr && n <= a.direct_up_to {
            let t = Instant::now();
            let _ = lsq_qr(&sys, &w);
            println!("{:>8} sparse QR reference: {:.2} s", n, t.elapsed().as_secs_f64());
        }
    }
    let fit = |k: usize| growth_exponent(&rows.iter().filter_map(|r| Some((r[0]?, r[k]?))).collect::<Vec<_>>());
    println!(
        "growth exponent p (t ∝ N^p, least squares over the sizes): assembly {}, direct set-up+solve {}, iterative set-up+solve (noise) {}, iterative (tight) {}",
        opt(fit(1), 2),
        opt(fit(2), 2),
        opt(fit(3), 2),
        opt(fit(4), 2)
    );
    Ok(EXIT_OK)
}

/// `bench --conic`: per size, an equilibrium-only network with noisy stresses (so that many cone
/// constraints are active), then the ADMM over grains as `solve --method conic --conic-solver
/// admm` runs it (set-up, iterations, the exact balance; the local rank check is not timed), and
/// clarabel up to `--clarabel-up-to` grains, with the answers' difference. A run stopped at
/// `--max-iterations` is balanced as well, to time the balance on an unfinished iterate.
fn run_conic(a: &BenchArgs, sizes: &[usize]) -> Result<i32, CliError> {
    use crate::solve::admm::AdmmParams;
    use crate::solve::{conic, consensus, polish};
    if !(a.friction >= 0.0) {
        return Err(CliError::usage(anyhow::anyhow!("--friction {}: must be ≥ 0", a.friction)));
    }
    let mu = Some(a.friction);
    let d = consensus::default_params();
    let params = AdmmParams { max_iterations: a.max_iterations.unwrap_or(d.max_iterations), anderson_memory: a.anderson_memory.unwrap_or(d.anderson_memory), anderson_round: a.anderson_round.unwrap_or(d.anderson_round), ..d };
    println!(
        "grainforce bench --conic: 3D random packings (seed {}, equilibrium-only, noise {}), hard equilibrium + Coulomb cones μ = {}; {} rayon threads",
        a.seed,
        a.noise,
        a.friction,
        rayon::current_num_threads()
    );
    println!(
        "times in seconds; ADMM over grains to ε_rel = {:.0e} as `solve` (Anderson memory {}, rounds of {} steps), then balanced exactly (balance: CGLS steps, time; imbalance = max |K_e x − b_e|, scaled, before → after); against clarabel: err = ‖W_s K_s (x − x_cl)‖ / σ_w√(n − m_e) (fraction of the noise-induced uncertainty), diff = relative 2-norm difference",
        params.eps_rel, params.anderson_memory, params.anderson_round
    );
    println!(
        "{:>8} {:>8} {:>8} | {:>6} {:>5} | {:>5} {:>7} {:>7} {:>7} {:>7} {:>7} | {:>5} {:>5} {:>17} | {:>7} {:>7} {:>7} | {:>9}",
        "grains", "contacts", "unknowns", "gen", "asm", "setup", "its", "admm", "ms/it", "prim", "dual", "CGLS", "bal", "imbalance", "clarab", "err", "diff", "peak RSS"
    );
    let mut pts = Vec::new();
    for &n in sizes {
        reset_peak();
        let t = Instant::now();
        let noise = (a.noise > 0.0).then_some(Noise { std: NoiseStd::Relative(a.noise) });
        let p = SynthParams { dim: Dim::Three, n_grains: n, seed: a.seed, admissibility: Admissibility::EquilibriumOnly, noise, friction: a.friction, ..SynthParams::default() };
        let syn = generate(&p).map_err(CliError::failed)?;
        let t_gen = t.elapsed().as_secs_f64();
        let t = Instant::now();
        let sys = assemble(&syn.fabric, &syn.stresses, &AssembleParams::default());
        let t_asm = t.elapsed().as_secs_f64();
        let w = row_weights(&sys, Weighting::Measurement);
        let t = Instant::now();
        let prepared = consensus::prepare(&sys, &syn.fabric, &w, mu).map_err(CliError::failed)?.ok_or_else(|| CliError::failed(anyhow::anyhow!("a cone is not closed-form in its unknowns")))?;
        let cones = prepared.cones().to_vec();
        let t_set = t.elapsed().as_secs_f64();
        let t = Instant::now();
        let mut out = prepared.solve(0.0, &params);
        let t_admm = t.elapsed().as_secs_f64();
        let t = Instant::now();
        let bal = polish::balance(&sys, &cones, &mut out.x);
        let t_bal = t.elapsed().as_secs_f64();
        let (mut t_cl, mut vs_cl) = (None, None);
        if n <= a.clarabel_up_to {
            let t = Instant::now();
            if let Ok(c) = conic::solve(&sys, &syn.fabric, &w, mu, 0.0) {
                t_cl = Some(t.elapsed().as_secs_f64());
                let neq = sys.rows.iter().filter(|r| r.kind.is_equilibrium()).count();
                let unc = noise_level(&sys, &w).unwrap_or(1.0) * (sys.unknowns.len().saturating_sub(neq).max(1) as f64).sqrt();
                let dx: Vec<f64> = out.x.iter().zip(&c.x).map(|(a, b)| a - b).collect();
                let kd = sys.apply(&dx);
                let fit = (0..kd.len()).filter(|&i| !sys.rows[i].kind.is_equilibrium()).map(|i| (w[i] * kd[i]).powi(2)).sum::<f64>().sqrt();
                vs_cl = Some((fit / unc, rel_diff(&out.x, &c.x)));
            }
        }
        println!(
            "{:>8} {:>8} {:>8} | {:>6.2} {:>5.2} | {:>5.2} {:>7} {:>7.2} {:>7.3} {:>7} {:>7} | {:>5} {:>5.2} {:>17} | {:>7} {:>7} {:>7} | {:>9}",
            n,
            syn.fabric.contacts.len(),
            sys.unknowns.len(),
            t_gen,
            t_asm,
            t_set,
            format!("{}{}", out.iterations, if out.converged { "" } else { "*" }),
            t_admm,
            1e3 * t_admm / out.iterations.max(1) as f64,
            sci(Some(out.primal_residual)),
            sci(Some(out.dual_residual)),
            bal.cgls_iterations,
            t_bal,
            format!("{:.1e} → {:.1e}{}", bal.before, bal.after, if bal.unbalanced_rows > 0 { format!(" ({} rows left)", bal.unbalanced_rows) } else { String::new() }),
            opt(t_cl, 2),
            sci(vs_cl.map(|v| v.0)),
            sci(vs_cl.map(|v| v.1)),
            gib(peak_rss())
        );
        if out.converged {
            pts.push((n as f64, t_set + t_admm + t_bal));
        }
    }
    println!("(* = stopped at the iteration limit, not converged)");
    println!("growth exponent p of the ADMM set-up + iterations + balance (t ∝ N^p, converged sizes): {}", opt(growth_exponent(&pts), 2));
    Ok(EXIT_OK)
}

/// `bench --orderings`: the factor of `KᵀW²K` under AMD and under the nested dissection by grains
/// ([`crate::solve::ordering::contact_order`]), on the same generated packings as the least
/// squares; what [`crate::solve::sparse::Factor::analyse_best`] chooses between.
fn run_orderings(a: &BenchArgs, sizes: &[usize]) -> Result<i32, CliError> {
    use crate::solve::sparse::{normal_upper, Factor};
    println!("grainforce bench --orderings: 3D random packings (seed {}, noise {}); Cholesky of KᵀW²K, sequential; times in seconds", a.seed, a.noise);
    println!("{:>8} {:>9} | {:>6} | {:>14} {:>7} {:>8} {:>7} | {:>14} {:>7} {:>8} {:>7} | {:>6}", "grains", "unknowns", "asm", "AMD nnz(L)", "analyse", "factor", "solve", "ND nnz(L)", "analyse", "factor", "solve", "ND/AMD");
    for &n in sizes {
        let noise = (a.noise > 0.0).then_some(Noise { std: NoiseStd::Relative(a.noise) });
        let p = SynthParams { dim: Dim::Three, n_grains: n, seed: a.seed, admissibility: Admissibility::EquilibriumOnly, noise, ..SynthParams::default() };
        let syn = generate(&p).map_err(CliError::failed)?;
        let t = Instant::now();
        let sys = assemble(&syn.fabric, &syn.stresses, &AssembleParams::default());
        let t_asm = t.elapsed().as_secs_f64();
        let w = row_weights(&sys, Weighting::Measurement);
        let h = normal_upper(crate::solve::weighted(&sys, &w).as_ref(), None, 0.0);
        let perm = sys.fill_permutation();
        let mut cells = Vec::new();
        let mut nnz = Vec::new();
        for perm in [None, Some(perm.as_slice())] {
            let t = Instant::now();
            let sym = std::sync::Arc::new(Factor::analyse(h.as_ref(), perm));
            let t_an = t.elapsed().as_secs_f64();
            nnz.push(sym.len_val() as f64);
            let (mut t_f, mut t_s) = (None, None);
            if n <= a.direct_up_to {
                let t = Instant::now();
                let f = Factor::llt_reusing(h.as_ref(), sym.clone()).map_err(|e| CliError::failed(anyhow::anyhow!("factorisation of {n} grains: {e:?}")))?;
                t_f = Some(t.elapsed().as_secs_f64());
                let mut x = vec![1.0; h.nrows()];
                let t = Instant::now();
                f.solve_in_place(&mut x);
                t_s = Some(t.elapsed().as_secs_f64());
            }
            cells.push(format!("{:>14} {:>7.2} {:>8} {:>7}", sym.len_val(), t_an, opt(t_f, 2), opt(t_s, 3)));
        }
        println!("{:>8} {:>9} | {:>6.3} | {} | {} | {:>6.2}", n, h.nrows(), t_asm, cells[0], cells[1], nnz[1] / nnz[0]);
        // The equilibrium estimator's KKT system (its pattern only).
        let (eq_rows, st_rows) = sys.split_rows();
        let hs = normal_upper(crate::solve::sparse::select_rows(sys.k.as_ref(), &st_rows, Some(&w)).as_ref(), None, 0.0);
        let kkt = crate::solve::kkt_upper(&hs, &crate::solve::sparse::select_rows(sys.k.as_ref(), &eq_rows, None), 1.0, 1.0);
        let t = Instant::now();
        let amd = Factor::analyse(kkt.as_ref(), None).len_val();
        let t_amd = t.elapsed().as_secs_f64();
        let t = Instant::now();
        let nd = Factor::analyse(kkt.as_ref(), Some(&sys.kkt_permutation(&eq_rows))).len_val();
        let t_nd = t.elapsed().as_secs_f64();
        println!("{:>8} {:>9} |    KKT | {:>14} {:>7.2} {:>8} {:>7} | {:>14} {:>7.2} {:>8} {:>7} | {:>6.2}", "", kkt.nrows(), amd, t_amd, "-", "-", nd, t_nd, "-", "-", nd as f64 / amd as f64);
    }
    println!("(asm: the assembly, which orders the contacts by nested dissection; factor and solve only up to --direct-up-to grains; KKT: the equilibrium estimator's [[H_s, K_eᵀ], [K_e, −δ]], symbolic only)");
    Ok(EXIT_OK)
}

#[cfg(test)]
mod tests {
    use super::growth_exponent;

    #[test]
    fn growth_exponent_of_a_power_law() {
        let pts: Vec<(f64, f64)> = [1e3, 1e4, 1e5].iter().map(|&n: &f64| (n, 3.0 * n.powf(1.25))).collect();
        assert!((growth_exponent(&pts).unwrap() - 1.25).abs() < 1e-12);
        assert_eq!(growth_exponent(&pts[..1]), None);
    }
}
