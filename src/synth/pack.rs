//! Random polydisperse packings relaxed by FIRE on the harmonic overlap energy, with a cell list.

use rand::Rng;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use super::{GeoContact, Side, SynthError, SynthParams};
use crate::fabric::Dim;
use crate::tensor::Vec3;

/// ChaCha stream of the packing draws (noise and corruption use others).
pub(crate) const STREAM_PACKING: u64 = 1;

/// A relaxed packing, in metres.
#[derive(Debug, Clone)]
pub(crate) struct Packing {
    pub centres: Vec<Vec3>,
    pub radii: Vec<f64>,
    pub lo: Vec3,
    pub hi: Vec3,
}

/// A uniform grid of cells of side ≥ the largest interaction distance, grains sorted by cell
/// (counting sort: O(N)).
struct Cells {
    n: [usize; 3],
    start: Vec<usize>,
    order: Vec<usize>,
}

impl Cells {
    fn build(x: &[Vec3], nd: usize, box_len: &Vec3, size: f64) -> Cells {
        let mut n = [1usize; 3];
        for k in 0..nd {
            n[k] = ((box_len[k] / size).floor() as usize).max(1);
        }
        let size_k = [box_len[0] / n[0] as f64, box_len[1] / n[1] as f64, box_len[2] / n[2] as f64];
        let total = n[0] * n[1] * n[2];
        let cell_of = |p: &Vec3| -> usize {
            let mut idx = [0usize; 3];
            for k in 0..nd {
                let c = (p[k] / size_k[k]).floor();
                idx[k] = if c < 0.0 { 0 } else { (c as usize).min(n[k] - 1) };
            }
            (idx[2] * n[1] + idx[1]) * n[0] + idx[0]
        };
        let cell: Vec<usize> = x.iter().map(cell_of).collect();
        let (start, order) = crate::solve::sparse::occurrences(&cell, total);
        Cells { n, start, order }
    }

    /// Calls `f(j)` for every grain in the cells around `p` (the 3^nd block).
    fn for_neighbours(&self, p: &Vec3, nd: usize, box_len: &Vec3, mut f: impl FnMut(usize)) {
        let mut idx = [0i64; 3];
        for k in 0..nd {
            let s = box_len[k] / self.n[k] as f64;
            idx[k] = ((p[k] / s).floor() as i64).clamp(0, self.n[k] as i64 - 1);
        }
        let (zr, n2) = if nd == 3 { (-1i64..=1, self.n[2] as i64) } else { (0i64..=0, 1) };
        for dz in zr {
            let cz = idx[2] + dz;
            if cz < 0 || cz >= n2 {
                continue;
            }
            for dy in -1i64..=1 {
                let cy = idx[1] + dy;
                if cy < 0 || cy >= self.n[1] as i64 {
                    continue;
                }
                for dx in -1i64..=1 {
                    let cx = idx[0] + dx;
                    if cx < 0 || cx >= self.n[0] as i64 {
                        continue;
                    }
                    let c = ((cz as usize * self.n[1]) + cy as usize) * self.n[0] + cx as usize;
                    for &j in &self.order[self.start[c]..self.start[c + 1]] {
                        f(j);
                    }
                }
            }
        }
    }
}

/// Per-grain results of [`overlap_forces`].
#[derive(Clone, Copy, Default)]
struct GrainForce {
    /// Net overlap force.
    f: Vec3,
    /// Force magnitude the grain exerts on the walls of each axis (both walls).
    wall: [f64; 3],
    /// Sum of the grain–grain overlaps of pairs (i, j > i), and their number.
    overlap: f64,
    pairs: u32,
}

/// Verlet neighbour list: for each grain, the grains within `r_i + r_j + skin` when it was built
/// (both directions, so each grain's force is computed independently, in parallel).
struct Neighbours {
    start: Vec<usize>,
    idx: Vec<usize>,
    /// Positions at build time.
    x0: Vec<Vec3>,
}

