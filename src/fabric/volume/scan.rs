//! The two streaming passes over a label volume.
//!
//! Pass 1 ([`scan_pass1`]) visits each z-slice once, with the next slice for the faces between
//! them, and accumulates per label the voxel count, first and second moments of the voxel indices
//! and the bounding box; per pair of face-adjacent labels the number of shared faces, the sum of
//! their centres and of their oriented normals; per label and face of the imaged domain the faces
//! it has there. Pass 2 ([`scan_pass2`]) re-reads the volume and, for each contact, counts and sums
//! the voxels of each of the two grains inside a ball around the contact point (the normal
//! estimate of `super::normal_from_balls`).
//!
//! Every sum is an integer (voxel indices, face centres in half-voxel units), so the reduction
//! over threads is exact and the result does not depend on the thread count or the order in which
//! slabs are merged. Slices are read by one thread and processed in slabs of several slices by the
//! rayon pool; at most two slabs are held at once.

use std::collections::HashMap;
use std::hash::{BuildHasherDefault, Hasher};

use rayon::prelude::*;

use super::source::{Label, SliceReader};
use crate::error::InputError;

/// A fast hasher for integer keys (Fibonacci multiplicative hashing): the keys are labels, not
/// attacker-controlled.
#[derive(Default, Clone, Copy)]
pub struct IntHasher(u64);

impl Hasher for IntHasher {
    fn finish(&self) -> u64 {
        self.0
    }
    fn write(&mut self, bytes: &[u8]) {
        for &b in bytes {
            self.0 = (self.0.rotate_left(8) ^ b as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15);
        }
    }
    fn write_u32(&mut self, v: u32) {
        self.write_u64(v as u64);
    }
    fn write_u64(&mut self, v: u64) {
        self.0 = (self.0 ^ v).wrapping_mul(0x9E37_79B9_7F4A_7C15).rotate_left(29);
    }
    fn write_u8(&mut self, v: u8) {
        self.write_u64(v as u64);
    }
    fn write_usize(&mut self, v: usize) {
        self.write_u64(v as u64);
    }
}

/// A hash map keyed by integers.
pub type IntMap<K, V> = HashMap<K, V, BuildHasherDefault<IntHasher>>;

/// Per-label sums over its voxels `(i, j, k)` (x, y, z indices).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct GrainSums {
    /// Number of voxels.
    pub n: u64,
    /// `Σ i, Σ j, Σ k`.
    pub s: [u64; 3],
    /// `Σ i², Σ j², Σ k², Σ jk, Σ ik, Σ ij`.
    pub ss: [u64; 6],
    /// Smallest `i, j, k`.
    pub min: [u32; 3],
    /// Largest `i, j, k`.
    pub max: [u32; 3],
}

impl Default for GrainSums {
    fn default() -> Self {
        GrainSums { n: 0, s: [0; 3], ss: [0; 6], min: [u32::MAX; 3], max: [0; 3] }
    }
}

impl GrainSums {
    fn merge(&mut self, o: &GrainSums) {
        self.n += o.n;
        for a in 0..3 {
            self.s[a] += o.s[a];
            self.min[a] = self.min[a].min(o.min[a]);
            self.max[a] = self.max[a].max(o.max[a]);
        }
        for a in 0..6 {
            self.ss[a] += o.ss[a];
        }
    }

    /// Adds the run of `len` voxels `i0 .. i0+len` of row `j` of slice `k`.
    #[inline]
    fn add_run(&mut self, i0: u64, len: u64, j: u64, k: u64) {
        let i1 = i0 + len - 1;
        // Σ_{i=i0}^{i1} i and Σ i², closed forms.
        let si = (i0 + i1) * len / 2;
        let sii = sum_sq(i1) - if i0 > 0 { sum_sq(i0 - 1) } else { 0 };
        self.n += len;
        self.s[0] += si;
        self.s[1] += len * j;
        self.s[2] += len * k;
        self.ss[0] += sii;
        self.ss[1] += len * j * j;
        self.ss[2] += len * k * k;
        self.ss[3] += len * j * k;
        self.ss[4] += si * k;
        self.ss[5] += si * j;
        self.min[0] = self.min[0].min(i0 as u32);
        self.max[0] = self.max[0].max(i1 as u32);
        self.min[1] = self.min[1].min(j as u32);
        self.max[1] = self.max[1].max(j as u32);
        self.min[2] = self.min[2].min(k as u32);
        self.max[2] = self.max[2].max(k as u32);
    }
}

