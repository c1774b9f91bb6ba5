//! The lift against ground truth: noiseless, with the D435 noise model, with
//! injected outliers, and a yawed box.

use cybo_grounding::frame::Intrinsics;
use cybo_grounding::frame::{RayTable, U16Image};
use cybo_grounding::lift::{LiftParams, LiftScratch, Lifted, lift};
use cybo_grounding::mask::Mask;
use nalgebra::Vector3;

use crate::raycast::{self, CX, CY, FX, FY, H, Noise, Object, W};

fn rays() -> RayTable {
    RayTable::new(&Intrinsics { width: W, height: H, fx: FX, fy: FY, cx: CX, cy: CY })
}

fn mask_of(ids: &[u16], id: u16) -> Mask {
    Mask::from_fn(W, H, (0, 0, W, H), |u, v| ids[(v * W + u) as usize] == id)
}

fn lift_object(objects: &[Object], id: u16, noise: Noise, eye_target: [f64; 3]) -> (Lifted, Object) {
    let pose = raycast::head(eye_target);
    let r = raycast::render(objects, &pose, noise);
    let depth = U16Image { width: W, height: H, data: r.depth.into() };
    let m = mask_of(&r.ids, id);
    let l = lift(&depth, &rays(), &pose, &m, 0.9, &LiftParams::default(), &mut LiftScratch::default());
    let obj = objects.iter().find(|o| o.id == id).cloned();
    match (l, obj) {
        (Ok(l), Some(o)) => (l, o),
        (l, o) => panic!("lift of {id} failed: {l:?} {o:?}"),
    }
}

fn tabletop() -> Vec<Object> {
    vec![
        raycast::table(1),
        Object::boxed(2, "box", &["box"], [200, 30, 30], [0.95, 0.1, 0.81], [0.05, 0.04, 0.06]),
        Object::cylinder(3, "cup", &["cup"], [30, 60, 200], [1.0, -0.15, 0.81], 0.04, 0.06),
        Object::boxed(4, "book", &["book"], [30, 160, 60], [1.1, 0.3, 0.765], [0.1, 0.075, 0.015]),
    ]
}

#[test]
fn noiseless_centroid_within_5mm_and_extents_within_1cm() {
    let scene = tabletop();
    for id in [2u16, 3, 4] {
        let (l, o) = lift_object(&scene, id, Noise::NONE, [1.0, 0.0, 0.75]);
        let (c, dims) = o.truth();
        let err = (l.centroid - c).norm();
        let ext = l.aabb.dims() - dims;
        eprintln!(
            "id {id}: centroid error {:.4} m {:?}, extent error {:?}, rot {:?}",
            err,
            (l.centroid - c).as_slice(),
            ext.as_slice(),
            l.obb.rotation.euler_angles()
        );
        assert!(err <= 0.005, "id {id}: centroid error {err} m");
        assert!(ext.amax() <= 0.01, "id {id}: extents {:?} vs {:?}", l.aabb.dims(), dims);
        assert!(l.confidence > 0.8 && l.valid_fraction > 0.99, "{l:?}");
    }
}

#[test]
fn default_noise_at_one_and_a_half_metres_within_2cm() {
    let scene = vec![
        raycast::table(1),
        Object::cylinder(2, "bottle", &["bottle"], [30, 160, 60], [1.4, 0.0, 0.85], 0.035, 0.1),
        Object::boxed(3, "box", &["box"], [200, 30, 30], [1.4, 0.25, 0.81], [0.05, 0.05, 0.06]),
    ];
    for seed in 0..5u64 {
        for id in [2u16, 3] {
            let (l, o) = lift_object(&scene, id, Noise::d435(seed), [1.4, 0.0, 0.8]);
            let (c, _) = o.truth();
            let range = (c - Vector3::new(0.0, 0.0, 1.3)).norm();
            assert!((1.4..1.6).contains(&range), "object at {range} m");
            let err = (l.centroid - c).norm();
            assert!(err <= 0.02, "seed {seed} id {id}: centroid error {err} m at {range} m");
            assert!(l.normal.is_none() || id == 3);
        }
    }
}

