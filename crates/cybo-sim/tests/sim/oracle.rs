//! A scripted oracle that reaches every scene's goal with body commands
//! alone, reading only the true state (no teleporting): proof that each task
//! is solvable by the simulated body.
//!
//! Locomotion: A* on a 10 cm grid around inflated furniture and people, then
//! turn–walk–align with the gait primitives. Manipulation: damped least
//! squares IK on the 10-DoF waist+arm chain of `cybo-g1` (position plus a
//! loosely weighted, fixed hand orientation so held things stay upright).

use std::collections::{BinaryHeap, HashMap};

use cybo_g1::{ArmChain, Side};
use cybo_sim::{BaseCommand, BodyCommand, EntityKind, Holder, JointTarget, Shape, Sim, TrueEntity};
use nalgebra::{DMatrix, DVector, Isometry3, Point3, UnitQuaternion, Vector2, Vector3};

const DT: f64 = 0.05;
const ROBOT_R: f64 = 0.22;
/// Distance kept between the pelvis centre and a support's edge when working at it.
const STAND_OFF: f64 = 0.25;

struct Oracle {
    sim: Sim,
    /// Current arm/waist targets (29-DoF order).
    q_target: [f64; 29],
    closure: [f64; 2],
    chains: [ArmChain; 2],
    /// Placements made per container (for slots).
    slots_used: HashMap<String, usize>,
    log: Vec<String>,
}

fn yaw_of(p: &Isometry3<f64>) -> f64 {
    p.rotation.euler_angles().2
}

fn wrap(a: f64) -> f64 {
    cybo_sim::robot::wrap_angle(a)
}

impl Oracle {
    fn new(sim: Sim) -> Self {
        let q = sim.joint_positions();
        Self {
            sim,
            q_target: q,
            closure: [0.0, 0.0],
            chains: [ArmChain::g1(Side::Left, true), ArmChain::g1(Side::Right, true)],
            slots_used: HashMap::new(),
            log: Vec::new(),
        }
    }

    fn truth(&self, id: &str) -> Result<TrueEntity, String> {
        self.sim.ground_truth().into_iter().find(|e| e.id == id).ok_or_else(|| format!("no entity {id}"))
    }

    fn step(&mut self, base: Option<BaseCommand>) -> Result<(), String> {
        let cmd = BodyCommand {
            base,
            joint_targets: (12..29).map(|i| JointTarget { index: i, position: self.q_target[i] }).collect(),
            hand_closure: [Some(self.closure[0]), Some(self.closure[1])],
            camera_pitch: None,
        };
        self.sim.step(&cmd, DT).map_err(|e| e.to_string())
    }

    fn wait(&mut self, seconds: f64) -> Result<(), String> {
        for _ in 0..(seconds / DT).ceil() as usize {
            self.step(None)?;
        }
        Ok(())
    }

    // ---------- locomotion ----------

    fn blocked(&self, p: Vector2<f64>, margin: f64) -> bool {
        let [rx, ry] = self.sim.layout().spec.room.size;
        if p.x.abs() + ROBOT_R + margin > rx / 2.0 || p.y.abs() + ROBOT_R + margin > ry / 2.0 {
            return true;
        }
        for e in self.sim.ground_truth() {
            match e.kind {
                EntityKind::Furniture => {
                    let h = e.obb.half_extents;
                    let local = e.pose.inverse() * Point3::new(p.x, p.y, e.pose.translation.z);
                    let dx = (local.x.abs() - h.x).max(0.0);
                    let dy = (local.y.abs() - h.y).max(0.0);
                    if (dx * dx + dy * dy).sqrt() < ROBOT_R + margin {
                        return true;
                    }
                }
                EntityKind::Person => {
                    let c = Vector2::new(e.pose.translation.x, e.pose.translation.y);
                    if (p - c).norm() < ROBOT_R + 0.2 + margin {
                        return true;
                    }
                }
                _ => {}
            }
        }
        false
    }