/// `Σ_{i=0}^{n} i² = n(n+1)(2n+1)/6`.
#[inline]
fn sum_sq(n: u64) -> u64 {
    n * (n + 1) * (2 * n + 1) / 6
}

/// Sums over the voxel faces shared by two labels `a < b`: count, `Σ 2·centre` (half-voxel
/// units, so integer) and `Σ` of the face normals oriented from `a` to `b`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct PairSums {
    /// Number of shared faces.
    pub n: u64,
    /// `Σ 2 (x, y, z)` of the face centres, voxel-index units.
    pub s2: [i64; 3],
    /// `Σ` oriented unit normals (from a to b), per axis.
    pub o: [i64; 3],
}

impl PairSums {
    fn merge(&mut self, o: &PairSums) {
        self.n += o.n;
        for a in 0..3 {
            self.s2[a] += o.s2[a];
            self.o[a] += o.o[a];
        }
    }
}

/// Faces of the imaged domain: `xmin, xmax, ymin, ymax, zmin, zmax` = 0..6.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct FaceSums {
    /// Number of voxel faces of the label on that domain face.
    pub n: u64,
    /// `Σ 2 (x, y, z)` of their centres.
    pub s2: [i64; 3],
}

/// The result of pass 1.
#[derive(Debug, Default, Clone)]
pub struct Pass1 {
    /// Per label (0 excluded).
    pub grains: IntMap<u32, GrainSums>,
    /// Per pair `(a << 32) | b`, `a < b`, both non-zero.
    pub pairs: IntMap<u64, PairSums>,
    /// Per `(label << 3) | face`.
    pub faces: IntMap<u64, FaceSums>,
}

impl Pass1 {
    fn merge(mut self, o: Pass1) -> Pass1 {
        for (k, v) in o.grains {
            self.grains.entry(k).or_default().merge(&v);
        }
        for (k, v) in o.pairs {
            self.pairs.entry(k).or_default().merge(&v);
        }
        for (k, v) in o.faces {
            let e = self.faces.entry(k).or_default();
            e.n += v.n;
            for a in 0..3 {
                e.s2[a] += v.s2[a];
            }
        }
        self
    }

    #[inline]
    fn pair_face(&mut self, lo_side: u32, hi_side: u32, axis: usize, c2: [i64; 3]) {
        // lo_side is at the smaller coordinate along `axis`; the normal from it to hi_side is +axis.
        let (a, b, sign) = if lo_side < hi_side { (lo_side, hi_side, 1) } else { (hi_side, lo_side, -1) };
        let e = self.pairs.entry(((a as u64) << 32) | b as u64).or_default();
        e.n += 1;
        for (s, c) in e.s2.iter_mut().zip(c2) {
            *s += c;
        }
        e.o[axis] += sign;
    }

    #[inline]
    fn domain_face(&mut self, label: u32, face: u8, len: u64, c2: [i64; 3], run_axis: usize) {
        // `len` faces starting at c2, consecutive along `run_axis` (2 half-units apart).
        let e = self.faces.entry(((label as u64) << 3) | face as u64).or_default();
        e.n += len;
        for (s, c) in e.s2.iter_mut().zip(c2) {
            *s += c * len as i64;
        }
        let l = len as i64;
        e.s2[run_axis] += l * (l - 1); // Σ_{t<l} 2t
    }
}

