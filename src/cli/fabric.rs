//! `grainforce fabric`: a labelled CT volume to the fabric tables.

use std::io::IsTerminal;

use super::{CliError, FabricArgs, FabricFormat, EXIT_OK};
use crate::fabric::volume::{extract_fabric, Face, VolumeParams};
use crate::tensor::Vec3;
use crate::units::parse_length;

fn pair<'a>(s: &'a str, flag: &str) -> Result<(&'a str, &'a str), CliError> {
    s.split_once('=')
        .filter(|(k, v)| !k.trim().is_empty() && !v.trim().is_empty())
        .map(|(k, v)| (k.trim(), v.trim()))
        .ok_or_else(|| CliError::usage(anyhow::anyhow!("{flag} '{s}': expected KEY=NAME")))
}

pub(super) fn run(a: FabricArgs) -> Result<i32, CliError> {
    // Up front, not after the extraction: the output is a directory.
    if a.output.exists() && !a.output.is_dir() {
        return Err(CliError::usage(anyhow::anyhow!(
            "-o {}: is a file; grainforce fabric writes a directory (grains.csv and contacts.csv, or fabric.h5): give a directory",
            a.output.display()
        )));
    }
    let file = a.labels.display();
    let voxel = match a.voxel_size.as_deref() {
        None => {
            return Err(CliError::usage(anyhow::anyhow!(
                "{file}: no voxel size: give the edge of a voxel of this labelled volume with its unit, e.g. --voxel-size 6.5um (or 1e-5m, 0.0065mm)"
            )))
        }
        Some(s) => parse_length(s).map_err(|e| CliError::usage(anyhow::anyhow!("{file}: --voxel-size {s}: {e}")))?,
    };
    if voxel <= 0.0 {
        let s = a.voxel_size.as_deref().unwrap_or_default();
        return Err(CliError::usage(anyhow::anyhow!(
            "{file}: --voxel-size {s}: the voxel size must be a positive length: give the edge of a voxel of this volume with its unit, e.g. --voxel-size 6.5um"
        )));
    }
    let mut p = VolumeParams::new(voxel);
    if let Some(o) = &a.origin {
        let v: Vec<f64> = o
            .split(',')
            .map(|t| t.trim().parse::<f64>())
            .collect::<Result<_, _>>()
            .ok()
            .filter(|v: &Vec<f64>| v.len() == 3 && v.iter().all(|x| x.is_finite()))
            .ok_or_else(|| CliError::usage(anyhow::anyhow!("--origin '{o}': expected three numbers in metres, x,y,z")))?;
        p.origin = Vec3::new(v[0], v[1], v[2]);
    }
    p.dataset = a.dataset.clone();
    p.min_area_voxels = a.min_area;
    p.exclude_cut = a.exclude_cut;
    p.area_curvature_correction = !a.no_area_correction;
    for b in &a.boundary {
        let (face, name) = pair(b, "--boundary")?;
        let face: Face = face.parse().map_err(|e| CliError::usage(anyhow::anyhow!("--boundary '{b}': {e}")))?;
        p.domain_boundaries.push((face, name.to_string()));
    }
    for b in &a.platen {
        let (label, name) = pair(b, "--platen")?;
        let label: u32 = label.parse().map_err(|_| CliError::usage(anyhow::anyhow!("--platen '{b}': the label must be a positive integer")))?;
        p.platen_labels.push((label, name.to_string()));
    }
    let show = !a.quiet && std::io::stderr().is_terminal();
    let bar = show.then(|| {
        let b = indicatif::ProgressBar::new(1);
        b.set_style(indicatif::ProgressStyle::with_template("{msg} [{bar:40}] {pos}/{len} slabs, {eta} left").expect("valid template"));
        b.set_message(format!("{}", a.labels.display()));
        b
    });
    let progress = |done: usize, total: usize| {
        if let Some(b) = &bar {
            b.set_length(total as u64);
            b.set_position(done as u64);
        }
    };
    let fab = extract_fabric(&a.labels, &p, &progress).map_err(CliError::usage)?;
    if let Some(b) = bar {
        b.finish_and_clear();
    }
    // A platen label that is not in the volume is a mistake (a typo, or another segmentation):
    // the real platen would silently be a grain. As the manifest's `platens` refuses it.
    let absent: Vec<String> = p.platen_labels.iter().filter(|(l, _)| !fab.info.platens_found.contains(l)).map(|(l, n)| format!("{l}={n}")).collect();
    if !absent.is_empty() {
        return Err(CliError::usage(anyhow::anyhow!(
            "{}: --platen {}: no voxel has that label: give the platen's label in this segmentation (nothing was written)",
            a.labels.display(),
            absent.join(", --platen ")
        )));
    }
    match a.format {
        FabricFormat::Csv => fab.write_tables(&a.output).map_err(CliError::failed)?,
        FabricFormat::H5 => {
            std::fs::create_dir_all(&a.output).map_err(|e| CliError::failed(anyhow::anyhow!("cannot create {}: {e}", a.output.display())))?;
            fab.write_h5(&a.output.join("fabric.h5")).map_err(CliError::failed)?
        }
    }
    if !a.quiet {
        let nb = fab.contacts.iter().filter(|c| matches!(c.partner, crate::fabric::volume::VolumePartner::Boundary(_))).count();
        let cut = fab.grains.iter().filter(|g| g.cut()).count();
        println!(
            "{}: {} grains ({} cut by the field of view), {} contacts ({} on boundaries) → {}",
            a.labels.display(),
            fab.grains.len(),
            cut,
            fab.contacts.len(),
            nb,
            a.output.display()
        );
        let i = &fab.info;
        println!(
            "dropped: {} contacts below --min-area, {} cut grains (and {} of their contacts); platen labels found: {:?}",
            i.small_contacts_dropped, i.cut_grains_excluded, i.cut_contacts_excluded, i.platens_found
        );
    }
    Ok(EXIT_OK)
}