impl Neighbours {
    fn build(x: &[Vec3], r: &[f64], nd: usize, box_len: &Vec3, rmax: f64, skin: f64) -> Neighbours {
        let cells = Cells::build(x, nd, box_len, 2.0 * rmax + skin);
        let lists: Vec<Vec<usize>> = (0..x.len())
            .into_par_iter()
            .map(|i| {
                let mut l = Vec::new();
                cells.for_neighbours(&x[i], nd, box_len, |j| {
                    let reach = r[i] + r[j] + skin;
                    if j != i && (x[i] - x[j]).norm_squared() < reach * reach {
                        l.push(j);
                    }
                });
                l.sort_unstable();
                l
            })
            .collect();
        let mut start = Vec::with_capacity(x.len() + 1);
        start.push(0);
        let mut idx = Vec::new();
        for l in lists {
            idx.extend_from_slice(&l);
            start.push(idx.len());
        }
        Neighbours { start, idx, x0: x.to_vec() }
    }

    /// Whether some grain moved by more than half the skin since the build (then a pair may
    /// have come into contact unseen).
    fn stale(&self, x: &[Vec3], skin: f64) -> bool {
        let lim = 0.25 * skin * skin;
        x.par_iter().zip(self.x0.par_iter()).any(|(a, b)| (a - b).norm_squared() > lim)
    }
}

/// Net overlap force on every grain: `F_i = Σ_j δ_ij n_ji + walls`, `δ = r_i + r_j − d` (unit
/// stiffness; lengths in mean radii). The box is `[0, L]`.
fn overlap_forces(x: &[Vec3], r: &[f64], nd: usize, box_len: &Vec3, nb: &Neighbours, out: &mut [GrainForce]) {
    out.par_iter_mut().enumerate().for_each(|(i, gi)| {
        let mut g = GrainForce::default();
        let xi = x[i];
        for &j in &nb.idx[nb.start[i]..nb.start[i + 1]] {
            let d = xi - x[j];
            let d2 = d.norm_squared();
            let s = r[i] + r[j];
            if d2 < s * s && d2 > 0.0 {
                let dist = d2.sqrt();
                g.f += d * ((s - dist) / dist);
                if j > i {
                    g.overlap += s - dist;
                    g.pairs += 1;
                }
            }
        }
        for k in 0..nd {
            let lo = r[i] - xi[k];
            if lo > 0.0 {
                g.f[k] += lo;
                g.wall[k] += lo;
            }
            let hi = xi[k] + r[i] - box_len[k];
            if hi > 0.0 {
                g.f[k] -= hi;
                g.wall[k] += hi;
            }
        }
        *gi = g;
    });
}

/// Order-fixed sum (deterministic whatever the thread count).
fn det_sum(v: impl Iterator<Item = f64>) -> f64 {
    v.fold(0.0, |a, b| a + b)
}

