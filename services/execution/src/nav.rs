//! Approach and locomotion: the stance pose in front of a grounded target, a
//! grid A* path around obstacle footprints, and a path follower emitting
//! `(vx, vy, ωz, gait_id)` for velocity-level bodies.
//!
//! Simplifications: obstacles are yaw-oriented boxes and only their
//! footprints matter for the base; the robot is a disc of `robot_radius`;
//! the grid is 8-connected with the octile heuristic and the path is
//! shortened by line-of-sight string pulling.

use crate::error::{ExecError, Result};
use crate::gait::{BaseVelocity, ClipSelection, GaitId, Primitive};
use crate::kinematics::Side;
use crate::types::{Obstacle, Pose2, wrap_angle};
use serde::{Deserialize, Serialize};
use std::cmp::Ordering;
use std::collections::BinaryHeap;

/// Stance and planning parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct NavConfig {
    /// Preferred horizontal distance from the pelvis to the target along the heading, m.
    pub reach_distance: f64,
    /// Range of acceptable reach distances, m.
    pub reach_range: [f64; 2],
    /// Lateral offset of the target toward the arm's side, m. Small enough
    /// that the target stays in the head camera's view (G1 D435: ±27.6°
    /// horizontally; 0.12 m at 0.30 m is 22°), near enough to the
    /// shoulder's line (±0.10 m) for a forward reach.
    pub lateral_offset: f64,
    /// Largest bearing of a target from the heading (rad) at which a
    /// manipulation starts; beyond it the base first turns in place to face
    /// it as a stance would. The head camera sees ±27.6° horizontally and
    /// has no yaw of its own: a target it does not see cannot be confirmed.
    pub view_half_angle: f64,
    /// Radius of the robot's footprint disc, m.
    pub robot_radius: f64,
    /// Extra clearance kept from furniture, m.
    pub clearance: f64,
    /// Approach directions tried around the target.
    pub candidates: usize,
    /// Grid resolution, m.
    pub resolution: f64,
    /// Largest grid side, cells.
    pub max_cells: usize,
}

impl Default for NavConfig {
    fn default() -> Self {
        Self {
            reach_distance: 0.30,
            // the far end is for goals the torso leans toward
            reach_range: [0.22, 0.46],
            lateral_offset: 0.12,
            // a stance's target is at 22°; a can 0.4 m off is 5° wide
            view_half_angle: 0.42,
            // about half the G1's shoulder width (and the simulated body's footprint)
            robot_radius: 0.22,
            // perceived footprints are a few cm off: paths and stances keep this much more
            clearance: 0.04,
            candidates: 48,
            resolution: 0.05,
            max_cells: 400,
        }
    }
}

/// The heading from which `side`'s hand works on `target` (world xy) as
/// from a stance ([`stance_pose`]: the target `lateral_offset` toward the
/// arm's side) without moving from `here`; `None` when the target's bearing
/// is already within `view_half_angle` or the target is under the pelvis.
pub fn facing_yaw(target: [f64; 2], side: Side, here: Pose2, cfg: &NavConfig) -> Option<f64> {
    let (dx, dy) = (target[0] - here.x, target[1] - here.y);
    let d = dx.hypot(dy);
    if d < 0.05 {
        return None;
    }
    let bearing = wrap_angle(dy.atan2(dx) - here.yaw);
    if bearing.abs() <= cfg.view_half_angle {
        return None;
    }
    let lateral = (side.sign() * cfg.lateral_offset).clamp(-0.9 * d, 0.9 * d);
    let along = (d * d - lateral * lateral).sqrt();
    Some(wrap_angle(dy.atan2(dx) - lateral.atan2(along)))
}

/// Distance from `p` to the nearest footprint among `obstacles` (negative inside).
pub fn footprint_clearance(obstacles: &[&Obstacle], p: [f64; 2]) -> f64 {
    obstacles.iter().map(|o| o.footprint_distance(p)).fold(f64::INFINITY, f64::min)
}

