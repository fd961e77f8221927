//! The command-line interface: arguments, commands, printing and exit codes.
//!
//! Exit codes: 0 all good; 1 the command ran but something failed (a solve, an increment, a
//! write); 2 the command could not start (bad arguments, unreadable or malformed input).
//! Errors are printed once, as `error: …` with their cause chain.

mod bench;
mod check;
mod demo;
pub mod export;
mod fabric;
mod merge;
mod run;
mod solve;
mod stress;
mod synth;
mod plot;
mod report;
mod vtk;

use std::path::PathBuf;

use clap::{Parser, Subcommand, ValueEnum};

/// Exit code: success.
pub const EXIT_OK: i32 = 0;
/// Exit code: ran, but something failed.
pub const EXIT_FAILED: i32 = 1;
/// Exit code: could not start.
pub const EXIT_USAGE: i32 = 2;

/// grainforce: contact forces between grains from X-ray CT fabric and 3D X-ray diffraction
/// strains, with the granular element method (GEM).
#[derive(Debug, Parser)]
#[command(version, about, long_about = None, propagate_version = true)]
pub struct Args {
    /// What to do.
    #[command(subcommand)]
    pub command: Command,
}

/// The subcommands.
#[derive(Debug, Subcommand)]
pub enum Command {
    /// Process a whole campaign (every increment of a manifest) into one netCDF results file.
    Run(RunArgs),
    /// Join the part files of a sharded run (`run --shard k/n`) into one results file.
    Merge(MergeArgs),
    /// Solve one increment from its tables and write the contact forces.
    Solve(SolveArgs),
    /// Validate a campaign manifest and every increment's inputs without solving.
    Check(CheckArgs),
    /// Turn a 3DXRD grain file into per-grain stresses (and strains) to check before solving.
    Stress(StressArgs),
    /// Extract the fabric (grains, contacts, normals, platen contacts) from a labelled CT volume.
    Fabric(FabricArgs),
    /// Generate a packing with an exactly known force network, as tables (ground truth).
    Synth(SynthArgs),
    /// Generate a small synthetic loading sequence, solve it, and show how well it is recovered.
    Demo(DemoArgs),
    /// Time generation, assembly and solves on generated 3D packings (performance, not a test).
    Bench(BenchArgs),
    /// Figures of a results file (SVG and PNG): ⟨σ⟩ over the increments, the force network,
    /// principal stresses, misfit and normal-force histograms.
    Plot(PlotArgs),
    /// The force network of every increment as VTK files (.vtp or .vtu) and a .pvd time series
    /// for ParaView.
    #[command(name = "export-vtk")]
    ExportVtk(ExportVtkArgs),
    /// Print, per increment, status, counts, residual, macro stresses, flagged grains and every
    /// extra statistic of a results file.
    Report(ReportArgs),
    /// Write the weighted, scaled least-squares system as Matrix Market files (K.mtx, b.mtx,
    /// w.mtx, x.mtx; rows.csv and unknowns.csv say what each row and column is) for comparisons
    /// with other solvers.
    ExportSystem(ExportArgs),
    /// Internal: read a netCDF file whole in this process and exit 0, or 2 with the error. The
    /// readers of the other commands run it on every file before opening it, so that a damaged
    /// file that crashes or hangs the netCDF library fails here, in a child process.
    #[command(name = "probe-netcdf", hide = true)]
    ProbeNetcdf(ProbeArgs),
    /// Internal: read an HDF5 label volume in this process and write its z-slices to standard
    /// output, exit 0, or 2 with the error. The fabric extraction reads every HDF5 volume through
    /// this child process, so that a damaged file that crashes or hangs libhdf5 fails there.
    #[command(name = "probe-labels", hide = true)]
    ProbeLabels(ProbeLabelsArgs),
    /// Internal: read an HDF5 tables or grain file whole in this process and exit 0 (or 2 if it
    /// cannot be opened). The readers run it on every such file before opening it.
    #[command(name = "probe-hdf5", hide = true)]
    ProbeHdf5(ProbeArgs),
}

/// `grainforce probe-labels` (internal).
#[derive(Debug, clap::Args)]
pub struct ProbeLabelsArgs {
    /// The dataset of the labels.
    #[arg(long, value_name = "NAME")]
    pub dataset: String,
    /// The HDF5 file.
    #[arg(value_name = "FILE")]
    pub file: PathBuf,
}

/// Set (to anything but the empty string), the `grainforce` executable reads netCDF and HDF5
/// files in its own process only, without the child-process probe (docs/robustness.md).
pub const NO_PROBE_ENV: &str = "GRAINFORCE_NO_PROBE";

/// `grainforce probe-netcdf` and `probe-hdf5` (internal).
#[derive(Debug, clap::Args)]
pub struct ProbeArgs {
    /// The netCDF (or HDF5) file.
    #[arg(value_name = "FILE")]
    pub file: PathBuf,
}

