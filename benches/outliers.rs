//! Detection and false-flag rates of the iterative outlier flagging
//! ([`grainforce::diagnostics::fit_and_flag`], equilibrium estimator, χ² rule at α = 1e-3) over
//! corruption magnitudes 2×…50× the noise std, in 2D and 3D, over several seeds; prints a table.
//!
//! `cargo bench --bench outliers` (or `--profile dev` for a quicker build). Arguments:
//! `[n2d] [n3d] [seeds] [modes]`, defaults `300 150 3 additive`; modes is a comma list of
//! `additive,scale,rotate,swap`.
//!
//! The noise is Gaussian, 1% of the mean grain stress norm on every independent component; 5% of
//! the grains (with contacts) are corrupted: `additive` adds ±k·s to every component, `scale`
//! multiplies σ by `1 + k s √d / ‖σ‖`, `rotate` rotates it by the angle that moves it by ~k s √d,
//! `swap` exchanges the stresses of pairs of grains (no magnitude).

use grainforce::diagnostics::{fit_and_flag, FlagOptions};
use grainforce::fabric::Dim;
use grainforce::solve::{Method, SolveParams};
use grainforce::synth::{generate, perturb_stresses, Noise, NoiseStd, SynthParams};
use grainforce::tensor::{Mat3, Stress, Vec3};

#[path = "../tests/common/corrupt.rs"]
mod corrupt;
use corrupt::{corrupt, Mode};

fn mode(name: &str) -> Mode {
    match name {
        "additive" => Mode::Additive,
        "scale" => Mode::Scale,
        "rotate" => Mode::Rotate,
        "swap" => Mode::Swap,
        other => panic!("unknown mode {other} (additive, scale, rotate or swap)"),
    }
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).filter(|a| !a.starts_with("--")).collect();
    let n2 = args.first().and_then(|a| a.parse().ok()).unwrap_or(300usize);
    let n3 = args.get(1).and_then(|a| a.parse().ok()).unwrap_or(150usize);
    let seeds = args.get(2).and_then(|a| a.parse().ok()).unwrap_or(3u64);
    let modes: Vec<String> = args.get(3).map_or(vec!["additive".into()], |m| m.split(',').map(String::from).collect());
    let params = SolveParams { method: Method::Equilibrium, ..Default::default() };
    println!("| dim | grains | mode | k (× noise) | detection | false flags | solves | seconds |");
    println!("|---|---|---|---|---|---|---|---|");
    for (dim, n) in [(Dim::Two, n2), (Dim::Three, n3)] {
        let packs: Vec<_> = (0..seeds)
            .map(|seed| {
                let stress = if dim == Dim::Two { Mat3::from_diagonal(&Vec3::new(-1e5, -1.6e5, 0.0)) } else { Mat3::from_diagonal(&Vec3::new(-1e5, -1.6e5, -1e5)) };
                let p = SynthParams { dim, n_grains: n, seed: seed + 1, boundary_stress: stress, ..Default::default() };
                let syn = generate(&p).expect("packing");
                let norms: Vec<f64> = syn.true_stress.iter().map(Stress::norm).filter(|v| *v > 0.0).collect();
                let s = 0.01 * norms.iter().sum::<f64>() / norms.len() as f64;
                (syn, p, s)
            })
            .collect();
        for name in &modes {
            let mode_name = name.as_str();
            let mags: &[f64] = if mode_name == "swap" { &[0.0] } else { &[2.0, 5.0, 10.0, 20.0, 50.0] };
            for &k in mags {
                let t = std::time::Instant::now();
                let (mut hit, mut bad_total, mut ff, mut good_total, mut solves) = (0usize, 0usize, 0usize, 0usize, 0usize);
                for (i, (syn, p, s)) in packs.iter().enumerate() {
                    let q = SynthParams { noise: Some(Noise { std: NoiseStd::Absolute(*s) }), ..p.clone() };
                    let mut st = perturb_stresses(syn, &q, 100 + i as u64).expect("noise");
                    let measured = st.stress.iter().flatten().count();
                    let bad = corrupt(&mut st, &syn.true_stress, dim, mode(mode_name), k, *s, n / 20, 200 + i as u64);
                    let out = fit_and_flag(&syn.fabric, &st, &params, &FlagOptions { force_std: false, ..Default::default() }).expect("fit");
                    let flagged = out.flagged();
                    hit += bad.iter().filter(|g| flagged.contains(g)).count();
                    ff += flagged.iter().filter(|g| !bad.contains(g)).count();
                    bad_total += bad.len();
                    good_total += measured - bad.len();
                    solves += out.iterations;
                }
                println!(
                    "| {} | {n} | {mode_name} | {} | {:.3} | {:.4} | {:.1} | {:.1} |",
                    dim.n(),
                    if mode_name == "swap" { "-".to_string() } else { format!("{k}") },
                    hit as f64 / bad_total as f64,
                    ff as f64 / good_total as f64,
                    solves as f64 / packs.len() as f64,
                    t.elapsed().as_secs_f64()
                );
            }
        }
    }
}
