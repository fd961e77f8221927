//! Large-campaign soak: memory of `grainforce run` ([`run_campaign`]) over many increments.
//!
//! Generates a campaign like `grainforce demo` ([`write_demo`]: one polydisperse 3D packing of
//! quartz sand, HEXRD strain files with noise, the CT fabric tables, the manifest), in a child
//! process so that the generator's freed memory cannot hide growth of the run; then runs it with
//! [`run_campaign`] and records the process's resident set size (`VmRSS`, and the peak `VmHWM`,
//! from `/proc/self/status`) after every increment through the [`Progress`] callback, and once
//! more after the final write. Prints RSS against increments done and the least-squares slope
//! (MiB per increment) over all increments and over the second half.
//!
//! ```text
//! cargo bench --bench soak -- [--grains 5000] [--increments 200] [--distinct 20] [--threads 2]
//!                             [--backend iterative|normal] [--dir DIR] [--keep] [--limit N]
//! ```
//!
//! `--distinct k`: only `k` load networks are generated (`synth::generate_loads` solves one
//! network per load) and the increments reuse their strain files cyclically (increment `i` reads
//! those of network `i mod k`); every increment is still loaded, solved and written on its own.
//! `--dir`: where the campaign is written (default a temporary directory); an existing campaign
//! there is reused. `--limit N`: run only increments `0..N` of the campaign. The solver is the manifest's least squares with the iterative backend unless
//! `--backend normal`.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::Mutex;
use std::time::Instant;

use grainforce::campaign::demo::{write_demo, DemoParams};
use grainforce::campaign::manifest::Manifest;
use grainforce::campaign::run::{run_campaign, Progress, RunOptions, RunRow};
use grainforce::solve::Backend;

/// `VmRSS` and `VmHWM` of this process, MiB.
fn memory() -> (f64, f64) {
    let s = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    let kib = |key: &str| {
        s.lines()
            .find_map(|l| l.strip_prefix(key))
            .and_then(|v| v.trim().trim_end_matches("kB").trim().parse::<f64>().ok())
            .unwrap_or(f64::NAN)
    };
    (kib("VmRSS:") / 1024.0, kib("VmHWM:") / 1024.0)
}

struct Sampler {
    t0: Instant,
    done: AtomicUsize,
    /// Set when every increment is computed: the final (streamed) write runs.
    writing: AtomicBool,
    /// (increments done, seconds, RSS MiB, HWM MiB, failed)
    samples: Mutex<Vec<(usize, f64, f64, f64, bool)>>,
}

impl Progress for Sampler {
    fn start(&self, total: usize, reused: usize) {
        let (rss, hwm) = memory();
        eprintln!("run: {total} increments to compute ({reused} reused); RSS {rss:.1} MiB, HWM {hwm:.1} MiB");
        self.samples.lock().unwrap().push((0, 0.0, rss, hwm, false));
    }
    fn done(&self, row: &RunRow) {
        let n = self.done.fetch_add(1, Ordering::SeqCst) + 1;
        let (rss, hwm) = memory();
        let t = self.t0.elapsed().as_secs_f64();
        self.samples.lock().unwrap().push((n, t, rss, hwm, row.failed()));
        if n % 10 == 0 {
            eprintln!("  {n:>4} done  {t:>7.1} s  RSS {rss:>8.1} MiB  HWM {hwm:>8.1} MiB");
        }
    }
    fn finish(&self) {
        self.writing.store(true, Ordering::SeqCst);
    }
}

/// Least-squares slope of y against x.
fn slope(pts: &[(f64, f64)]) -> f64 {
    let n = pts.len() as f64;
    let (mx, my) = (pts.iter().map(|p| p.0).sum::<f64>() / n, pts.iter().map(|p| p.1).sum::<f64>() / n);
    let sxy: f64 = pts.iter().map(|p| (p.0 - mx) * (p.1 - my)).sum();
    let sxx: f64 = pts.iter().map(|p| (p.0 - mx).powi(2)).sum();
    sxy / sxx
}

fn arg<T: std::str::FromStr>(args: &[String], name: &str, default: T) -> T {
    match args.iter().position(|a| a == name) {
        Some(i) => args.get(i + 1).and_then(|v| v.parse().ok()).unwrap_or_else(|| panic!("{name}: expected a value")),
        None => default,
    }
}

