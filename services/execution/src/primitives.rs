//! Manipulation primitives as phase machines (issue 7 item 5).
//!
//! A primitive is a list of stages; each stage gives every active arm a goal
//! (a grasp-frame position in the world, the rest posture, a hand closure,
//! or a wait) and a completion test on the measured state. The coordinator
//! turns the goal into joint setpoints with the MPC (or the DLS fallback)
//! and advances the stage when the test passes.
//!
//! | action | stages |
//! |---|---|
//! | REACH | reach |
//! | GRASP | open, pre-grasp (10 cm back, 5 cm up), approach, close |
//! | LIFT | lift 18 cm |
//! | PLACE | (grasp + lift when not holding), straight up until the object clears the destination's top by 5 cm, over the destination, lower to contact height, open, retreat |
//! | RELEASE | open, retreat |
//! | HANDOVER | (grasp + lift when not holding), present to the person's hand (the destination), wait for the take, open, retract |
//! | RETRACT | rest posture |
//!
//! Simplifications: position-only grasps from the approach direction (the
//! horizontal line from the pelvis to the object); the contact height of
//! PLACE is the destination's top face plus the grasp point's height above
//! the object's bottom, plus 1 cm of drop; a BOTH-arm primitive puts the two
//! hands on either side of the object along the robot's lateral axis.

use crate::kinematics::Side;
use crate::types::{Action, TargetHandle};
use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

/// The phase a primitive is in (reported in telemetry).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "SCREAMING_SNAKE_CASE")]
pub enum Phase {
    /// Walking to the stance.
    Approach,
    /// Hand to the target.
    Reach,
    /// Opening the hand before a grasp.
    Open,
    /// Hand to the pre-grasp pose.
    PreGrasp,
    /// Hand onto the grasp point.
    GraspApproach,
    /// Closing the hand.
    Close,
    /// Raising the object.
    Lift,
    /// Raising the held object straight up until it clears the
    /// destination's top, before moving over it.
    Clear,
    /// Hand over the destination.
    OverDestination,
    /// Lowering to contact height.
    Lower,
    /// Opening to release.
    Release,
    /// Backing off after a release.
    Retreat,
    /// Presenting the object to the person.
    Present,
    /// Waiting for the person to take the object.
    WaitTake,
    /// Back to the rest posture.
    Retract,
    /// Finished.
    Done,
}

/// What an arm does in a stage.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Goal {
    /// Grasp frame to a world position within `tolerance` m.
    HandTo {
        /// World position.
        position: Vector3<f64>,
        /// m.
        tolerance: f64,
    },
    /// Grasp frame `dz` above where it was when the stage began.
    Raise {
        /// m.
        dz: f64,
        /// m.
        tolerance: f64,
    },
    /// Grasp frame straight up (or staying where it is) to at least world
    /// height `z`, above where it was when the stage began.
    RaiseTo {
        /// m.
        z: f64,
        /// m.
        tolerance: f64,
    },
    /// Joint-space rest posture.
    Rest,
    /// Hold still and set the hand closure for `duration` s.
    Hand {
        /// 0 open … 1 closed.
        closure: f64,
        /// s.
        duration: f64,
    },
    /// Hold still until the take is observed.
    WaitTake,
}

/// One stage of a primitive.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Stage {
    /// Reported phase.
    pub phase: Phase,
    /// The goal (per arm offsets are added by the coordinator for BOTH).
    pub goal: Goal,
    /// Hand closure to hold during the stage.
    pub closure: f64,
}

/// Geometry a primitive is built from.
#[derive(Debug, Clone)]
pub struct Scene<'a> {
    /// The object (or, for REACH, the point) handle.
    pub target: &'a TargetHandle,
    /// Destination for PLACE and the person's hand for HANDOVER.
    pub destination: Option<&'a TargetHandle>,
    /// Height of the surface the target rests on, m.
    pub support_top: f64,
    /// Pelvis position in the world (for the approach direction).
    pub pelvis: Vector3<f64>,
    /// Whether the arm already holds the object.
    pub holding: bool,
}