/// A stance from which `side`'s hand reaches `target` (world xy), facing it,
/// clear of every footprint by `robot_radius + clearance`. Among the valid
/// candidates the one nearest the preferred reach distance wins, then the
/// one closest to the robot's current pose (turning costs 0.33 m per rad). `None` when the target cannot be approached.
pub fn stance_pose(
    target: [f64; 2],
    side: Side,
    robot: Pose2,
    obstacles: &[&Obstacle],
    cfg: &NavConfig,
) -> Option<Pose2> {
    stance_pose_keeping(target, side, robot, obstacles, cfg, cfg.robot_radius + cfg.clearance)
}

/// [`stance_pose`] with every footprint kept `need` m away. The approach
/// takes one at `need = robot_radius` (what a path's goal needs,
/// [`plan_path`]) for a target that has no stance with the clearance: the
/// clearance is for perceived footprints being a few centimetres off, and
/// they are as often too large (a counter's front face seen 6 cm too near
/// from across the room left a bottle 22.5 cm in from it without a stance,
/// and the robot never came near enough to see the face right:
/// bring-me-a-drink seed 14).
pub fn stance_pose_keeping(
    target: [f64; 2],
    side: Side,
    robot: Pose2,
    obstacles: &[&Obstacle],
    cfg: &NavConfig,
    need: f64,
) -> Option<Pose2> {
    let mut best: Option<(f64, Pose2)> = None;
    let steps = 5;
    for i in 0..cfg.candidates.max(1) {
        let yaw = wrap_angle(i as f64 * std::f64::consts::TAU / cfg.candidates.max(1) as f64);
        let (s, c) = yaw.sin_cos();
        for r in 0..steps {
            let t = r as f64 / (steps - 1) as f64;
            let d = cfg.reach_range[0] + t * (cfg.reach_range[1] - cfg.reach_range[0]);
            // target at (d, sign·lateral) in the stance frame
            let (lx, ly) = (d, side.sign() * cfg.lateral_offset);
            let x = target[0] - (c * lx - s * ly);
            let y = target[1] - (s * lx + c * ly);
            if footprint_clearance(obstacles, [x, y]) < need {
                continue;
            }
            let pose = Pose2 { x, y, yaw };
            // reach quality first, then travel and turning
            let cost = 0.3 * robot.dist([x, y])
                + 0.1 * wrap_angle(yaw - robot.yaw).abs()
                + 2.0 * (d - cfg.reach_distance).abs();
            if best.is_none_or(|(b, _)| cost < b) {
                best = Some((cost, pose));
            }
        }
    }
    best.map(|(_, p)| p)
}

#[derive(Debug, Clone, Copy, PartialEq)]
struct Open {
    f: f64,
    g: f64,
    cell: usize,
}
impl Eq for Open {}
impl Ord for Open {
    fn cmp(&self, other: &Self) -> Ordering {
        other.f.total_cmp(&self.f).then_with(|| self.g.total_cmp(&other.g))
    }
}
impl PartialOrd for Open {
    fn partial_cmp(&self, other: &Self) -> Option<Ordering> {
        Some(self.cmp(other))
    }
}

/// A planned path: waypoints from the start to the goal, world xy.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Path {
    /// Waypoints, first the start, last the goal.
    pub points: Vec<[f64; 2]>,
}

impl Path {
    /// Total length, m.
    pub fn length(&self) -> f64 {
        self.points.windows(2).map(|w| (w[1][0] - w[0][0]).hypot(w[1][1] - w[0][1])).sum()
    }
}

