//! Round trips, merges, malformed files and the schema, on generated results whose every value is
//! known.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use super::*;
use crate::tensor::{Mat3, Vec3};

/// A distinct, exactly representable value for every (increment, item, slot).
fn val(k: i64, item: i64, slot: i64) -> f64 {
    (k * 10_000 + item * 10 + slot) as f64 * 0.25 - 7.0
}

fn tensor(k: i64, item: i64, base: i64) -> Mat3 {
    let s = |i: i64| val(k, item, base + i);
    // Symmetric, as stresses are; the file stores all d×d components anyway.
    Mat3::new(s(0), s(5), s(4), s(5), s(1), s(3), s(4), s(3), s(2))
}

fn meta() -> ResultsMeta {
    let mut m = ResultsMeta::new(
        "Test campaign results",
        "beads-2026",
        "grainforce solve campaign.toml",
    );
    m.solver_settings = vec![
        ("method".into(), "equilibrium_exact".into()),
        ("alpha".into(), "0.5".into()),
    ];
    m.flag_rule = "misfit > 3 (median absolute deviation)".into();
    m.extra_variables = vec![
        ExtraVariable {
            name: "chi2".into(),
            kind: ExtraKind::Increment,
            units: "1".into(),
            long_name: "chi-squared".into(),
        },
        ExtraVariable {
            name: "grain_leverage".into(),
            kind: ExtraKind::Grain,
            units: "1".into(),
            long_name: "leverage".into(),
        },
        ExtraVariable {
            name: "contact_z".into(),
            kind: ExtraKind::Contact,
            units: "1".into(),
            long_name: "z-score".into(),
        },
    ];
    m
}

/// Increment `k` of a campaign over grains 1..=5 and contacts between them and boundary `zmax`;
/// grain 5 only exists from increment 2 on, grain 3 has no measurement in increment 1, and the
/// contacts change.
fn increment(k: i64, dim: usize) -> IncrementRecord {
    let z = |v: Vec3| {
        if dim == 2 {
            Vec3::new(v.x, v.y, 0.0)
        } else {
            v
        }
    };
    let zm = |m: Mat3| {
        if dim == 2 {
            let mut o = Mat3::zeros();
            o.fixed_view_mut::<2, 2>(0, 0)
                .copy_from(&m.fixed_view::<2, 2>(0, 0));
            o
        } else {
            m
        }
    };
    let mut inc = IncrementRecord::new(k * 10);
    inc.applied_load = if k == 1 { None } else { Some(val(k, 0, 1)) };
    inc.status = if k == 3 {
        status::RANK_DEFICIENT
    } else {
        status::OK
    };
    inc.message = if k == 3 {
        "2 contacts span the null space of K".into()
    } else {
        String::new()
    };
    inc.n_grains = 4 + (k >= 2) as i64;
    inc.n_contacts = 5;
    inc.n_unknowns = 13 + k;
    inc.n_equations = 48 + k;
    inc.rank = 13;
    inc.n_flagged = k;
    inc.relative_residual = if k == 3 { f64::NAN } else { 1e-3 * k as f64 };
    inc.condition_estimate = (k != 1).then_some(1e4 * k as f64);
    inc.macro_stress_measured = zm(tensor(k, 0, 20));
    inc.macro_stress_reconstructed = zm(tensor(k, 0, 30));
    inc.macro_stress_applied = (k != 2).then(|| zm(tensor(k, 0, 40)));
    if k != 2 {
        inc.extra.insert("chi2".into(), val(k, 0, 9));
    }
    let grains: Vec<i64> = if k >= 2 {
        vec![5, 1, 2, 3, 4]
    } else {
        vec![4, 3, 2, 1]
    };
    for g in grains {
        let mut r = GrainRecord::new(
            g,
            z(Vec3::new(val(k, g, 0), val(k, g, 1), val(k, g, 2))),
            1e-9 * g as f64,
        );
        r.stress_measured = (!(k == 1 && g == 3)).then(|| zm(tensor(k, g, 3)));
        r.stress_reconstructed = Some(zm(tensor(k, g, 13)));
        r.misfit = (g != 4).then_some(val(k, g, 7) / 100.0);
        r.flagged = match g {
            1 => Some(true),
            2 => None,
            _ => Some(false),
        };
        if g % 2 == 1 {
            r.extra.insert("grain_leverage".into(), val(k, g, 8));
        }
        inc.grains.push(r);
    }
    let mut keys = vec![
        ContactKey::grains(1, 2),
        ContactKey::grains(2, 3),
        ContactKey::boundary(1, "zmax"),
        ContactKey::boundary(3, "xmin"),
    ];
    keys.push(if k >= 2 {
        ContactKey::grains(1, 5)
    } else {
        ContactKey::grains(3, 4)
    });
    for (c, key) in keys.into_iter().enumerate() {
        let c = c as i64 + 100;
        let n = (c != 103).then(|| z(Vec3::new(0.6, 0.8, 0.0)));
        let f =
            (!(k == 3 && c == 101)).then(|| z(Vec3::new(val(k, c, 0), val(k, c, 1), val(k, c, 2))));
        let std = (c % 2 == 0).then(|| z(Vec3::new(0.5, 0.25, 0.125)));
        let mut r = ContactRecordOut::new(
            key,
            z(Vec3::new(val(k, c, 3), val(k, c, 4), val(k, c, 5))),
            n,
            f,
            std,
        );
        r.area = (c % 2 == 1).then_some(val(k, c, 7) * 1e-9);
        if c == 102 {
            r.extra.insert("contact_z".into(), val(k, c, 6));
        }
        inc.contacts.push(r);
    }
    inc
}

fn sample(dim: usize, ks: &[i64]) -> ResultsFile {
    ResultsFile::from_increments(meta(), dim, ks.iter().map(|&k| increment(k, dim)).collect())
        .unwrap()
}

fn tmp(dir: &tempfile::TempDir, name: &str) -> PathBuf {
    dir.path().join(name)
}