/// A destination at most this tall (m) is a tabletop receptacle (tray,
/// basket, bowl, plate): PLACE lowers the object to its floor. Simplification:
/// a closed box that low would be pressed on, not into.
pub const LOW_DESTINATION_M: f64 = 0.25;
/// How high LIFT raises an object, m: a carried object's bottom must clear
/// what stands beside it on the table while the base walks (at 12 cm a
/// bottle swept a basket's rim and pushed the basket 5 cm).
pub const LIFT_M: f64 = 0.18;
/// Floor thickness assumed for a receptacle, m.
pub const CONTAINER_FLOOR_M: f64 = 0.015;

/// How close (m) the grasp frame must come to the grasp point before the
/// hand closes: a hand closes around an object from a few centimetres off
/// its centre (the simulated hand's grasp tolerance is 4 cm to the surface).
pub const GRASP_APPROACH_TOLERANCE: f64 = 0.03;

/// Grasp point and approach direction of `scene.target`.
pub fn grasp_point(scene: &Scene<'_>) -> (Vector3<f64>, Vector3<f64>) {
    let c = scene.target.center();
    let mut g = c;
    g.z = g.z.max(scene.support_top + 0.03);
    let mut a = c - scene.pelvis;
    a.z = 0.0;
    let a = if a.norm() > 1e-6 { a.normalize() } else { Vector3::x() };
    (g, a)
}