    fn plan(&self, from: Vector2<f64>, to: Vector2<f64>) -> Result<Vec<Vector2<f64>>, String> {
        let cell = 0.1;
        let [rx, ry] = self.sim.layout().spec.room.size;
        let (nx, ny) = ((rx / cell) as i32, (ry / cell) as i32);
        let to_cell =
            |p: Vector2<f64>| (((p.x + rx / 2.0) / cell).floor() as i32, ((p.y + ry / 2.0) / cell).floor() as i32);
        let centre =
            |c: (i32, i32)| Vector2::new((c.0 as f64 + 0.5) * cell - rx / 2.0, (c.1 as f64 + 0.5) * cell - ry / 2.0);
        let (s, g) = (to_cell(from), to_cell(to));
        let free = |c: (i32, i32)| {
            c == s || c == g || (c.0 >= 0 && c.1 >= 0 && c.0 < nx && c.1 < ny && !self.blocked(centre(c), 0.05))
        };
        let h = |c: (i32, i32)| (((c.0 - g.0).pow(2) + (c.1 - g.1).pow(2)) as f64).sqrt();
        let mut open = BinaryHeap::new();
        let mut cost: HashMap<(i32, i32), f64> = HashMap::new();
        let mut came: HashMap<(i32, i32), (i32, i32)> = HashMap::new();
        cost.insert(s, 0.0);
        open.push((std::cmp::Reverse((h(s) * 1000.0) as i64), s));
        let mut found = false;
        let mut expanded = 0;
        while let Some((_, c)) = open.pop() {
            if c == g {
                found = true;
                break;
            }
            expanded += 1;
            if expanded > 20000 {
                break;
            }
            let cc = cost[&c];
            for (dx, dy) in [(1, 0), (-1, 0), (0, 1), (0, -1), (1, 1), (1, -1), (-1, 1), (-1, -1)] {
                let n = (c.0 + dx, c.1 + dy);
                if !free(n) {
                    continue;
                }
                let nc = cc + (((dx * dx + dy * dy) as f64).sqrt());
                if cost.get(&n).is_none_or(|&old| nc < old) {
                    cost.insert(n, nc);
                    came.insert(n, c);
                    open.push((std::cmp::Reverse(((nc + h(n)) * 1000.0) as i64), n));
                }
            }
        }
        if !found {
            return Err(format!("no path from {from:?} to {to:?}"));
        }
        let mut cells = vec![g];
        let mut c = g;
        while let Some(p) = came.get(&c) {
            cells.push(*p);
            c = *p;
        }
        cells.reverse();
        // Keep corners only: drop a waypoint when the segment around it is free.
        let mut pts: Vec<Vector2<f64>> = cells.iter().map(|c| centre(*c)).collect();
        if let Some(first) = pts.first_mut() {
            *first = from;
        }
        if let Some(last) = pts.last_mut() {
            *last = to;
        }
        let seg_free = |a: Vector2<f64>, b: Vector2<f64>| {
            let n = ((b - a).norm() / 0.05).ceil().max(1.0) as usize;
            (1..n).all(|i| !self.blocked(a + (b - a) * (i as f64 / n as f64), 0.02))
        };
        let mut out = vec![pts[0]];
        let mut i = 0;
        while i + 1 < pts.len() {
            let mut j = pts.len() - 1;
            while j > i + 1 && !seg_free(pts[i], pts[j]) {
                j -= 1;
            }
            out.push(pts[j]);
            i = j;
        }
        Ok(out)
    }

    fn base(&self) -> (Vector2<f64>, f64) {
        let p = self.sim.base_pose();
        (Vector2::new(p.translation.x, p.translation.y), yaw_of(&p))
    }

    fn turn_to(&mut self, yaw: f64) -> Result<(), String> {
        for _ in 0..400 {
            let (_, y) = self.base();
            let e = wrap(yaw - y);
            if e.abs() < 0.03 {
                return Ok(());
            }
            let wz = (2.0 * e).clamp(-0.8, 0.8);
            let gait = if wz > 0.0 { 10 } else { 11 };
            self.step(Some(BaseCommand { vx: 0.0, vy: 0.0, wz, gait_id: gait }))?;
        }
        Err("turn did not converge".into())
    }