#[test]
fn from_increments_builds_sorted_unions() {
    let r = sample(3, &[3, 1, 2]);
    assert_eq!(r.increment_ids(), vec![10, 20, 30]);
    assert_eq!(r.grain_ids, vec![1, 2, 3, 4, 5]);
    let labels: Vec<String> = r.contacts.iter().map(|c| c.to_string()).collect();
    assert_eq!(labels, ["1-2", "1-5", "1-zmax", "2-3", "3-4", "3-xmin"]);
    assert_eq!(
        r.increments[0]
            .grains
            .iter()
            .map(|g| g.id)
            .collect::<Vec<_>>(),
        vec![1, 2, 3, 4]
    );
    assert_eq!(r.contact_index()[&ContactKey::boundary(3, "xmin")], 5);
    assert_eq!(r.grain_index()[&4], 3);
}

#[test]
fn from_increments_rejects_duplicates() {
    let e = ResultsFile::from_increments(meta(), 3, vec![increment(1, 3), increment(1, 3)])
        .unwrap_err();
    assert!(e.to_string().contains("increment 10 appears twice"), "{e}");
    let mut inc = increment(1, 3);
    inc.grains.push(inc.grains[0].clone());
    let e = ResultsFile::from_increments(meta(), 3, vec![inc]).unwrap_err();
    assert!(e.to_string().contains("grain 4 appears twice"), "{e}");
    let e = ResultsFile::from_increments(meta(), 4, vec![]).unwrap_err();
    assert!(e.to_string().contains("2 or 3"), "{e}");
}

#[test]
fn normal_and_tangential_force_from_force() {
    // f = (-3, 4, 0) on a contact with n = x: fn = 3 (compression), ft = 4.
    let r = ContactRecordOut::new(
        ContactKey::grains(1, 2),
        Vec3::zeros(),
        Some(Vec3::x()),
        Some(Vec3::new(-3.0, 4.0, 0.0)),
        None,
    );
    assert_eq!(r.normal_force, Some(3.0));
    assert_eq!(r.tangential_force, Some(4.0));
}

#[test]
fn records_from_a_fabric_use_ids_names_and_the_boundary_normal() {
    use crate::fabric::{
        Boundary, ContactId, ContactRecord, Dim, Fabric, FabricSources, Grain, GrainId, PartnerRef,
    };
    let grain = |id: i64, x: f64| Grain {
        id: GrainId(id),
        centroid: Vec3::new(x, 0.0, 0.0),
        volume: 1e-9,
    };
    let contact = |id: i64, a: i64, b: PartnerRef, normal: Option<Vec3>| ContactRecord {
        id: ContactId(id),
        grain_a: GrainId(a),
        grain_b: b,
        point: Vec3::new(0.5e-3, 0.0, 0.0),
        normal,
        area: Some(2e-8),
        prescribed: [None; 3],
        line: None,
    };
    let wall = Boundary {
        name: "zmax".into(),
        normal: Vec3::z(),
        smooth: true,
        total_force: None,
        area: None,
    };
    let fabric = Fabric::new(
        Dim::Three,
        vec![grain(40, 1e-3), grain(12, 0.0)],
        vec![
            contact(1, 12, PartnerRef::Grain(GrainId(40)), Some(Vec3::x())),
            contact(2, 40, PartnerRef::Boundary("zmax".into()), None),
        ],
        vec![wall],
        &FabricSources::default(),
    )
    .unwrap();
    let f = Some(Vec3::new(-2.0, 0.0, -5.0));
    let a = ContactRecordOut::from_fabric(&fabric, &fabric.contacts[0], f, None);
    assert_eq!(a.key, ContactKey::grains(12, 40));
    assert_eq!(
        (a.normal_force, a.tangential_force, a.area),
        (Some(2.0), Some(5.0), Some(2e-8))
    );
    let b = ContactRecordOut::from_fabric(&fabric, &fabric.contacts[1], f, None);
    assert_eq!(b.key, ContactKey::boundary(40, "zmax"));
    assert_eq!(b.key.to_string(), "40-zmax");
    assert_eq!(
        (b.normal, b.normal_force, b.tangential_force),
        (Some(Vec3::z()), Some(5.0), Some(2.0))
    );
}

#[test]
fn no_normal_no_normal_force() {
    let f = Some(Vec3::new(-3.0, 4.0, 0.0));
    let r = ContactRecordOut::new(ContactKey::grains(1, 2), Vec3::zeros(), None, f, None);
    assert_eq!((r.normal_force, r.tangential_force), (None, None));
}

#[test]
fn round_trip_3d_is_exact() {
    let dir = tempfile::tempdir().unwrap();
    let p = tmp(&dir, "r.nc");
    let r = sample(3, &[1, 2, 3]);
    write_results(&p, &r).unwrap();
    let back = read_results(&p).unwrap();
    assert!(
        back.same_content(&r),
        "round trip differs:\n{back:#?}\nvs\n{r:#?}"
    );
    // The parts without NaN compare equal with the derived PartialEq too.
    assert_eq!(back.meta, r.meta);
    assert_eq!(back.grain_ids, r.grain_ids);
    assert_eq!(back.contacts, r.contacts);
    assert_eq!(back.increments[0].grains, r.increments[0].grains);
    assert_eq!(back.increments[1].contacts, r.increments[1].contacts);
    // Absent values come back as absent, NaN as NaN.
    assert!(back.increments[0].applied_load.is_none());
    assert!(back.increments[2].relative_residual.is_nan());
    assert!(back.increments[1].macro_stress_applied.is_none());
    assert!(back.increments[0].grains[2].stress_measured.is_none());
    assert_eq!(back.increments[0].grains[1].flagged, None);
    assert_eq!(back.increments[0].grains[0].flagged, Some(true));
    assert!(back.increments[2]
        .contacts
        .iter()
        .find(|c| c.key == ContactKey::grains(2, 3))
        .unwrap()
        .force
        .is_none());
    // Grain 5 is absent from increment 10 and present in 20.
    assert!(back.increments[0].grains.iter().all(|g| g.id != 5));
    assert!(back.increments[1].grains.iter().any(|g| g.id == 5));
    assert_eq!(
        back.increments[2].message,
        "2 contacts span the null space of K"
    );
}

