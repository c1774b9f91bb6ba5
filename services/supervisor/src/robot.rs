//! What the supervisor reads from the robot state: the base (pelvis) pose and
//! the hands. Converted from `cybo_proto::v1::RobotState` with field-path
//! errors; the joints and the IMU are not needed here.

use cybo_model::{EffectorState, HandSide, Pose, Quat, Stamp, ValidationErrors, Vec3};
use cybo_proto::v1 as pb;

/// The parts of the robot state the predicates use.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct RobotView {
    pub stamp: Option<Stamp>,
    /// Pelvis pose in the world frame.
    pub base_pose: Option<Pose>,
    /// One entry per hand reported.
    pub hands: Vec<EffectorState>,
}

fn vec3(v: Option<pb::Vec3>, path: &str, errs: &mut ValidationErrors) -> Vec3 {
    match v {
        None => {
            errs.push(path, "must be set");
            Vec3::default()
        }
        Some(v) => {
            for (axis, c) in [("x", v.x), ("y", v.y), ("z", v.z)] {
                if !c.is_finite() {
                    errs.push(format!("{path}.{axis}"), format!("must be a finite number, got {c}"));
                }
            }
            Vec3::new(v.x, v.y, v.z)
        }
    }
}

fn pose(p: pb::Pose, path: &str, errs: &mut ValidationErrors) -> Pose {
    let position = vec3(p.position, &format!("{path}.position"), errs);
    let orientation = match p.orientation {
        None => Quat::IDENTITY,
        Some(q) => {
            let n2 = q.w * q.w + q.x * q.x + q.y * q.y + q.z * q.z;
            if !n2.is_finite() || n2 < 1e-12 {
                errs.push(format!("{path}.orientation"), "must be a finite, non-zero quaternion");
            }
            Quat { w: q.w, x: q.x, y: q.y, z: q.z }
        }
    };
    Pose { position, orientation }
}

impl TryFrom<pb::RobotState> for RobotView {
    type Error = ValidationErrors;

    fn try_from(r: pb::RobotState) -> Result<Self, ValidationErrors> {
        let mut errs = ValidationErrors::default();
        let base_pose = r.base_pose.map(|p| pose(p, "base_pose", &mut errs));
        let mut hands: Vec<EffectorState> = Vec::with_capacity(r.hands.len());
        for (i, h) in r.hands.into_iter().enumerate() {
            let path = format!("hands[{i}]");
            let side = match pb::HandSide::try_from(h.side) {
                Ok(pb::HandSide::Left) => Some(HandSide::Left),
                Ok(pb::HandSide::Right) => Some(HandSide::Right),
                _ => {
                    errs.push(format!("{path}.side"), "must be LEFT or RIGHT");
                    None
                }
            };
            if !(0.0..=1.0).contains(&h.closure) {
                errs.push(format!("{path}.closure"), format!("must be in [0, 1], got {}", h.closure));
            }
            let p = match h.pose {
                Some(p) => pose(p, &format!("{path}.pose"), &mut errs),
                None => {
                    errs.push(format!("{path}.pose"), "must be set");
                    Pose::default()
                }
            };
            if let Some(side) = side {
                if hands.iter().any(|o| o.side == side) {
                    errs.push(format!("{path}.side"), format!("{side:?} hand given twice"));
                }
                hands.push(EffectorState { side, pose: p, closure: h.closure, has_object: h.has_object });
            }
        }
        if errs.is_empty() {
            Ok(RobotView { stamp: r.stamp.map(|s| Stamp::from_nanos(s.nanos)), base_pose, hands })
        } else {
            Err(errs)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bad_hands_name_the_field() {
        let r = pb::RobotState {
            hands: vec![
                pb::HandState { side: 0, closure: 0.5, pose: Some(pb::Pose::default()), has_object: false },
                pb::HandState { side: 1, closure: 2.0, pose: None, has_object: false },
            ],
            ..Default::default()
        };
        let paths = RobotView::try_from(r).err().map(|e| e.paths().join(",")).unwrap_or_default();
        assert_eq!(paths, "hands[0].side,hands[0].pose.position,hands[1].closure,hands[1].pose");
    }
}