/// Grid A* from `start` to `goal` around obstacle footprints inflated by the
/// robot radius plus `clearance` (perceived footprints are a few centimetres
/// off; a path that grazes one gets the base stopped). A start inside an
/// inflated footprint may only move outward until it is free; the goal only
/// needs the robot radius.
pub fn plan_path(start: [f64; 2], goal: [f64; 2], obstacles: &[&Obstacle], cfg: &NavConfig) -> Result<Path> {
    for (f, p) in [("start", start), ("goal", goal)] {
        crate::error::all_finite(f, &p)?;
    }
    let r = cfg.robot_radius + cfg.clearance.max(0.0);
    if footprint_clearance(obstacles, goal) < cfg.robot_radius {
        return Err(ExecError::FailedPrecondition("path goal lies inside an obstacle".into()));
    }
    let res = cfg.resolution.max(0.01);
    let margin = 1.0;
    let mut lo = [start[0].min(goal[0]) - margin, start[1].min(goal[1]) - margin];
    let mut hi = [start[0].max(goal[0]) + margin, start[1].max(goal[1]) + margin];
    for o in obstacles {
        let e = o.half_extents[0].hypot(o.half_extents[1]) + r + 0.2;
        lo = [lo[0].min(o.center[0] - e), lo[1].min(o.center[1] - e)];
        hi = [hi[0].max(o.center[0] + e), hi[1].max(o.center[1] + e)];
    }
    let nx = (((hi[0] - lo[0]) / res).ceil() as usize + 1).min(cfg.max_cells);
    let ny = (((hi[1] - lo[1]) / res).ceil() as usize + 1).min(cfg.max_cells);
    let cell_of = |p: [f64; 2]| -> Option<usize> {
        let ix = ((p[0] - lo[0]) / res).round();
        let iy = ((p[1] - lo[1]) / res).round();
        (ix >= 0.0 && iy >= 0.0 && (ix as usize) < nx && (iy as usize) < ny).then(|| iy as usize * nx + ix as usize)
    };
    let center = |c: usize| [lo[0] + (c % nx) as f64 * res, lo[1] + (c / nx) as f64 * res];
    let (s, g) = match (cell_of(start), cell_of(goal)) {
        (Some(s), Some(g)) => (s, g),
        _ => return Err(ExecError::FailedPrecondition("path area exceeds the planning grid".into())),
    };
    let clear: Vec<f64> = (0..nx * ny).map(|c| footprint_clearance(obstacles, center(c))).collect();
    let near_goal = |p: [f64; 2]| (p[0] - goal[0]).hypot(p[1] - goal[1]) <= 1.5 * res;
    let mut gcost = vec![f64::INFINITY; nx * ny];
    let mut parent = vec![usize::MAX; nx * ny];
    let mut heap = BinaryHeap::new();
    let h = |c: usize| {
        let (a, b) = (center(c), goal);
        let (dx, dy) = ((a[0] - b[0]).abs(), (a[1] - b[1]).abs());
        dx.max(dy) + (std::f64::consts::SQRT_2 - 1.0) * dx.min(dy)
    };
    gcost[s] = 0.0;
    heap.push(Open { f: h(s), g: 0.0, cell: s });
    let mut found = false;
    while let Some(Open { g: gc, cell, .. }) = heap.pop() {
        if cell == g {
            found = true;
            break;
        }
        if gc > gcost[cell] {
            continue;
        }
        let (cx, cy) = ((cell % nx) as i64, (cell / nx) as i64);
        for (dx, dy) in [(1, 0), (-1, 0), (0, 1), (0, -1), (1, 1), (1, -1), (-1, 1), (-1, -1)] {
            let (x, y) = (cx + dx, cy + dy);
            if x < 0 || y < 0 || x >= nx as i64 || y >= ny as i64 {
                continue;
            }
            let n = y as usize * nx + x as usize;
            // the goal needs only the robot radius (checked exactly above):
            // cells right around it may be that close too
            let blocked = clear[n] < r && !(near_goal(center(n)) && clear[n] >= cfg.robot_radius);
            // inside an inflated footprint: only moves that do not get closer
            if blocked && !(clear[cell] < r && clear[n] >= clear[cell]) {
                continue;
            }
            let step = if dx != 0 && dy != 0 { std::f64::consts::SQRT_2 } else { 1.0 } * res;
            let cand = gc + step;
            if cand < gcost[n] {
                gcost[n] = cand;
                parent[n] = cell;
                heap.push(Open { f: cand + h(n), g: cand, cell: n });
            }
        }
    }
    if !found {
        return Err(ExecError::FailedPrecondition("no collision-free path to the goal".into()));
    }
    let mut cells = vec![g];
    while let Some(&c) = cells.last() {
        if c == s {
            break;
        }
        let p = parent[c];
        if p == usize::MAX {
            return Err(ExecError::FailedPrecondition("broken path".into()));
        }
        cells.push(p);
    }
    cells.reverse();
    let mut raw: Vec<[f64; 2]> = cells.iter().map(|&c| center(c)).collect();
    raw[0] = start;
    if let Some(last) = raw.last_mut() {
        *last = goal;
    }
    // string pulling: keep a waypoint only when the straight segment would hit an inflated footprint
    let free = |a: [f64; 2], b: [f64; 2]| {
        let len = (b[0] - a[0]).hypot(b[1] - a[1]);
        let n = (len / (res * 0.5)).ceil().max(1.0) as usize;
        let start_clear = footprint_clearance(obstacles, a);
        (0..=n).all(|k| {
            let t = k as f64 / n as f64;
            let p = [a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1])];
            let c = footprint_clearance(obstacles, p);
            c >= r || (start_clear < r && c >= start_clear - 1e-9) || (near_goal(p) && c >= cfg.robot_radius)
        })
    };
    let mut points = vec![raw[0]];
    let mut i = 0;
    while i + 1 < raw.len() {
        let mut j = raw.len() - 1;
        while j > i + 1 && !free(raw[i], raw[j]) {
            j -= 1;
        }
        points.push(raw[j]);
        i = j;
    }
    Ok(Path { points })
}