/// The stages of `action`; `None` when a needed destination is missing.
pub fn stages(action: Action, scene: &Scene<'_>) -> Option<Vec<Stage>> {
    let (g, a) = grasp_point(scene);
    let up = Vector3::z();
    let grasp = |v: &mut Vec<Stage>| {
        v.push(Stage { phase: Phase::Open, goal: Goal::Hand { closure: 0.0, duration: 0.2 }, closure: 0.0 });
        v.push(Stage {
            phase: Phase::PreGrasp,
            goal: Goal::HandTo { position: g - a * 0.10 + up * 0.05, tolerance: 0.03 },
            closure: 0.0,
        });
        v.push(Stage {
            phase: Phase::GraspApproach,
            goal: Goal::HandTo { position: g, tolerance: GRASP_APPROACH_TOLERANCE },
            closure: 0.0,
        });
        v.push(Stage { phase: Phase::Close, goal: Goal::Hand { closure: 1.0, duration: 0.5 }, closure: 1.0 });
    };
    let lift = Stage { phase: Phase::Lift, goal: Goal::Raise { dz: LIFT_M, tolerance: 0.025 }, closure: 1.0 };
    let mut v = Vec::new();
    match action {
        Action::Reach => {
            v.push(Stage { phase: Phase::Reach, goal: Goal::HandTo { position: g, tolerance: 0.02 }, closure: 0.0 })
        }
        // a hand already holding is not opened again (that would drop it)
        Action::Grasp => {
            if !scene.holding {
                grasp(&mut v);
            }
        }
        Action::Pick => {
            if !scene.holding {
                grasp(&mut v);
            }
            v.push(lift);
        }
        Action::Lift => v.push(lift),
        Action::Place => {
            let d = scene.destination?;
            if !scene.holding {
                grasp(&mut v);
                v.push(lift);
            }
            let top = d.centroid[2] + 0.5 * d.extent[2];
            let above_bottom = g.z - scene.target.bottom();
            let [x, y] = place_point(d, &scene.pelvis);
            // a low destination (tray, basket, bowl) is loaded onto its
            // floor, not dropped from its rim; furniture onto its top
            let rest = if d.extent[2] <= LOW_DESTINATION_M {
                d.centroid[2] - 0.5 * d.extent[2] + CONTAINER_FLOOR_M
            } else {
                top
            };
            let contact = Vector3::new(x, y, rest + above_bottom + 0.01);
            let over = (contact.z + 0.10).max(top + above_bottom + 0.05);
            // up first: a straight line from the lift to over the
            // destination sweeps the object's bottom through the rim of a
            // basket as tall as the lift (a basket was flung off the table)
            v.push(Stage { phase: Phase::Clear, goal: Goal::RaiseTo { z: over, tolerance: 0.03 }, closure: 1.0 });
            v.push(Stage {
                phase: Phase::OverDestination,
                goal: Goal::HandTo { position: Vector3::new(x, y, over), tolerance: 0.03 },
                closure: 1.0,
            });
            v.push(Stage {
                phase: Phase::Lower,
                goal: Goal::HandTo { position: contact, tolerance: 0.02 },
                closure: 1.0,
            });
            v.push(Stage { phase: Phase::Release, goal: Goal::Hand { closure: 0.0, duration: 0.4 }, closure: 0.0 });
            v.push(Stage { phase: Phase::Retreat, goal: Goal::Raise { dz: 0.08, tolerance: 0.03 }, closure: 0.0 });
            // and out of the camera's way: a hand hovering over a tray hid
            // the cup just put in it, so the placement could not be checked
            v.push(Stage { phase: Phase::Retract, goal: Goal::Rest, closure: 0.0 });
        }
        Action::Release => {
            v.push(Stage { phase: Phase::Release, goal: Goal::Hand { closure: 0.0, duration: 0.4 }, closure: 0.0 });
            v.push(Stage { phase: Phase::Retreat, goal: Goal::Raise { dz: 0.08, tolerance: 0.03 }, closure: 0.0 });
        }
        Action::Handover => {
            let person = scene.destination?;
            if !scene.holding {
                grasp(&mut v);
                v.push(lift);
            }
            let p = person.center();
            let mut toward = scene.pelvis - p;
            toward.z = 0.0;
            let toward = if toward.norm() > 1e-6 { toward.normalize() } else { -Vector3::x() };
            v.push(Stage {
                phase: Phase::Present,
                goal: Goal::HandTo { position: p + toward * 0.10, tolerance: 0.03 },
                closure: 1.0,
            });
            v.push(Stage { phase: Phase::WaitTake, goal: Goal::WaitTake, closure: 1.0 });
            v.push(Stage { phase: Phase::Release, goal: Goal::Hand { closure: 0.0, duration: 0.4 }, closure: 0.0 });
            v.push(Stage { phase: Phase::Retract, goal: Goal::Rest, closure: 0.0 });
        }
        Action::Retract => v.push(Stage { phase: Phase::Retract, goal: Goal::Rest, closure: scene_closure(scene) }),
    }
    Some(v)
}

fn scene_closure(scene: &Scene<'_>) -> f64 {
    if scene.holding { 1.0 } else { 0.0 }
}

/// Where an action's hand goes first (used to choose the arm and the stance).
pub fn first_reach_point(action: Action, scene: &Scene<'_>) -> Vector3<f64> {
    let (g, _) = grasp_point(scene);
    match (action, scene.holding, scene.destination) {
        (Action::Place, true, Some(d)) => {
            let [x, y] = place_point(d, &scene.pelvis);
            Vector3::new(x, y, d.centroid[2])
        }
        (Action::Handover, true, Some(d)) => d.center(),
        _ => g,
    }
}

/// How far inside the edge of a destination's top an object is put down, m.
pub const PLACE_INSET: f64 = 0.12;

/// Where on `dest`'s top (x, y) an object is put down: the point of the top
/// inset by [`PLACE_INSET`] nearest to the pelvis — the centre of a small
/// container, the near part of a large table (whose centre may be out of
/// reach from any stance beside it).
pub fn place_point(dest: &TargetHandle, pelvis: &Vector3<f64>) -> [f64; 2] {
    let (s, c) = dest.yaw.sin_cos();
    let (dx, dy) = (pelvis.x - dest.centroid[0], pelvis.y - dest.centroid[1]);
    // the pelvis in the destination's frame, clamped to the inset top
    let (lx, ly) = (c * dx + s * dy, -s * dx + c * dy);
    let hx = (0.5 * dest.extent[0] - PLACE_INSET).max(0.0);
    let hy = (0.5 * dest.extent[1] - PLACE_INSET).max(0.0);
    let (px, py) = (lx.clamp(-hx, hx), ly.clamp(-hy, hy));
    [dest.centroid[0] + c * px - s * py, dest.centroid[1] + s * px + c * py]
}

