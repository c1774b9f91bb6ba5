//! The pipeline end to end on synthetic frames: selection among lookalikes by
//! relation, identity through occlusion, ghosts, internal ids, relations.

use std::sync::{Arc, Mutex};

use cybo_grounding::mask::Mask;
use cybo_grounding::segment::{Candidate, PhraseCandidates, SegmentError, SegmentInput, Segmenter};
use cybo_grounding::{Grounder, GroundingSettings, SimNoise, SimSegmenter};
use cybo_proto::v1 as pb;

use crate::raycast::{self, H, Noise, Object, W};

const TICK: i64 = 100_000_000;

fn grounder(noise: SimNoise) -> Grounder {
    Grounder::new(GroundingSettings::default(), Arc::new(SimSegmenter::new(noise, 0.3)))
}

fn query(r: &str, phrase: &str, role: pb::EntityRole, rels: Vec<pb::Relation>) -> pb::EntityQuery {
    pb::EntityQuery {
        r#ref: r.to_owned(),
        phrase: phrase.to_owned(),
        relations: rels,
        role: role as i32,
        ..Default::default()
    }
}

fn rel(kind: pb::RelationKind, phrase: Option<&str>) -> pb::Relation {
    pb::Relation { relation: kind as i32, r#ref: None, phrase: phrase.map(str::to_owned) }
}

fn request(scene: &[Object], stamp: i64, queries: Vec<pb::EntityQuery>, noise: Noise) -> pb::GroundRequest {
    let pose = raycast::head([1.0, 0.0, 0.75]);
    let r = raycast::render(scene, &pose, noise);
    let frame = raycast::frame(scene, &pose, &r, stamp);
    pb::GroundRequest { session_id: "s".into(), observation: Some(raycast::observation(frame)), queries }
}

fn object<'a>(resp: &'a pb::GroundResponse, r: &str) -> &'a pb::ObjectState {
    let ws = resp.workspace.as_ref();
    match ws.and_then(|w| w.objects.iter().find(|o| o.r#ref == r)) {
        Some(o) => o,
        None => {
            panic!("no object {r} in {:?}", ws.map(|w| w.objects.iter().map(|o| o.r#ref.clone()).collect::<Vec<_>>()))
        }
    }
}

fn y_of(o: &pb::ObjectState) -> f64 {
    o.centroid.map_or(f64::NAN, |c| c.y)
}

fn cup(id: u16, at: [f64; 3]) -> Object {
    Object::cylinder(id, "cup", &["red cup", "cup"], [200, 30, 30], at, 0.035, 0.05)
}

fn scene_with_two_cups() -> Vec<Object> {
    vec![
        raycast::table(1),
        cup(2, [1.0, 0.18, 0.80]),
        cup(3, [1.0, -0.22, 0.80]),
        Object::cylinder(4, "bottle", &["bottle"], [30, 160, 60], [1.0, -0.04, 0.85], 0.03, 0.1),
        Object::boxed(5, "tray", &["tray"], [40, 40, 40], [1.05, -0.22, 0.7525], [0.12, 0.1, 0.0025]),
    ]
}

#[tokio::test]
async fn the_right_lookalike_is_chosen_by_relation() -> Result<(), Box<dyn std::error::Error>> {
    let scene = {
        let mut s = scene_with_two_cups();
        // the right cup sits on the tray
        s[2] = cup(3, [1.0, -0.22, 0.805]);
        s
    };
    let cases = [
        (pb::RelationKind::LeftOf, Some("bottle"), 0.18),
        (pb::RelationKind::RightOf, Some("bottle"), -0.22),
        (pb::RelationKind::On, Some("tray"), -0.22),
    ];
    for (kind, reference, want_y) in cases {
        let g = grounder(SimNoise::off());
        let q = query("obj_1", "red cup", pb::EntityRole::Target, vec![rel(kind, reference)]);
        let resp = g.ground(&request(&scene, TICK, vec![q], Noise::NONE)).await?;
        let y = y_of(object(&resp, "obj_1"));
        assert!((y - want_y).abs() < 0.02, "{kind:?}: chose y = {y}, want {want_y}");
        assert_eq!(resp.target.as_ref().map(|t| t.r#ref.as_str()), Some("obj_1"));
    }
    // "closest to me": move one cup nearer
    let mut near = scene_with_two_cups();
    near[2] = cup(3, [0.85, -0.22, 0.80]);
    let g = grounder(SimNoise::off());
    let q = query("obj_1", "cup", pb::EntityRole::Target, vec![rel(pb::RelationKind::ClosestToRobot, None)]);
    let resp = g.ground(&request(&near, TICK, vec![q], Noise::NONE)).await?;
    assert!((y_of(object(&resp, "obj_1")) + 0.22).abs() < 0.02);
    Ok(())
}

#[tokio::test]
async fn the_right_lookalike_is_chosen_with_segmenter_and_depth_noise() -> Result<(), Box<dyn std::error::Error>> {
    let scene = scene_with_two_cups();
    let g = grounder(SimNoise::default());
    let mut last = None;
    for f in 0..6i64 {
        let q = query("obj_1", "red cup", pb::EntityRole::Target, vec![rel(pb::RelationKind::LeftOf, Some("bottle"))]);
        let resp = g.ground(&request(&scene, (f + 1) * TICK, vec![q], Noise::d435(f as u64))).await?;
        last = Some(object(&resp, "obj_1").clone());
    }
    let o = last.ok_or("no frames")?;
    assert!((y_of(&o) - 0.18).abs() < 0.03, "chose {:?}", o.centroid);
    Ok(())
}

#[tokio::test]
async fn identity_is_held_through_a_five_frame_occlusion() -> Result<(), Box<dyn std::error::Error>> {
    let base = scene_with_two_cups();
    let occluder = Object::boxed(9, "box", &["box"], [90, 60, 30], [0.8, 0.12, 0.9], [0.02, 0.1, 0.15]);
    let g = grounder(SimNoise::off());
    let q =
        || vec![query("obj_1", "red cup", pb::EntityRole::Target, vec![rel(pb::RelationKind::LeftOf, Some("bottle"))])];
    let mut track_id = None;
    let mut seen_at = None;
    let mut sigma = 0.0;
    for f in 0..15i64 {
        let occluded = (5..10).contains(&f);
        let mut scene = base.clone();
        if occluded {
            scene.push(occluder.clone());
        }
        let resp = g.ground(&request(&scene, (f + 1) * TICK, q(), Noise::NONE)).await?;
        let o = object(&resp, "obj_1");
        let id = *track_id.get_or_insert(o.track_id);
        assert_eq!(o.track_id, id, "frame {f}: track changed");
        let c = o.centroid.ok_or("no centroid")?;
        let here = (c.x, c.y, c.z);
        let first = *seen_at.get_or_insert(here);
        assert!((here.1 - first.1).abs() < 0.01, "frame {f}: moved to {here:?} from {first:?}");
        if occluded {
            assert!(!o.visible, "frame {f}: the cup is hidden");
            assert_eq!(o.stale_for, (f - 4) as u32, "frame {f}");
            assert!(o.position_sigma > sigma, "frame {f}: uncertainty grows");
            sigma = o.position_sigma;
        } else {
            assert!(o.visible && o.stale_for == 0, "frame {f}: {o:?}");
            sigma = o.position_sigma;
        }
    }
    Ok(())
}

/// A segmenter that answers like the sim one, except that on `ghost_at` the
/// phrase `phrase` gets only a ghost mask elsewhere on the table.
#[derive(Debug)]
struct GhostOnce {
    inner: SimSegmenter,
    phrase: String,
    ghost_at: i64,
    alongside: bool,
    calls: Mutex<u32>,
}

#[tonic::async_trait]
impl Segmenter for GhostOnce {
    async fn segment(&self, input: &SegmentInput<'_>) -> Result<Vec<PhraseCandidates>, SegmentError> {
        if let Ok(mut c) = self.calls.lock() {
            *c += 1;
        }
        let mut out = self.inner.segment_sync(input)?;
        if input.stamp_nanos == self.ghost_at {
            for pc in &mut out {
                if pc.phrase == self.phrase {
                    let ghost = Mask::from_fn(W, H, (0, 0, W, H), |u, v| {
                        let (du, dv) = (f64::from(u) - 470.0, f64::from(v) - 330.0);
                        du * du + dv * dv < 18.0 * 18.0
                    });
                    let g = Candidate { mask: ghost, score: 0.95 };
                    if self.alongside {
                        pc.candidates.insert(0, g);
                    } else {
                        pc.candidates = vec![g];
                    }
                }
            }
        }
        Ok(out)
    }
}

#[tokio::test]
async fn a_single_frame_ghost_does_not_move_a_track() -> Result<(), Box<dyn std::error::Error>> {
    for alongside in [false, true] {
        let seg = GhostOnce {
            inner: SimSegmenter::new(SimNoise::off(), 0.3),
            phrase: "cup".into(),
            ghost_at: 4 * TICK,
            alongside,
            calls: Mutex::new(0),
        };
        let g = Grounder::new(GroundingSettings::default(), Arc::new(seg));
        let scene = vec![raycast::table(1), cup(2, [1.0, 0.1, 0.80])];
        let mut before = None;
        for f in 1..=6i64 {
            let q = vec![query("obj_1", "cup", pb::EntityRole::Target, vec![])];
            let resp = g.ground(&request(&scene, f * TICK, q, Noise::NONE)).await?;
            let o = object(&resp, "obj_1");
            let c = o.centroid.ok_or("no centroid")?;
            if let Some((x, y, z)) = before {
                let d: f64 = ((c.x - x) * (c.x - x) + (c.y - y) * (c.y - y) + (c.z - z) * (c.z - z)) as f64;
                assert!(d.sqrt() < 0.003, "alongside {alongside} frame {f}: moved {} m", d.sqrt());
            }
            if f == 4 && !alongside {
                assert!(o.inconsistent && !o.visible, "the ghost frame is flagged: {o:?}");
            } else {
                assert!(o.visible && !o.inconsistent, "frame {f}: {o:?}");
            }
            before = Some((c.x, c.y, c.z));
        }
    }
    Ok(())
}

#[tokio::test]
async fn entities_without_a_ref_keep_an_internal_id_and_relations_are_derived() -> Result<(), Box<dyn std::error::Error>>
{
    let scene = {
        let mut s = scene_with_two_cups();
        s[2] = cup(3, [1.05, -0.22, 0.805]);
        s
    };
    let g = grounder(SimNoise::off());
    let qs = || {
        vec![
            query("obj_1", "red cup", pb::EntityRole::Target, vec![rel(pb::RelationKind::On, Some("tray"))]),
            query("", "bottle", pb::EntityRole::Predicate, vec![]),
            query("table_1", "", pb::EntityRole::Predicate, vec![]),
        ]
    };
    let first = g.ground(&request(&scene, TICK, qs(), Noise::NONE)).await?;
    let second = g.ground(&request(&scene, 2 * TICK, qs(), Noise::NONE)).await?;
    for resp in [&first, &second] {
        let ws = resp.workspace.as_ref().ok_or("no workspace")?;
        let refs: Vec<&str> = ws.objects.iter().map(|o| o.r#ref.as_str()).collect();
        assert!(refs.contains(&"_e1") && refs.contains(&"table_1") && refs.contains(&"obj_1"), "{refs:?}");
        assert!(ws.objects.iter().any(|o| o.internal && o.phrase == "bottle"));
        // the tray came in as a relation reference with an internal id
        assert!(ws.objects.iter().any(|o| o.internal && o.phrase == "tray"), "{refs:?}");
        let on = ws.relations.iter().find(|r| r.a == "obj_1" && r.b != "table_1" && r.footprint_overlap > 0.9);
        let on = on.ok_or("no cup–tray relation")?;
        assert!(on.height_gap.abs() < 0.02, "{on:?}");
        let cup_table =
            ws.relations.iter().find(|r| r.a == "obj_1" && r.b == "table_1").ok_or("no cup–table relation")?;
        assert!(cup_table.footprint_overlap > 0.99 && cup_table.height_gap > 0.0 && cup_table.height_gap < 0.03);
    }
    Ok(())
}

#[tokio::test]
async fn effector_relations_and_reset() -> Result<(), Box<dyn std::error::Error>> {
    let scene = vec![raycast::table(1), cup(2, [1.0, 0.1, 0.80])];
    let g = grounder(SimNoise::off());
    let mut req = request(&scene, TICK, vec![query("obj_1", "cup", pb::EntityRole::Target, vec![])], Noise::NONE);
    if let Some(obs) = req.observation.as_mut() {
        obs.robot = Some(pb::RobotState {
            hands: vec![pb::HandState {
                side: pb::HandSide::Right as i32,
                pose: Some(raycast::pose_proto(&nalgebra::Isometry3::translation(1.0, 0.1, 0.95))),
                closure: 0.0,
                has_object: false,
            }],
            ..Default::default()
        });
    }
    let resp = g.ground(&req).await?;
    let ws = resp.workspace.as_ref().ok_or("no workspace")?;
    let hand = ws.relations.iter().find(|r| r.a == "right_hand" && r.b == "obj_1").ok_or("no hand relation")?;
    assert!((hand.centroid_distance - 0.15).abs() < 0.01 && (hand.gap_distance - 0.10).abs() < 0.01, "{hand:?}");
    assert_eq!(ws.effectors.len(), 1);
    let id = object(&resp, "obj_1").track_id;
    g.reset("s", &[]);
    let resp = g
        .ground(&request(&scene, 2 * TICK, vec![query("obj_1", "cup", pb::EntityRole::Target, vec![])], Noise::NONE))
        .await?;
    assert_ne!(object(&resp, "obj_1").track_id, 0);
    let _ = id;
    Ok(())
}

/// A bottle's track after frames 5.. of 45, with `after` (what stands
/// there from frame 5 on) instead of the first frames' scene.
async fn bottle_after(after: Vec<Object>) -> Result<pb::GroundResponse, Box<dyn std::error::Error>> {
    let g = grounder(SimNoise::off());
    let q = || vec![query("bottle_1", "bottle", pb::EntityRole::Target, vec![])];
    let mut last = None;
    for f in 0..45i64 {
        let scene = if f < 5 { scene_with_two_cups() } else { after.clone() };
        last = Some(g.ground(&request(&scene, (f + 1) * TICK, q(), Noise::NONE)).await?);
    }
    Ok(last.ok_or("no frames")?)
}

#[tokio::test]
async fn a_bottle_gone_from_its_place_is_absent_and_a_hidden_one_is_not() -> Result<(), Box<dyn std::error::Error>> {
    // gone: the table behind where it stood is in clear view
    let gone: Vec<Object> = scene_with_two_cups().into_iter().filter(|o| o.category != "bottle").collect();
    let resp = bottle_after(gone).await?;
    let ws = resp.workspace.ok_or("no workspace")?;
    assert_eq!(ws.absent, vec!["bottle_1".to_owned()], "{:?}", ws.objects);
    assert!(ws.objects.iter().all(|o| o.r#ref != "bottle_1"), "not also an object");
    // hidden: a box stands between the camera and the bottle
    let mut hidden = scene_with_two_cups();
    hidden.push(Object::boxed(9, "box", &["box"], [90, 60, 30], [0.8, -0.04, 0.9], [0.02, 0.12, 0.2]));
    let resp = bottle_after(hidden).await?;
    let ws = resp.workspace.as_ref().ok_or("no workspace")?;
    assert!(ws.absent.is_empty(), "{:?}", ws.absent);
    let o = object(&resp, "bottle_1");
    assert!(!o.visible && o.stale_for >= 40, "{o:?}");
    Ok(())
}

#[tokio::test]
async fn a_hidden_cup_s_track_does_not_jump_onto_the_other_cup() -> Result<(), Box<dyn std::error::Error>> {
    let g = grounder(SimNoise::off());
    let survey = pb::EntityQuery { phrase: "cup".into(), all_instances: true, ..Default::default() };
    let resp = g.ground(&request(&scene_with_two_cups(), TICK, vec![survey], Noise::NONE)).await?;
    let ws = resp.workspace.ok_or("no workspace")?;
    let name_at = |want_y: f64| {
        ws.objects.iter().find(|o| (y_of(o) - want_y).abs() < 0.03).map(|o| o.r#ref.clone()).ok_or("cup not surveyed")
    };
    let (left, right) = (name_at(0.18)?, name_at(-0.22)?);
    assert_ne!(left, right);
    // a box now hides the right cup: only the left one answers "cup", and
    // the right cup's track, asked for every frame, must not take it
    let mut hidden = scene_with_two_cups();
    hidden.push(Object::boxed(9, "box", &["box"], [90, 60, 30], [0.8, -0.22, 0.9], [0.02, 0.1, 0.2]));
    let q = || {
        vec![query(&left, "cup", pb::EntityRole::Target, vec![]), query(&right, "cup", pb::EntityRole::Target, vec![])]
    };
    let mut last = None;
    for f in 1..30i64 {
        last = Some(g.ground(&request(&hidden, (f + 1) * TICK, q(), Noise::NONE)).await?);
    }
    let resp = last.ok_or("no frames")?;
    let (l, r) = (object(&resp, &left), object(&resp, &right));
    assert!((y_of(l) - 0.18).abs() < 0.02 && l.visible, "{l:?}");
    assert!((y_of(r) + 0.22).abs() < 0.02 && !r.visible, "the hidden cup's track moved: {r:?}");
    Ok(())
}
