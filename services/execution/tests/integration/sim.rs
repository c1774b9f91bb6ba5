//! A kinematic stand-in for the simulated body: the base integrates the
//! velocity command, the arms (and the waist) take the setpoint due at the next tick, hands
//! close at once and pick up an object within 5 cm of the grasp point.

use cybo_execution::coordinator::TickOutput;
use cybo_execution::g1::G1Arm;
use cybo_execution::kinematics::{ArmKinematics, Side};
use cybo_execution::types::{HandState, Obstacle, RobotState, TargetHandle, Workspace};
use nalgebra::{UnitQuaternion, Vector3};

#[derive(Debug, Clone)]
pub(crate) struct Object {
    pub handle: TargetHandle,
    pub attached: Option<(Side, Vector3<f64>)>,
}

#[derive(Debug)]
pub(crate) struct KinSim {
    pub state: RobotState,
    pub objects: Vec<Object>,
    pub furniture: Vec<Obstacle>,
    pub arms: [G1Arm; 2],
    pub freeze_arms: bool,
    /// The base cannot go past this x (a table edge nearer than perceived).
    pub stop_x: Option<f64>,
}

pub(crate) fn standing(x: f64, y: f64, yaw: f64) -> RobotState {
    let q = UnitQuaternion::from_euler_angles(0.0, 0.0, yaw);
    let mut joints = vec![0.0; 29];
    for side in [Side::Left, Side::Right] {
        let arm = G1Arm::new(side, false);
        for (i, v) in arm.joint_indices().iter().zip(arm.rest_posture()) {
            joints[*i] = v;
        }
    }
    RobotState {
        stamp: 0.0,
        base_position: [x, y, 0.793],
        base_orientation: [q.w, q.i, q.j, q.k],
        gyro: [0.0; 3],
        q: joints,
        dq: vec![0.0; 29],
        left_hand: HandState { closure: 0.0, holding: Some(false) },
        right_hand: HandState { closure: 0.0, holding: Some(false) },
    }
}

impl KinSim {
    pub(crate) fn new(state: RobotState, furniture: Vec<Obstacle>, objects: Vec<TargetHandle>) -> Self {
        Self {
            state,
            objects: objects.into_iter().map(|handle| Object { handle, attached: None }).collect(),
            furniture,
            arms: [G1Arm::new(Side::Left, false), G1Arm::new(Side::Right, false)],
            freeze_arms: false,
            stop_x: None,
        }
    }

    pub(crate) fn world(&self) -> Workspace {
        let mut obstacles = self.furniture.clone();
        for o in &self.objects {
            let h = &o.handle;
            obstacles.push(Obstacle {
                id: h.ref_id.clone(),
                center: h.centroid,
                half_extents: [h.extent[0] / 2.0, h.extent[1] / 2.0, h.extent[2] / 2.0],
                yaw: h.yaw,
            });
        }
        Workspace { obstacles }
    }

    pub(crate) fn object(&self, id: &str) -> &TargetHandle {
        &self.objects.iter().find(|o| o.handle.ref_id == id).unwrap().handle
    }

    pub(crate) fn hand_world(&self, side: Side) -> Vector3<f64> {
        let arm = &self.arms[usize::from(side == Side::Right)];
        let q: Vec<f64> = arm.joint_indices().iter().map(|&j| self.state.q[j]).collect();
        // the arm hangs from the torso, which leans with the waist joints
        let p = arm.base_correction(&self.state.q) * nalgebra::Point3::from(arm.fk(&q).translation.vector);
        self.state.pelvis_to_world(&p.coords)
    }

    pub(crate) fn apply(&mut self, out: &TickOutput, dt: f64) {
        let s = &mut self.state;
        // base
        let pose = s.pose2();
        let v = out.base.velocity;
        let (sn, cs) = pose.yaw.sin_cos();
        let yaw = pose.yaw + v.wz * dt;
        s.base_position[0] += (cs * v.vx - sn * v.vy) * dt;
        s.base_position[1] += (sn * v.vx + cs * v.vy) * dt;
        if let Some(x) = self.stop_x {
            s.base_position[0] = s.base_position[0].min(x);
        }
        let q = UnitQuaternion::from_euler_angles(0.0, 0.0, yaw);
        s.base_orientation = [q.w, q.i, q.j, q.k];
        // arms: the setpoint due at the next tick (the last one if the list ends earlier)
        if !self.freeze_arms {
            let t_next = s.stamp + dt;
            for a in &out.arms {
                let p = a.points.iter().min_by(|x, y| (x.t - t_next).abs().total_cmp(&(y.t - t_next).abs())).unwrap();
                for (i, v) in a.joint_indices.iter().zip(&p.q) {
                    s.q[*i] = *v;
                }
            }
        }
        s.stamp += dt;
        // hands and objects
        for h in &out.hands {
            let hand = self.hand_world(h.side);
            let st = if h.side == Side::Left { &mut self.state.left_hand } else { &mut self.state.right_hand };
            st.closure = h.closure;
            let held = self.objects.iter().position(|o| o.attached.is_some_and(|(sd, _)| sd == h.side));
            if h.closure >= 0.8 {
                if held.is_none() {
                    let hit = self.objects.iter().position(|o| (o.handle.center() - hand).norm() < 0.05);
                    if let Some(i) = hit {
                        let off = self.objects[i].handle.center() - hand;
                        self.objects[i].attached = Some((h.side, off));
                    }
                }
            } else if h.closure <= 0.2
                && let Some(i) = held
            {
                self.objects[i].attached = None;
                // drop onto the highest surface under it
                let c = self.objects[i].handle.centroid;
                let half = self.objects[i].handle.extent[2] / 2.0;
                let below = self
                    .furniture
                    .iter()
                    .filter(|f| f.footprint_distance([c[0], c[1]]) <= 0.0 && f.top() <= c[2] - half + 0.03)
                    .map(|f| f.top())
                    .fold(0.0, f64::max);
                self.objects[i].handle.centroid[2] = below + half;
            }
            let holding = self.objects.iter().any(|o| o.attached.is_some_and(|(sd, _)| sd == h.side));
            let st = if h.side == Side::Left { &mut self.state.left_hand } else { &mut self.state.right_hand };
            st.holding = Some(holding);
        }
        for k in 0..self.objects.len() {
            if let Some((side, off)) = self.objects[k].attached {
                let p = self.hand_world(side) + off;
                self.objects[k].handle.centroid = [p.x, p.y, p.z];
            }
        }
    }
}