/// Follower gains and tolerances.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct FollowerConfig {
    /// Look-ahead distance, m.
    pub lookahead: f64,
    /// Position tolerance at the goal, m.
    pub position_tolerance: f64,
    /// Heading tolerance at the goal, rad.
    pub yaw_tolerance: f64,
    /// Heading error above which the robot turns in place, rad.
    pub turn_in_place: f64,
    /// Distance under which the final approach is omnidirectional (side and backward steps), m.
    pub fine_radius: f64,
    /// On the path's last (straight, obstacle-free) segment, a goal closer
    /// than this is stepped to directly, omnidirectionally, with the heading
    /// corrected on the way, instead of turning to face it, walking and
    /// turning back: a stance 36 cm to the side took two 90° turns and about
    /// 9 s that way, m.
    pub step_radius: f64,
    /// Heading gain, 1/s.
    pub k_yaw: f64,
    /// Position gain of the final approach, 1/s.
    pub k_pos: f64,
}

impl Default for FollowerConfig {
    fn default() -> Self {
        Self {
            lookahead: 0.35,
            position_tolerance: 0.04,
            yaw_tolerance: 0.06,
            turn_in_place: 0.6,
            fine_radius: 0.30,
            step_radius: 0.8,
            k_yaw: 1.5,
            k_pos: 1.2,
        }
    }
}

/// One follower output.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct FollowCommand {
    /// Velocity command (shaped by the gait's profile).
    pub velocity: BaseVelocity,
    /// Gait clip.
    pub gait: GaitId,
    /// Goal reached within tolerance (the command is then zero).
    pub arrived: bool,
    /// Path length left, m.
    pub remaining: f64,
}

/// Follows a [`Path`] to a final heading.
#[derive(Debug, Clone)]
pub struct PathFollower {
    path: Path,
    goal_yaw: f64,
    cfg: FollowerConfig,
    prev: BaseVelocity,
    primitive: Option<Primitive>,
    draws: u64,
    gait: GaitId,
    forced: Option<Primitive>,
}

impl PathFollower {
    /// A follower; `forced` (from the plan's gait id) replaces the
    /// translation primitive (e.g. run), turns stay turn primitives.
    pub fn new(path: Path, goal_yaw: f64, cfg: FollowerConfig, forced: Option<Primitive>) -> Self {
        Self {
            path,
            goal_yaw,
            cfg,
            prev: BaseVelocity::default(),
            primitive: None,
            draws: 0,
            gait: Primitive::ForwardWalk.canonical(),
            forced,
        }
    }