/// Pass 1 on slice `k` (`cur`), with `next` = slice `k + 1` if there is one.
pub fn scan_slice<T: Label>(cur: &[T], next: Option<&[T]>, k: usize, shape: [usize; 3], acc: &mut Pass1) {
    let [nz, ny, nx] = shape;
    let (k64, k2) = (k as u64, 2 * k as i64);
    let zero = T::default();
    for j in 0..ny {
        let row = &cur[j * nx..(j + 1) * nx];
        let j64 = j as u64;
        let j2 = 2 * j as i64;
        // Runs along x: voxel sums, x-faces between runs, and the domain faces.
        let mut i0 = 0usize;
        while i0 < nx {
            let l = row[i0];
            let mut i1 = i0 + 1;
            // Skip whole blocks of 16 equal labels with a branch-free test, then finish singly.
            while i1 + 16 <= nx && row[i1..i1 + 16].iter().fold(true, |e, &x| e & (x == l)) {
                i1 += 16;
            }
            while i1 < nx && row[i1] == l {
                i1 += 1;
            }
            if l != zero {
                let lab = l.get();
                let len = (i1 - i0) as u64;
                acc.grains.entry(lab).or_default().add_run(i0 as u64, len, j64, k64);
                if i0 == 0 {
                    acc.domain_face(lab, 0, 1, [-1, j2, k2], 0);
                }
                if i1 == nx {
                    acc.domain_face(lab, 1, 1, [2 * nx as i64 - 1, j2, k2], 0);
                }
                if j == 0 {
                    acc.domain_face(lab, 2, len, [2 * i0 as i64, -1, k2], 0);
                }
                if j == ny - 1 {
                    acc.domain_face(lab, 3, len, [2 * i0 as i64, 2 * ny as i64 - 1, k2], 0);
                }
                if k == 0 {
                    acc.domain_face(lab, 4, len, [2 * i0 as i64, j2, -1], 0);
                }
                if k == nz - 1 {
                    acc.domain_face(lab, 5, len, [2 * i0 as i64, j2, 2 * nz as i64 - 1], 0);
                }
                if i1 < nx && row[i1] != zero {
                    acc.pair_face(lab, row[i1].get(), 0, [2 * i1 as i64 - 1, j2, k2]);
                }
            }
            i0 = i1;
        }
        // y-faces between rows j and j + 1.
        if j + 1 < ny {
            let up = &cur[(j + 1) * nx..(j + 2) * nx];
            cross_faces(row, up, 1, j2 + 1, k2, acc);
        }
    }
    // z-faces between slices k and k + 1.
    if let Some(nxt) = next {
        for j in 0..ny {
            let r0 = &cur[j * nx..(j + 1) * nx];
            let r1 = &nxt[j * nx..(j + 1) * nx];
            cross_faces(r0, r1, 2, 2 * j as i64, k2 + 1, acc);
        }
    }
}

/// Faces between two parallel rows `r0` (lower along `axis`) and `r1`; `c1`, `c2` are the
/// half-unit coordinates of the faces along the other two axes (y then z).
#[inline]
fn cross_faces<T: Label>(r0: &[T], r1: &[T], axis: usize, cy: i64, cz: i64, acc: &mut Pass1) {
    let zero = T::default();
    // Faces between two different grains are rare (most neighbours are equal, or one is pore):
    // test blocks of 32 without branches (the compiler vectorises this), then look closer.
    const B: usize = 32;
    for (c, (b0, b1)) in r0.chunks(B).zip(r1.chunks(B)).enumerate() {
        let hit = b0.iter().zip(b1).fold(false, |h, (&a, &b)| h | ((a != b) & (a != zero) & (b != zero)));
        if !hit {
            continue;
        }
        for (t, (&a, &b)) in b0.iter().zip(b1).enumerate() {
            if a != b && a != zero && b != zero {
                acc.pair_face(a.get(), b.get(), axis, [2 * (c * B + t) as i64, cy, cz]);
            }
        }
    }
}