#[test]
fn injected_outliers_are_removed() {
    let scene = tabletop();
    let pose = raycast::head([1.0, 0.0, 0.75]);
    let r = raycast::render(&scene, &pose, Noise::NONE);
    let m = mask_of(&r.ids, 3);
    let mut depth = r.depth.clone();
    // every 37th mask pixel off the surface by 8–60 cm, towards and away from the camera
    let mut k = 0usize;
    let mut injected = 0usize;
    m.for_each(|u, v| {
        k += 1;
        if k.is_multiple_of(37) {
            let i = (v * W + u) as usize;
            let off = if k.is_multiple_of(2) { 80 + (k % 500) as i32 } else { -80 - (k % 300) as i32 };
            depth[i] = (i32::from(depth[i]) + off).max(1) as u16;
            injected += 1;
        }
    });
    let depth = U16Image { width: W, height: H, data: depth.into() };
    // every mask pixel taken (no stride lattice), so that every injected
    // pixel is one the outlier removal sees
    let p = LiftParams { max_points: usize::MAX, ..LiftParams::default() };
    let l = lift(&depth, &rays(), &pose, &m, 0.9, &p, &mut LiftScratch::default());
    let Ok(l) = l else { panic!("{l:?}") };
    let (c, dims) = scene[2].truth();
    assert!(l.outliers_removed >= injected * 8 / 10, "removed {} of {injected}", l.outliers_removed);
    assert!((l.centroid - c).norm() <= 0.005, "{:?} vs {c:?}", l.centroid);
    assert!((l.aabb.dims() - dims).amax() <= 0.01, "{:?} vs {dims:?}", l.aabb.dims());
}

#[test]
fn yawed_box_gets_a_gravity_aligned_yaw() {
    let mut o = Object::boxed(2, "box", &["box"], [200, 30, 30], [1.0, 0.0, 0.79], [0.12, 0.03, 0.04]);
    if let raycast::Shape::Box { yaw, .. } = &mut o.shape {
        *yaw = 0.5;
    }
    let scene = vec![raycast::table(1), o];
    let (l, _) = lift_object(&scene, 2, Noise::NONE, [1.0, 0.0, 0.75]);
    let z = l.obb.rotation * Vector3::z();
    assert!((z - Vector3::z()).norm() < 1e-9, "z axis {z:?}");
    let x = l.obb.rotation * Vector3::x();
    let yaw = x.y.atan2(x.x);
    assert!((yaw - 0.5).abs() < 0.12, "yaw {yaw}");
    assert!((l.centroid - Vector3::new(1.0, 0.0, 0.79)).norm() < 0.01, "{:?}", l.centroid);
}

/// On a stride lattice the extents still come from the outline at full
/// resolution (the rim): each bound of the box is as near the truth as at
/// stride 1, within 3 mm, where the lattice alone left a yawed box's far
/// corner 9 mm further off.
#[test]
fn a_stride_lattice_keeps_the_outline() {
    let mut o = Object::boxed(2, "box", &["box"], [200, 30, 30], [1.0, 0.0, 0.79], [0.12, 0.03, 0.04]);
    if let raycast::Shape::Box { yaw, .. } = &mut o.shape {
        *yaw = 0.5;
    }
    let cup = Object::cylinder(3, "cup", &["cup"], [30, 60, 200], [0.9, -0.2, 0.81], 0.04, 0.06);
    let scene = vec![raycast::table(1), o, cup];
    let pose = raycast::head([1.0, 0.0, 0.75]);
    for noise in [Noise::NONE, Noise::d435(3)] {
        let r = raycast::render(&scene, &pose, noise);
        let depth = U16Image { width: W, height: H, data: r.depth.into() };
        for (id, obj) in [(2u16, &scene[1]), (3, &scene[2])] {
            let (c, dims) = obj.truth();
            let (tlo, thi) = (c - dims / 2.0, c + dims / 2.0);
            let m = mask_of(&r.ids, id);
            let at = |max_points: usize| {
                let p = LiftParams { max_points, ..LiftParams::default() };
                match lift(&depth, &rays(), &pose, &m, 0.9, &p, &mut LiftScratch::default()) {
                    Ok(l) => l,
                    Err(e) => panic!("lift of {id} with at most {max_points} points: {e}"),
                }
            };
            let (full, strided) = (at(usize::MAX), at(m.area() / 5));
            assert!(
                strided.support_points * 3 < full.support_points,
                "{} vs {}",
                strided.support_points,
                full.support_points
            );
            for a in 0..3 {
                for (got, want, truth) in
                    [(strided.aabb.min[a], full.aabb.min[a], tlo[a]), (strided.aabb.max[a], full.aabb.max[a], thi[a])]
                {
                    assert!(
                        (got - truth).abs() <= (want - truth).abs() + 0.003,
                        "id {id} axis {a}: {got} at stride 3, {want} at stride 1, truth {truth}"
                    );
                }
            }
        }
    }
}

