//! Analytic phantoms: voxelised packings of slightly overlapping spheres whose grain volumes,
//! centroids, contact points, normals and areas are known exactly, for tests, benchmarks and the
//! solver's end-to-end checks.
//!
//! A voxel belongs to the sphere, among those containing its centre, with the smallest power
//! `|x − c|² − R²`. Two overlapping spheres are then separated by their radical plane, which
//! contains their circle of intersection: the grains are the spheres minus caps, their contact is
//! the disc of that circle (centre, normal and area in closed form, [`truth`]).
//!
//! Spheres that only touch share a voxel face by chance of the grid; [`voxelise_bridged`] also
//! fills the neck between them (voxels within a given distance of two surfaces), as partial
//! volume does in a scan, so that every touching pair is a contact (used by the phantom → solver
//! test, `tests/phantom_solve.rs`).

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::source::{Label, LabelVolume};
use crate::tensor::Vec3;

/// A sphere of the phantom, in voxel-index units (`x = i`, `y = j`, `z = k`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sphere {
    /// Its label (> 0).
    pub label: u32,
    /// Centre, voxel units.
    pub centre: Vec3,
    /// Radius, voxels.
    pub radius: f64,
}

/// The exact grain of a phantom: a sphere minus the caps cut off by its contacts' radical planes
/// (caps assumed disjoint, true for small overlaps).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrueGrain {
    /// Label.
    pub label: u32,
    /// Volume, voxels³.
    pub volume: f64,
    /// Centroid, voxel units.
    pub centroid: Vec3,
}

/// The exact contact of two overlapping spheres `a < b`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrueContact {
    /// Smaller label.
    pub a: u32,
    /// Larger label.
    pub b: u32,
    /// Centre of the intersection disc, voxel units.
    pub point: Vec3,
    /// Unit normal from a to b, `(c_b − c_a)/d`.
    pub normal: Vec3,
    /// Disc area `π ρ²`, voxels².
    pub area: f64,
    /// Overlap `R_a + R_b − d`, voxels.
    pub overlap: f64,
}

/// For spheres `a`, `b` at distance `d < R_a + R_b`: the radical plane lies at
/// `x_a = (d² + R_a² − R_b²)/(2d)` from `c_a` along `n = (c_b − c_a)/d`; the disc radius is
/// `ρ² = R_a² − x_a²`.
pub fn contact_of(a: &Sphere, b: &Sphere) -> Option<TrueContact> {
    let dv = b.centre - a.centre;
    let d = dv.norm();
    if d >= a.radius + b.radius || d == 0.0 {
        return None;
    }
    let n = dv / d;
    let xa = (d * d + a.radius * a.radius - b.radius * b.radius) / (2.0 * d);
    let rho2 = a.radius * a.radius - xa * xa;
    let (a_, b_, n_) = if a.label < b.label { (a.label, b.label, n) } else { (b.label, a.label, -n) };
    Some(TrueContact { a: a_, b: b_, point: a.centre + n * xa, normal: n_, area: std::f64::consts::PI * rho2.max(0.0), overlap: a.radius + b.radius - d })
}