    /// Back away from whatever the base is close to (stand spots sit inside
    /// the planner's margin).
    fn back_off(&mut self) -> Result<(), String> {
        for _ in 0..80 {
            let (p, _) = self.base();
            if !self.blocked(p, 0.07) {
                break;
            }
            self.step(Some(BaseCommand { vx: -0.25, vy: 0.0, wz: 0.0, gait_id: 2 }))?;
        }
        Ok(())
    }

    fn walk_to(&mut self, goal: Vector2<f64>, yaw: f64) -> Result<(), String> {
        let mut last = String::new();
        for _ in 0..3 {
            self.back_off()?;
            match self.walk_once(goal, yaw) {
                Ok(()) => return Ok(()),
                Err(e) => last = e,
            }
        }
        Err(last)
    }

    fn walk_once(&mut self, goal: Vector2<f64>, yaw: f64) -> Result<(), String> {
        let carrying = self.sim.robot_state().hands.iter().any(|h| h.holding.is_some());
        let (start, _) = self.base();
        let path = self.plan(start, goal)?;
        for (k, wp) in path.iter().enumerate().skip(1) {
            let last = k == path.len() - 1;
            let (p, _) = self.base();
            if (wp - p).norm() > 0.15 {
                let d = wp - p;
                self.turn_to(d.y.atan2(d.x))?;
            }
            for _ in 0..2000 {
                let (p, y) = self.base();
                let d = wp - p;
                let dist = d.norm();
                if dist < if last { 0.15 } else { 0.12 } {
                    break;
                }
                let head = wrap(d.y.atan2(d.x) - y);
                let vmax = if carrying { 0.35 } else { 0.6 };
                let vx = if head.abs() > 0.6 { 0.0 } else { (0.8 * dist).clamp(0.05, vmax) };
                let gait = if carrying { 4 } else { 0 };
                self.step(Some(BaseCommand { vx, vy: 0.0, wz: (2.0 * head).clamp(-0.5, 0.5), gait_id: gait }))?;
                if let Some(c) = self.sim.robot_state().collision {
                    return Err(format!("walked into {c}"));
                }
            }
        }
        self.turn_to(yaw)?;
        // Fine alignment with the side-walk gait.
        for _ in 0..600 {
            let (p, y) = self.base();
            let d = goal - p;
            let (s, c) = y.sin_cos();
            let ex = c * d.x + s * d.y;
            let ey = -s * d.x + c * d.y;
            let eyaw = wrap(yaw - y);
            if d.norm() < 0.02 && eyaw.abs() < 0.03 {
                self.step(None)?;
                return Ok(());
            }
            let cmd = BaseCommand {
                vx: (1.2 * ex).clamp(-0.1, 0.1),
                vy: (1.2 * ey).clamp(-0.3, 0.3),
                wz: (1.5 * eyaw).clamp(-0.3, 0.3),
                gait_id: 8,
            };
            self.step(Some(cmd))?;
        }
        let (p, y) = self.base();
        Err(format!("fine alignment failed at {p:?} yaw {y} for {goal:?} {yaw}"))
    }

    /// Stand spot facing the edge of `support` nearest to `point`, with the
    /// point in front of the arm of `side`.
    fn stand_spot(&self, support: &str, point: Vector3<f64>, hand: usize) -> Result<(Vector2<f64>, f64), String> {
        let s = self.truth(support)?;
        let h = s.obb.half_extents;
        let local = s.pose.inverse() * Point3::from(point);
        let syaw = yaw_of(&s.pose);
        let mut best: Option<(f64, Vector2<f64>, f64)> = None;
        for (axis, sign) in [(0usize, 1.0f64), (0, -1.0), (1, 1.0), (1, -1.0)] {
            let to_edge = h[axis] - sign * local[axis];
            // outward normal in world
            let n_local = if axis == 0 { Vector2::new(sign, 0.0) } else { Vector2::new(0.0, sign) };
            let (sn, cs) = syaw.sin_cos();
            let n = Vector2::new(cs * n_local.x - sn * n_local.y, sn * n_local.x + cs * n_local.y);
            let face = -n;
            let facing = face.y.atan2(face.x);
            let left = Vector2::new(-face.y, face.x);
            let lateral = if hand == 0 { -0.15 } else { 0.15 };
            let p2 = Vector2::new(point.x, point.y);
            let spot = p2 + n * (to_edge + STAND_OFF) + left * lateral;
            if self.blocked(spot, 0.0) {
                continue;
            }
            if best.as_ref().is_none_or(|(d, _, _)| to_edge < *d) {
                best = Some((to_edge, spot, facing));
            }
        }
        best.map(|(_, s, y)| (s, y)).ok_or_else(|| format!("no free stand spot at {support} for {point:?}"))
    }