/// `grainforce run`.
// The doc strings are also the `--help` text, where `[…]` is literal, not a link.
#[allow(rustdoc::broken_intra_doc_links)]
#[derive(Debug, clap::Args)]
pub struct RunArgs {
    /// The campaign manifest (campaign.toml).
    #[arg(value_name = "MANIFEST")]
    pub manifest: PathBuf,
    /// The results file (netCDF-4).
    #[arg(short, long, value_name = "NC", default_value = "results.nc")]
    pub output: PathBuf,
    /// Estimator (default: the manifest's [solver] method, else lsq).
    #[arg(long, value_enum)]
    pub method: Option<MethodArg>,
    /// Coulomb friction coefficient μ for --method conic (omit for no-tension only).
    #[arg(long, value_name = "MU")]
    pub friction: Option<f64>,
    /// Linear-algebra backend of the least-squares solve.
    #[arg(long, value_enum)]
    pub backend: Option<BackendArg>,
    /// Solver of --method conic (default auto: clarabel up to 20,000 unknowns, ADMM beyond).
    #[arg(long, value_enum)]
    pub conic_solver: Option<ConicSolverArg>,
    /// Tikhonov regularisation weight τ (scaled units) for --method conic: clarabel minimises
    /// ‖misfit‖ + ½τ‖x‖², the ADMM solvers ½‖misfit‖² + ½τ‖x‖² (the same answer only at τ = 0).
    #[arg(long, value_name = "TAU")]
    pub tikhonov: Option<f64>,
    /// Weigh every equation equally instead of by the measurement uncertainties.
    #[arg(long)]
    pub unweighted: bool,
    /// Flag mis-measured grains and solve again without their stress rows, until no new grain is
    /// flagged (also `[diagnostics] flag_outliers = true`).
    #[arg(long)]
    pub flag_outliers: bool,
    /// Also compute the standard deviation of every force component (`contact_force_std`) from
    /// the covariance of the solution (costly on large increments: one solve per unknown; also
    /// `[diagnostics] force_std = true`).
    #[arg(long)]
    pub force_std: bool,
    /// Increments to run, by id: `3..10` (3 to 10, both included; also `3..=10`), `0..99:5` (every 5th), lists `1,4,7`.
    #[arg(long, value_name = "IDS")]
    pub increments: Option<String>,
    /// Run part k of n (every n-th increment of the selection, starting with the k-th; 1 ≤ k ≤ n),
    /// e.g. for a Slurm job array; join the parts with `grainforce merge`.
    #[arg(long, value_name = "K/N")]
    pub shard: Option<String>,
    /// Keep the increments already computed (in the checkpoints `<OUTPUT>.parts/` of an
    /// interrupted run, or in an existing OUTPUT) and compute only the others.
    #[arg(long)]
    pub resume: bool,
    /// Worker threads (default: one per core). Results do not depend on it.
    #[arg(long, value_name = "N")]
    pub threads: Option<usize>,
    /// Also write the summary table as JSON.
    #[arg(long, value_name = "JSON")]
    pub summary: Option<PathBuf>,
    /// No progress bar and no summary table; warnings and errors only (on stderr).
    #[arg(short, long)]
    pub quiet: bool,
}

impl RunArgs {
    /// The solver parameters: the flags over the manifest's `[solver]`; `None` if no flag is given.
    pub fn solver(&self, defaults: &crate::solve::SolveParams) -> Result<Option<crate::solve::SolveParams>, String> {
        use crate::solve::{Backend, Method, Weighting};
        if self.method.is_none() && self.friction.is_none() && self.backend.is_none() && self.conic_solver.is_none() && self.tikhonov.is_none() && !self.unweighted {
            return Ok(None);
        }
        let mut p = *defaults;
        if let Some(m) = self.method {
            p.method = match m {
                MethodArg::Lsq => Method::LeastSquares,
                MethodArg::Equilibrium => Method::Equilibrium,
                MethodArg::Conic => Method::Conic { friction: None },
            };
        }
        if let Some(mu) = self.friction {
            if !(mu.is_finite() && mu >= 0.0) {
                return Err(format!("--friction {mu}: the friction coefficient must be ≥ 0"));
            }
            match &mut p.method {
                Method::Conic { friction } => *friction = Some(mu),
                _ => return Err("--friction only applies to --method conic".into()),
            }
        }
        if let Some(b) = self.backend {
            p.backend = match b {
                BackendArg::Auto => Backend::Auto,
                BackendArg::Normal => Backend::Normal,
                BackendArg::Qr => Backend::Qr,
                BackendArg::Dense => Backend::DenseSvd,
                BackendArg::Iterative => Backend::Iterative,
            };
        }
        if let Some(c) = self.conic_solver {
            p.conic_solver = c.resolve();
        }
        if let Some(t) = self.tikhonov {
            if !(t.is_finite() && t >= 0.0) {
                return Err(format!("--tikhonov {t}: must be ≥ 0"));
            }
            p.tikhonov = t;
        }
        if self.unweighted {
            p.weighting = Weighting::Unit;
        }
        conic_only(matches!(p.method, Method::Conic { .. }), self.tikhonov.is_some_and(|t| t != 0.0), self.conic_solver.is_some_and(|c| c != ConicSolverArg::Auto))?;
        Ok(Some(p))
    }
}