/// Random radii and centres, then FIRE relaxation (Bitzek et al. 2006) of `½ Σ δ²`.
pub(crate) fn pack(p: &SynthParams, attempt: u64) -> Result<Packing, SynthError> {
    let nd = p.dim.n();
    let n = p.n_grains;
    let mut rng = ChaCha8Rng::seed_from_u64(p.seed);
    rng.set_stream(STREAM_PACKING + 16 * attempt);
    // Radii uniform in [rmin, rmax] with mean 1 (units of the mean radius).
    let rmin = 2.0 / (1.0 + p.polydispersity);
    let rmax = p.polydispersity * rmin;
    let r: Vec<f64> = (0..n).map(|_| rmin + (rmax - rmin) * rng.random::<f64>()).collect();
    let phi = p.packing_fraction.unwrap_or(match p.dim {
        Dim::Two => 0.85,
        Dim::Three => 0.65,
    });
    let solid: f64 = match p.dim {
        Dim::Two => r.iter().map(|r| std::f64::consts::PI * r * r).sum(),
        Dim::Three => r.iter().map(|r| 4.0 / 3.0 * std::f64::consts::PI * r * r * r).sum(),
    };
    let side = (solid / phi).powf(1.0 / nd as f64);
    if side < 2.0 * rmax {
        return Err(super::param("n_grains", format!("{n} grains make a box smaller than the largest grain")));
    }
    let mut box_len = Vec3::zeros();
    for k in 0..nd {
        box_len[k] = side;
    }
    let mut x: Vec<Vec3> = (0..n)
        .map(|i| {
            let mut c = Vec3::zeros();
            for k in 0..nd {
                c[k] = r[i] + (side - 2.0 * r[i]) * rng.random::<f64>();
            }
            c
        })
        .collect();

    // FIRE with unit masses and unit stiffness: the stable step is ~ 2/sqrt(Z), dt_max below it.
    let (dt_max, n_min, f_inc, f_dec, alpha0, f_alpha): (f64, usize, f64, f64, f64, f64) = (0.2, 5, 1.1, 0.5, 0.1, 0.99);
    let mut dt: f64 = 0.02;
    let mut alpha = alpha0;
    let mut since_neg = 0usize;
    let mut v = vec![Vec3::zeros(); n];
    let mut gf = vec![GrainForce::default(); n];
    let mut f = vec![Vec3::zeros(); n];
    // Target wall pressures ∝ |σ_kk|: the box's aspect ratio follows the wall pressures (at fixed
    // volume) until their ratios are those of the boundary stress, so that the relaxed packing is
    // itself an equilibrium under (a multiple of) σ; a frictionless network for σ then exists.
    let smax = (0..nd).map(|k| p.boundary_stress[(k, k)].abs()).fold(0.0, f64::max);
    let target: Vec<f64> = (0..nd).map(|k| p.boundary_stress[(k, k)].abs().max(1e-3 * smax)).collect();
    // Only frictionless exact networks need it: with friction the cone leaves ample room, and a
    // moving box slows the relaxation down (the barostat stops at 1 % or at half the steps).
    let mut anisotropic = smax > 0.0 && p.friction == 0.0 && p.admissibility == super::Admissibility::Exact;
    let baro_steps = p.relax_iterations / 2;
    let mut log_rho = [0.0f64; 3];
    let ftol = 1e-7;
    let mut iters = 0;
    let skin = 0.2 * rmin;
    let mut nb = Neighbours::build(&x, &r, nd, &box_len, rmax, skin);
    for _ in 0..p.relax_iterations {
        iters += 1;
        if nb.stale(&x, skin) {
            nb = Neighbours::build(&x, &r, nd, &box_len, rmax, skin);
        }
        overlap_forces(&x, &r, nd, &box_len, &nb, &mut gf);
        f.iter_mut().zip(&gf).for_each(|(f, g)| *f = g.f);
        let fmax = f.iter().map(|f| f.norm()).fold(0.0, f64::max);
        // Wall pressure of each axis relative to its target, in logarithms.
        let mut balanced = true;
        let mut walls_loaded = true;
        if anisotropic {
            for k in 0..nd {
                let w = det_sum(gf.iter().map(|g| g.wall[k]));
                let area: f64 = (0..nd).filter(|&q| q != k).map(|q| box_len[q]).product();
                walls_loaded &= w > 0.0;
                log_rho[k] = (w / (2.0 * area) / target[k]).max(1e-300).ln();
            }
            let mean = log_rho[..nd].iter().sum::<f64>() / nd as f64;
            for v in log_rho[..nd].iter_mut() {
                *v -= mean;
            }
            balanced = walls_loaded && log_rho[..nd].iter().all(|v| v.abs() < 0.01);
            if balanced || iters > baro_steps {
                anisotropic = false;
            }
        }
        // Converged when every net force is below 1e-7 mean radii, or below 1e-3 of the mean
        // overlap, or the mean net force below 1 % of it: the network's forces come from the
        // network solve, not from the overlaps, so the geometry only needs small overlaps; large
        // packings keep creeping by small rearrangements long after that (10⁴ grains: 1 % at
        // ~3·10³ steps, still not 0.1 % everywhere at 2·10⁴).
        let ov = det_sum(gf.iter().map(|g| g.overlap));
        let np = gf.iter().map(|g| g.pairs as usize).sum::<usize>().max(1);
        let mean_ov = ov / np as f64;
        let fmean = det_sum(f.iter().map(|f| f.norm())) / n as f64;
        if (fmax < ftol || fmax < 1e-3 * mean_ov || fmean < 1e-2 * mean_ov) && balanced {
            break;
        }
        if anisotropic && walls_loaded {
            // d ln L_k = κ (ln ρ_k − mean): a relative length change ε moves the overlaps by
            // ~ε L, i.e. the pressure by ~ε L/δ̄, so the gain is scaled by δ̄/L to stay stable (and kept low, so the box stays near cubic: a
            // frictionless packing yields before it reaches a large stress ratio; the extra contacts
            // within gap_tol give the cone program the rest).
            let mean_ov = mean_ov.max(1e-6);
            for k in 0..nd {
                let step = (0.03 * mean_ov / box_len[k] * log_rho[k]).clamp(-1e-4, 1e-4);
                let factor = step.exp();
                box_len[k] *= factor;
                x.par_iter_mut().for_each(|x| x[k] *= factor);
            }
        }
        let power = det_sum(f.iter().zip(&v).map(|(f, v)| f.dot(v)));
        if power > 0.0 {
            let vn = det_sum(v.iter().map(|v| v.norm_squared())).sqrt();
            let fnorm = det_sum(f.iter().map(|f| f.norm_squared())).sqrt();
            let mix = alpha * vn / fnorm;
            v.par_iter_mut().zip(f.par_iter()).for_each(|(v, f)| *v = *v * (1.0 - alpha) + f * mix);
            since_neg += 1;
            if since_neg > n_min {
                dt = (dt * f_inc).min(dt_max);
                alpha *= f_alpha;
            }
        } else {
            v.iter_mut().for_each(|v| *v = Vec3::zeros());
            dt *= f_dec;
            alpha = alpha0;
            since_neg = 0;
        }
        // Semi-implicit Euler; a step never moves a grain by more than 0.1 radius (the first
        // steps, from random centres, have huge overlaps).
        let max_step = 0.1 * rmin;
        x.par_iter_mut().zip(v.par_iter_mut()).zip(f.par_iter()).for_each(|((x, v), f)| {
            *v += f * dt;
            let mut dx = *v * dt;
            let l = dx.norm();
            if l > max_step {
                dx *= max_step / l;
                *v *= max_step / l;
            }
            *x += dx;
        });
    }
    let s = p.mean_radius;
    Ok(Packing {
        centres: x.iter().map(|c| c * s).collect(),
        radii: r.iter().map(|r| r * s).collect(),
        lo: Vec3::zeros(),
        hi: box_len * s,
    })
}

