//! Property tests of the relation measures.

use cybo_geom::*;
use nalgebra::Vector3;
use proptest::prelude::*;

fn aabb() -> impl Strategy<Value = Aabb> {
    (prop::array::uniform3(-2.0f64..2.0), prop::array::uniform3(0.001f64..1.0))
        .prop_map(|(c, h)| Aabb::from_center_half_extents(Vector3::from(c), Vector3::from(h)))
}

proptest! {
    #[test]
    fn gap_is_symmetric_and_nonnegative(a in aabb(), b in aabb()) {
        let d1 = gap_distance(&a, &b);
        let d2 = gap_distance(&b, &a);
        prop_assert!(d1 >= 0.0);
        prop_assert!((d1 - d2).abs() < 1e-12);
        prop_assert_eq!(near(&a, &b), near(&b, &a));
    }

    #[test]
    fn gap_is_at_most_centroid_distance(a in aabb(), b in aabb()) {
        prop_assert!(gap_distance(&a, &b) <= centroid_distance(&a, &b) + 1e-12);
    }

    #[test]
    fn ratios_are_fractions(a in aabb(), b in aabb()) {
        let c = containment_ratio(&a, &b);
        let f = footprint_overlap(&a, &b);
        prop_assert!((0.0..=1.0).contains(&c));
        prop_assert!((0.0..=1.0).contains(&f));
    }

    #[test]
    fn a_box_is_inside_itself(a in aabb()) {
        prop_assert!((containment_ratio(&a, &a) - 1.0).abs() < 1e-12);
        prop_assert!(inside(&a, &a, 0.0));
        prop_assert!(inside_closed(&a, &a, 0.0));
        prop_assert_eq!(gap_distance(&a, &a), 0.0);
        prop_assert!(near(&a, &a));
    }

    #[test]
    fn measures_are_translation_invariant(a in aabb(), b in aabb(), t in prop::array::uniform3(-3.0f64..3.0)) {
        let t = Vector3::from(t);
        let (at, bt) = (a.translated(&t), b.translated(&t));
        prop_assert!((gap_distance(&a, &b) - gap_distance(&at, &bt)).abs() < 1e-9);
        prop_assert!((containment_ratio(&a, &b) - containment_ratio(&at, &bt)).abs() < 1e-9);
        prop_assert!((footprint_overlap(&a, &b) - footprint_overlap(&at, &bt)).abs() < 1e-9);
    }

    #[test]
    fn resting_on_top_is_supported(b in aabb(), h in prop::array::uniform3(0.001f64..0.5), fx in 0.0f64..1.0, fy in 0.0f64..1.0) {
        // A centred anywhere over B's top face with B wider than A → overlap ≥ 25 %;
        // centred over the middle half → always supported.
        let top = b.max.z;
        let cx = b.min.x + (0.25 + 0.5 * fx) * (b.max.x - b.min.x);
        let cy = b.min.y + (0.25 + 0.5 * fy) * (b.max.y - b.min.y);
        let hx = h[0].min((b.max.x - b.min.x) * 0.25);
        let hy = h[1].min((b.max.y - b.min.y) * 0.25);
        let a = Aabb::from_center_half_extents(Vector3::new(cx, cy, top + h[2]), Vector3::new(hx, hy, h[2]));
        prop_assert!(supported_by(&a, &b, DEFAULT_EPS_Z));
    }

    #[test]
    fn upright_angle_in_range(r in prop::array::uniform3(-3.2f64..3.2)) {
        let q = nalgebra::UnitQuaternion::from_euler_angles(r[0], r[1], r[2]);
        let a = upright_angle(&q);
        prop_assert!((0.0..=std::f64::consts::PI + 1e-12).contains(&a));
    }
}