/// `grainforce merge`.
#[derive(Debug, clap::Args)]
pub struct MergeArgs {
    /// The part files (results files of `grainforce run --shard k/n`).
    #[arg(value_name = "PART", required = true)]
    pub parts: Vec<PathBuf>,
    /// The merged results file.
    #[arg(short, long, value_name = "NC")]
    pub output: PathBuf,
    /// Print nothing but warnings and errors (on stderr).
    #[arg(short, long)]
    pub quiet: bool,
}

/// `grainforce export-system`.
#[derive(Debug, clap::Args)]
pub struct ExportArgs {
    /// Grains table (as for `solve`).
    #[arg(long, value_name = "CSV", required_unless_present = "synth")]
    pub grains: Option<PathBuf>,
    /// Contacts table (as for `solve`).
    #[arg(long, value_name = "CSV", required_unless_present = "synth")]
    pub contacts: Option<PathBuf>,
    /// Grain stresses (as for `solve`).
    #[arg(long, value_name = "CSV", required_unless_present = "synth")]
    pub stress: Option<PathBuf>,
    /// Boundaries (as for `solve`).
    #[arg(long, value_name = "TOML")]
    pub boundaries: Option<PathBuf>,
    /// Declared input units.
    #[command(flatten)]
    pub units: UnitArgs,
    /// Instead of tables: a generated packing of N grains (equilibrium-only forces).
    #[arg(long, value_name = "N", conflicts_with_all = ["grains", "contacts", "stress", "boundaries"])]
    pub synth: Option<usize>,
    /// Dimensions of the generated packing (2 or 3).
    #[arg(long, default_value_t = 3, requires = "synth")]
    pub dim: usize,
    /// Seed of the generated packing.
    #[arg(long, default_value_t = 1, requires = "synth")]
    pub seed: u64,
    /// Gaussian noise on the generated stresses, as a fraction of the mean grain stress.
    #[arg(long, value_name = "FRACTION", requires = "synth")]
    pub noise: Option<f64>,
    /// With --synth N: a simple cubic lattice of ≈ N equal spheres (side round(∛N)) between
    /// smooth walls, as `grainforce bench --lattice` solves, instead of a random packing (3D only).
    #[arg(long, requires = "synth")]
    pub lattice: bool,
    /// Weigh every equation equally instead of by the stresses' `std` column.
    #[arg(long)]
    pub unweighted: bool,
    /// Do not solve (no x.mtx).
    #[arg(long)]
    pub no_solution: bool,
    /// Output directory.
    #[arg(short, long, value_name = "DIR")]
    pub output: PathBuf,
    /// Print nothing but warnings and errors (on stderr).
    #[arg(short, long)]
    pub quiet: bool,
}

/// `grainforce check`.
#[derive(Debug, clap::Args)]
pub struct CheckArgs {
    /// The campaign manifest (campaign.toml).
    #[arg(value_name = "MANIFEST")]
    pub manifest: PathBuf,
}

/// `grainforce synth`.
#[derive(Debug, clap::Args)]
pub struct SynthArgs {
    /// Spatial dimensions: 2 (discs) or 3 (spheres).
    #[arg(long, default_value_t = 3)]
    pub dim: usize,
    /// Number of grains.
    #[arg(long, default_value_t = 500)]
    pub grains: usize,
    /// Seed of every random draw (the output is a function of it).
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Friction coefficient of the cone the network lies in (0: frictionless).
    #[arg(long, default_value_t = 0.5)]
    pub friction: f64,
    /// Principal boundary stresses along x,y(,z), Pa, tension positive [default: -1e5,-1.6e5,-1e5
    /// in 3D, -1e5,-1.6e5 in 2D].
    #[arg(long, value_name = "SXX,SYY[,SZZ]", allow_hyphen_values = true)]
    pub stress: Option<String>,
    /// Radius ratio r_max / r_min.
    #[arg(long, default_value_t = 2.0)]
    pub polydispersity: f64,
    /// Mean grain radius, m.
    #[arg(long, value_name = "METRES", default_value_t = 0.5e-3)]
    pub mean_radius: f64,
    /// Gaussian noise on every stress component, as a fraction of the mean grain stress.
    #[arg(long, value_name = "FRACTION")]
    pub noise: Option<f64>,
    /// Number of grains whose stress is corrupted (multiplied by --corrupt-factor).
    #[arg(long, default_value_t = 0)]
    pub corrupt: usize,
    /// Factor applied to the corrupted grains' stresses.
    #[arg(long, default_value_t = 3.0)]
    pub corrupt_factor: f64,
    /// Only force and moment balance (fast, for large sizes): not guaranteed compressive.
    #[arg(long)]
    pub equilibrium_only: bool,
    /// Output directory: grains.csv, contacts.csv, stress.csv, boundaries.toml, forces_true.csv,
    /// stress_true.csv (before noise and corruption), corrupted.csv (the corrupted grains).
    #[arg(short, long, value_name = "DIR")]
    pub output: PathBuf,
    /// Print nothing but warnings and errors (on stderr).
    #[arg(short, long)]
    pub quiet: bool,
}