#[test]
fn same_content_sees_a_single_changed_value() {
    let r = sample(3, &[1, 2]);
    let mut s = r.clone();
    assert!(s.same_content(&r));
    s.increments[1].contacts[3].force.as_mut().unwrap()[2] += 0.25;
    assert!(!s.same_content(&r));
    let mut s = r.clone();
    s.meta.history.push('x');
    assert!(!s.same_content(&r) && s.same_data(&r));
    let mut s = r.clone();
    s.increments[0].grains[0]
        .extra
        .insert("grain_leverage".into(), 1.0);
    assert!(!s.same_content(&r));
}

#[test]
fn round_trip_2d_stores_only_plane_components() {
    let dir = tempfile::tempdir().unwrap();
    let p = tmp(&dir, "r2.nc");
    let r = sample(2, &[1, 2, 3]);
    write_results(&p, &r).unwrap();
    let back = read_results(&p).unwrap();
    assert_eq!(back.dim, 2);
    assert!(back.same_content(&r));
    let f = ::netcdf::open(&p).unwrap();
    assert_eq!(f.dimension_len("component"), Some(2));
    assert_eq!(
        f.variable("grain_stress_measured").unwrap().len(),
        3 * 5 * 4
    );
    // A 2D record with NaN in its (unstored) z entries still round-trips: only x, y count.
    let mut r = sample(2, &[1]);
    r.increments[0].macro_stress_measured[(2, 2)] = f64::NAN;
    write_results(&p, &r).unwrap();
    assert!(read_results(&p).unwrap().same_content(&r));
}

#[test]
fn empty_files_round_trip() {
    let dir = tempfile::tempdir().unwrap();
    let p = tmp(&dir, "empty.nc");
    let r = ResultsFile::from_increments(meta(), 3, vec![]).unwrap();
    write_results(&p, &r).unwrap();
    assert!(read_results(&p).unwrap().same_content(&r));
    // One failed increment: no grains, no contacts.
    let mut inc = IncrementRecord::new(7);
    inc.status = status::INPUT_ERROR;
    inc.message = "grains.csv:3: column 'x': not a number".into();
    let r = ResultsFile::from_increments(meta(), 3, vec![inc]).unwrap();
    write_results(&p, &r).unwrap();
    let back = read_results(&p).unwrap();
    assert!(back.same_content(&r));
    assert_eq!(back.increments[0].status, status::INPUT_ERROR);
}

#[test]
fn every_variable_has_units_and_long_name_and_floats_a_nan_fill() {
    let dir = tempfile::tempdir().unwrap();
    let p = tmp(&dir, "r.nc");
    write_results(&p, &sample(3, &[1, 2])).unwrap();
    let f = ::netcdf::open(&p).unwrap();
    let mut n = 0;
    for v in f.variables() {
        n += 1;
        let name = v.name();
        for a in ["units", "long_name"] {
            assert!(v.attribute(a).is_some(), "{name} has no {a}");
        }
        if v.vartype() == ::netcdf::types::NcVariableType::Float(::netcdf::types::FloatType::F64) {
            let fill: Option<f64> = v.fill_value().unwrap();
            assert!(fill.is_some_and(f64::is_nan), "{name} fill {fill:?}");
        }
    }
    assert_eq!(
        n,
        write::BUILTIN_NAMES.len() - 1 + 3,
        "every built-in name but the contact dimension, plus 3 extras"
    );
    let units = |v: &str| match f
        .variable(v)
        .unwrap()
        .attribute_value("units")
        .unwrap()
        .unwrap()
    {
        ::netcdf::AttributeValue::Str(s) => s,
        o => panic!("{o:?}"),
    };
    assert_eq!(units("contact_force"), "N");
    assert_eq!(units("grain_volume"), "m3");
    assert_eq!(units("macro_stress_applied"), "Pa");
    assert_eq!(units("grain_centroid"), "m");
}

#[test]
fn writing_twice_gives_identical_bytes() {
    let dir = tempfile::tempdir().unwrap();
    let (a, b) = (tmp(&dir, "a.nc"), tmp(&dir, "b.nc"));
    let r = sample(3, &[1, 2, 3]);
    write_results(&a, &r).unwrap();
    write_results(&b, &r).unwrap();
    assert!(
        std::fs::read(&a).unwrap() == std::fs::read(&b).unwrap(),
        "two writes of the same results differ"
    );
}

/// Every variable of `a` and `b`: same names, dimensions, type, attributes (but `history`) and
/// values, bit for bit.
fn assert_same_file_content(a: &Path, b: &Path) {
    let (fa, fb) = (::netcdf::open(a).unwrap(), ::netcdf::open(b).unwrap());
    let attrs = |f: &::netcdf::File| -> Vec<(String, String)> {
        f.attributes()
            .filter(|x| x.name() != "history")
            .map(|x| (x.name().to_string(), format!("{:?}", x.value().unwrap())))
            .collect()
    };
    assert_eq!(attrs(&fa), attrs(&fb));
    let names = |f: &::netcdf::File| f.variables().map(|v| v.name()).collect::<Vec<_>>();
    assert_eq!(names(&fa), names(&fb));
    for va in fa.variables() {
        let name = va.name();
        let vb = fb.variable(&name).unwrap();
        let dims = |v: &::netcdf::Variable| {
            v.dimensions()
                .iter()
                .map(|d| (d.name(), d.len()))
                .collect::<Vec<_>>()
        };
        assert_eq!(dims(&va), dims(&vb), "{name}");
        assert_eq!(va.vartype(), vb.vartype(), "{name}");
        let at = |v: &::netcdf::Variable| {
            v.attributes()
                .map(|x| (x.name().to_string(), format!("{:?}", x.value().unwrap())))
                .collect::<Vec<_>>()
        };
        assert_eq!(at(&va), at(&vb), "{name}");
        if va.vartype() == ::netcdf::types::NcVariableType::String {
            for i in 0..va.len() {
                assert_eq!(
                    va.get_string([i]).unwrap(),
                    vb.get_string([i]).unwrap(),
                    "{name}[{i}]"
                );
            }
        } else if va.len() > 0 {
            assert_eq!(
                va.get_raw_values(..).unwrap(),
                vb.get_raw_values(..).unwrap(),
                "{name}"
            );
        }
    }
}

