//! The backend-independent check of a wire [`pb::BodyCommand`]: every number
//! finite and in range, joint names known and unique, trajectory points
//! increasing in time with one value per joint. Each backend maps the result
//! onto its own command type and adds what only it knows (the g1 backend's
//! gain limits). Errors name the field (`command.base.velocity.vx`,
//! `command.joints.points[1].positions[3]`, ...).

use cybo_proto::v1 as pb;

/// Largest |vx|, |vy| a body accepts, m/s (beyond any gait's limit: a
/// command this large is a bug upstream, not a request to run).
pub const MAX_LINEAR_SPEED: f64 = 3.0;
/// Largest |ωz| a body accepts, rad/s.
pub const MAX_YAW_RATE: f64 = 4.0;
/// Gait ids run 0..=MAX_GAIT_ID (the 12 clips).
pub const MAX_GAIT_ID: u32 = 11;

/// A field of the command and what is wrong with it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FieldError {
    /// The field's path, `command.…`.
    pub field: String,
    /// What is wrong.
    pub message: String,
}

fn invalid(field: impl Into<String>, message: impl Into<String>) -> FieldError {
    FieldError { field: field.into(), message: message.into() }
}

/// `v` if finite, else an error naming `field`.
pub fn finite(field: &str, v: f64) -> Result<f64, FieldError> {
    if v.is_finite() { Ok(v) } else { Err(invalid(field, format!("must be a finite number, got {v}"))) }
}

/// A checked command.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Checked {
    /// Base velocity (vx, vy, ωz) and gait id.
    pub base: Option<([f64; 3], u8)>,
    /// Hand closures 0..1 (left, right).
    pub hands: [Option<f64>; 2],
    /// Head pitch, rad.
    pub head_pitch: Option<f64>,
    /// Joint indices (29-DoF order) the trajectory drives.
    pub joints: Vec<usize>,
    /// `(time_from_start, positions, velocities)` per point; velocities empty
    /// or one per joint.
    pub points: Vec<(f64, Vec<f64>, Vec<f64>)>,
}

