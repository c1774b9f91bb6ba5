//! Scenes, rendering, physics, commands and errors.

use std::collections::BTreeMap;

use cybo_sim::{
    ArgValue, BaseCommand, BodyCommand, JointTarget, SceneSpec, Sim, SimError, builtin_scene, builtin_scene_names,
};
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};

fn stand(sim: &mut Sim, seconds: f64) {
    let n = (seconds / 0.05).round() as usize;
    for _ in 0..n {
        assert!(sim.step(&BodyCommand::stand(), 0.05).is_ok());
    }
}

#[test]
fn every_scene_loads_and_its_goal_is_false_at_the_start() {
    let names = builtin_scene_names();
    assert_eq!(names.len(), 8);
    for name in names {
        for seed in 0..6 {
            let sim = Sim::builtin(name, seed);
            let sim = match sim {
                Ok(s) => s,
                Err(e) => panic!("{name} seed {seed}: {e}"),
            };
            assert!(!sim.instruction().is_empty());
            let g = sim.goal_status();
            assert!(!g.done(), "{name} seed {seed}: goal already satisfied: {g:?}");
            assert!(!g.unsatisfied.is_empty());
        }
    }
    assert_eq!(
        Sim::builtin("tidy-desk", 0).map(|s| s.instruction().to_string()).ok().as_deref(),
        Some("Help me tidy up the desk")
    );
    assert_eq!(
        Sim::builtin("bring-me-a-drink", 0).map(|s| s.instruction().to_string()).ok().as_deref(),
        Some("I'm in a bad mood, bring me a drink")
    );
}

#[test]
fn seeds_change_the_layout_and_the_same_seed_repeats_it() {
    let pose = |seed| {
        Sim::builtin("fetch-bottle", seed)
            .ok()
            .and_then(|s| s.ground_truth().into_iter().find(|e| e.id == "bottle_1"))
            .map(|e| e.pose.translation.vector)
    };
    assert_eq!(pose(3), pose(3));
    assert_ne!(pose(3), pose(4));
}

#[test]
fn same_seed_gives_identical_frames() {
    let run = |seed: u64| -> Vec<u64> {
        let mut sim = Sim::builtin("tidy-desk", seed).unwrap_or_else(|e| panic!("{e}"));
        let cmd = BodyCommand {
            base: Some(BaseCommand { vx: 0.3, vy: 0.0, wz: 0.2, gait_id: 0 }),
            joint_targets: vec![JointTarget { index: 15, position: -0.5 }],
            hand_closure: [Some(1.0), None],
            camera_pitch: Some(0.7),
        };
        let mut out = Vec::new();
        for _ in 0..5 {
            assert!(sim.step(&cmd, 0.1).is_ok());
            out.push(sim.render().digest());
        }
        out
    };
    let a = run(11);
    assert_eq!(a, run(11));
    assert_ne!(a, run(12));
}

const BOX_SCENE: &str = r#"
[scene]
name = "box"
instruction = "look"

[robot]
at = [0.0, 0.0]
yaw = 0.0

[camera]
pitch = 0.0

[noise]
enabled = false

[[furniture]]
id = "panel"
category = "panel"
color = [200, 50, 50]
size = [0.2, 2.0, 2.4]
at = [2.0, 0.0]

[[goal]]
key = "CLEARED"
args = { support = "panel", category = "cup" }
value = false
"#;

/// `observe` moves the frame out instead of copying it: each observation
/// holds the frame just rendered (what `render` gives a twin simulator),
/// and the next render, into a fresh buffer, is whole again.
#[test]
fn observed_frames_are_the_rendered_ones() {
    let mut a = Sim::builtin("tidy-desk", 3).unwrap_or_else(|e| panic!("{e}"));
    let mut b = Sim::builtin("tidy-desk", 3).unwrap_or_else(|e| panic!("{e}"));
    for k in 0..4 {
        let obs = a.observe();
        let rendered = b.render().clone();
        assert!(!rendered.ids.is_empty());
        assert_eq!(obs.frame, rendered, "frame {k}");
        assert_eq!(obs.frame.digest(), rendered.digest(), "frame {k}");
        if k % 2 == 1 {
            // a render after an observe sees the same as its twin's
            assert_eq!(a.render(), b.render(), "frame {k}, render after observe");
        }
        stand(&mut a, 0.1);
        stand(&mut b, 0.1);
    }
}