#[test]
fn merge_of_parts_equals_the_single_run() {
    let dir = tempfile::tempdir().unwrap();
    let single = tmp(&dir, "single.nc");
    write_results(&single, &sample(3, &[1, 2, 3])).unwrap();
    // Shard 1 has increments 30 and 10 (grain 5 and contact 1-5 only in 30), shard 2 has 20 and,
    // as a resumed part would, 30 again.
    let (p1, p2) = (tmp(&dir, "part1.nc"), tmp(&dir, "part2.nc"));
    let mut s1 = sample(3, &[3, 1]);
    s1.meta.history = "grainforce solve --shard 1/2".into();
    let mut s2 = sample(3, &[2, 3]);
    s2.meta.history = "grainforce solve --shard 2/2".into();
    write_results(&p1, &s1).unwrap();
    write_results(&p2, &s2).unwrap();
    // Listed in the other order: the result does not depend on it, but for history.
    let m = merge(&[p2.clone(), p1.clone()]).unwrap();
    assert!(m.same_data(&sample(3, &[1, 2, 3])));
    assert_eq!(
        m.meta.history,
        "grainforce solve --shard 2/2\ngrainforce solve --shard 1/2"
    );
    let merged = tmp(&dir, "merged.nc");
    write_results(&merged, &m).unwrap();
    assert_same_file_content(&single, &merged);

    // The streaming merge writes the same file, one increment at a time.
    let plan = MergePlan::new(&[p2.clone(), p1.clone()]).unwrap();
    assert_eq!(plan.increment_ids(), vec![10, 20, 30]);
    assert_eq!(plan.meta, m.meta);
    let streamed = tmp(&dir, "streamed.nc");
    let w = plan.write(&streamed).unwrap();
    assert_eq!(
        (w.increment_ids.clone(), w.grains, w.contacts),
        (vec![10, 20, 30], 5, 6)
    );
    assert_same_file_content(&single, &streamed);
    assert!(read_results(&streamed).unwrap().same_content(&m));
}

/// Each increment of `ks` in a one-increment file of its own (as the checkpoints of a run), in
/// `dir`; the sources of a streamed write of them.
fn checkpoints(dir: &tempfile::TempDir, dim: usize, ks: &[i64]) -> Vec<IncrementSource> {
    ks.iter()
        .map(|&k| {
            let p = tmp(dir, &format!("increment_{k}.nc"));
            write_results(&p, &sample(dim, &[k])).unwrap();
            IncrementSource {
                id: k * 10,
                path: p,
                position: 0,
            }
        })
        .collect()
}

/// A contact listed as 3-4 in one increment and 4-3 in another (another segmentation's order) is
/// one contact, 3-4, the 4-3 records flipped: force and normal negated, the rest kept. In memory,
/// and in the streamed write from files that each hold one orientation.
#[test]
fn a_pair_listed_both_ways_is_one_contact() {
    for dim in [3, 2] {
        let dir = tempfile::tempdir().unwrap();
        let straight = sample(dim, &[0, 1]);
        let mut reversed = increment(1, dim);
        let at = reversed.contacts.iter().position(|c| c.key == ContactKey::grains(3, 4)).unwrap();
        let c = reversed.contacts[at].clone().flipped();
        assert_eq!(c.key, ContactKey::grains(4, 3));
        assert_eq!(c.force.map(|f| -f), reversed.contacts[at].force);
        assert_eq!((c.normal_force, c.tangential_force), (reversed.contacts[at].normal_force, reversed.contacts[at].tangential_force));
        reversed.contacts[at] = c;
        // Listed one way only, it keeps that way.
        let alone = ResultsFile::from_increments(meta(), dim, vec![reversed.clone()]).unwrap();
        assert!(alone.contacts.contains(&ContactKey::grains(4, 3)) && !alone.contacts.contains(&ContactKey::grains(3, 4)));
        // Both ways: one contact, as if listed 3-4 throughout.
        let both = ResultsFile::from_increments(meta(), dim, vec![increment(0, dim), reversed.clone()]).unwrap();
        assert!(both.same_content(&straight), "{dim}D in memory");
        let whole = tmp(&dir, "whole.nc");
        write_results(&whole, &straight).unwrap();
        let (p0, p1) = (tmp(&dir, "p0.nc"), tmp(&dir, "p1.nc"));
        write_results(&p0, &sample(dim, &[0])).unwrap();
        write_results(&p1, &alone).unwrap();
        let id = |k: i64| increment(k, dim).id;
        let sources = vec![IncrementSource { id: id(0), path: p0, position: 0 }, IncrementSource { id: id(1), path: p1, position: 0 }];
        let streamed = tmp(&dir, "streamed.nc");
        write_results_from(&streamed, &straight.meta, dim, &sources).unwrap();
        assert_same_file_content(&whole, &streamed);
    }
}

#[test]
fn streamed_file_equals_the_file_written_from_memory() {
    for dim in [3, 2] {
        let dir = tempfile::tempdir().unwrap();
        let whole = tmp(&dir, "whole.nc");
        let r = sample(dim, &[1, 2, 3]);
        write_results(&whole, &r).unwrap();
        // Given out of order: the file is by id.
        let sources = checkpoints(&dir, dim, &[3, 1, 2]);
        let streamed = tmp(&dir, "streamed.nc");
        let w = write_results_from(&streamed, &r.meta, dim, &sources).unwrap();
        assert_eq!(w.increment_ids, vec![10, 20, 30]);
        assert_eq!((w.grains, w.contacts), (r.grain_ids.len(), r.contacts.len()));
        assert_same_file_content(&whole, &streamed);
        // history too: same metadata.
        assert!(read_results(&streamed).unwrap().same_content(&r), "{dim}D");
        // Increments taken from a file of several (as --resume takes them from an earlier
        // output) equal those of the checkpoints.
        let mixed = vec![
            IncrementSource {
                id: 10,
                path: whole.clone(),
                position: 0,
            },
            sources[2].clone(),
            IncrementSource {
                id: 30,
                path: whole.clone(),
                position: 2,
            },
        ];
        let again = tmp(&dir, "mixed.nc");
        write_results_from(&again, &r.meta, dim, &mixed).unwrap();
        assert_same_file_content(&whole, &again);
    }
}