/// Exact grains and contacts of a sphere packing (cap volume `π t²(3R − t)/3`, cap centroid at
/// `3(2R − t)²/(4(3R − t))` from the centre, `t` the cap height).
pub fn truth(spheres: &[Sphere]) -> (Vec<TrueGrain>, Vec<TrueContact>) {
    let mut contacts = Vec::new();
    let mut grains: Vec<TrueGrain> = Vec::new();
    let mut caps: Vec<Vec<(f64, Vec3)>> = vec![Vec::new(); spheres.len()];
    for i in 0..spheres.len() {
        for j in i + 1..spheres.len() {
            if let Some(c) = contact_of(&spheres[i], &spheres[j]) {
                // Cap of i beyond the plane, and of j.
                for (s, o) in [(i, j), (j, i)] {
                    let (ss, so) = (&spheres[s], &spheres[o]);
                    let dv = so.centre - ss.centre;
                    let d = dv.norm();
                    let x = (d * d + ss.radius * ss.radius - so.radius * so.radius) / (2.0 * d);
                    let t = ss.radius - x;
                    let r = ss.radius;
                    let v = std::f64::consts::PI * t * t * (3.0 * r - t) / 3.0;
                    let z = 3.0 * (2.0 * r - t).powi(2) / (4.0 * (3.0 * r - t));
                    caps[s].push((v, ss.centre + dv / d * z));
                }
                contacts.push(c);
            }
        }
    }
    for (s, sp) in spheres.iter().enumerate() {
        let v0 = 4.0 / 3.0 * std::f64::consts::PI * sp.radius.powi(3);
        let mut v = v0;
        let mut m = sp.centre * v0;
        for (vc, cc) in &caps[s] {
            v -= vc;
            m -= cc * *vc;
        }
        grains.push(TrueGrain { label: sp.label, volume: v, centroid: m / v });
    }
    grains.sort_by_key(|g| g.label);
    contacts.sort_by_key(|c| (c.a, c.b));
    (grains, contacts)
}

/// Voxelises slice `k` of a phantom of `ny × nx` voxels: `spheres` is any superset of the spheres
/// crossing the slice.
pub fn slice<T: Label + TryFrom<u32>>(spheres: &[Sphere], k: usize, ny: usize, nx: usize) -> Vec<T> {
    slice_bridged(spheres, k, ny, nx, 0.0)
}

/// As [`slice()`], and a voxel whose centre lies within `bridge` voxels of the surfaces of two or
/// more spheres (outside all of them) is solid too, labelled by the same smallest-power rule.
///
/// This is the neck that partial-volume blurring fills between touching grains in a CT image:
/// without it two spheres that touch at a point (or overlap by much less than a voxel) share no
/// voxel face, and their contact is lost. With `bridge = 0.5` a voxel half inside each of two
/// grains is solid. The interface between the two grains stays on their radical plane (the
/// tangent plane of touching spheres), so contact points and normals are not biased; each grain
/// gains the half of the neck on its side, about `π (6R + 4 bridge) bridge² / 6` voxels per
/// contact for equal radii `R`: 0.3 % of the volume of a sphere of `R = 8` voxels. Pairs closer
/// than `2 bridge` voxels without touching become contacts too (they carry no force).
pub fn slice_bridged<T: Label + TryFrom<u32>>(spheres: &[Sphere], k: usize, ny: usize, nx: usize, bridge: f64) -> Vec<T> {
    let bridge = bridge.max(0.0);
    let mut lab = vec![T::default(); ny * nx];
    let mut pow = vec![f64::INFINITY; ny * nx];
    // Per voxel: inside an undilated sphere (bit 0), number of dilated spheres containing it
    // (saturating, from bit 1): a bridged voxel needs two.
    let mut cover = if bridge > 0.0 { vec![0u8; ny * nx] } else { Vec::new() };
    let z = k as f64;
    for s in spheres {
        let rd = s.radius + bridge;
        let dz = z - s.centre.z;
        let r2 = rd * rd - dz * dz;
        if r2 < 0.0 {
            continue;
        }
        let Ok(l) = T::try_from(s.label) else { continue };
        let ry = r2.sqrt();
        let j0 = (s.centre.y - ry).ceil().max(0.0) as usize;
        let j1 = (s.centre.y + ry).floor().min(ny as f64 - 1.0);
        if j1 < 0.0 {
            continue;
        }
        for j in j0..=j1 as usize {
            let dy = j as f64 - s.centre.y;
            let w2 = r2 - dy * dy;
            if w2 < 0.0 {
                continue;
            }
            let w = w2.sqrt();
            let i0 = (s.centre.x - w).ceil().max(0.0) as usize;
            let i1 = (s.centre.x + w).floor().min(nx as f64 - 1.0);
            if i1 < 0.0 {
                continue;
            }
            for i in i0..=i1 as usize {
                let dx = i as f64 - s.centre.x;
                let d2 = dx * dx + dy * dy + dz * dz;
                let p = d2 - s.radius * s.radius;
                let idx = j * nx + i;
                if bridge > 0.0 {
                    let c = &mut cover[idx];
                    *c = c.saturating_add(2) | (p <= 0.0) as u8;
                }
                if p < pow[idx] {
                    pow[idx] = p;
                    lab[idx] = l;
                }
            }
        }
    }
    if bridge > 0.0 {
        // Keep voxels inside a sphere, or in the dilations of at least two.
        for (l, c) in lab.iter_mut().zip(&cover) {
            if c & 1 == 0 && *c < 4 {
                *l = T::default();
            }
        }
    }
    lab
}