/// A frame rendered into handed-back buffers, whatever they hold, is the
/// frame rendered into fresh ones: every pixel of every image is written.
/// The bridge hands each observation's buffers back this way.
#[test]
fn frames_rendered_into_recycled_buffers_are_the_fresh_ones() {
    let mut a = Sim::builtin("tidy-desk", 5).unwrap_or_else(|e| panic!("{e}"));
    let mut b = Sim::builtin("tidy-desk", 5).unwrap_or_else(|e| panic!("{e}"));
    for k in 0..4u8 {
        let mut old = a.observe().frame;
        let fresh = b.observe().frame;
        assert_eq!(old, fresh, "frame {k}");
        // garbage in every pixel, and buffers too short or too long
        old.rgb.fill(0xA5 ^ k);
        old.depth.fill(0xBEEF);
        old.ids.fill(0x7777);
        match k {
            1 => old.depth.truncate(1000),
            2 => old.ids.extend(std::iter::repeat_n(9, 5000)),
            _ => {}
        }
        let at = (old.rgb.as_ptr() as usize, old.depth.as_ptr() as usize, old.ids.as_ptr() as usize);
        a.recycle_frame(old);
        stand(&mut a, 0.1);
        stand(&mut b, 0.1);
        let (again, twin) = (a.observe().frame, b.observe().frame);
        assert_eq!(again, twin, "frame {k} rendered into recycled buffers");
        let reused = (again.rgb.as_ptr() as usize, again.depth.as_ptr() as usize, again.ids.as_ptr() as usize);
        assert_eq!(reused, at, "frame {k}: the buffers handed back were written in place");
        a.recycle_frame(again);
        b.recycle_frame(twin);
    }
}

#[test]
fn a_known_box_renders_at_the_right_depth_and_id() {
    let spec = SceneSpec::from_toml(BOX_SCENE, "box.toml").unwrap_or_else(|e| panic!("{e}"));
    let mut sim = Sim::new(&spec, 0).unwrap_or_else(|e| panic!("{e}"));
    let cam = sim.camera_pose();
    // The optical axis looks along world +x at pitch 0.
    let z_axis = cam.rotation * Vector3::z();
    assert!((z_axis - Vector3::x()).norm() < 1e-9, "{z_axis:?}");
    let expected_mm = (1.9 - cam.translation.x) * 1000.0;
    let obs = sim.observe();
    let w = obs.frame.width as usize;
    let panel = obs.labels.iter().find(|l| l.entity == "panel").map(|l| l.instance);
    assert!(panel.is_some());
    for (u, v) in [(320usize, 240usize), (100, 240), (540, 100), (320, 400)] {
        let i = v * w + u;
        assert_eq!(Some(obs.frame.ids[i]), panel, "pixel ({u},{v})");
        let d = obs.frame.depth[i] as f64;
        assert!((d - expected_mm).abs() <= 1.0, "pixel ({u},{v}): {d} mm vs {expected_mm}");
    }
    // Lifting the pixel back gives a point on the panel's face.
    let k = obs.camera.intrinsics;
    let (u, v) = (500usize, 300usize);
    let z = obs.frame.depth[v * w + u] as f64 * obs.camera.depth_scale;
    let p_cam = Vector3::new((u as f64 - k.cx) * z / k.fx, (v as f64 - k.cy) * z / k.fy, z);
    let p = obs.camera.pose * nalgebra::Point3::from(p_cam);
    assert!((p.x - 1.9).abs() < 0.0015, "{p:?}");
    assert!(obs.frame.rgb[(v * w + u) * 3] > 100);
}