/// Reads slices on a separate thread and hands out slabs `[first, first + len)` with the slice
/// after the slab (if any) for the faces between slabs.
fn for_each_slab<T: Label>(
    reader: &mut dyn SliceReader<T>,
    slab: usize,
    mut f: impl FnMut(usize, &[Vec<T>], Option<&Vec<T>>),
) -> Result<(), InputError> {
    let [nz, ny, nx] = reader.shape();
    let slab = slab.max(1);
    let file = reader.file().to_path_buf();
    std::thread::scope(|scope| -> Result<(), InputError> {
        let (tx, rx) = std::sync::mpsc::sync_channel::<Result<Vec<T>, InputError>>(slab);
        let producer = scope.spawn(move || {
            for _ in 0..nz {
                match reader.next_slice() {
                    Ok(Some(s)) => {
                        if tx.send(Ok(s)).is_err() {
                            return;
                        }
                    }
                    Ok(None) => {
                        let _ = tx.send(Err(InputError::new(
                            crate::error::InputErrorKind::Format,
                            reader.file(),
                            "the volume ended before its declared number of z-slices (truncated file?)",
                        )));
                        return;
                    }
                    Err(e) => {
                        let _ = tx.send(Err(e));
                        return;
                    }
                }
            }
        });
        let mut buf: Vec<Vec<T>> = Vec::with_capacity(slab + 1);
        let mut first = 0usize;
        let mut received = 0usize;
        let mut result = Ok(());
        while first < nz {
            while buf.len() < slab + 1 && received < nz {
                match rx.recv() {
                    Ok(Ok(s)) => {
                        if s.len() != ny * nx {
                            result = Err(InputError::new(crate::error::InputErrorKind::Format, &file, format!("z-slice {received} has {} voxels, expected {}", s.len(), ny * nx)));
                            break;
                        }
                        buf.push(s);
                        received += 1;
                    }
                    Ok(Err(e)) => {
                        result = Err(e);
                        break;
                    }
                    Err(_) => {
                        result = Err(InputError::new(crate::error::InputErrorKind::Io, &file, "the reading thread stopped"));
                        break;
                    }
                }
            }
            if result.is_err() {
                break;
            }
            let len = buf.len().min(slab).min(nz - first);
            f(first, &buf[..len], buf.get(len));
            buf.drain(..len);
            first += len;
        }
        drop(rx);
        let _ = producer.join();
        result
    })
}

/// Pass 1 over the whole volume; `progress(done_slices)` after each slab.
pub fn scan_pass1<T: Label>(reader: &mut dyn SliceReader<T>, slab: usize, progress: &mut dyn FnMut(usize)) -> Result<Pass1, InputError> {
    let shape = reader.shape();
    let mut total = Pass1::default();
    for_each_slab(reader, slab, |first, slices, after| {
        let part = (0..slices.len())
            .into_par_iter()
            .map(|t| {
                let mut acc = Pass1::default();
                let next = if t + 1 < slices.len() { Some(slices[t + 1].as_slice()) } else { after.map(|v| v.as_slice()) };
                scan_slice(&slices[t], next, first + t, shape, &mut acc);
                acc
            })
            .reduce(Pass1::default, Pass1::merge);
        total = std::mem::take(&mut total).merge(part);
        progress(first + slices.len());
    })?;
    Ok(total)
}

/// A ball around a contact point, and the two labels whose voxels inside it are counted.
#[derive(Debug, Clone, Copy)]
pub struct Ball {
    /// Centre, voxel-index units `(i, j, k)`.
    pub centre: [f64; 3],
    /// Radius, voxels.
    pub radius: f64,
    /// The two labels.
    pub labels: [u32; 2],
}

/// Counts and index sums of each label's voxels inside a [`Ball`].
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct BallSums {
    /// Voxels of `labels[0]`, `labels[1]`.
    pub n: [u64; 2],
    /// `Σ (i, j, k)` of each.
    pub s: [[u64; 3]; 2],
}