    // ---------- arms ----------

    fn nominal_orientation(&self, hand: usize) -> UnitQuaternion<f64> {
        self.chains[hand].fk(&[0.0; 10]).rotation
    }

    /// Move the grasp point to `target` (world) along a straight line, in
    /// 3 cm IK waypoints (a joint-space move could sweep a held object
    /// through the table).
    fn reach(&mut self, hand: usize, target: Vector3<f64>) -> Result<f64, String> {
        let from = self.hand_pos(hand);
        let n = ((target - from).norm() / 0.03).ceil().max(1.0) as usize;
        let mut err = 0.0;
        for i in 1..=n {
            err = self.reach_point(hand, from + (target - from) * (i as f64 / n as f64))?;
        }
        Ok(err)
    }

    /// Solve IK for the grasp point at `target` (world) and move there.
    fn reach_point(&mut self, hand: usize, target: Vector3<f64>) -> Result<f64, String> {
        let chain = self.chains[hand].clone();
        let pelvis = self.sim.base_pose();
        let t_local = pelvis.inverse() * Point3::from(target);
        let r_goal = self.nominal_orientation(hand);
        let mut q = DVector::from_vec(chain.select(&self.q_target));
        let limits = chain.limits().to_vec();
        let mut err_p = f64::INFINITY;
        for _ in 0..300 {
            let f = chain.fk(q.as_slice());
            let ep = t_local.coords - f.translation.vector;
            let eo = (r_goal * f.rotation.inverse()).scaled_axis();
            err_p = ep.norm();
            if err_p < 0.002 && eo.norm() < 0.05 {
                break;
            }
            let j = chain.jacobian(q.as_slice());
            let w = 0.3;
            let mut e = DVector::zeros(6);
            for r in 0..3 {
                e[r] = ep[r];
                e[r + 3] = w * eo[r];
            }
            let mut jw = DMatrix::from_fn(6, j.ncols(), |r, c| j[(r, c)]);
            for r in 3..6 {
                for c in 0..jw.ncols() {
                    jw[(r, c)] *= w;
                }
            }
            // Waist moves cost more (keep the torso near upright).
            for c in 0..3 {
                for r in 0..6 {
                    jw[(r, c)] *= 0.5;
                }
            }
            let lambda = 0.03;
            let jjt = &jw * jw.transpose() + DMatrix::identity(6, 6) * lambda * lambda;
            let Some(inv) = jjt.try_inverse() else { break };
            let mut dq = jw.transpose() * inv * e;
            for c in 0..3 {
                dq[c] *= 0.5;
            }
            let n = dq.norm();
            if n > 0.2 {
                dq *= 0.2 / n;
            }
            q += dq;
            for (k, l) in limits.iter().enumerate() {
                q[k] = q[k].clamp(l.lower + 0.01, l.upper - 0.01);
            }
        }
        for (k, &i) in chain.joint_indices().iter().enumerate() {
            self.q_target[i] = q[k];
        }
        // Track until the joints arrive.
        for _ in 0..200 {
            self.step(None)?;
            let now = self.sim.joint_positions();
            if chain.joint_indices().iter().all(|&i| (now[i] - self.q_target[i]).abs() < 1e-3) {
                break;
            }
        }
        Ok(err_p)
    }