#[test]
fn streamed_file_takes_the_keys_of_the_increments_taken_only() {
    let dir = tempfile::tempdir().unwrap();
    let whole = tmp(&dir, "whole.nc");
    write_results(&whole, &sample(3, &[1, 2, 3])).unwrap();
    // Increments 20 and 30 only: contact 3-4 (increment 10 only) is in the file's coordinates but
    // must not be in the output, as a run over 20 and 30 does not have it.
    let sources: Vec<IncrementSource> = [(20, 1), (30, 2)]
        .into_iter()
        .map(|(id, position)| IncrementSource {
            id,
            path: whole.clone(),
            position,
        })
        .collect();
    let out = tmp(&dir, "out.nc");
    let w = write_results_from(&out, &meta(), 3, &sources).unwrap();
    assert_eq!((w.grains, w.contacts), (5, 5));
    let expected = sample(3, &[2, 3]);
    assert!(!expected.contacts.contains(&ContactKey::grains(3, 4)));
    assert!(read_results(&out).unwrap().same_content(&expected));
    // Writing over a source (resume from an existing output) reads it before replacing it.
    write_results_from(&whole, &meta(), 3, &sources).unwrap();
    assert!(read_results(&whole).unwrap().same_content(&expected));
}

#[test]
fn streamed_write_rejects_bad_sources_and_leaves_no_file() {
    let dir = tempfile::tempdir().unwrap();
    let sources = checkpoints(&dir, 3, &[1, 2]);
    let out = tmp(&dir, "out.nc");
    let twice = vec![sources[0].clone(), sources[0].clone()];
    let e = write_results_from(&out, &meta(), 3, &twice).unwrap_err().to_string();
    assert!(e.contains("increment 10 given twice"), "{e}");
    let mut wrong = sources.clone();
    wrong[1].position = 1;
    let e = write_results_from(&out, &meta(), 3, &wrong).unwrap_err().to_string();
    assert!(e.contains("increment_2.nc") && e.contains("no increment at position 1"), "{e}");
    let mut wrong = sources.clone();
    wrong[1].id = 40;
    let e = write_results_from(&out, &meta(), 3, &wrong).unwrap_err().to_string();
    assert!(e.contains("increment_2.nc") && e.contains("expected increment 40 at position 0, found 20"), "{e}");
    let e = write_results_from(&out, &meta(), 2, &sources).unwrap_err().to_string();
    assert!(e.contains("increment_1.nc") && e.contains("spatial dimension 3"), "{e}");
    assert!(!out.exists());
    let left: Vec<_> = std::fs::read_dir(dir.path())
        .unwrap()
        .filter_map(|e| e.ok())
        .filter(|e| e.file_name().to_string_lossy().ends_with(".tmp"))
        .collect();
    assert!(left.is_empty(), "temporary files left: {left:?}");
}

#[test]
fn index_and_one_increment_read_what_the_whole_read_gives() {
    let dir = tempfile::tempdir().unwrap();
    let p = tmp(&dir, "r.nc");
    let r = sample(3, &[1, 2, 3]);
    write_results(&p, &r).unwrap();
    let ix = read_index(&p).unwrap();
    assert_eq!(ix.meta, r.meta);
    assert_eq!((ix.dim, &ix.grain_ids, &ix.contacts), (3, &r.grain_ids, &r.contacts));
    assert_eq!(ix.increment_ids, vec![10, 20, 30]);
    assert_eq!(ix.statuses, vec![status::OK, status::OK, status::RANK_DEFICIENT]);
    assert_eq!(ix.position(20), Some(1));
    for (k, inc) in r.increments.iter().enumerate() {
        assert!(read_increment(&p, k).unwrap().content_eq(inc, 3), "position {k}");
    }
    let e = read_increment(&p, 3).unwrap_err().to_string();
    assert!(e.contains("no increment at position 3"), "{e}");
}

#[test]
fn merge_detects_conflicts_and_names_the_files() {
    let dir = tempfile::tempdir().unwrap();
    let (p1, p2) = (tmp(&dir, "part1.nc"), tmp(&dir, "part2.nc"));
    write_results(&p1, &sample(3, &[1, 2])).unwrap();
    let mut s2 = sample(3, &[2, 3]);
    s2.increments[0].grains[1].volume *= 2.0;
    write_results(&p2, &s2).unwrap();
    let e = merge(&[p1.clone(), p2.clone()]).unwrap_err().to_string();
    assert!(
        e.contains("part2.nc") && e.contains("increment 20") && e.contains("part1.nc"),
        "{e}"
    );

    write_results(&p2, &sample(2, &[3])).unwrap();
    let e = merge(&[p1.clone(), p2.clone()]).unwrap_err().to_string();
    assert!(
        e.contains("part2.nc") && e.contains("spatial dimension"),
        "{e}"
    );

    let mut s2 = sample(3, &[3]);
    s2.meta.source = "grainforce 0.0.9".into();
    write_results(&p2, &s2).unwrap();
    let e = merge(&[p1.clone(), p2.clone()]).unwrap_err().to_string();
    assert!(e.contains("part2.nc") && e.contains("source"), "{e}");

    let mut s2 = sample(3, &[3]);
    s2.meta.solver_settings[1].1 = "0.25".into();
    write_results(&p2, &s2).unwrap();
    let e = merge(&[p1.clone(), p2]).unwrap_err().to_string();
    assert!(e.contains("solver settings"), "{e}");

    assert!(merge(&[]).is_err());
    // A single part merges to itself.
    assert!(merge(std::slice::from_ref(&p1))
        .unwrap()
        .same_content(&read_results(&p1).unwrap()));
}