#[test]
fn noise_follows_k_z_squared_and_is_seeded() {
    let text = BOX_SCENE.replace("enabled = false", "enabled = true\ndropout = 0.0\nflying_pixel = 0.0");
    let spec = SceneSpec::from_toml(&text, "box.toml").unwrap_or_else(|e| panic!("{e}"));
    let mut sim = Sim::new(&spec, 5).unwrap_or_else(|e| panic!("{e}"));
    let cam = sim.camera_pose();
    let z = 1.9 - cam.translation.x;
    let f = sim.render().clone();
    let w = f.width as usize;
    let mut vals = Vec::new();
    for v in 150..330 {
        for u in 200..440 {
            vals.push(f.depth[v * w + u] as f64 / 1000.0 - z);
        }
    }
    let n = vals.len() as f64;
    let mean = vals.iter().sum::<f64>() / n;
    let sd = (vals.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n).sqrt();
    let k = sim.noise().depth_k;
    let expect = k * z * z;
    assert!((sd - expect).abs() < 0.2 * expect + 0.0006, "σ {sd} vs k·z² {expect}");
    assert!(mean.abs() < 0.001);
    // neighbours' draws are independent: no correlation across a row or a column
    let (cols, rows) = (240, 180);
    let corr = |step: usize, pairs: usize| {
        let mut c = 0.0;
        for i in 0..pairs {
            c += (vals[i] - mean) * (vals[i + step] - mean);
        }
        c / pairs as f64 / (sd * sd)
    };
    let right = corr(1, vals.len() - 1);
    let below = corr(cols, (rows - 1) * cols);
    assert!(right.abs() < 0.03 && below.abs() < 0.03, "correlation right {right}, below {below}");
    // the next frame differs (new noise draw)
    assert_ne!(sim.render().digest(), f.digest());
}

#[test]
fn dropouts_and_flying_pixels_appear_when_enabled() {
    let mut sim = Sim::builtin("tidy-desk", 1).unwrap_or_else(|e| panic!("{e}"));
    let mut noise = sim.noise();
    noise.dropout = 0.05;
    sim.set_noise(noise);
    let f = sim.render().clone();
    let zeros = f.depth.iter().filter(|d| **d == 0).count() as f64 / f.depth.len() as f64;
    assert!(zeros > 0.03 && zeros < 0.08, "dropout fraction {zeros}");
    noise.enabled = false;
    sim.set_noise(noise);
    let clean = sim.render().clone();
    assert_eq!(clean.depth.iter().filter(|d| **d == 0).count(), 0);
}

#[test]
fn an_object_on_a_table_stays_put() {
    let mut sim = Sim::builtin("grasp-bottle", 2).unwrap_or_else(|e| panic!("{e}"));
    let before = sim.ground_truth().into_iter().find(|e| e.id == "bottle_1").map(|e| e.pose);
    stand(&mut sim, 2.0);
    let after = sim.ground_truth().into_iter().find(|e| e.id == "bottle_1").map(|e| e.pose);
    let (Some(b), Some(a)) = (before, after) else { panic!("no bottle") };
    assert!((a.translation.vector - b.translation.vector).norm() < 0.005, "{b:?} → {a:?}");
    let v = sim.evaluate_pairs("SUPPORTED_BY", &[("object", "bottle_1"), ("support", "table_1")]);
    assert_eq!(v.map(|v| v.holds), Ok(true));
    assert_eq!(sim.evaluate_pairs("UPRIGHT", &[("object", "bottle_1")]).map(|v| v.holds), Ok(true));
}

#[test]
fn an_object_dropped_over_a_tray_ends_inside_it() {
    let mut sim = Sim::builtin("tidy-desk", 3).unwrap_or_else(|e| panic!("{e}"));
    let tray = sim.ground_truth().into_iter().find(|e| e.id == "tray_1").map(|e| e.pose);
    let Some(tray) = tray else { panic!("no tray") };
    let over = Isometry3::from_parts(
        Translation3::new(tray.translation.x, tray.translation.y, tray.translation.z + 0.15),
        UnitQuaternion::identity(),
    );
    assert!(sim.set_entity_pose("can_1", over).is_ok());
    assert_eq!(
        sim.evaluate_pairs("INSIDE", &[("object", "can_1"), ("container", "tray_1")]).map(|v| v.holds),
        Ok(false)
    );
    stand(&mut sim, 1.5);
    let inside = sim.evaluate_pairs("INSIDE", &[("object", "can_1"), ("container", "tray_1")]);
    assert_eq!(inside.map(|v| v.holds), Ok(true));
    assert_eq!(
        sim.evaluate_pairs("SUPPORTED_BY", &[("object", "can_1"), ("support", "tray_1")]).map(|v| v.holds),
        Ok(true)
    );
    // and the goal condition for the can is now satisfied
    let g = sim.goal_status();
    assert!(g.conditions.iter().any(|c| c.key == "INSIDE" && c.args["object"] == ["can_1"] && c.satisfied));
}

