//! The bundled demo campaign: a synthetic triaxial loading sequence on quartz sand whose true
//! forces are known, written as a beamline run would give it.
//!
//! [`write_demo`] generates one polydisperse 3D packing ([`crate::synth::generate_loads`]) in a box
//! of six smooth platens under a confining stress and a rising axial (z) stress, and for every
//! increment the force network that carries the load. What it writes into the directory:
//! - `fabric/grains.csv`, `fabric/contacts.csv`: the CT fabric (m), the same in every increment;
//! - `incNNN/grains.out`: a HEXRD `fit-grains` file per increment: for each grain a random
//!   α-quartz orientation, its centroid in mm with 10 µm of position noise, and the elastic
//!   strain `ε = C⁻¹(U) : σ_true` (inverse of Hooke's law,
//!   [`crate::constitutive::Material::strain_of_stress`]) plus Gaussian noise of std `strain_noise`
//!   on every component;
//! - three grains mis-measured in every increment, as 3DXRD goes wrong: one with its strain
//!   multiplied by 3, one with its strain tensor rotated by 90° about x (a wrong orientation), and
//!   one with a dilatation of 1e-3 added (a wrong reference lattice parameter);
//! - `incNNN/forces_true.csv`: the true forces;
//! - `campaign.toml`: the manifest (α-quartz, the six platens with their areas, load-cell totals
//!   per increment, the identity frame transform).

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use nalgebra::{Rotation3, UnitQuaternion, Vector4};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

use crate::constitutive::Material;
use crate::fabric::{tables, Partner};
use crate::output::atomic::{write_atomic, WriteError};
use crate::output::csv::write_forces;
use crate::output::netcdf::ContactKey;
use crate::strain::hexrd::{format_grains_out, HexrdGrainOut};
use crate::synth::{generate_loads, Admissibility, SynthError, SynthParams};
use crate::tensor::{Mat3, Vec3};

/// Parameters of the demo campaign.
#[derive(Debug, Clone)]
pub struct DemoParams {
    /// Grains.
    pub grains: usize,
    /// Load increments.
    pub increments: usize,
    /// Seed of every random draw.
    pub seed: u64,
    /// Confining stress on the four lateral platens, Pa (tension positive: negative).
    pub confining: f64,
    /// Axial stress of the first and of the last increment, Pa.
    pub axial: (f64, f64),
    /// Standard deviation of every strain component's noise.
    pub strain_noise: f64,
}

impl Default for DemoParams {
    fn default() -> Self {
        DemoParams { grains: 2000, increments: 8, seed: 1, confining: -30e6, axial: (-50e6, -200e6), strain_noise: 1e-4 }
    }
}

impl DemoParams {
    /// The axial stress of increment `k`, Pa.
    pub fn axial_stress(&self, k: usize) -> f64 {
        let t = if self.increments > 1 { k as f64 / (self.increments - 1) as f64 } else { 0.0 };
        self.axial.0 + t * (self.axial.1 - self.axial.0)
    }
}

