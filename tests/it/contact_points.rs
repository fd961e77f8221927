//! The contact-point warning (`campaign::check::misplaced_contact_points`): silent on generated
//! polydisperse packings and on YADE's, and firing on a contact point moved to the far side of
//! its grain, through `physics_warnings` (which `check`, `solve` and `run` print).

use crate::common::*;
use grainforce::assemble::{assemble, AssembleParams};
use grainforce::campaign::check::{misplaced_contact_points, physics_warnings, WarningKind, CONTACT_POINT_TOLERANCE};
use grainforce::fabric::{Dim, Fabric, GrainStresses, Partner};
use grainforce::synth::{generate, Admissibility, SynthParams};

fn far_warning(f: &Fabric, s: &GrainStresses, thickness: Option<f64>) -> Option<usize> {
    let counts = assemble(f, s, &AssembleParams::default()).counts;
    physics_warnings(f, s, &counts, None, true, 1e-3, thickness).into_iter().find(|w| w.kind == WarningKind::ContactPointFar).map(|w| w.count)
}

/// Moves the point of contact `i` to the far side of its grain_a: reflected through the centroid,
/// so that it is still on grain_a's (equivalent) surface but a diameter from its partner.
fn move_to_far_side(f: &mut Fabric, i: usize) {
    let c = f.grains[f.contacts[i].a].centroid;
    f.contacts[i].point = c * 2.0 - f.contacts[i].point;
}

#[test]
fn generated_polydisperse_packings_raise_no_contact_point_warning() {
    for (dim, seed) in [(Dim::Three, 1), (Dim::Three, 7), (Dim::Two, 3)] {
        let p = SynthParams { dim, n_grains: 400, seed, admissibility: Admissibility::EquilibriumOnly, polydispersity: 3.0, ..SynthParams::default() };
        let syn = generate(&p).unwrap();
        let t = (dim == Dim::Two).then_some(p.thickness);
        let far = misplaced_contact_points(&syn.fabric, t, CONTACT_POINT_TOLERANCE).unwrap();
        assert!(far.is_empty(), "{dim:?} seed {seed}: {} of {} contacts flagged, e.g. {}", far.len(), syn.fabric.contacts.len(), syn.fabric.describe_contact(far[0]));
        assert_eq!(far_warning(&syn.fabric, &syn.stresses, t), None);

        // One grain–grain and one boundary contact moved to the far side of their grain_a: those
        // two, and only those, are flagged.
        let mut f = syn.fabric.clone();
        let gg = f.contacts.iter().position(|c| matches!(c.b, Partner::Grain(_))).unwrap();
        let gb = f.contacts.iter().position(|c| matches!(c.b, Partner::Boundary(_))).unwrap();
        move_to_far_side(&mut f, gg);
        move_to_far_side(&mut f, gb);
        let mut want = vec![gg, gb];
        want.sort();
        assert_eq!(misplaced_contact_points(&f, t, CONTACT_POINT_TOLERANCE).unwrap(), want, "{dim:?}");
        assert_eq!(far_warning(&f, &syn.stresses, t), Some(2), "{dim:?}");
        if dim == Dim::Two {
            // Without the thickness the 2D radii are unknown: no check, no warning.
            assert_eq!(misplaced_contact_points(&f, None, CONTACT_POINT_TOLERANCE), None);
            assert_eq!(far_warning(&f, &syn.stresses, None), None);
        }
    }
}

#[test]
fn yade_packings_raise_no_contact_point_warning() {
    for name in ["triaxial3d-300-step00.json", "triaxial3d-300-step01.json"] {
        let s = load_dem(name);
        let far = misplaced_contact_points(&s.fabric, None, CONTACT_POINT_TOLERANCE).unwrap();
        assert!(far.is_empty(), "{name}: {} flagged, e.g. {}", far.len(), s.fabric.describe_contact(far[0]));
        assert_eq!(far_warning(&s.fabric, &s.stresses, None), None, "{name}");
        let mut f = s.fabric.clone();
        move_to_far_side(&mut f, 10);
        assert_eq!(misplaced_contact_points(&f, None, CONTACT_POINT_TOLERANCE).unwrap(), vec![10], "{name}");
        assert_eq!(far_warning(&f, &s.stresses, None), Some(1), "{name}");
    }
}