    fn hand_pos(&self, hand: usize) -> Vector3<f64> {
        self.sim.robot_state().hands[hand].pose.translation.vector
    }

    fn holding(&self, hand: usize) -> Option<String> {
        self.sim.robot_state().hands[hand].holding.clone()
    }

    fn support_of(&self, id: &str) -> Result<String, String> {
        for e in self.sim.ground_truth() {
            if matches!(e.kind, EntityKind::Furniture | EntityKind::Container { .. } | EntityKind::Floor) && e.id != id
            {
                let v = self.sim.evaluate_pairs("SUPPORTED_BY", &[("object", id), ("support", &e.id)]);
                if v.map(|v| v.holds).unwrap_or(false) {
                    if matches!(e.kind, EntityKind::Container { .. }) {
                        return self.support_of(&e.id);
                    }
                    return Ok(e.id);
                }
            }
        }
        Err(format!("{id} rests on nothing"))
    }

    fn grasp_point(&self, obj: &TrueEntity, facing: f64) -> Vector3<f64> {
        let c = obj.pose.translation.vector;
        match obj.kind {
            EntityKind::Container { .. } => {
                // the near wall's middle, a little above the centre
                let face = Vector3::new(facing.cos(), facing.sin(), 0.0);
                let h = obj.obb.half_extents;
                let reach = (obj.obb.rotation.inverse() * face).abs();
                let extent = h.x * reach.x + h.y * reach.y;
                c - face * (extent - 0.005) + Vector3::new(0.0, 0.0, 0.02)
            }
            _ => c,
        }
    }

    fn pick(&mut self, id: &str) -> Result<usize, String> {
        let support = self.support_of(id)?;
        let mut last_err = String::new();
        for attempt in 0..4 {
            let obj = self.truth(id)?;
            let c = obj.pose.translation.vector;
            let hand = if attempt % 2 == 0 { 0 } else { 1 };
            let (spot, yaw) = match self.stand_spot(&support, c, hand) {
                Ok(s) => s,
                Err(e) => {
                    last_err = e;
                    continue;
                }
            };
            self.walk_to(spot, yaw)?;
            let obj = self.truth(id)?;
            let gp = self.grasp_point(&obj, yaw);
            let face = Vector3::new(yaw.cos(), yaw.sin(), 0.0);
            self.closure[hand] = 0.0;
            self.reach(hand, gp - face * 0.1 + Vector3::new(0.0, 0.0, 0.04))?;
            let err = self.reach(hand, gp)?;
            self.closure[hand] = 1.0;
            self.wait(0.6)?;
            if self.holding(hand).as_deref() == Some(id) {
                let up = self.hand_pos(hand) + Vector3::new(0.0, 0.0, 0.22) - face * 0.08;
                self.reach(hand, up)?;
                self.log.push(format!("picked {id} with hand {hand}"));
                return Ok(hand);
            }
            last_err = format!("grasp of {id} failed (IK error {err:.3} m, events {:?})", self.sim.events());
            self.closure[hand] = 0.0;
            self.wait(0.5)?;
            self.reach(hand, gp - face * 0.12 + Vector3::new(0.0, 0.0, 0.1))?;
        }
        Err(last_err)
    }

    /// Put the held object's centre at `target` (world) above `support`, then let go.
    fn place(&mut self, hand: usize, support: &str, target: Vector3<f64>) -> Result<(), String> {
        let id = self.holding(hand).ok_or("nothing held")?;
        let (spot, yaw) = self.stand_spot(support, target, hand)?;
        self.walk_to(spot, yaw)?;
        let obj = self.truth(&id)?;
        let offset = obj.pose.translation.vector - self.hand_pos(hand);
        self.reach(hand, target - offset + Vector3::new(0.0, 0.0, 0.1))?;
        let obj = self.truth(&id)?;
        let offset = obj.pose.translation.vector - self.hand_pos(hand);
        self.reach(hand, target - offset)?;
        self.closure[hand] = 0.0;
        self.wait(0.8)?;
        let face = Vector3::new(yaw.cos(), yaw.sin(), 0.0);
        let back = self.hand_pos(hand) - face * 0.12 + Vector3::new(0.0, 0.0, 0.08);
        self.reach(hand, back)?;
        self.wait(0.5)?;
        self.log.push(format!("placed {id} on {support}"));
        Ok(())
    }