/// What the demo knows and the solver does not.
#[derive(Debug, Clone)]
pub struct DemoTruth {
    /// The manifest written.
    pub manifest: PathBuf,
    /// Per increment (by id, 0-based), the true force of every contact.
    pub forces: Vec<HashMap<ContactKey, Vec3>>,
    /// The mis-measured grains: (id, what was done to it).
    pub corrupted: Vec<(i64, &'static str)>,
    /// The axial load on the top platen per increment, N (compressive, positive).
    pub axial_load: Vec<f64>,
}

/// Why the demo could not be written.
#[derive(Debug, thiserror::Error)]
pub enum DemoError {
    /// Generating the packing.
    #[error(transparent)]
    Synth(#[from] SynthError),
    /// Writing a file.
    #[error(transparent)]
    Write(#[from] WriteError),
}

/// A uniformly random rotation (normalised Gaussian quaternion).
fn random_rotation(rng: &mut ChaCha8Rng) -> Mat3 {
    let q: [f64; 4] = std::array::from_fn(|_| StandardNormal.sample(rng));
    UnitQuaternion::from_quaternion(nalgebra::Quaternion::from_vector(Vector4::from(q))).to_rotation_matrix().into_inner()
}

/// Writes the demo campaign into `dir` (see the module documentation).
pub fn write_demo(dir: &Path, p: &DemoParams) -> Result<DemoTruth, DemoError> {
    let loads: Vec<Mat3> = (0..p.increments).map(|k| Mat3::from_diagonal(&Vec3::new(p.confining, p.confining, p.axial_stress(k)))).collect();
    let sp = SynthParams {
        n_grains: p.grains,
        seed: p.seed,
        friction: 0.5,
        boundary_stress: loads[0],
        // Exact force and moment balance without the cone program (a minute at this size): a few
        // contacts of the generated network may pull.
        admissibility: Admissibility::EquilibriumOnly,
        relax_iterations: 1500,
        // Near jamming: a coordination number of about 6.6, as CT finds in dense sand (denser
        // packings leave too few equations per unknown to average the strain noise out).
        packing_fraction: Some(0.62),
        ..SynthParams::default()
    };
    let seq = generate_loads(&sp, &loads)?;
    for sub in std::iter::once("fabric".to_string()).chain((0..p.increments).map(|k| format!("inc{k:03}"))) {
        let d = dir.join(sub);
        std::fs::create_dir_all(&d).map_err(|e| WriteError { path: d.clone(), source: e })?;
    }
    let fabric = &seq[0].fabric;
    let header = "grainforce demo campaign: a synthetic packing of quartz sand (true forces in incNNN/forces_true.csv)";
    tables::write_grains(&dir.join("fabric/grains.csv"), fabric, header)?;
    tables::write_contacts(&dir.join("fabric/contacts.csv"), fabric, header)?;

    let material = Material::preset("alpha-quartz").expect("a built-in preset");
    let mut rng = ChaCha8Rng::seed_from_u64(p.seed ^ 0x5eed_3d8d);
    let n = fabric.grains.len();
    let orientation: Vec<Mat3> = (0..n).map(|_| random_rotation(&mut rng)).collect();
    // 3DXRD centroids are good to ~10 µm.
    let position_noise: Vec<Vec3> = (0..n).map(|_| Vec3::from_fn(|_, _| { let z: f64 = StandardNormal.sample(&mut rng); 1e-5 * z })).collect();
    // Three distinct grains, away from the list's start so that they are not the first rows.
    let mut bad: Vec<usize> = Vec::new();
    while bad.len() < 3.min(n) {
        let g = rng.random_range(0..n);
        if !bad.contains(&g) {
            bad.push(g);
        }
    }
    let kinds = ["strain multiplied by 3", "strain rotated by 90 degrees about x", "dilatation of 1e-3 added (wrong lattice parameter)"];
    let rot90 = Rotation3::from_axis_angle(&Vec3::x_axis(), std::f64::consts::FRAC_PI_2).into_inner();

    let mut truth = DemoTruth {
        manifest: dir.join("campaign.toml"),
        forces: Vec::new(),
        corrupted: bad.iter().zip(kinds).map(|(&g, k)| (fabric.grains[g].id.0, k)).collect(),
        axial_load: Vec::new(),
    };
    let mut increments_toml = String::new();
    for (k, syn) in seq.iter().enumerate() {
        let rows: Vec<HexrdGrainOut> = (0..n)
            .map(|g| {
                let u = orientation[g];
                let mut eps = material.strain_of_stress(&syn.true_stress[g].0, Some(&u)).expect("an orientation is given");
                if let Some(j) = bad.iter().position(|&b| b == g) {
                    eps = match j {
                        0 => eps * 3.0,
                        1 => rot90 * eps * rot90.transpose(),
                        _ => eps + Mat3::identity() * 1e-3,
                    };
                }
                let noise = crate::tensor::sym_from_voigt(std::array::from_fn(|_| { let z: f64 = StandardNormal.sample(&mut rng); p.strain_noise * z }));
                let pos = (fabric.grains[g].centroid + position_noise[g]) * 1e3;
                HexrdGrainOut {
                    id: 1000 + g as i64,
                    completeness: rng.random_range(0.85..1.0),
                    chi2: rng.random_range(1e-4..3e-3),
                    orientation: u,
                    position_mm: pos,
                    stretch: Mat3::identity() + eps + noise,
                }
            })
            .collect();
        let inc_dir = dir.join(format!("inc{k:03}"));
        let text = format_grains_out(&rows);
        write_atomic(&inc_dir.join("grains.out"), |w| w.write_all(text.as_bytes()))?;
        write_forces(&inc_dir.join("forces_true.csv"), &syn.fabric, &syn.true_forces, &format!("{header}\nincrement {k}: the TRUE forces"))?;
        truth.forces.push(syn.fabric.contacts.iter().zip(&syn.true_forces).map(|(c, f)| (ContactKey::of(&syn.fabric, c), *f)).collect());

        // The load cell and the confining pressure give every platen's total force on the grains.
        let mut totals = Vec::new();
        let mut axial_load = 0.0;
        for (bi, b) in syn.fabric.boundaries.iter().enumerate() {
            let t: Vec3 = syn.fabric.contacts.iter().zip(&syn.true_forces).filter(|(c, _)| c.b == Partner::Boundary(bi)).map(|(_, f)| *f).sum();
            if b.name == "zmax" {
                axial_load = t.z.abs();
            }
            totals.push(format!("{} = [{:?}, {:?}, {:?}]", b.name, t.x, t.y, t.z));
        }
        truth.axial_load.push(axial_load);
        increments_toml += &format!(
            "\n[[increment]]\nid = {k}\ngrains = \"fabric/grains.csv\"\ncontacts = \"fabric/contacts.csv\"\nstrain = \"inc{k:03}/grains.out\"\nstrain_format = \"hexrd\"\nvolume = {vol:?}\napplied_load = {axial_load:?}\nboundary_force = {{ {} }}\n",
            totals.join(", "),
            vol = syn.volume,
        );
    }

    let mut boundaries = String::new();
    for b in &fabric.boundaries {
        boundaries += &format!(
            "\n[[boundary]]\nname = \"{}\"\nnormal = [{:?}, {:?}, {:?}]\nsmooth = true\narea = {:?}\n",
            b.name,
            b.normal.x,
            b.normal.y,
            b.normal.z,
            b.area.unwrap_or(f64::NAN)
        );
    }
    let manifest = format!(
        r#"# grainforce demo campaign: {n} grains of quartz sand in a box of six smooth platens, {ni} load
# increments of rising axial (z) stress ({a0:.0} to {a1:.0} MPa) at {c:.0} MPa confinement.
# Fabric from "CT" (fabric/), strains from "3DXRD" (incNNN/grains.out, HEXRD format, strain noise
# {noise:e}), three grains mis-measured in every increment. Generated by `grainforce demo`.
[campaign]
name = "grainforce-demo"
dimensions = 3
length_unit = "m"       # the tables; HEXRD files are always mm
stress_unit = "MPa"
force_unit = "N"
{strain_std}

[material]
preset = "alpha-quartz"

[solver]
method = "lsq"

[diagnostics]
# flag mis-measured grains by a chi-square test of each grain's stress residual and solve again
# without them (docs/diagnostics.md)
flag_outliers = true

[quality]
min_completeness = 0.8

[matching]
tolerance = 1e-4        # m: 0.1 mm, a fifth of a grain radius
frame_transform = {{ rotation_vector_deg = [0.0, 0.0, 0.0], translation = [0.0, 0.0, 0.0] }}
{boundaries}{increments_toml}"#,
        ni = p.increments,
        a0 = p.axial.0 / 1e6,
        a1 = p.axial.1 / 1e6,
        c = p.confining / 1e6,
        noise = p.strain_noise,
        strain_std = if p.strain_noise > 0.0 { format!("strain_std = {:e}  # 3DXRD strain uncertainty, per component", p.strain_noise) } else { String::new() },
    );
    write_atomic(&truth.manifest, |w| w.write_all(manifest.as_bytes()))?;
    Ok(truth)
}