#[test]
fn writer_rejects_inconsistent_results() {
    let dir = tempfile::tempdir().unwrap();
    let p = tmp(&dir, "bad.nc");
    let check = |r: &ResultsFile, want: &str| {
        let e = write_results(&p, r).unwrap_err().to_string();
        assert!(e.contains(want) && e.contains("bad.nc"), "{e}");
        assert!(!p.exists());
    };
    let mut r = sample(3, &[1]);
    r.increments[0].status = 17;
    check(&r, "status 17 has no meaning");
    let mut r = sample(3, &[1]);
    r.grain_ids.swap(0, 1);
    check(&r, "grain ids not strictly increasing");
    let mut r = sample(3, &[1]);
    r.grain_ids.retain(|&g| g != 3);
    check(&r, "grain 3 is not in grain_ids");
    let mut r = sample(3, &[1]);
    r.meta.status_meanings.push((9, "two words".into()));
    check(&r, "must be one word");
    let mut r = sample(3, &[1]);
    r.increments[0].extra.insert("undeclared".into(), 1.0);
    check(&r, "'undeclared' is not declared");
    let mut r = sample(3, &[1]);
    r.meta.extra_variables[0].name = "contact_force".into();
    check(&r, "not a built-in name");
    let mut r = sample(3, &[1]);
    r.meta.solver_settings.push(("bad key".into(), "1".into()));
    check(&r, "solver setting name 'bad key'");
    let mut r = sample(3, &[1]);
    r.contacts[0] = ContactKey {
        grain_a: 1,
        grain_b: Some(2),
        boundary: Some("zmax".into()),
    };
    check(&r, "exactly one of grain_b");
}

#[test]
fn failed_write_keeps_the_old_file_and_leaves_no_temporary() {
    let dir = tempfile::tempdir().unwrap();
    let p = tmp(&dir, "r.nc");
    let r = sample(3, &[1]);
    write_results(&p, &r).unwrap();
    let mut bad = sample(3, &[1, 2]);
    bad.increments[1].message = "nul \0 inside".into();
    let e = write_results(&p, &bad).unwrap_err().to_string();
    assert!(e.contains("r.nc") && e.contains("status_message"), "{e}");
    assert!(read_results(&p).unwrap().same_content(&r));
    let names: Vec<_> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert_eq!(names.len(), 1, "{names:?}");
    let e = write_results(&dir.path().join("no/such/dir/r.nc"), &r)
        .unwrap_err()
        .to_string();
    assert!(e.contains("no/such/dir/r.nc"), "{e}");
}

#[test]
fn reader_errors_name_the_file_and_variable() {
    let dir = tempfile::tempdir().unwrap();
    let txt = tmp(&dir, "notes.nc");
    std::fs::write(&txt, "not netcdf\n").unwrap();
    let e = read_results(&txt).unwrap_err().to_string();
    assert!(e.contains("notes.nc") && e.contains("cannot open"), "{e}");
    let e = read_results(&tmp(&dir, "missing.nc"))
        .unwrap_err()
        .to_string();
    assert!(e.contains("missing.nc"), "{e}");

    // A netCDF file that is not ours.
    let other = tmp(&dir, "other.nc");
    {
        let mut f = ::netcdf::create(&other).unwrap();
        f.add_dimension("x", 2).unwrap();
    }
    let e = read_results(&other).unwrap_err().to_string();
    assert!(
        e.contains("other.nc") && e.contains("not a grainforce results file"),
        "{e}"
    );

    // Ours but damaged: a variable with the wrong dimensions, a missing variable.
    let p2 = tmp(&dir, "r2.nc");
    {
        let mut f = ::netcdf::create_with(&p2, ::netcdf::Options::NETCDF4).unwrap();
        f.add_attribute("grainforce_format", FORMAT).unwrap();
        f.add_attribute("spatial_dimension", 3i32).unwrap();
        for (d, n) in [
            ("component", 3),
            ("row", 3),
            ("col", 3),
            ("grain", 1),
            ("contact", 1),
        ] {
            f.add_dimension(d, n).unwrap();
        }
        f.add_unlimited_dimension("increment").unwrap();
        f.add_variable::<i32>("status", &["grain"]).unwrap();
    }
    let e = read_results(&p2).unwrap_err().to_string();
    assert!(
        e.contains("r2.nc: variable 'status': expected dimensions (increment), found (grain)"),
        "{e}"
    );
    let p3 = tmp(&dir, "r3.nc");
    {
        let mut f = ::netcdf::create_with(&p3, ::netcdf::Options::NETCDF4).unwrap();
        f.add_attribute("grainforce_format", FORMAT).unwrap();
        f.add_attribute("spatial_dimension", 3i32).unwrap();
        for (d, n) in [
            ("component", 3),
            ("row", 3),
            ("col", 3),
            ("grain", 1),
            ("contact", 1),
        ] {
            f.add_dimension(d, n).unwrap();
        }
        f.add_unlimited_dimension("increment").unwrap();
        f.add_variable::<i32>("status", &["increment"]).unwrap();
    }
    let e = read_results(&p3).unwrap_err().to_string();
    assert!(
        e.contains("r3.nc: variable 'grain_flagged': missing"),
        "{e}"
    );
}

#[test]
fn extras_round_trip_in_declaration_order() {
    let dir = tempfile::tempdir().unwrap();
    let p = tmp(&dir, "r.nc");
    let r = sample(3, &[1, 2]);
    write_results(&p, &r).unwrap();
    let back = read_results(&p).unwrap();
    assert_eq!(back.meta.extra_variables, r.meta.extra_variables);
    assert_eq!(
        back.increments[0].extra,
        BTreeMap::from([("chi2".to_string(), val(1, 0, 9))])
    );
    assert!(back.increments[1].extra.is_empty());
    assert_eq!(
        back.increments[0].grains[0].extra["grain_leverage"],
        val(1, 1, 8)
    );
}

/// `(type, name, dims)` of each variable declared in `schemas/results.cdl`, and its units.
fn schema() -> Vec<(String, String, Vec<String>, String)> {
    let cdl = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/schemas/results.cdl"))
        .unwrap();
    let mut out: Vec<(String, String, Vec<String>, String)> = Vec::new();
    let mut in_vars = false;
    for line in cdl.lines() {
        let t = line.trim();
        if t.starts_with("variables:") {
            in_vars = true;
            continue;
        }
        // The extras `grainforce run` declares are listed after the built-in variables
        // (checked by campaign::run's tests), the global attributes last.
        if t.starts_with("//") && (t.contains("global attributes") || t.contains("The extra variables of `grainforce run`")) {
            in_vars = false;
        }
        if !in_vars || t.is_empty() || t.starts_with("//") {
            continue;
        }
        if let Some(rest) = t
            .strip_prefix(|c: char| c.is_ascii_alphabetic())
            .and(Some(t))
        {
            if let Some((decl, _)) = rest.split_once('(').filter(|_| !rest.contains(':')) {
                let mut it = decl.split_whitespace();
                let (ty, name) = (
                    it.next().unwrap().to_string(),
                    it.next().unwrap().to_string(),
                );
                let dims = rest[rest.find('(').unwrap() + 1..rest.find(')').unwrap()]
                    .split(',')
                    .map(|s| s.trim().to_string())
                    .collect();
                out.push((ty, name, dims, String::new()));
            } else if let Some((lhs, rhs)) = rest.split_once(":units = ") {
                let units = rhs
                    .trim()
                    .trim_end_matches(';')
                    .trim()
                    .trim_matches('"')
                    .to_string();
                if let Some(e) = out.iter_mut().find(|e| e.1 == lhs.trim()) {
                    e.3 = units;
                }
            }
        }
    }
    out
}