/// `grainforce demo`.
#[derive(Debug, clap::Args)]
pub struct DemoArgs {
    /// Directory to write the demo campaign into (default: ./grainforce-demo).
    #[arg(value_name = "DIR")]
    pub dir: Option<PathBuf>,
    /// Number of grains.
    #[arg(long, default_value_t = 2000)]
    pub grains: usize,
    /// Number of load increments.
    #[arg(long, default_value_t = 8)]
    pub increments: usize,
    /// Seed.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Standard deviation of the noise on every strain component of the 3DXRD files.
    #[arg(long, value_name = "STD", default_value_t = 1e-4)]
    pub strain_noise: f64,
    /// Print nothing but warnings and errors (on stderr).
    #[arg(short, long)]
    pub quiet: bool,
}

/// `grainforce bench`.
#[derive(Debug, clap::Args)]
pub struct BenchArgs {
    /// Packing sizes (grains).
    #[arg(long, value_delimiter = ',', default_values_t = vec![1000, 10_000, 100_000])]
    pub sizes: Vec<usize>,
    /// Also run 1,000,000 grains.
    #[arg(long)]
    pub million: bool,
    /// Also time the sparse QR reference.
    #[arg(long)]
    pub qr: bool,
    /// Skip the rank and condition analysis.
    #[arg(long)]
    pub skip_rank: bool,
    /// Seed.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Gaussian noise on the generated stresses (fraction of the mean grain stress), with its
    /// std recorded, so that the rows are weighted and the iterative solve stops at the noise.
    #[arg(long, value_name = "FRACTION", default_value_t = 0.05)]
    pub noise: f64,
    /// Run the direct (Cholesky) solve only up to this many grains.
    #[arg(long, value_name = "GRAINS", default_value_t = 20_000)]
    pub direct_up_to: usize,
    /// Run the tight (1e-12) iterative solve only up to this many grains.
    #[arg(long, value_name = "GRAINS", default_value_t = 20_000)]
    pub tight_up_to: usize,
    /// Preconditioner of the iterative solve.
    #[arg(long, value_enum, default_value = "none")]
    pub preconditioner: PreconditionerArg,
    /// Simple cubic lattices of equal spheres between smooth walls (closed-form exact forces,
    /// built in O(N): for 10⁵–10⁶ grains, where the random packing generator is too slow)
    /// instead of random polydisperse packings.
    #[arg(long)]
    pub lattice: bool,
    /// Store `WK` for the CGLS (both compressed copies) instead of the matrix-free operator, to
    /// compare the two (e2e, the `solve` path, always uses the matrix-free one in 3D).
    #[arg(long)]
    pub stored_operator: bool,
    /// Time the physically admissible estimator instead (hard equilibrium and Coulomb cones, the
    /// ADMM over grains of `--conic-solver admm`) on equilibrium-only networks with noise.
    #[arg(long)]
    pub conic: bool,
    /// Compare the fill-reducing orderings of the normal matrix's Cholesky factor instead: AMD
    /// against the nested dissection by grains (non-zeros of the factor, symbolic analysis and,
    /// up to --direct-up-to grains, numeric factorisation and a solve).
    #[arg(long)]
    pub orderings: bool,
    /// With --conic: the friction coefficient μ.
    #[arg(long, value_name = "MU", default_value_t = 0.5)]
    pub friction: f64,
    /// With --conic: also run the interior point (clarabel, the reference) up to this many grains.
    #[arg(long, value_name = "GRAINS", default_value_t = 2_000)]
    pub clarabel_up_to: usize,
    /// With --conic: stop the ADMM after this many iterations (it then reports the residuals it
    /// reached), to bound the time of the largest sizes.
    #[arg(long, value_name = "N")]
    pub max_iterations: Option<usize>,
    /// With --conic: rounds remembered by the Anderson acceleration of the ADMM (0 = plain ADMM,
    /// to measure what the acceleration gains).
    #[arg(long, value_name = "M")]
    pub anderson_memory: Option<usize>,
    /// With --conic: ADMM steps per round of that acceleration (the default was picked at 10k
    /// grains).
    #[arg(long, value_name = "STEPS")]
    pub anderson_round: Option<usize>,
}

/// Preconditioner of the iterative least-squares solve.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum PreconditionerArg {
    /// None (plain CGLS).
    None,
    /// 3×3 blocks per contact.
    Jacobi,
    /// Additive Schwarz over grains.
    Schwarz,
    /// Additive Schwarz over aggregates (a grain and its neighbours).
    Aggregate,
}

/// Output format of `grainforce fabric`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum FabricFormat {
    /// grains.csv and contacts.csv in the output directory.
    Csv,
    /// One HDF5 file, fabric.h5, in the output directory.
    H5,
}