/// Contacts of a packing: grain pairs with `d < (r_a + r_b)(1 + gap_tol)` (a = lower index) and
/// grains within `r (1 + gap_tol)` of a wall. Ordered by grain a, then partner (grains first, in
/// index order, then walls), so the output is deterministic.
pub(crate) fn detect_contacts(dim: Dim, p: &Packing, gap_tol: f64) -> Vec<GeoContact> {
    let nd = dim.n();
    let n = p.radii.len();
    let rmax = p.radii.iter().copied().fold(0.0, f64::max);
    let box_len = p.hi - p.lo;
    let local: Vec<Vec3> = p.centres.iter().map(|c| c - p.lo).collect();
    let cells = Cells::build(&local, nd, &box_len, 2.0 * rmax * (1.0 + gap_tol));
    let per_grain: Vec<Vec<GeoContact>> = (0..n)
        .into_par_iter()
        .map(|i| {
            let mut out = Vec::new();
            let xi = p.centres[i];
            let ri = p.radii[i];
            let mut partners = Vec::new();
            cells.for_neighbours(&local[i], nd, &box_len, |j| {
                if j > i {
                    let d = p.centres[j] - xi;
                    let reach = (ri + p.radii[j]) * (1.0 + gap_tol);
                    if d.norm_squared() < reach * reach {
                        partners.push(j);
                    }
                }
            });
            partners.sort_unstable();
            for j in partners {
                let d = p.centres[j] - xi;
                let dist = d.norm();
                let normal = d / dist;
                let point = xi + d * (ri / (ri + p.radii[j]));
                out.push(GeoContact { a: i, b: Side::Grain(j), point, normal });
            }
            for k in 0..nd {
                for (w, upper) in [(2 * k, false), (2 * k + 1, true)] {
                    let gap = if upper { p.hi[k] - xi[k] } else { xi[k] - p.lo[k] };
                    if gap < ri * (1.0 + gap_tol) {
                        let mut normal = Vec3::zeros();
                        normal[k] = if upper { 1.0 } else { -1.0 };
                        let mut point = xi;
                        point[k] = if upper { p.hi[k] } else { p.lo[k] };
                        out.push(GeoContact { a: i, b: Side::Wall(w), point, normal });
                    }
                }
            }
            out
        })
        .collect();
    per_grain.into_iter().flatten().collect()
}