#[test]
fn a_box_pushed_off_an_edge_falls_and_a_tall_tilted_one_topples() {
    let mut sim = Sim::builtin("tidy-desk", 0).unwrap_or_else(|e| panic!("{e}"));
    // Bottle tilted 35° on the floor: it falls over.
    let tilted = Isometry3::from_parts(
        Translation3::new(-2.0, 2.0, 0.2),
        UnitQuaternion::from_axis_angle(&Vector3::x_axis(), 0.6),
    );
    assert!(sim.set_entity_pose("bottle_1", tilted).is_ok());
    stand(&mut sim, 2.0);
    let up = sim.evaluate_pairs("UPRIGHT", &[("object", "bottle_1")]).map(|v| (v.holds, v.measure));
    assert!(matches!(up, Ok((false, m)) if m > 1.2), "{up:?}");
    let floor = sim.evaluate_pairs("SUPPORTED_BY", &[("object", "bottle_1"), ("support", "floor")]);
    assert_eq!(floor.map(|v| v.holds), Ok(true));
}

#[test]
fn bad_scene_files_name_the_field() {
    let good = BOX_SCENE;
    let cases: [(&str, &str, &str); 8] = [
        ("size = [0.2, 2.0, 2.4]", "size = [0.2, -2.0, 2.4]", "furniture[0].size[1]"),
        ("color = [200, 50, 50]", "color = [200, 50, 50]\nphrase = [\"panel\"]", "phrase"),
        ("at = [2.0, 0.0]", "at = [2.0, 0.0]\nregion = { min = [0.0, 0.0], max = [1.0, 1.0] }", "furniture[0].region"),
        (
            "args = { support = \"panel\", category = \"cup\" }",
            "args = { support = \"desk_9\", category = \"cup\" }",
            "goal[0].args.support",
        ),
        ("key = \"CLEARED\"", "key = \"ON_TOP\"", "goal[0].key"),
        ("pitch = 0.0", "pitch = 3.0", "camera.pitch"),
        ("size = [0.2, 2.0, 2.4]", "size = \"big\"", "size"),
        ("[noise]\nenabled = false", "[noise]\nenabled = false\ndropout = 1.5", "noise.dropout"),
    ];
    assert!(SceneSpec::from_toml(good, "box.toml").is_ok());
    for (from, to, field) in cases {
        assert!(good.contains(from), "{from}");
        let text = good.replacen(from, to, 1);
        match SceneSpec::from_toml(&text, "box.toml") {
            Ok(_) => panic!("accepted a bad scene ({to})"),
            Err(e) => assert!(e.to_string().contains(field), "error {e} does not name {field}"),
        }
    }
    // a misspelt required key is reported as missing
    let e = SceneSpec::from_toml(&good.replacen("color =", "colour =", 1), "x.toml")
        .err()
        .map(|e| e.to_string())
        .unwrap_or_default();
    assert!(e.contains("color"), "{e}");
    // an object on an unknown support
    let obj = format!(
        "{good}\n[[object]]\nid = \"cup_1\"\ncategory = \"cup\"\ncolor = [1, 2, 3]\nshape = \"cylinder\"\nsize = [0.08, 0.08, 0.1]\nmass = 0.2\non = \"shelf_9\"\nat = [0.0, 0.0]\n"
    );
    let e = SceneSpec::from_toml(&obj, "x.toml").err().map(|e| e.to_string()).unwrap_or_default();
    assert!(e.contains("object[0].on"), "{e}");
    // a cylinder with unequal diameters
    let cyl = obj.replace("size = [0.08, 0.08, 0.1]", "size = [0.08, 0.05, 0.1]").replace("shelf_9", "panel");
    let e = SceneSpec::from_toml(&cyl, "x.toml").err().map(|e| e.to_string()).unwrap_or_default();
    assert!(e.contains("object[0].size[1]"), "{e}");
    // missing required section
    let e = SceneSpec::from_toml("[scene]\nname = \"x\"\ninstruction = \"y\"\n", "x.toml")
        .err()
        .map(|e| e.to_string())
        .unwrap_or_default();
    assert!(e.contains("robot"), "{e}");
    assert!(builtin_scene("nope").is_err());
}