/// `grainforce fabric`.
#[derive(Debug, clap::Args)]
pub struct FabricArgs {
    /// Labelled volume: multi-page TIFF (8/16/32-bit unsigned) or HDF5 (with --dataset); axis
    /// order z, y, x (x fastest), 0 = pore space.
    #[arg(value_name = "LABELS")]
    pub labels: PathBuf,
    /// Path of the dataset inside an HDF5 file, e.g. /labels.
    #[arg(long, value_name = "PATH")]
    pub dataset: Option<String>,
    /// Voxel size with its unit, e.g. 6.5um, 1e-5m, 0.0065mm (required).
    ///
    /// Optional to clap so that a missing size is reported by `grainforce fabric` itself, naming
    /// the labels file, rather than by clap's generic message.
    #[arg(long, value_name = "LENGTH")]
    pub voxel_size: Option<String>,
    /// Position (m) of the centre of voxel (0, 0, 0), as x,y,z.
    #[arg(long, value_name = "X,Y,Z")]
    pub origin: Option<String>,
    /// A face of the imaged domain that is a boundary: FACE=NAME with FACE one of xmin, xmax,
    /// ymin, ymax, zmin, zmax (repeatable).
    #[arg(long, value_name = "FACE=NAME")]
    pub boundary: Vec<String>,
    /// A label that is a platen, not a grain: LABEL=NAME (repeatable), e.g. 1=zmax.
    #[arg(long, value_name = "LABEL=NAME")]
    pub platen: Vec<String>,
    /// Ignore contacts with fewer shared voxel faces than this (segmentation noise).
    #[arg(long, value_name = "FACES", default_value_t = 1)]
    pub min_area: u64,
    /// Leave out grains cut by the field of view (they cannot be balanced).
    #[arg(long)]
    pub exclude_cut: bool,
    /// Contact areas as face counts only, without removing the curvature ring.
    ///
    /// By default the area is (F − π R*) h² / ‖n‖₁: the F shared faces less the ring that two
    /// convex grains closer than a voxel add (R* = 1/(1/R_a + 1/R_b) from the equivalent radii).
    /// Use this flag for grains in contact along flat faces, which have no such ring.
    #[arg(long)]
    pub no_area_correction: bool,
    /// Output format.
    #[arg(long, value_enum, default_value = "csv")]
    pub format: FabricFormat,
    /// Output directory.
    #[arg(short, long, value_name = "DIR")]
    pub output: PathBuf,
    /// Print nothing but warnings and errors (on stderr).
    #[arg(short, long)]
    pub quiet: bool,
}

/// Format of a diffraction grain file.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum StrainFormatArg {
    /// HEXRD `grains.out`.
    Hexrd,
    /// ImageD11 `.map`/`.ubi`, or `*_grains.h5`.
    Imaged11,
    /// MIDAS `Grains.csv`.
    Midas,
    /// grainforce `strain.csv` (grain,x,y,z,exx,eyy,ezz,eyz,exz,exy [std] [u11..u33]).
    Table,
}

/// `grainforce stress`.
#[derive(Debug, clap::Args)]
pub struct StressArgs {
    /// The diffraction grain file.
    #[arg(value_name = "FILE")]
    pub input: PathBuf,
    /// Its format.
    #[arg(long, value_enum)]
    pub format: StrainFormatArg,
    /// Material: model, symmetry + stiffness or preset, stress_unit, crystal_frame,
    /// reference_cell, strain_measure.
    #[arg(long, value_name = "TOML")]
    pub material: PathBuf,
    /// Unit of positions in the file where the format does not fix it (ImageD11 translations,
    /// tables): m, mm, um. HEXRD is always mm and MIDAS µm.
    #[arg(long, value_name = "UNIT")]
    pub length_unit: Option<String>,
    /// Reject grains with completeness below this.
    #[arg(long, value_name = "FRACTION")]
    pub min_completeness: Option<f64>,
    /// Reject grains with chi² above this.
    #[arg(long, value_name = "CHI2")]
    pub max_chi2: Option<f64>,
    /// Reject grains indexed with fewer peaks than this.
    #[arg(long, value_name = "N")]
    pub min_npks: Option<u64>,
    /// Output stresses: grain,x,y,z,sxx,syy,szz,syz,sxz,sxy (m, Pa, sample frame).
    #[arg(short, long, value_name = "CSV")]
    pub output: PathBuf,
    /// Also write the strains: grain,x,y,z,exx,eyy,ezz,eyz,exz,exy (tensor shear).
    #[arg(long, value_name = "CSV")]
    pub strain_out: Option<PathBuf>,
    /// Print nothing but warnings and errors (on stderr).
    #[arg(short, long)]
    pub quiet: bool,
}

/// Units of the input files, as declared by the user (never guessed; default SI).
#[derive(Debug, Clone, clap::Args)]
pub struct UnitArgs {
    /// Unit of every position and length in the input files: m, mm, um.
    #[arg(long, value_name = "UNIT", default_value = "m")]
    pub length_unit: String,
    /// Unit of stresses in the input files: Pa, kPa, MPa, GPa.
    #[arg(long, value_name = "UNIT", default_value = "Pa")]
    pub stress_unit: String,
    /// Unit of forces in the input files (prescribed forces, boundary totals): N, kN, mN.
    #[arg(long, value_name = "UNIT", default_value = "N")]
    pub force_unit: String,
}