#[test]
fn the_cdl_schema_describes_the_written_file() {
    let dir = tempfile::tempdir().unwrap();
    let p = tmp(&dir, "r.nc");
    let mut r = sample(3, &[1]);
    r.meta.extra_variables.clear();
    for inc in &mut r.increments {
        inc.extra.clear();
        inc.grains.iter_mut().for_each(|g| g.extra.clear());
        inc.contacts.iter_mut().for_each(|c| c.extra.clear());
    }
    write_results(&p, &r).unwrap();
    let f = ::netcdf::open(&p).unwrap();
    let cdl = schema();
    let ty = |v: &::netcdf::Variable| {
        use ::netcdf::types::{FloatType, IntType, NcVariableType as T};
        match v.vartype() {
            T::Float(FloatType::F64) => "double",
            T::Int(IntType::I64) => "int64",
            T::Int(IntType::I32) => "int",
            T::Int(IntType::I8) => "byte",
            T::String => "string",
            _ => "?",
        }
    };
    let file: Vec<(String, String, Vec<String>, String)> = f
        .variables()
        .map(|v| {
            let units = match v.attribute_value("units").unwrap().unwrap() {
                ::netcdf::AttributeValue::Str(s) => s,
                o => panic!("{o:?}"),
            };
            (
                ty(&v).to_string(),
                v.name(),
                v.dimensions().iter().map(|d| d.name()).collect(),
                units,
            )
        })
        .collect();
    assert_eq!(
        cdl, file,
        "schemas/results.cdl and the written file disagree"
    );
}

#[test]
fn resume_adds_increments_to_a_read_part() {
    let dir = tempfile::tempdir().unwrap();
    let p = tmp(&dir, "part.nc");
    write_results(&p, &sample(3, &[1, 3])).unwrap();
    let mut r = read_results(&p).unwrap();
    let done = r.increment_ids();
    assert_eq!(done, vec![10, 30]);
    r.add_increments(vec![increment(2, 3)]).unwrap();
    assert!(r.same_content(&sample(3, &[1, 2, 3])));
    let e = r
        .add_increments(vec![increment(2, 3)])
        .unwrap_err()
        .to_string();
    assert!(e.contains("increment 20 is already"), "{e}");
}

/// A campaign of realistic size: 50 increments of 3000 grains and 9000 contacts. Timing only;
/// run with `cargo test --lib large_campaign -- --ignored --nocapture`.
#[test]
#[ignore]
fn large_campaign_timing() {
    let (ng, nc, ni) = (3000i64, 9000i64, 50i64);
    let incs = (0..ni)
        .map(|k| {
            let mut inc = IncrementRecord::new(k);
            inc.macro_stress_measured = tensor(k, 0, 0);
            inc.macro_stress_reconstructed = tensor(k, 0, 1);
            for g in 0..ng {
                let mut r =
                    GrainRecord::new(g, Vec3::new(val(k, g, 0), val(k, g, 1), val(k, g, 2)), 1e-9);
                r.stress_measured = Some(tensor(k, g, 3));
                r.stress_reconstructed = Some(tensor(k, g, 4));
                inc.grains.push(r);
            }
            for c in 0..nc {
                // 1 % of the contacts change at every increment.
                let key =
                    ContactKey::grains(c % ng, ng + c + if c % 100 == 0 { k * nc } else { 0 });
                let f = Vec3::new(val(k, c, 0), val(k, c, 1), val(k, c, 2));
                inc.contacts.push(ContactRecordOut::new(
                    key,
                    f,
                    Some(Vec3::z()),
                    Some(f),
                    None,
                ));
            }
            inc
        })
        .collect();
    let r = ResultsFile::from_increments(meta(), 3, incs).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let p = tmp(&dir, "big.nc");
    let t = std::time::Instant::now();
    write_results(&p, &r).unwrap();
    let tw = t.elapsed();
    let t = std::time::Instant::now();
    let back = read_results(&p).unwrap();
    let tr = t.elapsed();
    assert!(back.same_content(&r));
    eprintln!(
        "{} increments, {} grains, {} contacts (union): write {:.2?}, read {:.2?}, {:.1} MB",
        ni,
        r.grain_ids.len(),
        r.contacts.len(),
        tw,
        tr,
        std::fs::metadata(&p).unwrap().len() as f64 / 1e6
    );
}

/// The variable names of a file.
fn variable_names(p: &Path) -> Vec<String> {
    let f = ::netcdf::open(p).unwrap();
    f.variables().map(|v| v.name()).collect()
}