/// Per-arm lateral offset of a BOTH-arm goal: half the object's width toward
/// each arm's side, along the robot's left axis `left`.
pub fn bimanual_offset(side: Side, target: &TargetHandle, left: Vector3<f64>) -> Vector3<f64> {
    let half = 0.5 * target.extent[0].max(target.extent[1]);
    left * (side.sign() * half)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cup() -> TargetHandle {
        TargetHandle {
            ref_id: "obj_1".into(),
            centroid: [1.0, 0.0, 0.80],
            extent: [0.08, 0.08, 0.10],
            yaw: 0.0,
            confidence: 0.9,
        }
    }

    #[test]
    fn every_action_has_its_phases() {
        let c = cup();
        let bin = TargetHandle { ref_id: "bin".into(), centroid: [1.0, -0.3, 0.8], extent: [0.2, 0.2, 0.1], ..cup() };
        let scene = Scene {
            target: &c,
            destination: Some(&bin),
            support_top: 0.75,
            pelvis: Vector3::new(0.6, 0.0, 0.79),
            holding: false,
        };
        let phases = |a: Action| stages(a, &scene).unwrap().iter().map(|s| s.phase).collect::<Vec<_>>();
        assert_eq!(phases(Action::Grasp), vec![Phase::Open, Phase::PreGrasp, Phase::GraspApproach, Phase::Close]);
        assert_eq!(
            phases(Action::Pick),
            vec![Phase::Open, Phase::PreGrasp, Phase::GraspApproach, Phase::Close, Phase::Lift]
        );
        assert_eq!(
            phases(Action::Place)[4..],
            [
                Phase::Lift,
                Phase::Clear,
                Phase::OverDestination,
                Phase::Lower,
                Phase::Release,
                Phase::Retreat,
                Phase::Retract
            ]
        );
        assert_eq!(phases(Action::Handover)[5..], [Phase::Present, Phase::WaitTake, Phase::Release, Phase::Retract]);
        assert_eq!(phases(Action::Reach), vec![Phase::Reach]);
        assert_eq!(phases(Action::Retract), vec![Phase::Retract]);
        let no_dest = Scene { destination: None, ..scene.clone() };
        // a small container is filled at its centre, a large table near its edge
        let p = place_point(&bin, &scene.pelvis);
        assert!((p[0] - 1.0).abs() < 1e-12 && (p[1] + 0.3).abs() < 1e-12, "{p:?}");
        let table = TargetHandle { centroid: [1.6, 0.0, 0.375], extent: [0.8, 1.2, 0.75], yaw: 0.3, ..cup() };
        let p = place_point(&table, &scene.pelvis);
        let (s, c) = table.yaw.sin_cos();
        let (lx, ly) = (c * (p[0] - 1.6) + s * p[1], -s * (p[0] - 1.6) + c * p[1]);
        assert!((lx + (0.4 - PLACE_INSET)).abs() < 1e-9, "on the near edge's inset line: {lx}");
        assert!(ly.abs() <= 0.6 - PLACE_INSET + 1e-9);
        assert!(stages(Action::Place, &no_dest).is_none());
        // the pre-grasp is behind and above the grasp point
        let s = stages(Action::Grasp, &scene).unwrap();
        if let (Goal::HandTo { position: pre, .. }, Goal::HandTo { position: g, .. }) = (s[1].goal, s[2].goal) {
            assert!(pre.x < g.x && pre.z > g.z);
        } else {
            panic!("hand goals expected");
        }
    }
}