impl UnitArgs {
    /// The validated units.
    pub fn resolve(&self) -> Result<crate::units::InputUnits, crate::units::UnitError> {
        Ok(crate::units::InputUnits { length: self.length_unit.parse()?, stress: self.stress_unit.parse()?, force: self.force_unit.parse()? })
    }
}

/// The estimator.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum MethodArg {
    /// Least squares on all equations.
    Lsq,
    /// Least squares on the measurements with force and moment balance exact.
    Equilibrium,
    /// Exact equilibrium, no tension and Coulomb friction (needs --friction, else no-tension only).
    Conic,
}

/// The least-squares backend.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum BackendArg {
    /// `normal` up to 60,000 unknowns (≈ 6,000 grains), `iterative` beyond or where the normal
    /// factor would not fit in the memory budget (`GRAINFORCE_MEMORY_BUDGET`).
    Auto,
    /// Cholesky of the normal equations with refinement (fast).
    Normal,
    /// Sparse QR (the reference).
    Qr,
    /// Dense SVD (small systems).
    Dense,
    /// Iterative least squares, CGLS without factorisation (10⁴ grains and more; local rank check).
    Iterative,
}

/// The solver of the conic estimator.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum ConicSolverArg {
    /// `clarabel` up to 20,000 unknowns (≈ 2,000 grains), `admm` beyond (and where clarabel's
    /// KKT factor would exceed the memory budget).
    Auto,
    /// Interior point (clarabel): the reference, to 1e-11.
    Clarabel,
    /// Operator splitting (ADMM over grains; no factorisation, for 10⁴ grains and more).
    Admm,
}

impl ConicSolverArg {
    fn resolve(self) -> crate::solve::ConicSolver {
        match self {
            ConicSolverArg::Auto => crate::solve::ConicSolver::Auto,
            ConicSolverArg::Clarabel => crate::solve::ConicSolver::Clarabel,
            ConicSolverArg::Admm => crate::solve::ConicSolver::Admm,
        }
    }
}

/// Solver options shared by `solve` and `run`.
#[derive(Debug, Clone, clap::Args)]
pub struct SolverArgs {
    /// Estimator.
    #[arg(long, value_enum, default_value = "lsq")]
    pub method: MethodArg,
    /// Coulomb friction coefficient μ for --method conic (omit for no-tension only; 0 for
    /// frictionless).
    #[arg(long, value_name = "MU")]
    pub friction: Option<f64>,
    /// Linear-algebra backend of the least-squares solve.
    #[arg(long, value_enum, default_value = "auto")]
    pub backend: BackendArg,
    /// Solver of --method conic.
    #[arg(long, value_enum, default_value = "auto")]
    pub conic_solver: ConicSolverArg,
    /// Tikhonov regularisation weight τ (scaled units) for --method conic: clarabel minimises
    /// ‖misfit‖ + ½τ‖x‖², the ADMM solvers ½‖misfit‖² + ½τ‖x‖² (the same answer only at τ = 0).
    #[arg(long, value_name = "TAU", default_value_t = 0.0)]
    pub tikhonov: f64,
    /// Weigh every equation equally instead of by the stresses' `std` column.
    #[arg(long)]
    pub unweighted: bool,
}

impl SolverArgs {
    /// The validated solver parameters.
    pub fn resolve(&self) -> Result<crate::solve::SolveParams, String> {
        use crate::solve::{Backend, Method, SolveParams, Weighting};
        if let Some(mu) = self.friction {
            if !(mu.is_finite() && mu >= 0.0) {
                return Err(format!("--friction {mu}: the friction coefficient must be ≥ 0"));
            }
            if self.method != MethodArg::Conic {
                return Err("--friction only applies to --method conic".into());
            }
        }
        if !(self.tikhonov.is_finite() && self.tikhonov >= 0.0) {
            return Err(format!("--tikhonov {}: must be ≥ 0", self.tikhonov));
        }
        conic_only(self.method == MethodArg::Conic, self.tikhonov != 0.0, self.conic_solver != ConicSolverArg::Auto)?;
        Ok(SolveParams {
            method: match self.method {
                MethodArg::Lsq => Method::LeastSquares,
                MethodArg::Equilibrium => Method::Equilibrium,
                MethodArg::Conic => Method::Conic { friction: self.friction },
            },
            backend: match self.backend {
                BackendArg::Auto => Backend::Auto,
                BackendArg::Normal => Backend::Normal,
                BackendArg::Qr => Backend::Qr,
                BackendArg::Dense => Backend::DenseSvd,
                BackendArg::Iterative => Backend::Iterative,
            },
            weighting: if self.unweighted { Weighting::Unit } else { Weighting::Measurement },
            tikhonov: self.tikhonov,
            conic_solver: self.conic_solver.resolve(),
            ..SolveParams::default()
        })
    }
}