/// Pass 2: for every ball, the count and sum of the voxels of each of its two labels whose
/// centres lie inside it (`|x − c| ≤ r`).
pub fn scan_pass2<T: Label>(reader: &mut dyn SliceReader<T>, balls: &[Ball], slab: usize, progress: &mut dyn FnMut(usize)) -> Result<Vec<BallSums>, InputError> {
    let [nz, ny, nx] = reader.shape();
    // The balls that cross each slice.
    let mut by_slice: Vec<Vec<u32>> = vec![Vec::new(); nz];
    for (bi, b) in balls.iter().enumerate() {
        let k0 = (b.centre[2] - b.radius).ceil().max(0.0) as usize;
        let k1 = (b.centre[2] + b.radius).floor();
        if k1 < 0.0 {
            continue;
        }
        let k1 = (k1 as usize).min(nz.saturating_sub(1));
        for s in by_slice.iter_mut().take(k1 + 1).skip(k0) {
            s.push(bi as u32);
        }
    }
    let mut out = vec![BallSums::default(); balls.len()];
    for_each_slab(reader, slab, |first, slices, _| {
        let parts: Vec<Vec<(u32, BallSums)>> = (0..slices.len())
            .into_par_iter()
            .map(|t| {
                let k = first + t;
                let sl = &slices[t];
                by_slice[k]
                    .iter()
                    .map(|&bi| {
                        let b = &balls[bi as usize];
                        let mut acc = BallSums::default();
                        // Labels come from this volume, so they fit its type.
                        let (Some(la), Some(lb)) = (T::from_u32(b.labels[0]), T::from_u32(b.labels[1])) else {
                            return (bi, acc);
                        };
                        let dz = k as f64 - b.centre[2];
                        let r2 = b.radius * b.radius - dz * dz;
                        if r2 < 0.0 {
                            return (bi, acc);
                        }
                        let ry = r2.sqrt();
                        let j0 = (b.centre[1] - ry).ceil().max(0.0) as usize;
                        let j1 = ((b.centre[1] + ry).floor().max(-1.0) as i64).min(ny as i64 - 1);
                        for j in j0 as i64..=j1 {
                            let dy = j as f64 - b.centre[1];
                            let w2 = r2 - dy * dy;
                            if w2 < 0.0 {
                                continue;
                            }
                            let w = w2.sqrt();
                            let i0 = (b.centre[0] - w).ceil().max(0.0) as usize;
                            let i1 = ((b.centre[0] + w).floor() as i64).min(nx as i64 - 1);
                            if i1 < i0 as i64 {
                                continue;
                            }
                            let row = &sl[j as usize * nx + i0..j as usize * nx + i1 as usize + 1];
                            // Branch-free counts and Σ i of each label along the row.
                            let (mut na, mut nb, mut sa, mut sb) = (0u64, 0u64, 0u64, 0u64);
                            for (t, &l) in row.iter().enumerate() {
                                let (ma, mb) = ((l == la) as u64, (l == lb) as u64);
                                na += ma;
                                nb += mb;
                                sa += ma * t as u64;
                                sb += mb * t as u64;
                            }
                            for (side, n, si) in [(0, na, sa), (1, nb, sb)] {
                                acc.n[side] += n;
                                acc.s[side][0] += si + n * i0 as u64;
                                acc.s[side][1] += n * j as u64;
                                acc.s[side][2] += n * k as u64;
                            }
                        }
                        (bi, acc)
                    })
                    .collect()
            })
            .collect();
        for p in parts {
            for (bi, a) in p {
                let o = &mut out[bi as usize];
                for side in 0..2 {
                    o.n[side] += a.n[side];
                    for d in 0..3 {
                        o.s[side][d] += a.s[side][d];
                    }
                }
            }
        }
        progress(first + slices.len());
    })?;
    Ok(out)
}