    fn half_height(&self, id: &str) -> Result<f64, String> {
        let e = self.truth(id)?;
        Ok(e.aabb.half_extents().z)
    }

    fn put_inside(&mut self, id: &str, container: &str) -> Result<(), String> {
        let hand = self.pick(id)?;
        let c = self.truth(container)?;
        let (wall, half) =
            match (c.kind, self.sim.layout().entities.iter().find(|(i, _)| i.id == container).map(|(i, _)| i.shape)) {
                (EntityKind::Container { wall }, Some(Shape::Box { half })) => (wall, half),
                _ => return Err(format!("{container} is not a container")),
            };
        let long_x = half.x >= half.y;
        let inner_long = 2.0 * (if long_x { half.x } else { half.y } - wall);
        let n_slots = (((inner_long - 0.02) / 0.1).floor() as usize).max(1);
        let k = *self.slots_used.get(container).unwrap_or(&0) % n_slots;
        self.slots_used.insert(container.to_string(), k + 1);
        let off = (k as f64 - (n_slots as f64 - 1.0) / 2.0) * 0.1;
        let local = if long_x { Vector3::new(off, 0.0, 0.0) } else { Vector3::new(0.0, off, 0.0) };
        let floor_top = c.pose.translation.z - half.z + wall;
        let xy = c.pose * Point3::from(local);
        let target = Vector3::new(xy.x, xy.y, floor_top + self.half_height(id)? + 0.015);
        let support = self.support_of(container)?;
        self.place(hand, &support, target)
    }

    fn put_on(&mut self, id: &str, support: &str) -> Result<(), String> {
        let hand = self.pick(id)?;
        let s = self.truth(support)?;
        let h = s.obb.half_extents;
        // A free spot 15 cm in from the support's edge nearest to the robot.
        let (p, _) = self.base();
        let local_robot = s.pose.inverse() * Point3::new(p.x, p.y, s.pose.translation.z);
        let mut candidates = Vec::new();
        for lat in [0.0f64, -0.25, 0.25, -0.4, 0.4] {
            let (axis, sign) = if (local_robot.x.abs() - h.x) > (local_robot.y.abs() - h.y) {
                (0, local_robot.x.signum())
            } else {
                (1, local_robot.y.signum())
            };
            let mut l = Vector3::zeros();
            l[axis] = sign * (h[axis] - 0.15);
            l[1 - axis] = lat.clamp(-(h[1 - axis] - 0.15), h[1 - axis] - 0.15);
            candidates.push(s.pose * Point3::from(l));
        }
        let held = self.truth(id)?;
        let others: Vec<TrueEntity> = self
            .sim
            .ground_truth()
            .into_iter()
            .filter(|e| e.id != id && matches!(e.kind, EntityKind::Object | EntityKind::Container { .. }))
            .collect();
        let hh = held.aabb.half_extents();
        let spot = candidates
            .into_iter()
            .find(|c| {
                others.iter().all(|o| {
                    let g = cybo_geom::gap_distance(
                        &cybo_geom::Aabb::from_center_half_extents(Vector3::new(c.x, c.y, o.aabb.center().z), hh),
                        &o.aabb,
                    );
                    g > 0.03
                })
            })
            .ok_or("no free spot")?;
        let target = Vector3::new(spot.x, spot.y, s.aabb.max.z + hh.z + 0.015);
        self.place(hand, support, target)
    }

