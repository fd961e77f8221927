//! Benchmark: the whole fabric extraction (both passes) from a generated 16-bit phantom TIFF.
//!
//! `cargo bench --bench volume_extract` — 512³ voxels, ~10k grains. Environment:
//! `GRAINFORCE_BENCH_N` (side, default 512), `GRAINFORCE_BENCH_DIR` (where the TIFF is written,
//! default a temporary directory; the file is reused if it exists), `GRAINFORCE_BENCH_THREADS`,
//! `GRAINFORCE_BENCH_RUNS` (timed extractions, default 2).
//! Prints voxels per second and the process's peak resident memory (VmHWM).

use std::time::Instant;

use grainforce::fabric::volume::{extract_fabric, phantom, VolumeParams};

fn peak_rss_mb() -> f64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| s.lines().find(|l| l.starts_with("VmHWM")).and_then(|l| l.split_whitespace().nth(1)?.parse::<f64>().ok()))
        .map(|kb| kb / 1024.0)
        .unwrap_or(f64::NAN)
}

/// User + system CPU seconds of this process so far (from /proc/self/stat, 100 ticks a second).
fn cpu_seconds() -> f64 {
    std::fs::read_to_string("/proc/self/stat")
        .ok()
        .and_then(|s| {
            let after = s.rsplit_once(')')?.1.split_whitespace().collect::<Vec<_>>();
            Some((after[11].parse::<f64>().ok()? + after[12].parse::<f64>().ok()?) / 100.0)
        })
        .unwrap_or(f64::NAN)
}

fn main() {
    let n: usize = std::env::var("GRAINFORCE_BENCH_N").ok().and_then(|v| v.parse().ok()).unwrap_or(512);
    let threads: usize = std::env::var("GRAINFORCE_BENCH_THREADS").ok().and_then(|v| v.parse().ok()).unwrap_or(2);
    let tmp = tempfile::tempdir().unwrap();
    let dir = std::env::var("GRAINFORCE_BENCH_DIR").map(std::path::PathBuf::from).unwrap_or_else(|_| tmp.path().to_path_buf());
    // ~10k grains at 512³: 22 per side, spacing ≈ 23.3 voxels, radius 3% above half the spacing.
    // At most 40³ = 64000 grains: the labels must fit in 16 bits.
    let m = (((n as f64 / 512.0) * 22.0).round() as usize).min(40);
    let a = n as f64 / m as f64;
    let path = dir.join(format!("phantom_{n}.tif"));
    if !path.exists() {
        let t = Instant::now();
        let s = phantom::jittered_lattice(m, a, 0.515 * a, 0.02, 0.4, 1);
        phantom::write_tiff_u16(&path, &s, [n, n, n]).unwrap();
        eprintln!("wrote {} ({} spheres) in {:.1} s", path.display(), s.len(), t.elapsed().as_secs_f64());
    }
    {
        // Reading alone (decode of every page), for comparison.
        use grainforce::fabric::volume::source::{probe_tiff, SliceReader, TiffReader};
        let t = Instant::now();
        let (shape, _) = probe_tiff(&path).unwrap();
        let mut r = TiffReader::<u16>::open(&path, shape).unwrap();
        let mut sum = 0u64;
        while let Some(s) = r.next_slice().unwrap() {
            sum += s[0] as u64;
        }
        let s = t.elapsed().as_secs_f64();
        println!("read only: {s:.2} s, {:.0} M voxels/s ({sum})", (n * n * n) as f64 / s / 1e6);
    }
    let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
    let p = VolumeParams::new(6.5e-6);
    {
        // Pass 1 alone (read + per-label and per-pair sums): the rest of a run is pass 2 (read
        // again + the contact balls) and the assembly of the result.
        use grainforce::fabric::volume::scan::scan_pass1;
        use grainforce::fabric::volume::source::{probe_tiff, TiffReader};
        let (shape, _) = probe_tiff(&path).unwrap();
        let mut r = TiffReader::<u16>::open(&path, shape).unwrap();
        let t = Instant::now();
        let c0 = cpu_seconds();
        let p1 = pool.install(|| scan_pass1(&mut r, p.slab, &mut |_| {})).unwrap();
        let (s, cpu) = (t.elapsed().as_secs_f64(), cpu_seconds() - c0);
        println!("pass 1 only: wall {s:.2} s, CPU {cpu:.2} s ({} labels, {} pairs)", p1.grains.len(), p1.pairs.len());
    }
    let runs: usize = std::env::var("GRAINFORCE_BENCH_RUNS").ok().and_then(|v| v.parse().ok()).unwrap_or(2);
    for run in 0..runs {
        let t = Instant::now();
        let c0 = cpu_seconds();
        let f = pool.install(|| extract_fabric(&path, &p, &|_, _| {})).unwrap();
        let s = t.elapsed().as_secs_f64();
        let cpu = cpu_seconds() - c0;
        let vox = (n * n * n) as f64;
        // FNV-1a over the bits of every output, to check that a change to the scan leaves the
        // result bit-identical.
        let mut digest = 0xcbf2_9ce4_8422_2325u64;
        let mut eat = |v: f64| {
            for b in v.to_bits().to_le_bytes() {
                digest = (digest ^ b as u64).wrapping_mul(0x100_0000_01b3);
            }
        };
        for g in &f.grains {
            g.centroid.iter().chain(g.second_moment.iter()).for_each(|v| eat(*v));
            eat(g.volume);
        }
        for c in &f.contacts {
            c.point.iter().chain(c.normal.iter()).for_each(|v| eat(*v));
            eat(c.area);
            eat(c.plane_fit);
        }
        // On a shared machine the wall time includes waiting for a core: the CPU time says what
        // `threads` dedicated cores would do.
        println!(
            "run {run}: {n}^3 voxels, {} grains, {} contacts, {threads} threads: wall {s:.2} s = {:.0} M voxels/s; CPU {cpu:.2} s = {:.0} M voxels/s per {threads} dedicated cores; peak RSS {:.0} MB; digest {digest:016x}",
            f.grains.len(),
            f.contacts.len(),
            vox / s / 1e6,
            vox / (cpu / threads as f64) / 1e6,
            peak_rss_mb()
        );
    }
}