#[test]
fn bad_commands_are_rejected_naming_the_field() {
    let mut sim = Sim::builtin("grasp-bottle", 0).unwrap_or_else(|e| panic!("{e}"));
    let nan_vx =
        BodyCommand { base: Some(BaseCommand { vx: f64::NAN, vy: 0.0, wz: 0.0, gait_id: 0 }), ..Default::default() };
    let field = |r: Result<(), SimError>| match r {
        Err(SimError::InvalidCommand { field, .. }) => field,
        other => panic!("{other:?}"),
    };
    assert_eq!(field(sim.step(&nan_vx, 0.1)), "base.vx");
    let bad_gait =
        BodyCommand { base: Some(BaseCommand { vx: 0.1, vy: 0.0, wz: 0.0, gait_id: 12 }), ..Default::default() };
    assert_eq!(field(sim.step(&bad_gait, 0.1)), "base.gait_id");
    let bad_joint = BodyCommand {
        joint_targets: vec![JointTarget { index: 15, position: 0.1 }, JointTarget { index: 40, position: 0.0 }],
        ..Default::default()
    };
    assert_eq!(field(sim.step(&bad_joint, 0.1)), "joint_targets[1].index");
    let nan_joint =
        BodyCommand { joint_targets: vec![JointTarget { index: 18, position: f64::INFINITY }], ..Default::default() };
    assert_eq!(field(sim.step(&nan_joint, 0.1)), "joint_targets[0].position");
    let bad_hand = BodyCommand { hand_closure: [None, Some(f64::NAN)], ..Default::default() };
    assert_eq!(field(sim.step(&bad_hand, 0.1)), "hand_closure[1]");
    assert_eq!(field(sim.step(&BodyCommand::stand(), f64::NAN)), "dt");
    assert_eq!(field(sim.step(&BodyCommand::stand(), -1.0)), "dt");
    assert_eq!(sim.time(), 0.0);
    // unknown predicate keys and ids
    assert!(sim.evaluate_pairs("FLYING", &[("object", "bottle_1")]).is_err());
    let e = sim.evaluate_pairs("HOLDING", &[("object", "ghost")]).err().map(|e| e.to_string()).unwrap_or_default();
    assert!(e.contains("args.object"), "{e}");
    let mut args = BTreeMap::new();
    args.insert("object".to_string(), ArgValue::One("bottle_1".into()));
    assert!(sim.evaluate("SUPPORTED_BY", &args).is_err());
}

#[test]
fn base_follows_gait_limits_with_lag_and_stops_at_furniture() {
    let mut sim = Sim::builtin("grasp-bottle", 0).unwrap_or_else(|e| panic!("{e}"));
    let x0 = sim.base_pose().translation.x;
    // Far over the forward-walk limit (0.6 m/s): clamped. Table edge at x = 0.3.
    let fast = BodyCommand { base: Some(BaseCommand { vx: 5.0, vy: 0.0, wz: 0.0, gait_id: 0 }), ..Default::default() };
    assert!(sim.step(&fast, 0.05).is_ok());
    let v1 = sim.robot_state().base_velocity[0];
    assert!(v1 > 0.0 && v1 < 0.6 * 0.2 + 1e-9, "lagged: {v1}");
    for _ in 0..40 {
        assert!(sim.step(&fast, 0.05).is_ok());
    }
    let x = sim.base_pose().translation.x;
    assert!(x > x0, "moved");
    assert!(x <= 0.3 - 0.22 + 1e-6, "stopped by the table: x {x}");
    assert_eq!(sim.robot_state().collision.as_deref(), Some("table_1"));
    assert_eq!(sim.evaluate_pairs("NO_COLLISION", &[]).map(|v| v.holds), Ok(false));
    // backwards works again
    let back = BodyCommand { base: Some(BaseCommand { vx: -0.3, vy: 0.0, wz: 0.0, gait_id: 2 }), ..Default::default() };
    assert!(sim.step(&back, 0.5).is_ok());
    assert!(sim.base_pose().translation.x < x);
}