/// Writes the campaign into `dir`: `distinct` load networks by `write_demo`, then the manifest's
/// increments extended cyclically to `increments`.
fn generate(dir: &Path, grains: usize, increments: usize, distinct: usize) {
    let t = Instant::now();
    let p = DemoParams { grains, increments: distinct, ..DemoParams::default() };
    let truth = write_demo(dir, &p).expect("campaign generated");
    let text = std::fs::read_to_string(&truth.manifest).unwrap();
    let first = text.find("\n[[increment]]").expect("increments in the manifest");
    let (head, blocks) = text.split_at(first);
    let blocks: Vec<&str> = blocks.split("\n[[increment]]").filter(|b| !b.trim().is_empty()).collect();
    assert_eq!(blocks.len(), distinct);
    let mut out = head.to_string();
    for i in 0..increments {
        let b = blocks[i % distinct];
        let k = i % distinct;
        out += "\n[[increment]]";
        out += &b.replacen(&format!("\nid = {k}\n"), &format!("\nid = {i}\n"), 1);
    }
    std::fs::write(&truth.manifest, out).unwrap();
    let (rss, hwm) = memory();
    eprintln!(
        "generated {grains} grains, {distinct} load networks, {increments} increments in {:.1} s (generator: RSS {rss:.1} MiB, HWM {hwm:.1} MiB)",
        t.elapsed().as_secs_f64()
    );
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let grains: usize = arg(&args, "--grains", 5000);
    let increments: usize = arg(&args, "--increments", 200);
    let distinct: usize = arg(&args, "--distinct", 20).min(increments);
    let threads: usize = arg(&args, "--threads", 2);
    let backend: String = arg(&args, "--backend", "iterative".to_string());
    if let Some(i) = args.iter().position(|a| a == "--generate-only") {
        generate(Path::new(&args[i + 1]), grains, increments, distinct);
        return;
    }
    let tmp = tempfile::tempdir().unwrap();
    let dir: PathBuf = args.iter().position(|a| a == "--dir").map(|i| PathBuf::from(&args[i + 1])).unwrap_or_else(|| tmp.path().to_path_buf());
    let manifest_path = dir.join("campaign.toml");
    if !manifest_path.is_file() {
        // In a child process: the generator's freed memory stays out of this one.
        let st = std::process::Command::new(std::env::current_exe().unwrap())
            .args(["--generate-only", dir.to_str().unwrap()])
            .args(["--grains", &grains.to_string(), "--increments", &increments.to_string(), "--distinct", &distinct.to_string()])
            .status()
            .unwrap();
        assert!(st.success(), "generation failed");
    }
    let m = Manifest::read(&manifest_path).expect("manifest");
    let mut solver = m.solver.params();
    solver.backend = match backend.as_str() {
        "iterative" => Backend::Iterative,
        "normal" => Backend::Normal,
        other => panic!("--backend {other}: iterative or normal"),
    };
    let limit: Option<usize> = args.iter().position(|a| a == "--limit").map(|i| args[i + 1].parse().expect("--limit N"));
    let opts = RunOptions {
        solver: Some(solver),
        threads: Some(threads),
        history: "soak benchmark".into(),
        increments: limit.map(|n| format!("0..{n}")),
        ..RunOptions::default()
    };
    let output = dir.join("results.nc");
    let s = Sampler { t0: Instant::now(), done: AtomicUsize::new(0), writing: AtomicBool::new(false), samples: Mutex::new(Vec::new()) };
    let (rss0, hwm0) = memory();
    eprintln!("before the run: RSS {rss0:.1} MiB, HWM {hwm0:.1} MiB; {} increments, {threads} threads, backend {backend}", m.increments.len());
    // The peak RSS of the final write, polled every 10 ms (VmHWM holds the solves' peak).
    let stop = AtomicBool::new(false);
    let write_peak_kib = AtomicU64::new(0);
    let report = std::thread::scope(|sc| {
        sc.spawn(|| {
            while !stop.load(Ordering::SeqCst) {
                if s.writing.load(Ordering::SeqCst) {
                    write_peak_kib.fetch_max((memory().0 * 1024.0) as u64, Ordering::SeqCst);
                }
                std::thread::sleep(std::time::Duration::from_millis(10));
            }
        });
        let r = run_campaign(&m, &opts, &output, &s).expect("run");
        stop.store(true, Ordering::SeqCst);
        r
    });
    let write_peak = write_peak_kib.load(Ordering::SeqCst) as f64 / 1024.0;
    let t_all = s.t0.elapsed().as_secs_f64();
    let (rss_end, hwm_end) = memory();
    let samples = s.samples.into_inner().unwrap();
    let last = samples.last().copied().unwrap();
    let size = std::fs::metadata(&output).map(|m| m.len() as f64 / (1 << 20) as f64).unwrap_or(f64::NAN);

    println!("# soak: {} increments of {grains} grains ({distinct} distinct load networks), {threads} threads, backend {backend}", report.rows.len());
    println!("# failed increments: {}", report.failed());
    println!("{:>6} {:>9} {:>10} {:>10}", "done", "time_s", "rss_MiB", "hwm_MiB");
    for (i, smp) in samples.iter().enumerate() {
        if i == 0 || smp.0 % 10 == 0 || i == samples.len() - 1 {
            println!("{:>6} {:>9.1} {:>10.1} {:>10.1}", smp.0, smp.1, smp.2, smp.3);
        }
    }
    let pts: Vec<(f64, f64)> = samples.iter().filter(|p| p.0 > 0).map(|p| (p.0 as f64, p.2)).collect();
    let half: Vec<(f64, f64)> = pts[pts.len() / 2..].to_vec();
    let min = pts.iter().map(|p| p.1).fold(f64::INFINITY, f64::min);
    let max = pts.iter().map(|p| p.1).fold(0.0, f64::max);
    println!("RSS after each increment: min {min:.1} MiB, max {max:.1} MiB");
    println!("fitted slope, all {} increments: {:.3} MiB/increment", pts.len(), slope(&pts));
    println!("fitted slope, second half ({} increments): {:.3} MiB/increment", half.len(), slope(&half));
    println!(
        "solve phase: {:.1} s; final streamed write: {:.1} s, peak RSS during it {write_peak:.1} MiB; after it RSS {rss_end:.1} MiB, HWM {hwm_end:.1} MiB (HWM at the last increment {:.1} MiB); results file {size:.1} MiB",
        last.1,
        t_all - last.1,
        last.3
    );
    if args.iter().any(|a| a == "--keep") {
        let _ = tmp.keep();
    }
}