/// The whole phantom in memory, `[nz, ny, nx]`.
pub fn voxelise<T: Label + TryFrom<u32>>(spheres: &[Sphere], shape: [usize; 3]) -> LabelVolume<T> {
    voxelise_bridged(spheres, shape, 0.0)
}

/// The whole phantom in memory with the necks of [`slice_bridged`] filled.
pub fn voxelise_bridged<T: Label + TryFrom<u32>>(spheres: &[Sphere], shape: [usize; 3], bridge: f64) -> LabelVolume<T> {
    let [nz, ny, nx] = shape;
    let mut data = Vec::with_capacity(nz * ny * nx);
    let by = buckets_reaching(spheres, nz, bridge.max(0.0));
    for (k, b) in by.iter().enumerate() {
        data.extend(slice_bridged::<T>(b, k, ny, nx, bridge));
    }
    LabelVolume { shape, data }
}

/// The spheres crossing each z-slice.
pub fn buckets(spheres: &[Sphere], nz: usize) -> Vec<Vec<Sphere>> {
    buckets_reaching(spheres, nz, 0.0)
}

/// The spheres whose dilation by `extra` voxels crosses each z-slice.
fn buckets_reaching(spheres: &[Sphere], nz: usize, extra: f64) -> Vec<Vec<Sphere>> {
    let mut by = vec![Vec::new(); nz];
    for s in spheres {
        let r = s.radius + extra;
        let k0 = (s.centre.z - r).ceil().max(0.0) as usize;
        let k1 = (s.centre.z + r).floor();
        if k1 < 0.0 {
            continue;
        }
        for b in by.iter_mut().take((k1 as usize).min(nz.saturating_sub(1)) + 1).skip(k0) {
            b.push(*s);
        }
    }
    by
}

/// Writes the phantom as a multi-page 16-bit TIFF, one page per z-slice, generating one slice at
/// a time (so a 512³ phantom needs no 512³ buffer).
pub fn write_tiff_u16(path: &std::path::Path, spheres: &[Sphere], shape: [usize; 3]) -> Result<(), String> {
    write_tiff_u16_bridged(path, spheres, shape, 0.0)
}

/// As [`write_tiff_u16`], with the necks of [`slice_bridged`] filled.
pub fn write_tiff_u16_bridged(path: &std::path::Path, spheres: &[Sphere], shape: [usize; 3], bridge: f64) -> Result<(), String> {
    let [nz, ny, nx] = shape;
    let f = std::fs::File::create(path).map_err(|e| format!("{}: {e}", path.display()))?;
    let mut enc = tiff::encoder::TiffEncoder::new(std::io::BufWriter::new(f)).map_err(|e| e.to_string())?;
    let by = buckets_reaching(spheres, nz, bridge.max(0.0));
    for (k, b) in by.iter().enumerate() {
        let s = slice_bridged::<u16>(b, k, ny, nx, bridge);
        enc.write_image::<tiff::encoder::colortype::Gray16>(nx as u32, ny as u32, &s).map_err(|e| e.to_string())?;
    }
    Ok(())
}

