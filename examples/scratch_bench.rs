use grainforce::assemble::{assemble, AssembleParams};
use grainforce::fabric::*;
use grainforce::solve::*;
use grainforce::tensor::*;
use rand::{Rng, SeedableRng};
use std::time::Instant;

fn lattice(n: usize, seed: u64) -> Fabric {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let id = |i: usize, j: usize, k: usize| (i + n * (j + n * k)) as i64 + 1;
    let mut grains = Vec::new();
    for k in 0..n { for j in 0..n { for i in 0..n {
        let mut c = Vec3::new(i as f64 + 0.5, j as f64 + 0.5, k as f64 + 0.5);
        for a in 0..3 { c[a] += rng.random_range(-0.1..0.1); }
        grains.push(Grain { id: GrainId(id(i, j, k)), centroid: c * 1e-3, volume: 0.5e-9 });
    }}}
    let mut contacts = Vec::new();
    let mut cid = 0;
    for k in 0..n { for j in 0..n { for i in 0..n {
        let a = id(i,j,k); let ca = grains[(a-1) as usize].centroid;
        let idx=[i,j,k];
        for ax in 0..3 { if idx[ax]+1<n { let mut nb=idx; nb[ax]+=1; let b=id(nb[0],nb[1],nb[2]); let cb=grains[(b-1) as usize].centroid;
            let mut p=(ca+cb)*0.5; for q in 0..3 { if q!=ax { p[q]+=rng.random_range(-0.05..0.05)*1e-3; } }
            contacts.push(ContactRecord{id:ContactId(cid),grain_a:GrainId(a),grain_b:PartnerRef::Grain(GrainId(b)),point:p,normal:Some((cb-ca).normalize()),area:None,prescribed:[None;3],line:None}); cid+=1; }
            // diagonal contacts to get Z ~ 7
            if ax==0 && i+1<n && j+1<n && rng.random_bool(0.5) { let b=id(i+1,j+1,k); let cb=grains[(b-1) as usize].centroid; let p=(ca+cb)*0.5;
            contacts.push(ContactRecord{id:ContactId(cid),grain_a:GrainId(a),grain_b:PartnerRef::Grain(GrainId(b)),point:p,normal:Some((cb-ca).normalize()),area:None,prescribed:[None;3],line:None}); cid+=1; }
        }
    }}}
    Fabric::new(Dim::Three, grains, contacts, vec![], &FabricSources::generated()).unwrap()
}

fn main() {
    let n: usize = std::env::args().nth(1).map(|s| s.parse().unwrap()).unwrap_or(22);
    let t = Instant::now();
    let f = lattice(n, 1);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(2);
    let st = GrainStresses::from_stresses((0..f.grains.len()).map(|_| Stress::from_voigt([rng.random_range(-1e6..0.0),rng.random_range(-1e6..0.0),rng.random_range(-1e6..0.0),1e4,1e4,1e4])).collect());
    println!("grains {} contacts {} gen {:?}", f.grains.len(), f.contacts.len(), t.elapsed());
    let t = Instant::now();
    let sys = assemble(&f, &st, &AssembleParams::default());
    println!("assemble {:?} unknowns {} rows {} nnz {}", t.elapsed(), sys.unknowns.len(), sys.rows.len(), sys.k.compute_nnz());
    let w = row_weights(&sys, Weighting::Unit);
    let t = Instant::now();
    let r = analyse(&sys, &f, &w, 1e8);
    println!("analyse {:?} cond {:.2e} full {}", t.elapsed(), r.condition, r.full_rank);
    let t = Instant::now();
    let (x, it) = lsq_normal(&sys, &w);
    println!("lsq_normal {:?} it {}", t.elapsed(), it);
    if std::env::args().nth(2).is_some() {
        let t = Instant::now();
        let y = lsq_qr(&sys, &w);
        let d: f64 = x.iter().zip(&y).map(|(a,b)|(a-b)*(a-b)).sum::<f64>().sqrt() / y.iter().map(|a|a*a).sum::<f64>().sqrt();
        println!("lsq_qr {:?} diff {:.2e}", t.elapsed(), d);
    }
}