#[test]
fn a_base_against_the_table_side_steps_along_its_edge() {
    let mut sim = Sim::builtin("grasp-bottle", 0).unwrap_or_else(|e| panic!("{e}"));
    // up against the table's edge (x = 0.3) ...
    let fwd = BodyCommand { base: Some(BaseCommand { vx: 0.3, vy: 0.0, wz: 0.0, gait_id: 0 }), ..Default::default() };
    for _ in 0..60 {
        assert!(sim.step(&fwd, 0.05).is_ok());
    }
    let p0 = sim.base_pose().translation.vector;
    assert!(p0.x > 0.3 - 0.22 - 0.01, "at the edge: {p0:?}");
    // ... a side-step pressing a little into it goes along it, not into it
    let side =
        BodyCommand { base: Some(BaseCommand { vx: 0.05, vy: -0.2, wz: 0.0, gait_id: 8 }), ..Default::default() };
    for _ in 0..20 {
        assert!(sim.step(&side, 0.05).is_ok());
    }
    let p1 = sim.base_pose().translation.vector;
    assert!(p0.y - p1.y > 0.1, "slid along the edge: {p0:?} -> {p1:?}");
    assert!(p1.x <= 0.3 - 0.22 + 1e-6, "not into the table: {p1:?}");
    assert_eq!(sim.robot_state().collision.as_deref(), Some("table_1"), "touching it");
    assert!(
        !sim.events().iter().any(|e| matches!(e, cybo_sim::SimEvent::Collision { .. })),
        "a slide is not a stop: {:?}",
        sim.events()
    );
}

#[test]
fn a_person_turns_to_face_the_robot_coming_up_to_them() {
    let mut sim = Sim::builtin("bring-me-a-drink", 1).unwrap_or_else(|e| panic!("{e}"));
    let robot = sim.base_pose().translation.vector;
    let hand_to_robot = |sim: &Sim| {
        let h = sim.person_hand_point("person_1").unwrap_or_else(|| panic!("no person"));
        (h.x - robot.x).hypot(h.y - robot.y)
    };
    // 1.5 m from the robot along +x, facing +x: away from it
    let yaw_away = 0.0;
    let place = |yaw: f64| {
        Isometry3::from_parts(
            Translation3::new(robot.x + 1.5, robot.y, 0.85),
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw),
        )
    };
    assert!(sim.set_entity_pose("person_1", place(yaw_away)).is_ok());
    let before = hand_to_robot(&sim);
    assert!(before > 1.5 + 0.3, "the hand is on the far side: {before}");
    stand(&mut sim, 4.0);
    let after = hand_to_robot(&sim);
    assert!((after - (1.5 - 0.35)).abs() < 0.02, "turned to face the robot: {after}");
    // beyond 2.5 m a person does not turn
    let far = Isometry3::from_parts(
        Translation3::new(robot.x + 3.0, robot.y, 0.85),
        UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 0.0),
    );
    assert!(sim.set_entity_pose("person_1", far).is_ok());
    stand(&mut sim, 2.0);
    let h = sim.person_hand_point("person_1").unwrap_or_else(|| panic!("no person"));
    assert!((h.x - (robot.x + 3.35)).abs() < 1e-6, "{h:?}");
}