#[test]
fn a_checkpoint_reads_back_as_written_and_streams_into_the_same_file() {
    for dim in [3, 2] {
        let dir = tempfile::tempdir().unwrap();
        let r = sample(dim, &[1, 2, 3]);
        // One checkpoint per increment, as a run writes them.
        let mut sources = Vec::new();
        for inc in &r.increments {
            let one = ResultsFile::from_increments(r.meta.clone(), dim, vec![inc.clone()]).unwrap();
            let p = tmp(&dir, &format!("increment_{}.nc", inc.id));
            write_checkpoint(&p, &one).unwrap();
            // Read back exactly: keys rebuilt from the boundary indices, values untouched.
            let back = read_results(&p).unwrap();
            assert!(back.same_content(&one), "{dim}D increment {}", inc.id);
            let ix = read_index(&p).unwrap();
            assert_eq!((&ix.grain_ids, &ix.contacts), (&one.grain_ids, &one.contacts));
            assert!(read_increment(&p, 0).unwrap().content_eq(inc, dim));
            // What makes it cheap: no per-contact strings, no deflate.
            let names = variable_names(&p);
            assert!(names.contains(&"contact_boundary_index".to_string()), "{names:?}");
            assert!(!names.contains(&"contact_label".to_string()) && !names.contains(&"contact_boundary".to_string()), "{names:?}");
            {
                let _serialised = library_lock();
                let h = hdf5_metno::File::open(&p).unwrap();
                assert!(h.dataset("contact_force").unwrap().filters().is_empty(), "checkpoints are not deflated");
            }
            sources.push(IncrementSource { id: inc.id, path: p, position: 0 });
        }
        // The output streamed from checkpoints is the documented file, identical in content to
        // the one written from memory.
        let whole = tmp(&dir, "whole.nc");
        write_results(&whole, &r).unwrap();
        let streamed = tmp(&dir, "streamed.nc");
        write_results_from(&streamed, &r.meta, dim, &sources).unwrap();
        assert_same_file_content(&whole, &streamed);
        assert!(variable_names(&streamed).contains(&"contact_label".to_string()));
        let _serialised = library_lock();
        let h = hdf5_metno::File::open(&streamed).unwrap();
        assert!(!h.dataset("contact_force").unwrap().filters().is_empty(), "the output is deflated");
    }
}

#[test]
fn a_checkpoint_with_a_bad_boundary_index_is_a_layout_error() {
    let dir = tempfile::tempdir().unwrap();
    let p = tmp(&dir, "c.nc");
    write_checkpoint(&p, &sample(3, &[1])).unwrap();
    {
        let mut f = ::netcdf::append(&p).unwrap();
        let mut v = f.variable_mut("contact_boundary_index").unwrap();
        v.put_values(&[7i32], [0..1]).unwrap();
    }
    let e = read_index(&p).unwrap_err().to_string();
    assert!(e.contains("c.nc") && e.contains("contact_boundary_index") && e.contains("value 7 at contact 0"), "{e}");
}

#[test]
fn live_results_give_the_streamed_file_when_the_union_is_exact() {
    for dim in [3, 2] {
        let dir = tempfile::tempdir().unwrap();
        let r = sample(dim, &[1, 2, 3]);
        let whole = tmp(&dir, "whole.nc");
        write_results(&whole, &r).unwrap();
        let out = tmp(&dir, "live.nc");
        let t = tmp(&dir, "live.tmp");
        // The union given unsorted, with repeats: sorted here.
        let mut g = r.grain_ids.clone();
        g.reverse();
        g.push(r.grain_ids[0]);
        let mut c = r.contacts.clone();
        c.reverse();
        let mut live = LiveResults::create(&out, &t, &r.meta, dim, g, c).unwrap();
        assert!(t.exists() && !out.exists());
        for inc in &r.increments {
            assert!(live.fits(inc));
            live.put(inc).unwrap();
            // Not in increasing order: does not fit, and is refused.
            assert!(!live.fits(inc));
            assert!(live.put(inc).unwrap_err().to_string().contains("written after"));
        }
        assert_eq!(live.written(), &[10, 20, 30]);
        assert!(live.exact());
        let w = live.finish().unwrap().expect("exact union: the file is in place");
        assert_eq!((w.increment_ids, w.grains, w.contacts), (vec![10, 20, 30], r.grain_ids.len(), r.contacts.len()));
        assert!(!t.exists());
        assert_same_file_content(&whole, &out);
        assert!(read_results(&out).unwrap().same_content(&r), "{dim}D");
    }
}

#[test]
fn live_results_with_a_wrong_union_leave_no_file() {
    let dir = tempfile::tempdir().unwrap();
    let r = sample(3, &[2, 3]);
    let out = tmp(&dir, "live.nc");
    let t = tmp(&dir, "live.tmp");
    // A contact that no increment has: the file would differ from a run's, so it is not kept.
    let mut c = r.contacts.clone();
    c.push(ContactKey::grains(3, 4));
    let mut live = LiveResults::create(&out, &t, &r.meta, 3, r.grain_ids.clone(), c).unwrap();
    for inc in &r.increments {
        live.put(inc).unwrap();
    }
    assert!(!live.exact());
    assert!(live.finish().unwrap().is_none());
    assert!(!out.exists() && !t.exists());
    // An increment with a contact outside the union does not fit, and is not written.
    let mut live = LiveResults::create(&out, &t, &r.meta, 3, r.grain_ids.clone(), r.contacts.clone()).unwrap();
    let inc1 = increment(1, 3);
    assert!(!live.fits(&inc1));
    let e = live.put(&inc1).unwrap_err().to_string();
    assert!(e.contains("contact 3-4 is not in contacts"), "{e}");
    assert!(live.written().is_empty());
    // Dropped unfinished: the temporary goes.
    drop(live);
    assert!(!out.exists() && !t.exists());
}

#[test]
fn records_out_of_order_are_placed_by_key() {
    // Sorted records are placed by a merge walk, others by hashing: the same file.
    let dir = tempfile::tempdir().unwrap();
    let r = sample(3, &[1, 2, 3]);
    let mut shuffled = r.clone();
    for inc in &mut shuffled.increments {
        inc.grains.reverse();
        inc.contacts.rotate_left(2);
    }
    let (a, b) = (tmp(&dir, "sorted.nc"), tmp(&dir, "shuffled.nc"));
    write_results(&a, &r).unwrap();
    write_results(&b, &shuffled).unwrap();
    assert_same_file_content(&a, &b);
    // The merge walk itself: positions of a strictly increasing subset, nothing otherwise.
    let layout = [2i64, 3, 5, 8, 13];
    assert_eq!(super::write::merge_positions(&layout, [3i64, 8, 13].iter()), Some(vec![1, 3, 4]));
    assert_eq!(super::write::merge_positions(&layout, [2i64].iter()), Some(vec![0]));
    assert_eq!(super::write::merge_positions(&layout, [8i64, 3].iter()), None, "not increasing");
    assert_eq!(super::write::merge_positions(&layout, [3i64, 3].iter()), None, "repeated");
    assert_eq!(super::write::merge_positions(&layout, [4i64].iter()), None, "absent");
    assert_eq!(super::write::merge_positions(&layout, [21i64].iter()), None, "beyond the end");
}