/// `grainforce solve`.
// The doc strings are also the `--help` text, where `[…]` is literal, not a link.
#[allow(rustdoc::broken_intra_doc_links)]
#[derive(Debug, clap::Args)]
pub struct SolveArgs {
    /// Grains table: grain,x,y,z,volume (2D: grain,x,y,volume).
    #[arg(long, value_name = "CSV")]
    pub grains: PathBuf,
    /// Contacts table: contact,grain_a,grain_b,x,y,z [nx,ny,nz] [area] [fx,fy,fz].
    #[arg(long, value_name = "CSV")]
    pub contacts: PathBuf,
    /// Grain stresses: grain,sxx,syy,szz,syz,sxz,sxy [std] (2D: grain,sxx,syy,sxy [std]).
    #[arg(long, value_name = "CSV")]
    pub stress: PathBuf,
    /// Boundaries: [[boundary]] name, normal (outward), smooth, total_force, area.
    #[arg(long, value_name = "TOML")]
    pub boundaries: Option<PathBuf>,
    /// Declared input units.
    #[command(flatten)]
    pub units: UnitArgs,
    /// Specimen volume Ω for ⟨σ⟩, in length unit cubed (default: the box the boundaries bound).
    #[arg(long, value_name = "VOLUME")]
    pub volume: Option<f64>,
    /// Out-of-plane thickness of a 2D specimen, in length unit (for Ω from the boundaries).
    #[arg(long, value_name = "LENGTH")]
    pub thickness: Option<f64>,
    /// Solver options.
    #[command(flatten)]
    pub solver: SolverArgs,
    /// Output forces table: contact,grain_a,grain_b,fx,fy,fz,fn,ft (N).
    #[arg(short, long, value_name = "CSV")]
    pub output: PathBuf,
    /// Also write the summary as JSON.
    #[arg(long, value_name = "JSON")]
    pub summary: Option<PathBuf>,
    /// Print nothing but warnings and errors (on stderr).
    #[arg(short, long)]
    pub quiet: bool,
}

/// `grainforce plot`.
#[derive(Debug, clap::Args)]
pub struct PlotArgs {
    /// The results file (netCDF) written by `grainforce run`.
    #[arg(value_name = "RESULTS")]
    pub results: PathBuf,
    /// Output directory for the SVG and PNG files (created if needed).
    #[arg(short, long, value_name = "DIR")]
    pub output: PathBuf,
    /// The increment of the network, principal-stress and histogram figures (default: the last
    /// one with status ok).
    #[arg(long, value_name = "ID", allow_hyphen_values = true)]
    pub increment: Option<i64>,
    /// The plane of the network figures, two of x, y, z (default: xy in 2D, xz in 3D).
    #[arg(long, value_name = "AB")]
    pub axes: Option<String>,
    /// 3D: show only a slab of this thickness about the mid-plane along the third axis, with its
    /// unit (e.g. 2mm); default: project every grain.
    #[arg(long, value_name = "LENGTH")]
    pub slab: Option<String>,
    /// Print nothing but warnings and errors (on stderr).
    #[arg(short, long)]
    pub quiet: bool,
}

/// Dataset kind of `grainforce export-vtk`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum VtkFormatArg {
    /// VTK XML PolyData (.vtp).
    Vtp,
    /// VTK XML UnstructuredGrid (.vtu), for readers without PolyData (e.g. meshio).
    Vtu,
}

/// `grainforce export-vtk`.
#[derive(Debug, clap::Args)]
pub struct ExportVtkArgs {
    /// The results file (netCDF).
    #[arg(value_name = "RESULTS")]
    pub results: PathBuf,
    /// Output directory (created if needed): increment_ID.vtp per increment and forces.pvd.
    #[arg(short, long, value_name = "DIR")]
    pub output: PathBuf,
    /// Dataset kind.
    #[arg(long, value_enum, default_value = "vtp")]
    pub format: VtkFormatArg,
    /// Print nothing but warnings and errors (on stderr).
    #[arg(short, long)]
    pub quiet: bool,
}

/// `grainforce report`.
#[derive(Debug, clap::Args)]
pub struct ReportArgs {
    /// The results file (netCDF).
    #[arg(value_name = "RESULTS")]
    pub results: PathBuf,
    /// Report only this increment.
    #[arg(long, value_name = "ID", allow_hyphen_values = true)]
    pub increment: Option<i64>,
    /// Machine-readable JSON instead of text.
    #[arg(long)]
    pub json: bool,
}

/// Before [`run`] in the `grainforce` executable (only there: the probe re-invokes the running
/// executable as `grainforce probe-netcdf`, `probe-labels` or `probe-hdf5`): every netCDF and
/// HDF5 file is first read by a child process, since a damaged one may crash or hang the C
/// library ([`crate::probe`]). Without the executable's path, or with the environment variable
/// [`NO_PROBE_ENV`] set (tests that show what an unguarded read does), no probe.
pub fn enable_netcdf_probe(args: &Args) {
    if std::env::var_os(NO_PROBE_ENV).is_some_and(|v| !v.is_empty()) {
        return;
    }
    if !matches!(args.command, Command::ProbeNetcdf(_) | Command::ProbeLabels(_) | Command::ProbeHdf5(_)) {
        if let Ok(exe) = std::env::current_exe() {
            crate::output::netcdf::enable_probe(exe);
        }
    }
}