    fn hand_over(&mut self, id: &str, person: &str) -> Result<(), String> {
        let hand = self.pick(id)?;
        let p = self.truth(person)?;
        let fwd = p.pose.rotation * Vector3::x();
        let f2 = Vector2::new(fwd.x, fwd.y).normalize();
        let pc = Vector2::new(p.pose.translation.x, p.pose.translation.y);
        let left = Vector2::new(-f2.y, f2.x);
        let lateral = if hand == 0 { 0.15 } else { -0.15 };
        let spot = pc + f2 * 0.85 + left * lateral;
        let facing = (-f2).y.atan2((-f2).x);
        self.walk_to(spot, facing)?;
        let hp = self.sim.person_hand_point(person).ok_or("no person")?;
        let obj = self.truth(id)?;
        let offset = obj.pose.translation.vector - self.hand_pos(hand);
        self.reach(hand, hp - offset)?;
        for _ in 0..40 {
            self.step(None)?;
            if self.truth(id)?.holder == Some(Holder::Person(0)) || self.holding(hand).is_none() {
                break;
            }
        }
        self.closure[hand] = 0.0;
        self.wait(0.3)?;
        Ok(())
    }

    fn solve(&mut self) -> Result<(), String> {
        let goal = self.sim.layout().spec.goal.clone();
        for g in &goal {
            let ids = |r: &str| g.args.get(r).map(|v| v.ids()).unwrap_or_default();
            let status = self.sim.goal_status();
            if status.conditions.iter().all(|c| c.satisfied) {
                break;
            }
            match g.key.as_str() {
                "INSIDE" => {
                    let obj = ids("object").first().cloned().ok_or("no object")?;
                    let containers = ids("container");
                    let container = containers
                        .iter()
                        .find(|c| {
                            let cap = if c.starts_with("tray") { 3 } else { 2 };
                            self.slots_used.get(*c).copied().unwrap_or(0) < cap
                        })
                        .or(containers.first())
                        .cloned()
                        .ok_or("no container")?;
                    self.put_inside(&obj, &container)?;
                }
                "SUPPORTED_BY" => {
                    let obj = ids("object").first().cloned().ok_or("no object")?;
                    let sup = ids("support").first().cloned().ok_or("no support")?;
                    self.put_on(&obj, &sup)?;
                }
                "HOLDING" => {
                    let obj = ids("object").first().cloned().ok_or("no object")?;
                    self.pick(&obj)?;
                }
                "HANDED_OVER" => {
                    let obj = ids("object").first().cloned().ok_or("no object")?;
                    let person = ids("person").first().cloned().ok_or("no person")?;
                    self.hand_over(&obj, &person)?;
                }
                // Satisfied by the placements above (CLEARED, UPRIGHT).
                _ => {}
            }
        }
        self.wait(1.0)
    }
}

fn solve_scene(name: &str, seed: u64) {
    let sim = Sim::builtin(name, seed).unwrap_or_else(|e| panic!("{name}: {e}"));
    assert!(!sim.goal_status().done());
    let mut o = Oracle::new(sim);
    let r = o.solve();
    let status = o.sim.goal_status();
    assert!(
        r.is_ok() && status.done(),
        "{name} seed {seed}: {r:?}\nunsatisfied: {:?}\nlog: {:?}\nt = {:.1} s",
        status.conditions.iter().filter(|c| !c.satisfied).collect::<Vec<_>>(),
        o.log,
        o.sim.time()
    );
}

macro_rules! oracle_tests {
    ($($fn:ident => $name:literal),* $(,)?) => {
        $(
            #[test]
            fn $fn() {
                // CYBO_ORACLE_SEEDS=N widens the sweep (default 3 seeds).
                let n = std::env::var("CYBO_ORACLE_SEEDS").ok().and_then(|v| v.parse::<u64>().ok()).unwrap_or(3);
                for seed in 0..n {
                    solve_scene($name, seed);
                }
            }
        )*
    };
}

oracle_tests! {
    oracle_reaches_fetch_bottle => "fetch-bottle",
    oracle_reaches_deliver_basket => "deliver-basket",
    oracle_reaches_grasp_bottle => "grasp-bottle",
    oracle_reaches_place_basket => "place-basket",
    oracle_reaches_place_coffee => "place-coffee",
    oracle_reaches_tidy_desk => "tidy-desk",
    oracle_reaches_tabletop_sorting => "tabletop-sorting",
    oracle_reaches_bring_me_a_drink => "bring-me-a-drink",
}