    /// The path being followed.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The final heading.
    pub fn goal_yaw(&self) -> f64 {
        self.goal_yaw
    }

    /// One tick of `dt` seconds from `pose`; `carrying` selects carry-and-walk for translation.
    pub fn step(&mut self, pose: Pose2, carrying: bool, clip: ClipSelection, dt: f64) -> FollowCommand {
        let pts = &self.path.points;
        let goal = pts.last().copied().unwrap_or([pose.x, pose.y]);
        // progress: closest segment
        let mut best = (f64::INFINITY, 0usize, [pose.x, pose.y]);
        for (i, w) in pts.windows(2).enumerate() {
            let (a, b) = (w[0], w[1]);
            let (vx, vy) = (b[0] - a[0], b[1] - a[1]);
            let l2 = (vx * vx + vy * vy).max(1e-12);
            let t = (((pose.x - a[0]) * vx + (pose.y - a[1]) * vy) / l2).clamp(0.0, 1.0);
            let p = [a[0] + t * vx, a[1] + t * vy];
            let d = pose.dist(p);
            if d < best.0 - 1e-9 {
                best = (d, i, p);
            }
        }
        let (_, seg, proj) = best;
        let mut remaining = 0.0;
        let mut prev = proj;
        for p in pts.iter().skip(seg + 1) {
            remaining += (p[0] - prev[0]).hypot(p[1] - prev[1]);
            prev = *p;
        }
        let dist_goal = pose.dist(goal);
        let yaw_err = wrap_angle(self.goal_yaw - pose.yaw);
        let want: BaseVelocity;
        let prim: Primitive;
        let translate = |carrying: bool, forced: Option<Primitive>, backward: bool| {
            if carrying {
                Primitive::CarryAndWalk
            } else if backward {
                Primitive::BackwardWalk
            } else {
                forced
                    .filter(|p| matches!(p, Primitive::ForwardWalk | Primitive::Run))
                    .unwrap_or(Primitive::ForwardWalk)
            }
        };
        let mut arrived = false;
        if dist_goal <= self.cfg.position_tolerance {
            if yaw_err.abs() <= self.cfg.yaw_tolerance {
                arrived = true;
                want = BaseVelocity::default();
                prim = self.primitive.unwrap_or(Primitive::ForwardWalk);
            } else {
                prim = if yaw_err > 0.0 { Primitive::TurnLeft } else { Primitive::TurnRight };
                want = BaseVelocity { vx: 0.0, vy: 0.0, wz: self.cfg.k_yaw * yaw_err };
            }
        } else if dist_goal <= self.cfg.fine_radius
            || remaining <= self.cfg.fine_radius
            || (seg + 2 >= pts.len() && dist_goal <= self.cfg.step_radius)
        {
            let l = pose.to_local(goal);
            let (vx, vy) = (self.cfg.k_pos * l[0], self.cfg.k_pos * l[1]);
            prim = if l[1].abs() > l[0].abs() {
                Primitive::SideWalk
            } else {
                translate(carrying, self.forced, l[0] < 0.0)
            };
            want = BaseVelocity { vx, vy, wz: self.cfg.k_yaw * yaw_err };
        } else {
            // look-ahead point along the path
            let mut need = self.cfg.lookahead;
            let mut look = goal;
            let mut a = proj;
            for p in pts.iter().skip(seg + 1) {
                let l = (p[0] - a[0]).hypot(p[1] - a[1]);
                if l >= need {
                    let t = need / l.max(1e-12);
                    look = [a[0] + t * (p[0] - a[0]), a[1] + t * (p[1] - a[1])];
                    break;
                }
                need -= l;
                a = *p;
            }
            let l = pose.to_local(look);
            let heading = l[1].atan2(l[0]);
            if heading.abs() > self.cfg.turn_in_place {
                prim = if heading > 0.0 { Primitive::TurnLeft } else { Primitive::TurnRight };
                want = BaseVelocity { vx: 0.0, vy: 0.0, wz: self.cfg.k_yaw * heading };
            } else {
                prim = translate(carrying, self.forced, false);
                let vmax = prim.profile().vx.max;
                // slow down for the final approach and in curves
                let v = vmax.min(self.cfg.k_pos * remaining).max(0.1) * heading.cos();
                want = BaseVelocity { vx: v, vy: 0.0, wz: self.cfg.k_yaw * heading };
            }
        }
        if self.primitive != Some(prim) {
            self.primitive = Some(prim);
            self.gait = clip.select(prim, self.draws);
            self.draws += 1;
        }
        let velocity = if arrived { BaseVelocity::default() } else { prim.profile().shape(self.prev, want, dt) };
        self.prev = velocity;
        FollowCommand { velocity, gait: self.gait, arrived, remaining }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn table() -> Obstacle {
        Obstacle { id: "table_1".into(), center: [2.0, 0.0, 0.375], half_extents: [0.4, 0.6, 0.375], yaw: 0.0 }
    }

    fn integrate(p: Pose2, v: BaseVelocity, dt: f64) -> Pose2 {
        let (s, c) = p.yaw.sin_cos();
        Pose2 {
            x: p.x + (c * v.vx - s * v.vy) * dt,
            y: p.y + (s * v.vx + c * v.vy) * dt,
            yaw: wrap_angle(p.yaw + v.wz * dt),
        }
    }

    #[test]
    fn stance_faces_the_target_at_reach() {
        let t = table();
        let obs = [&t];
        let cfg = NavConfig::default();
        let target = [1.75, 0.1];
        let robot = Pose2 { x: 0.0, y: 0.0, yaw: 0.0 };
        let s = stance_pose(target, Side::Right, robot, &obs, &cfg).unwrap();
        let l = s.to_local(target);
        assert!(l[0] >= cfg.reach_range[0] - 1e-9 && l[0] <= cfg.reach_range[1] + 1e-9, "{l:?}");
        assert!((l[1] + cfg.lateral_offset).abs() < 1e-9, "target on the right: {l:?}");
        assert!(t.footprint_distance([s.x, s.y]) >= cfg.robot_radius + cfg.clearance - 1e-9);
        assert!(s.x < 1.6, "approached from the robot's side: {s:?}");
        // a target deep in the middle of a large table has no stance
        let big = Obstacle { half_extents: [1.5, 1.5, 0.375], ..table() };
        assert!(stance_pose([2.0, 0.0], Side::Right, robot, &[&big], &cfg).is_none());
    }

    #[test]
    fn a_target_too_deep_for_the_clearance_gets_a_stance_at_the_robot_radius() {
        let t = table();
        let cfg = NavConfig::default();
        let robot = Pose2 { x: 0.0, y: 0.0, yaw: 0.0 };
        let edge = t.center[0] - t.half_extents[0];
        // the farthest the hand reaches from the pelvis
        let far = cfg.reach_range[1].hypot(cfg.lateral_offset);
        // deeper than the reach less radius and clearance, not than the reach less the radius
        let depth = far - cfg.robot_radius - 0.5 * cfg.clearance;
        assert!(stance_pose([edge + depth, 0.0], Side::Right, robot, &[&t], &cfg).is_none());
        let s = stance_pose_keeping([edge + depth, 0.0], Side::Right, robot, &[&t], &cfg, cfg.robot_radius).unwrap();
        let clear = t.footprint_distance([s.x, s.y]);
        assert!(clear >= cfg.robot_radius - 1e-9 && clear < cfg.robot_radius + cfg.clearance, "{clear}");
        let l = s.to_local([edge + depth, 0.0]);
        assert!(l[0] <= cfg.reach_range[1] + 1e-9, "{l:?}");
        // beyond the reach less the radius, none
        let deeper = far - cfg.robot_radius + 0.02;
        assert!(stance_pose_keeping([edge + deeper, 0.0], Side::Right, robot, &[&t], &cfg, cfg.robot_radius).is_none());
    }

    #[test]
    fn path_goes_around_the_table() {
        let t = table();
        let obs = [&t];
        let cfg = NavConfig::default();
        let path = plan_path([0.0, 0.0], [4.0, 0.0], &obs, &cfg).unwrap();
        assert!(path.length() > 4.0);
        for w in path.points.windows(2) {
            for k in 0..=20 {
                let s = k as f64 / 20.0;
                let p = [w[0][0] + s * (w[1][0] - w[0][0]), w[0][1] + s * (w[1][1] - w[0][1])];
                assert!(t.footprint_distance(p) >= cfg.robot_radius - 1e-6, "{p:?}");
            }
        }
        assert!(plan_path([0.0, 0.0], [2.0, 0.0], &obs, &cfg).is_err());
    }

    #[test]
    fn a_goal_just_clear_of_a_footprint_is_reached_whatever_the_grid() {
        // stances sit just outside the inflated footprint; the grid cell
        // holding one may be centred a little inside it
        let t = table();
        let obs = [&t];
        let cfg = NavConfig::default();
        let edge = t.center[0] - t.half_extents[0];
        for k in 0..20 {
            let x = edge - cfg.robot_radius - 0.001 - 0.0025 * f64::from(k);
            let path = plan_path([x - 1.3, 0.4], [x, 0.1], &obs, &cfg).unwrap_or_else(|e| panic!("goal x {x}: {e}"));
            assert_eq!(path.points.last(), Some(&[x, 0.1]));
        }
    }

    #[test]
    fn follower_arrives_with_the_right_gaits() {
        let t = table();
        let obs = [&t];
        let cfg = NavConfig::default();
        let goal = Pose2 { x: 4.0, y: 0.5, yaw: std::f64::consts::PI };
        let path = plan_path([0.0, 0.0], [goal.x, goal.y], &obs, &cfg).unwrap();
        for carrying in [false, true] {
            let mut f = PathFollower::new(path.clone(), goal.yaw, FollowerConfig::default(), None);
            let mut pose = Pose2::default();
            let mut prims = std::collections::BTreeSet::new();
            let mut arrived = false;
            for _ in 0..3000 {
                let c = f.step(pose, carrying, ClipSelection::Sampled { seed: 3 }, 0.1);
                prims.insert(format!("{:?}", c.gait.primitive()));
                if c.arrived {
                    arrived = true;
                    break;
                }
                pose = integrate(pose, c.velocity, 0.1);
                assert!(t.footprint_distance([pose.x, pose.y]) > 0.1, "{pose:?}");
            }
            assert!(arrived, "carrying={carrying} ended at {pose:?}");
            assert!(pose.dist([goal.x, goal.y]) < 0.05);
            assert_eq!(prims.contains("CarryAndWalk"), carrying, "{prims:?}");
            assert!(!prims.contains("Run"));
        }
    }

    /// A stance a short straight step away (tidy-desk: 36 cm to the side,
    /// beside the desk, to the tray) is stepped to without turning to face
    /// it; turning in place to walk there and back took two 90° turns.
    #[test]
    fn a_short_step_to_the_side_or_back_is_taken_without_turning() {
        for (goal, carrying) in [([0.05, -0.36], true), ([0.0, 0.6], false), ([-0.5, 0.1], true)] {
            let path = Path { points: vec![[0.0, 0.0], goal] };
            let mut f = PathFollower::new(path, 0.0, FollowerConfig::default(), None);
            let mut pose = Pose2::default();
            let mut worst_yaw: f64 = 0.0;
            let mut ticks = 0;
            while ticks < 600 {
                let c = f.step(pose, carrying, ClipSelection::Canonical, 0.1);
                if c.arrived {
                    break;
                }
                pose = integrate(pose, c.velocity, 0.1);
                worst_yaw = worst_yaw.max(pose.yaw.abs());
                ticks += 1;
            }
            assert!(ticks < 600 && pose.dist(goal) <= 0.04, "{goal:?}: ended at {pose:?}");
            assert!(worst_yaw < 0.1, "{goal:?}: turned {worst_yaw:.2} rad on the way");
            assert!(ticks <= 40, "{goal:?}: {ticks} ticks");
        }
    }
}