/// Runs the command; returns the process exit code.
pub fn run(args: Args) -> i32 {
    crate::output::atomic::ignore_file_size_signal();
    let result = match args.command {
        Command::Run(a) => run::run(a),
        Command::Merge(a) => merge::run(a),
        Command::Solve(a) => solve::run(a),
        Command::Check(a) => check::run(a),
        Command::Stress(a) => stress::run(a),
        Command::Fabric(a) => fabric::run(a),
        Command::Synth(a) => synth::run(a),
        Command::Demo(a) => demo::run(a),
        Command::Bench(a) => bench::run(a),
        Command::Plot(a) => plot::run(a),
        Command::ExportVtk(a) => vtk::run(a),
        Command::Report(a) => report::run(a),
        Command::ExportSystem(a) => export::run(a),
        Command::ProbeNetcdf(a) => crate::output::netcdf::probe_file(&a.file).map(|()| EXIT_OK).map_err(CliError::usage),
        Command::ProbeLabels(a) => {
            let out = std::io::stdout();
            let mut out = std::io::BufWriter::with_capacity(1 << 20, out.lock());
            match crate::fabric::volume::stream::write_stream(&a.file, &a.dataset, &mut out) {
                Ok(()) => Ok(EXIT_OK),
                Err(e) => {
                    drop(out);
                    // The parent reads this line back as the same error.
                    eprintln!("{}", crate::fabric::volume::stream::error_record(&e));
                    Err(CliError::usage(e))
                }
            }
        }
        Command::ProbeHdf5(a) => crate::probe::read_hdf5_through(&a.file).map(|()| EXIT_OK).map_err(CliError::usage),
    };
    match result {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {}", error_text(&e.error));
            e.code
        }
    }
}

/// The error and its causes, `: `-joined as anyhow's `{:#}`, but without a cause whose text the
/// message before it already holds (our errors often quote their source's text, e.g. the netCDF
/// library's, which the chain would then repeat).
fn error_text(e: &anyhow::Error) -> String {
    let mut out = String::new();
    for cause in e.chain() {
        let t = cause.to_string();
        if out.contains(&t) {
            continue;
        }
        if !out.is_empty() {
            out.push_str(": ");
        }
        out.push_str(&t);
    }
    out
}

/// An error with the exit code it maps to.
pub struct CliError {
    /// What went wrong.
    pub error: anyhow::Error,
    /// The exit code.
    pub code: i32,
}

impl CliError {
    /// Could not start (bad input or arguments): exit 2.
    pub fn usage(e: impl Into<anyhow::Error>) -> Self {
        CliError { error: e.into(), code: EXIT_USAGE }
    }
    /// Ran but failed: exit 1.
    pub fn failed(e: impl Into<anyhow::Error>) -> Self {
        CliError { error: e.into(), code: EXIT_FAILED }
    }
}

/// The command line as typed, for provenance headers.
pub fn command_line() -> String {
    std::env::args().collect::<Vec<_>>().join(" ")
}

/// As `--friction`: `--tikhonov` and `--conic-solver`, given (`tikhonov`, `solver`) for an
/// estimator other than the conic one (`conic` false), would be ignored; they are refused, not
/// silently dropped.
fn conic_only(conic: bool, tikhonov: bool, solver: bool) -> Result<(), String> {
    if !conic && tikhonov {
        return Err("--tikhonov only applies to --method conic".into());
    }
    if !conic && solver {
        return Err("--conic-solver only applies to --method conic".into());
    }
    Ok(())
}

/// Bad input (exit 2), before any work, if the output file `path` is a directory, or the
/// directory it goes into does not exist, is not a directory or takes no new files: a run would
/// otherwise compute everything and fail at the write (the atomic write's temporary file goes
/// beside `path`).
pub(crate) fn check_output_dir(path: &std::path::Path, flag: &str) -> Result<(), CliError> {
    if path.is_dir() {
        return Err(CliError::usage(anyhow::anyhow!("{}: the output ({flag}) is a directory: give a file name, e.g. {}", path.display(), path.join("out").display())));
    }
    let parent = match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p,
        _ => std::path::Path::new("."),
    };
    if !parent.is_dir() {
        let why = if parent.exists() { "is not a directory" } else { "does not exist" };
        return Err(CliError::usage(anyhow::anyhow!(
            "{}: the directory of the output ({flag} {}) {why}; create it (mkdir -p {}) or choose another",
            parent.display(),
            path.display(),
            parent.display()
        )));
    }
    // Outputs go to a temporary file beside the target, then are renamed: the directory must
    // take new files (a read-only mount, a directory without write permission).
    if let Err(e) = tempfile::Builder::new().prefix(".grainforce-write-check.").tempfile_in(parent) {
        return Err(CliError::usage(anyhow::anyhow!(
            "{}: cannot create files in the directory of the output ({flag} {}): {e}; make it writable or choose another",
            parent.display(),
            path.display()
        )));
    }
    Ok(())
}