/// Two spheres of radii `r1`, `r2` overlapping by `overlap`, along the unit direction `dir`,
/// centred in a cube of `n` voxels (`centre` shifts them, to place them off the voxel grid).
pub fn two_spheres(n: usize, r1: f64, r2: f64, overlap: f64, dir: Vec3, shift: Vec3) -> Vec<Sphere> {
    let d = r1 + r2 - overlap;
    let u = dir.normalize();
    let mid = Vec3::repeat((n as f64 - 1.0) / 2.0) + shift;
    let c1 = mid - u * (d * r1 / (r1 + r2));
    vec![Sphere { label: 1, centre: c1, radius: r1 }, Sphere { label: 2, centre: c1 + u * d, radius: r2 }]
}

/// A cubic lattice of `m³` equal spheres of radius `r`, spacing `2r − overlap`, starting at
/// `start` (voxel units), labels from 1 in x-fastest order.
pub fn cubic_lattice(m: usize, r: f64, overlap: f64, start: Vec3) -> Vec<Sphere> {
    let a = 2.0 * r - overlap;
    let mut out = Vec::with_capacity(m * m * m);
    for z in 0..m {
        for y in 0..m {
            for x in 0..m {
                out.push(Sphere { label: out.len() as u32 + 1, centre: start + Vec3::new(x as f64, y as f64, z as f64) * a, radius: r });
            }
        }
    }
    out
}

/// A jittered cubic lattice of `m³` spheres (radius `r (1 ± poly)`, centres moved by up to
/// `jitter` voxels) in a box of side `m · a` voxels, `a` the spacing: for the benchmark.
pub fn jittered_lattice(m: usize, a: f64, r: f64, poly: f64, jitter: f64, seed: u64) -> Vec<Sphere> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut out = Vec::with_capacity(m * m * m);
    for z in 0..m {
        for y in 0..m {
            for x in 0..m {
                let c = Vec3::new(x as f64 + 0.5, y as f64 + 0.5, z as f64 + 0.5) * a - Vec3::repeat(0.5);
                let j = Vec3::new(rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0)) * jitter;
                let rr = r * (1.0 + poly * rng.random_range(-1.0..1.0));
                out.push(Sphere { label: out.len() as u32 + 1, centre: c + j, radius: rr });
            }
        }
    }
    out
}

/// A random dense packing of `n` spheres of radius `r (1 ± poly)` in a cube of side `l` voxels,
/// relaxed by pairwise repulsion until no overlap exceeds `max_overlap · r`: at a solid fraction
/// near jamming (≳ 0.55) a disordered packing with many contacts of all orientations. Spheres stay at least `r_max + 1` voxels from
/// the cube's faces (none is cut). Deterministic for a `seed`.
pub fn random_packing(n: usize, r: f64, poly: f64, l: f64, max_overlap: f64, seed: u64) -> Vec<Sphere> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let rmax = r * (1.0 + poly);
    let (lo, hi) = (rmax + 1.0, l - rmax - 2.0);
    let mut s: Vec<Sphere> = (0..n)
        .map(|i| Sphere {
            label: i as u32 + 1,
            centre: Vec3::new(rng.random_range(lo..hi), rng.random_range(lo..hi), rng.random_range(lo..hi)),
            radius: r * (1.0 + poly * rng.random_range(-1.0..1.0)),
        })
        .collect();
    // Repulsion towards overlaps of about max_overlap/2 (soft spheres, Jacobi steps).
    let target = 0.5 * max_overlap * r;
    for _ in 0..400 {
        let mut moves = vec![Vec3::zeros(); n];
        let mut worst: f64 = 0.0;
        for i in 0..n {
            for j in i + 1..n {
                let dv = s[j].centre - s[i].centre;
                let d = dv.norm().max(1e-9);
                let ov = s[i].radius + s[j].radius - d;
                if ov > target {
                    worst = worst.max(ov);
                    let push = dv / d * (0.5 * (ov - target));
                    moves[i] -= push;
                    moves[j] += push;
                }
            }
        }
        for (sp, m) in s.iter_mut().zip(&moves) {
            sp.centre += m;
            for d in 0..3 {
                sp.centre[d] = sp.centre[d].clamp(lo, hi);
            }
        }
        if worst <= max_overlap * r {
            break;
        }
    }
    s
}