/// Checks `c`; trajectory points may reach at most `max_horizon` seconds ahead.
pub fn check(c: &pb::BodyCommand, max_horizon: Option<f64>) -> Result<Checked, FieldError> {
    let mut out = Checked::default();
    if let Some(b) = &c.base {
        let v = b.velocity.unwrap_or_default();
        let vx = finite("command.base.velocity.vx", v.vx)?;
        let vy = finite("command.base.velocity.vy", v.vy)?;
        let wz = finite("command.base.velocity.wz", v.wz)?;
        for (name, x, max) in [("vx", vx, MAX_LINEAR_SPEED), ("vy", vy, MAX_LINEAR_SPEED), ("wz", wz, MAX_YAW_RATE)] {
            if x.abs() > max {
                return Err(invalid(format!("command.base.velocity.{name}"), format!("|{x}| exceeds {max}")));
            }
        }
        let gait = u8::try_from(b.gait_id).ok().filter(|g| u32::from(*g) <= MAX_GAIT_ID).ok_or_else(|| {
            invalid("command.base.gait_id", format!("{} is not a gait id (0..={MAX_GAIT_ID})", b.gait_id))
        })?;
        out.base = Some(([vx, vy, wz], gait));
    }
    for (i, h) in c.hands.iter().enumerate() {
        let slot = match pb::HandSide::try_from(h.side) {
            Ok(pb::HandSide::Left) => 0,
            Ok(pb::HandSide::Right) => 1,
            _ => return Err(invalid(format!("command.hands[{i}].side"), "must be LEFT or RIGHT")),
        };
        let closure = finite(&format!("command.hands[{i}].closure"), h.closure)?;
        if !(0.0..=1.0).contains(&closure) {
            return Err(invalid(format!("command.hands[{i}].closure"), format!("must be within 0..1, got {closure}")));
        }
        out.hands[slot] = Some(closure);
    }
    if let Some(p) = c.head_pitch {
        out.head_pitch = Some(finite("command.head_pitch", p)?);
    }
    let Some(traj) = &c.joints else {
        return Ok(out);
    };
    for (i, name) in traj.joint_names.iter().enumerate() {
        let idx = cybo_g1::index(name)
            .ok_or_else(|| invalid(format!("command.joints.joint_names[{i}]"), format!("unknown joint {name:?}")))?;
        if out.joints.contains(&idx) {
            return Err(invalid(format!("command.joints.joint_names[{i}]"), format!("joint {name:?} given twice")));
        }
        out.joints.push(idx);
    }
    let n = out.joints.len();
    if traj.points.is_empty() {
        return Err(invalid("command.joints.points", "a trajectory needs at least one point"));
    }
    let mut prev = -1.0;
    for (k, p) in traj.points.iter().enumerate() {
        let field = |what: &str| format!("command.joints.points[{k}].{what}");
        let t = finite(&field("time_from_start"), p.time_from_start)?;
        if t < 0.0 || t <= prev {
            return Err(invalid(field("time_from_start"), "must be non-negative and increasing"));
        }
        if let Some(max) = max_horizon
            && t > max
        {
            return Err(invalid(field("time_from_start"), format!("{t} s is beyond {max} s")));
        }
        prev = t;
        if p.positions.len() != n {
            return Err(invalid(field("positions"), format!("has {} values for {n} joints", p.positions.len())));
        }
        if !p.velocities.is_empty() && p.velocities.len() != n {
            return Err(invalid(field("velocities"), format!("has {} values for {n} joints", p.velocities.len())));
        }
        let values = |what: &str, v: &[f64]| {
            v.iter()
                .enumerate()
                .map(|(j, x)| finite(&field(&format!("{what}[{j}]")), *x))
                .collect::<Result<Vec<_>, _>>()
        };
        out.points.push((t, values("positions", &p.positions)?, values("velocities", &p.velocities)?));
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn traj(names: &[&str], points: Vec<pb::JointTrajectoryPoint>) -> pb::BodyCommand {
        pb::BodyCommand {
            joints: Some(pb::JointTrajectory {
                joint_names: names.iter().map(|s| (*s).to_owned()).collect(),
                points,
                ..Default::default()
            }),
            ..Default::default()
        }
    }

    fn point(t: f64, q: Vec<f64>) -> pb::JointTrajectoryPoint {
        pb::JointTrajectoryPoint { time_from_start: t, positions: q, velocities: vec![] }
    }

    #[test]
    fn errors_name_the_field() {
        let field = |c: &pb::BodyCommand, h| check(c, h).expect_err("must be refused").field;
        let base = |vx: f64, gait_id| pb::BodyCommand {
            base: Some(pb::BaseCommand { velocity: Some(pb::Twist2 { vx, vy: 0.0, wz: 0.0 }), gait_id }),
            ..Default::default()
        };
        assert_eq!(field(&base(f64::NAN, 0), None), "command.base.velocity.vx");
        assert_eq!(field(&base(9.0, 0), None), "command.base.velocity.vx");
        assert_eq!(field(&base(0.1, 12), None), "command.base.gait_id");
        let hand = pb::BodyCommand {
            hands: vec![pb::HandCommand { side: pb::HandSide::Left as i32, closure: 1.5 }],
            ..Default::default()
        };
        assert_eq!(field(&hand, None), "command.hands[0].closure");
        let j = "left_elbow_joint";
        assert_eq!(field(&traj(&["nope"], vec![point(0.1, vec![0.0])]), None), "command.joints.joint_names[0]");
        assert_eq!(field(&traj(&[j, j], vec![point(0.1, vec![0.0, 0.0])]), None), "command.joints.joint_names[1]");
        assert_eq!(field(&traj(&[j], vec![]), None), "command.joints.points");
        let two = vec![point(0.2, vec![0.0]), point(0.1, vec![0.0])];
        assert_eq!(field(&traj(&[j], two), None), "command.joints.points[1].time_from_start");
        assert_eq!(
            field(&traj(&[j], vec![point(11.0, vec![0.0])]), Some(10.0)),
            "command.joints.points[0].time_from_start"
        );
        assert_eq!(
            field(&traj(&[j], vec![point(0.1, vec![f64::INFINITY])]), None),
            "command.joints.points[0].positions[0]"
        );
        assert_eq!(field(&traj(&[j], vec![point(0.1, vec![0.0, 1.0])]), None), "command.joints.points[0].positions");
    }

    #[test]
    fn a_good_command_comes_through_whole() {
        let mut c = traj(&["left_elbow_joint", "waist_pitch_joint"], vec![point(0.05, vec![0.3, 0.1])]);
        c.base = Some(pb::BaseCommand { velocity: Some(pb::Twist2 { vx: 0.2, vy: 0.0, wz: -0.1 }), gait_id: 4 });
        c.hands = vec![pb::HandCommand { side: pb::HandSide::Right as i32, closure: 0.7 }];
        c.head_pitch = Some(0.4);
        let k = check(&c, Some(10.0)).expect("a good command");
        assert_eq!(k.base, Some(([0.2, 0.0, -0.1], 4)));
        assert_eq!(k.hands, [None, Some(0.7)]);
        assert_eq!(k.head_pitch, Some(0.4));
        assert_eq!(k.joints, [cybo_g1::index("left_elbow_joint").expect("a G1 joint"), cybo_g1::WAIST_PITCH]);
        assert_eq!(k.points, [(0.05, vec![0.3, 0.1], vec![])]);
    }
}