/// A low table seen from 3 m across its corner (the place-coffee scene's
/// view from the robot's start): the side faces the camera sees fall, in xy,
/// on the table's near edges; the box's yaw comes from the table's top, so
/// those edge lines do not turn it (from the whole cloud it came out 20° off).
#[test]
fn a_table_seen_across_its_corner_keeps_its_yaw() {
    let table =
        Object::boxed(1, "coffee table", &["coffee table"], [100, 60, 40], [1.11, 2.38, 0.325], [0.3, 0.5, 0.325]);
    let scene = vec![table];
    for seed in 0..4u64 {
        let pose = raycast::looking_at([-0.9, 0.0, 1.25], [1.11, 2.38, 0.4]);
        let r = raycast::render(&scene, &pose, Noise::d435(seed));
        let depth = U16Image { width: W, height: H, data: r.depth.into() };
        let m = mask_of(&r.ids, 1);
        let l = lift(&depth, &rays(), &pose, &m, 0.9, &LiftParams::default(), &mut LiftScratch::default())
            .unwrap_or_else(|e| panic!("seed {seed}: {e}"));
        // the major axis (the table's 1 m side) is world y
        let x = l.obb.rotation * Vector3::x();
        let off = x.y.atan2(x.x).abs().to_degrees();
        let off = (off - 90.0).abs();
        assert!(off < 6.0, "seed {seed}: the major axis is {off:.1}° off the table's long side");
        let half = l.obb.half_extents;
        assert!((half.x - 0.5).abs() < 0.08 && (half.y - 0.3).abs() < 0.08, "seed {seed}: half extents {half:?}");
    }
}

#[test]
fn a_flat_object_gets_an_upward_normal() {
    let scene = vec![
        raycast::table(1),
        Object::boxed(2, "plate", &["plate"], [240, 240, 240], [1.0, 0.0, 0.752], [0.12, 0.12, 0.002]),
    ];
    let (l, _) = lift_object(&scene, 2, Noise::NONE, [1.0, 0.0, 0.75]);
    let n = l.normal.unwrap_or_else(Vector3::zeros);
    assert!(n.z > 0.99, "normal {n:?}");
}

#[test]
fn a_box_cut_by_the_image_border_is_flagged_truncated_and_less_certain() {
    let big = |y: f64| Object::boxed(2, "basket", &["basket"], [185, 140, 70], [1.0, y, 0.81], [0.13, 0.11, 0.06]);
    // looking straight at it: whole; looking far to its side: cut by the border
    let (whole, _) = lift_object(&[raycast::table(1), big(0.0)], 2, Noise::NONE, [1.0, 0.0, 0.75]);
    assert!(!whole.truncated, "{whole:?}");
    let eye = raycast::head([1.0, 0.0, 0.75]);
    let mut y = 0.0;
    let cut = loop {
        y += 0.02;
        assert!(y < 2.0, "the box never reached the image border");
        let scene = [raycast::table(1), big(y)];
        let r = raycast::render(&scene, &eye, Noise::NONE);
        let m = mask_of(&r.ids, 2);
        let (u0, v0, u1, v1) = m.bbox().expect("the box is in view");
        if u0 == 0 || v0 == 0 || u1 == W || v1 == H {
            let depth = U16Image { width: W, height: H, data: r.depth.into() };
            break lift(&depth, &rays(), &eye, &m, 0.9, &LiftParams::default(), &mut LiftScratch::default())
                .expect("a cut box still lifts");
        }
    };
    assert!(cut.truncated, "{cut:?}");
    let p = LiftParams::default();
    assert!(
        cut.position_sigma() >= p.truncated_sigma_m * 0.99 && whole.position_sigma() < p.truncated_sigma_m / 4.0,
        "sigma cut {} whole {}",
        cut.position_sigma(),
        whole.position_sigma()
    );
}

#[test]
fn a_box_behind_a_nearer_one_is_flagged_cut_and_one_in_the_open_is_not() {
    let basket = Object::boxed(2, "basket", &["basket"], [185, 140, 70], [1.0, 0.0, 0.81], [0.13, 0.11, 0.06]);
    let (open, _) = lift_object(&[raycast::table(1), basket.clone()], 2, Noise::NONE, [1.0, 0.0, 0.75]);
    assert!(!open.truncated && open.occluded_fraction < 0.1, "{open:?}");
    // a tall bottle between the head and the basket hides its middle and
    // its far side's outline
    let bottle = Object::boxed(3, "bottle", &["bottle"], [40, 110, 200], [0.8, 0.0, 0.86], [0.06, 0.06, 0.11]);
    let (behind, _) = lift_object(&[raycast::table(1), basket, bottle], 2, Noise::NONE, [1.0, 0.0, 0.75]);
    assert!(behind.occluded_fraction > open.occluded_fraction + 0.2, "{behind:?}");
    assert!(behind.truncated, "{behind:?}");
    // the bottle in front is not cut by the basket behind it
    let (front, _) = lift_object(
        &[
            raycast::table(1),
            Object::boxed(2, "basket", &["basket"], [185, 140, 70], [1.0, 0.0, 0.81], [0.13, 0.11, 0.06]),
            Object::boxed(3, "bottle", &["bottle"], [40, 110, 200], [0.8, 0.0, 0.86], [0.06, 0.06, 0.11]),
        ],
        3,
        Noise::NONE,
        [1.0, 0.0, 0.75],
    );
    assert!(!front.truncated && front.occluded_fraction < 0.05, "{front:?}");
}