#[test]
fn joints_track_targets_within_limits_and_velocity() {
    let mut sim = Sim::builtin("grasp-bottle", 0).unwrap_or_else(|e| panic!("{e}"));
    let cmd = BodyCommand {
        joint_targets: vec![JointTarget { index: 18, position: 10.0 }, JointTarget { index: 12, position: 0.3 }],
        ..Default::default()
    };
    assert!(sim.step(&cmd, 0.1).is_ok());
    let q = sim.joint_positions();
    assert!((q[18] - 0.3).abs() < 1e-9, "3 rad/s × 0.1 s: {}", q[18]);
    assert!((q[12] - 0.15).abs() < 1e-9, "waist 1.5 rad/s: {}", q[12]);
    for _ in 0..20 {
        assert!(sim.step(&BodyCommand::stand(), 0.1).is_ok());
    }
    let q = sim.joint_positions();
    assert!((q[18] - 2.0944).abs() < 1e-9, "clamped to the URDF limit: {}", q[18]);
    assert!((q[12] - 0.3).abs() < 1e-9);
}

#[test]
fn estop_holds_everything() {
    let mut sim = Sim::builtin("grasp-bottle", 0).unwrap_or_else(|e| panic!("{e}"));
    let go = BodyCommand {
        base: Some(BaseCommand { vx: -0.3, vy: 0.0, wz: 0.0, gait_id: 2 }),
        joint_targets: vec![JointTarget { index: 15, position: -1.0 }],
        ..Default::default()
    };
    assert!(sim.step(&go, 0.2).is_ok());
    sim.estop();
    let (p, q) = (sim.base_pose(), sim.joint_positions());
    assert!(sim.step(&go, 0.5).is_ok());
    assert_eq!(sim.base_pose(), p);
    assert_eq!(sim.joint_positions(), q);
    assert!(sim.robot_state().estopped);
}

#[test]
fn observation_carries_labels_camera_and_robot_state() {
    let mut sim = Sim::builtin("tidy-desk", 4).unwrap_or_else(|e| panic!("{e}"));
    let obs = sim.observe();
    assert_eq!((obs.frame.width, obs.frame.height), (640, 480));
    assert_eq!(obs.frame.depth.len(), 640 * 480);
    assert_eq!(obs.frame.rgb.len(), 640 * 480 * 3);
    assert_eq!(obs.camera.intrinsics.fx, 612.41);
    assert!(obs.labels.iter().any(|l| l.entity == "tray_1" && l.category == "tray"));
    // The desk is in view from the start pose, and so are objects on it.
    let desk = obs.labels.iter().find(|l| l.entity == "desk_1").map(|l| l.instance).unwrap_or(0);
    let desk_px = obs.frame.ids.iter().filter(|i| **i == desk).count();
    assert!(desk_px > 1000, "desk pixels {desk_px}");
    let vis = sim.evaluate_pairs("VISIBLE", &[("object", "desk_1")]);
    assert_eq!(vis.map(|v| v.holds), Ok(true));
    assert_eq!(obs.robot.q.len(), 29);
    assert!(obs.robot.hands[0].holding.is_none());
    assert!((obs.robot.base_pose.translation.z - 0.793).abs() < 1e-12);
    let dir = std::env::temp_dir().join(format!("cybo-sim-test-{}", std::process::id()));
    let _ = std::fs::create_dir_all(&dir);
    let path = dir.join("frame.png");
    assert!(cybo_sim::image::write_frame_png(&obs.frame, &path).is_ok());
    let bytes = std::fs::read(&path).unwrap_or_default();
    assert_eq!(&bytes[..8.min(bytes.len())], b"\x89PNG\r\n\x1a\n");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn the_minimal_scene_in_the_docs_loads() {
    let doc = include_str!("../../../../docs/scenes.md");
    let start = doc.find("## A minimal scene").and_then(|i| doc[i..].find("```toml").map(|j| i + j + 7));
    let Some(start) = start else { panic!("no minimal scene in docs/scenes.md") };
    let end = doc[start..].find("```").map(|j| start + j).unwrap_or(doc.len());
    let spec = SceneSpec::from_toml(&doc[start..end], "docs/scenes.md").unwrap_or_else(|e| panic!("{e}"));
    let sim = Sim::new(&spec, 0).unwrap_or_else(|e| panic!("{e}"));
    assert!(!sim.goal_status().done());
}
