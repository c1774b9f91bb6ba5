//! The simulator: state, stepping, observation.

use cybo_geom::{Aabb, Obb};
use nalgebra::{Isometry3, Matrix3, Translation3, Vector2, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rapier3d::prelude as rp;

use crate::camera::{Intrinsics, default_depth_k, optical_pose};
use crate::error::{SimError, bad_command};
use crate::render::{Frame, NoiseParams, PrimShape, Renderer, WorldPrim};
use crate::robot::{Body, BodyCommand, GRASP_CLOSURE, RELEASE_CLOSURE, wrap_angle};
use crate::scene::{
    EntityInfo, EntityKind, Layout, PERSON_RADIUS, PersonParams, ROBOT_RADIUS, SceneSpec, Shape, rect_point_distance,
};

/// A base step that brings it nearer an obstacle it touches by less than
/// this (m) moves along the obstacle, not into it.
const SLIDE_TOLERANCE_M: f64 = 1e-6;

/// A person turns to face the robot within this distance of them, m …
const PERSON_ATTEND_M: f64 = 2.5;
/// … at this rate, rad/s.
const PERSON_TURN_RATE: f64 = 1.0;

/// Who holds an object.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Holder {
    /// A robot hand: 0 left, 1 right.
    Hand(usize),
    /// A person (entity index).
    Person(usize),
}

#[derive(Debug, Clone)]
pub(crate) struct Entity {
    pub info: EntityInfo,
    pub pose: Isometry3<f64>,
    pub body: Option<rp::RigidBodyHandle>,
    pub holder: Option<Holder>,
}

#[derive(Debug, Clone)]
pub(crate) struct PersonState {
    pub entity: usize,
    pub params: PersonParams,
    pub offered_for: f64,
}

struct Physics {
    pipeline: rp::PhysicsPipeline,
    params: rp::IntegrationParameters,
    islands: rp::IslandManager,
    broad: rp::DefaultBroadPhase,
    narrow: rp::NarrowPhase,
    bodies: rp::RigidBodySet,
    colliders: rp::ColliderSet,
    joints: rp::ImpulseJointSet,
    multibody: rp::MultibodyJointSet,
    ccd: rp::CCDSolver,
    gravity: rp::Vector<f32>,
}

impl std::fmt::Debug for Physics {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Physics").field("bodies", &self.bodies.len()).finish()
    }
}

impl Clone for Physics {
    fn clone(&self) -> Self {
        Self {
            pipeline: rp::PhysicsPipeline::new(),
            params: self.params,
            islands: self.islands.clone(),
            broad: self.broad.clone(),
            narrow: self.narrow.clone(),
            bodies: self.bodies.clone(),
            colliders: self.colliders.clone(),
            joints: self.joints.clone(),
            multibody: self.multibody.clone(),
            ccd: self.ccd.clone(),
            gravity: self.gravity,
        }
    }
}

impl Physics {
    fn step(&mut self, h: f64) {
        self.params.dt = h as f32;
        self.pipeline.step(
            &self.gravity,
            &self.params,
            &mut self.islands,
            &mut self.broad,
            &mut self.narrow,
            &mut self.bodies,
            &mut self.colliders,
            &mut self.joints,
            &mut self.multibody,
            &mut self.ccd,
            &(),
            &(),
        );
    }
}

fn to_f32(p: &Isometry3<f64>) -> rp::Isometry<f32> {
    p.cast::<f32>()
}

fn to_f64(p: &rp::Isometry<f32>) -> Isometry3<f64> {
    p.cast::<f64>()
}

/// A notable thing that happened during a step.
#[derive(Debug, Clone, PartialEq)]
pub enum SimEvent {
    /// A hand attached an object.
    Grasped {
        /// 0 left, 1 right.
        hand: usize,
        /// Object id.
        object: String,
    },
    /// A closing hand found nothing to hold, or the grasp failed.
    GraspFailed {
        /// 0 left, 1 right.
        hand: usize,
        /// The object tried, if any was in tolerance.
        object: Option<String>,
    },
    /// A hand let go of an object.
    Released {
        /// 0 left, 1 right.
        hand: usize,
        /// Object id.
        object: String,
    },
    /// A person took an object from a hand.
    HandedOver {
        /// Object id.
        object: String,
        /// Person id.
        person: String,
    },
    /// The base was stopped by something.
    Collision {
        /// What it ran into.
        with: String,
    },
}

/// One hand in an observation.
#[derive(Debug, Clone, PartialEq)]
pub struct HandObservation {
    /// Grasp frame in the world.
    pub pose: Isometry3<f64>,
    /// Closure, 0 open .. 1 closed.
    pub closure: f64,
    /// Id of the object held.
    pub holding: Option<String>,
}

/// Proprioception.
#[derive(Debug, Clone, PartialEq)]
pub struct RobotObservation {
    /// Joint angles, rad, 29-DoF order.
    pub q: [f64; cybo_g1::NUM_MOTORS],
    /// Joint velocities, rad/s.
    pub dq: [f64; cybo_g1::NUM_MOTORS],
    /// Pelvis pose in the world.
    pub base_pose: Isometry3<f64>,
    /// Body-frame velocity (vx, vy, wz), m/s and rad/s.
    pub base_velocity: [f64; 3],
    /// Current gait id, `None` standing.
    pub gait_id: Option<u8>,
    /// Left, right.
    pub hands: [HandObservation; 2],
    /// Camera pitch, rad.
    pub camera_pitch: f64,
    /// What the base touched during the last step: it was stopped there,
    /// or slid along it (a step into furniture keeps its part along the
    /// surface; the `Collision` event is only for a stop).
    pub collision: Option<String>,
    /// E-stop latched.
    pub estopped: bool,
}

/// A label-table row: what an instance id stands for.
#[derive(Debug, Clone, PartialEq)]
pub struct Label {
    /// Instance id in the id image.
    pub instance: u16,
    /// Scene id.
    pub entity: String,
    /// Category.
    pub category: String,
    /// Phrases.
    pub phrases: Vec<String>,
}

/// The camera of an observation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CameraInfo {
    /// Intrinsics (px).
    pub intrinsics: Intrinsics,
    /// Optical frame (x right, y down, z forward) in the world.
    pub pose: Isometry3<f64>,
    /// Metres per depth unit (0.001).
    pub depth_scale: f64,
}

/// Everything the body reports at one instant.
#[derive(Debug, Clone, PartialEq)]
pub struct Observation {
    /// Simulation time, s.
    pub stamp: f64,
    /// Frame number (1 for the first `observe`).
    pub frame_index: u64,
    /// Camera.
    pub camera: CameraInfo,
    /// RGB, depth (mm), instance ids.
    pub frame: Frame,
    /// Instance id → entity.
    pub labels: Vec<Label>,
    /// Robot state.
    pub robot: RobotObservation,
}

/// True state of one entity.
#[derive(Debug, Clone, PartialEq)]
pub struct TrueEntity {
    /// Scene id.
    pub id: String,
    /// Instance id in the id image.
    pub instance: u16,
    /// Category.
    pub category: String,
    /// Kind.
    pub kind: EntityKind,
    /// Pose of the shape's centre.
    pub pose: Isometry3<f64>,
    /// Oriented box.
    pub obb: Obb,
    /// World-aligned box (what the relation measures use).
    pub aabb: Aabb,
    /// Who holds it.
    pub holder: Option<Holder>,
}

/// The simulated world and body.
#[derive(Debug, Clone)]
pub struct Sim {
    layout: Layout,
    pub(crate) entities: Vec<Entity>,
    phys: Physics,
    pub(crate) body: Body,
    pub(crate) people: Vec<PersonState>,
    pub(crate) holding: [Option<(usize, Isometry3<f64>)>; 2],
    rng: ChaCha8Rng,
    renderer: Renderer,
    frame: Frame,
    frame_index: u64,
    pub(crate) pixel_counts: Vec<u32>,
    time: f64,
    noise: NoiseParams,
    estopped: bool,
    collision: Option<String>,
    events: Vec<SimEvent>,
    prims: Vec<WorldPrim>,
}

fn shape_collider(shape: &Shape, friction: f32, restitution: f32) -> rp::ColliderBuilder {
    let b = match *shape {
        Shape::Box { half } => rp::ColliderBuilder::cuboid(half.x as f32, half.y as f32, half.z as f32),
        Shape::Cylinder { radius, half_height } => rp::ColliderBuilder::cylinder(half_height as f32, radius as f32)
            .rotation(rp::Vector::new(std::f32::consts::FRAC_PI_2, 0.0, 0.0)),
        Shape::Sphere { radius } => rp::ColliderBuilder::ball(radius as f32),
    };
    b.friction(friction).restitution(restitution)
}

/// The five boxes of an open-top container: floor then four walls, in its frame.
pub(crate) fn container_parts(half: &Vector3<f64>, wall: f64) -> [(Vector3<f64>, Vector3<f64>); 5] {
    let t = wall / 2.0;
    [
        (Vector3::new(0.0, 0.0, -half.z + t), Vector3::new(half.x, half.y, t)),
        (Vector3::new(half.x - t, 0.0, 0.0), Vector3::new(t, half.y, half.z)),
        (Vector3::new(-half.x + t, 0.0, 0.0), Vector3::new(t, half.y, half.z)),
        (Vector3::new(0.0, half.y - t, 0.0), Vector3::new(half.x - wall, t, half.z)),
        (Vector3::new(0.0, -half.y + t, 0.0), Vector3::new(half.x - wall, t, half.z)),
    ]
}

impl Sim {
    /// Build the world of `scene` with every region drawn from `seed`.
    pub fn new(scene: &SceneSpec, seed: u64) -> Result<Sim, SimError> {
        let layout = scene.instantiate(seed)?;
        let spec = &layout.spec;
        let fr = spec.physics.friction as f32;
        let re = spec.physics.restitution as f32;
        let mut bodies = rp::RigidBodySet::new();
        let mut colliders = rp::ColliderSet::new();
        let mut entities = Vec::with_capacity(layout.entities.len());
        for (info, pose) in &layout.entities {
            let handle = match info.kind {
                EntityKind::Floor => {
                    colliders.insert(shape_collider(&info.shape, fr, re).position(to_f32(pose)));
                    None
                }
                EntityKind::Wall => {
                    let h = info.shape.half_extents();
                    for (c, hh) in [
                        (Vector3::new(h.x + 0.05, 0.0, h.z), Vector3::new(0.05, h.y + 0.1, h.z)),
                        (Vector3::new(-h.x - 0.05, 0.0, h.z), Vector3::new(0.05, h.y + 0.1, h.z)),
                        (Vector3::new(0.0, h.y + 0.05, h.z), Vector3::new(h.x + 0.1, 0.05, h.z)),
                        (Vector3::new(0.0, -h.y - 0.05, h.z), Vector3::new(h.x + 0.1, 0.05, h.z)),
                    ] {
                        colliders.insert(
                            rp::ColliderBuilder::cuboid(hh.x as f32, hh.y as f32, hh.z as f32)
                                .translation(c.cast::<f32>())
                                .friction(fr),
                        );
                    }
                    None
                }
                EntityKind::Furniture | EntityKind::Person => {
                    colliders.insert(shape_collider(&info.shape, fr, re).position(to_f32(pose)));
                    None
                }
                EntityKind::Container { wall } => {
                    let h = info.shape.half_extents();
                    let parts: Vec<(rp::Isometry<f32>, rp::SharedShape)> = container_parts(&h, wall)
                        .iter()
                        .map(|(c, hh)| {
                            (
                                rp::Isometry::translation(c.x as f32, c.y as f32, c.z as f32),
                                rp::SharedShape::cuboid(hh.x as f32, hh.y as f32, hh.z as f32),
                            )
                        })
                        .collect();
                    let rb =
                        bodies.insert(rp::RigidBodyBuilder::dynamic().pose(to_f32(pose)).ccd_enabled(true).build());
                    colliders.insert_with_parent(
                        rp::ColliderBuilder::compound(parts).mass(info.mass as f32).friction(fr).restitution(re),
                        rb,
                        &mut bodies,
                    );
                    Some(rb)
                }
                EntityKind::Object => {
                    let rb = bodies.insert(
                        rp::RigidBodyBuilder::dynamic()
                            .pose(to_f32(pose))
                            .ccd_enabled(true)
                            .angular_damping(0.2)
                            .build(),
                    );
                    colliders.insert_with_parent(
                        shape_collider(&info.shape, fr, re).mass(info.mass as f32),
                        rb,
                        &mut bodies,
                    );
                    Some(rb)
                }
            };
            entities.push(Entity { info: info.clone(), pose: *pose, body: handle, holder: None });
        }
        let params = rp::IntegrationParameters {
            dt: spec.physics.max_substep as f32,
            normalized_max_corrective_velocity: spec.physics.max_corrective_velocity as f32,
            ..Default::default()
        };
        let phys = Physics {
            pipeline: rp::PhysicsPipeline::new(),
            params,
            islands: rp::IslandManager::new(),
            broad: rp::DefaultBroadPhase::new(),
            narrow: rp::NarrowPhase::new(),
            bodies,
            colliders,
            joints: rp::ImpulseJointSet::new(),
            multibody: rp::MultibodyJointSet::new(),
            ccd: rp::CCDSolver::new(),
            gravity: rp::Vector::new(0.0, 0.0, -spec.physics.gravity as f32),
        };
        let cam = &spec.camera;
        let intr = Intrinsics { width: cam.width, height: cam.height, fx: cam.fx, fy: cam.fy, cx: cam.cx, cy: cam.cy };
        let noise = NoiseParams {
            enabled: spec.noise.enabled,
            depth_k: spec.noise.depth_k.unwrap_or_else(|| default_depth_k(cam.fx)),
            dropout: spec.noise.dropout,
            flying_pixel: spec.noise.flying_pixel,
            edge_threshold: spec.noise.edge_threshold,
            min_range: cam.min_range,
            max_range: cam.max_range,
        };
        let (x, y, yaw) = layout.robot_start;
        let people = layout
            .people
            .iter()
            .map(|(e, p)| PersonState { entity: *e, params: p.clone(), offered_for: 0.0 })
            .collect();
        let n = entities.len();
        let sim = Sim {
            renderer: Renderer::new(intr, seed ^ 0x005E_ED0F_D0E5, 2),
            body: Body::new(x, y, yaw, cam.pitch),
            rng: ChaCha8Rng::seed_from_u64(seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ 0x6752_A5B1),
            layout,
            entities,
            phys,
            people,
            holding: [None, None],
            frame: Frame::default(),
            frame_index: 0,
            pixel_counts: vec![0; n + 1],
            time: 0.0,
            noise,
            estopped: false,
            collision: None,
            events: Vec::new(),
            prims: Vec::new(),
        };
        Ok(sim)
    }

    /// A built-in scene by name.
    pub fn builtin(name: &str, seed: u64) -> Result<Sim, SimError> {
        Sim::new(&crate::scene::builtin_scene(name)?, seed)
    }

    /// The scene with its drawn layout.
    pub fn layout(&self) -> &Layout {
        &self.layout
    }

    /// The scene's default instruction.
    pub fn instruction(&self) -> &str {
        &self.layout.spec.scene.instruction
    }

    /// Simulation time, s.
    pub fn time(&self) -> f64 {
        self.time
    }

    /// Events of the last `step`.
    pub fn events(&self) -> &[SimEvent] {
        &self.events
    }

    /// Latch the e-stop: zero motion, hold everything where it is; commands
    /// are ignored until a new `Sim` is made (reset). Physics keeps running
    /// (things still fall).
    pub fn estop(&mut self) {
        self.estopped = true;
        self.body.freeze();
    }

    /// Whether the e-stop is latched.
    pub fn is_estopped(&self) -> bool {
        self.estopped
    }

    pub(crate) fn entity_index(&self, id: &str) -> Option<usize> {
        self.entities.iter().position(|e| e.info.id == id)
    }

    /// The receiving-hand point of a person (world).
    pub(crate) fn person_hand(&self, p: &PersonState) -> Vector3<f64> {
        let e = &self.entities[p.entity];
        let fwd = e.pose.rotation * Vector3::x();
        Vector3::new(
            e.pose.translation.x + fwd.x * p.params.hand_forward,
            e.pose.translation.y + fwd.y * p.params.hand_forward,
            p.params.hand_height,
        )
    }

    /// Advance by `dt` seconds under `cmd` (split into even physics substeps
    /// of at most `physics.max_substep`). Errors (NaN, bad ids, bad `dt`)
    /// leave the state unchanged.
    pub fn step(&mut self, cmd: &BodyCommand, dt: f64) -> Result<(), SimError> {
        if !(dt.is_finite() && dt > 0.0 && dt <= 1.0) {
            return Err(bad_command("dt", format!("must be within (0, 1] s, got {dt}")));
        }
        cmd.validate()?;
        self.events.clear();
        self.collision = None;
        if !self.estopped {
            self.body.apply(cmd);
        }
        let n = (dt / self.layout.spec.physics.max_substep).ceil().max(1.0) as usize;
        let h = dt / n as f64;
        for _ in 0..n {
            self.substep(h);
        }
        self.time += dt;
        Ok(())
    }

    fn substep(&mut self, h: f64) {
        // Base.
        let (nx, ny, nyaw) = self.body.propose_base(h);
        if let Some(with) = self.base_blocked(nx, ny)
            && let Some((sx, sy)) = self.slide(&with, nx, ny)
        {
            // in contact, the step goes on along the surface (a side-step
            // along a desk's edge is not stopped by the desk): a contact,
            // not a stop
            self.collision = Some(with);
            self.body.x = sx;
            self.body.y = sy;
            self.body.yaw = nyaw;
        } else if let Some(with) = self.base_blocked(nx, ny) {
            self.body.vel = [0.0, 0.0, self.body.vel[2]];
            self.body.yaw = nyaw;
            if self.collision.is_none() {
                self.events.push(SimEvent::Collision { with: with.clone() });
            }
            self.collision = Some(with);
        } else {
            self.body.x = nx;
            self.body.y = ny;
            self.body.yaw = nyaw;
        }
        // Joints, hands.
        let before = self.body.closure;
        self.body.track(h);
        for (hand, was) in before.into_iter().enumerate() {
            let c = self.body.closure[hand];
            if self.holding[hand].is_none() && was < GRASP_CLOSURE && c >= GRASP_CLOSURE {
                self.try_grasp(hand);
            } else if self.holding[hand].is_some() && c < RELEASE_CLOSURE {
                self.release(hand);
            }
        }
        // Held objects follow their holder.
        for hand in 0..2 {
            if let Some((ei, rel)) = self.holding[hand] {
                let target = self.body.hand_pose(hand) * rel;
                self.set_kinematic_target(ei, &target);
            }
        }
        self.people_behaviour(h);
        self.phys.step(h);
        for e in &mut self.entities {
            if let Some(b) = e.body.and_then(|b| self.phys.bodies.get(b)) {
                e.pose = to_f64(b.position());
            }
        }
    }

    fn set_kinematic_target(&mut self, ei: usize, target: &Isometry3<f64>) {
        if let Some(b) = self.entities[ei].body.and_then(|b| self.phys.bodies.get_mut(b)) {
            b.set_next_kinematic_position(to_f32(target));
        }
    }

    /// Collide and slide: the proposed step `(x, y)` less its part into the
    /// furniture or person `with`, when that is free; `None` when nothing
    /// of it is left or the remainder is blocked too.
    fn slide(&self, with: &str, x: f64, y: f64) -> Option<(f64, f64)> {
        let e = self.entities.iter().find(|e| e.info.id == with)?;
        let c = Vector2::new(e.pose.translation.x, e.pose.translation.y);
        let dist = |p: &Vector2<f64>| match e.info.kind {
            EntityKind::Furniture => {
                let h = e.info.shape.half_extents();
                rect_point_distance(c, e.pose.rotation.euler_angles().2, Vector2::new(h.x, h.y), p)
            }
            _ => (p - c).norm(),
        };
        let cur = Vector2::new(self.body.x, self.body.y);
        let eps = 1e-5;
        let grad = Vector2::new(
            dist(&(cur + Vector2::new(eps, 0.0))) - dist(&(cur - Vector2::new(eps, 0.0))),
            dist(&(cur + Vector2::new(0.0, eps))) - dist(&(cur - Vector2::new(0.0, eps))),
        );
        let n = grad.try_normalize(1e-12)?;
        let step = Vector2::new(x, y) - cur;
        let into = step.dot(&n).min(0.0);
        let along = step - n * into;
        if along.norm() < 1e-9 {
            return None;
        }
        let p = cur + along;
        self.base_blocked(p.x, p.y).is_none().then_some((p.x, p.y))
    }

    fn base_blocked(&self, x: f64, y: f64) -> Option<String> {
        let p = Vector2::new(x, y);
        let cur = Vector2::new(self.body.x, self.body.y);
        let [rx, ry] = self.layout.spec.room.size;
        if x.abs() + ROBOT_RADIUS > rx / 2.0 || y.abs() + ROBOT_RADIUS > ry / 2.0 {
            // Allow moving back inside.
            if !(x.abs() < cur.x.abs() || y.abs() < cur.y.abs()) || x.abs() + ROBOT_RADIUS > rx / 2.0 + 0.01 {
                return Some("wall".into());
            }
        }
        for e in &self.entities {
            match e.info.kind {
                EntityKind::Furniture => {
                    let h = e.info.shape.half_extents();
                    let c = Vector2::new(e.pose.translation.x, e.pose.translation.y);
                    let yaw = e.pose.rotation.euler_angles().2;
                    let d_new = rect_point_distance(c, yaw, Vector2::new(h.x, h.y), &p);
                    if d_new < ROBOT_RADIUS {
                        let d_old = rect_point_distance(c, yaw, Vector2::new(h.x, h.y), &cur);
                        // moving along it (or away) is not blocked
                        if d_new < d_old - SLIDE_TOLERANCE_M {
                            return Some(e.info.id.clone());
                        }
                    }
                }
                EntityKind::Person => {
                    let c = Vector2::new(e.pose.translation.x, e.pose.translation.y);
                    let d_new = (p - c).norm();
                    if d_new < ROBOT_RADIUS + PERSON_RADIUS && d_new < (cur - c).norm() - SLIDE_TOLERANCE_M {
                        return Some(e.info.id.clone());
                    }
                }
                _ => {}
            }
        }
        None
    }

    fn try_grasp(&mut self, hand: usize) {
        let g = self.body.hand_pose(hand);
        let gp = g.translation.vector;
        let spec = &self.layout.spec.grasp;
        let mut best: Option<(usize, f64)> = None;
        for (i, e) in self.entities.iter().enumerate() {
            if !e.info.graspable || e.holder.is_some() {
                continue;
            }
            let obb = Obb::new(e.pose.translation.vector, e.info.shape.half_extents(), e.pose.rotation);
            let d = cybo_geom::point_obb_distance(&gp, &obb);
            if d <= spec.tolerance && best.is_none_or(|(_, bd)| d < bd) {
                best = Some((i, d));
            }
        }
        let Some((ei, d)) = best else {
            self.events.push(SimEvent::GraspFailed { hand, object: None });
            return;
        };
        let tilt = cybo_geom::upright_angle(&self.entities[ei].pose.rotation).min(std::f64::consts::FRAC_PI_2);
        let m = d / spec.tolerance;
        let p_fail =
            (spec.base_failure + spec.offset_failure * m * m + spec.tilt_failure * tilt / std::f64::consts::FRAC_PI_2)
                .clamp(0.0, 1.0);
        let roll: f64 = self.rng.random();
        let id = self.entities[ei].info.id.clone();
        if roll < p_fail {
            self.events.push(SimEvent::GraspFailed { hand, object: Some(id) });
            return;
        }
        let rel = g.inverse() * self.entities[ei].pose;
        if let Some(b) = self.entities[ei].body.and_then(|b| self.phys.bodies.get_mut(b)) {
            b.set_body_type(rp::RigidBodyType::KinematicPositionBased, true);
        }
        self.entities[ei].holder = Some(Holder::Hand(hand));
        self.holding[hand] = Some((ei, rel));
        self.events.push(SimEvent::Grasped { hand, object: id });
    }

    fn release(&mut self, hand: usize) {
        if let Some((ei, _)) = self.holding[hand].take() {
            self.make_dynamic(ei);
            self.entities[ei].holder = None;
            self.events.push(SimEvent::Released { hand, object: self.entities[ei].info.id.clone() });
        }
    }

    fn make_dynamic(&mut self, ei: usize) {
        if let Some(b) = self.entities[ei].body.and_then(|b| self.phys.bodies.get_mut(b)) {
            b.set_body_type(rp::RigidBodyType::Dynamic, true);
            b.set_linvel(rp::Vector::zeros(), true);
            b.set_angvel(rp::Vector::zeros(), true);
        }
    }

    fn people_behaviour(&mut self, h: f64) {
        // A person turns to face the robot coming up to them (their
        // receiving hand is in front of them): the body is a plain
        // cylinder, which way it faces cannot be seen.
        let robot = Vector2::new(self.body.x, self.body.y);
        for pi in 0..self.people.len() {
            let e = &mut self.entities[self.people[pi].entity];
            let at = Vector2::new(e.pose.translation.x, e.pose.translation.y);
            let d = robot - at;
            if d.norm() <= PERSON_ATTEND_M && d.norm() > 1e-6 {
                let yaw = e.pose.rotation.euler_angles().2;
                let turn = wrap_angle(d.y.atan2(d.x) - yaw).clamp(-PERSON_TURN_RATE * h, PERSON_TURN_RATE * h);
                e.pose.rotation = nalgebra::UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw + turn);
            }
        }
        for pi in 0..self.people.len() {
            let hand_pt = self.person_hand(&self.people[pi]);
            let person_entity = self.people[pi].entity;
            let mut offered = None;
            for hand in 0..2 {
                if let Some((ei, _)) = self.holding[hand] {
                    let c = self.entities[ei].pose.translation.vector;
                    if (c - hand_pt).norm() <= self.people[pi].params.reach {
                        offered = Some((hand, ei));
                    }
                }
            }
            let p = &mut self.people[pi];
            match offered {
                Some((hand, ei)) => {
                    p.offered_for += h;
                    if p.offered_for >= p.params.take_after {
                        p.offered_for = 0.0;
                        self.holding[hand] = None;
                        self.entities[ei].holder = Some(Holder::Person(person_entity));
                        self.events.push(SimEvent::HandedOver {
                            object: self.entities[ei].info.id.clone(),
                            person: self.entities[person_entity].info.id.clone(),
                        });
                    }
                }
                None => p.offered_for = 0.0,
            }
        }
        // Objects held by people stay at their hand.
        for ei in 0..self.entities.len() {
            if let Some(Holder::Person(pe)) = self.entities[ei].holder
                && let Some(ps) = self.people.iter().find(|p| p.entity == pe)
            {
                let hp = self.person_hand(ps);
                let target = Isometry3::from_parts(Translation3::from(hp), self.entities[ei].pose.rotation);
                self.set_kinematic_target(ei, &target);
            }
        }
    }

    /// Optical frame of the head camera in the world.
    pub fn camera_pose(&self) -> Isometry3<f64> {
        let link = cybo_g1::camera_in_pelvis(&self.body.q).unwrap_or_else(|_| Isometry3::identity());
        optical_pose(&(self.body.pelvis() * link), self.body.camera_pitch)
    }

    fn build_prims(&mut self) {
        self.prims.clear();
        let [rx, ry] = self.layout.spec.room.size;
        let rh = self.layout.spec.room.height;
        for (i, e) in self.entities.iter().enumerate() {
            let id = (i + 1) as u16;
            let rot: Matrix3<f64> = *e.pose.rotation.to_rotation_matrix().matrix();
            let center = e.pose.translation.vector;
            let color = e.info.color;
            match (e.info.kind, e.info.shape) {
                (EntityKind::Floor, _) => {}
                (EntityKind::Wall, _) => self.prims.push(WorldPrim {
                    shape: PrimShape::Room(Vector3::new(rx / 2.0, ry / 2.0, rh / 2.0).cast()),
                    rot: Matrix3::identity(),
                    center: Vector3::new(0.0, 0.0, rh / 2.0),
                    id: 1,
                    color: self.layout.spec.room.floor_color,
                    alt_color: color,
                }),
                (EntityKind::Container { wall }, Shape::Box { half }) => {
                    for (c, hh) in container_parts(&half, wall) {
                        self.prims.push(WorldPrim {
                            shape: PrimShape::Box(hh.cast()),
                            rot,
                            center: center + rot * c,
                            id,
                            color,
                            alt_color: color,
                        });
                    }
                }
                (_, Shape::Box { half }) => self.prims.push(WorldPrim {
                    shape: PrimShape::Box(half.cast()),
                    rot,
                    center,
                    id,
                    color,
                    alt_color: color,
                }),
                (_, Shape::Cylinder { radius, half_height }) => self.prims.push(WorldPrim {
                    shape: PrimShape::Cylinder(radius as f32, half_height as f32),
                    rot,
                    center,
                    id,
                    color,
                    alt_color: color,
                }),
                (_, Shape::Sphere { radius }) => self.prims.push(WorldPrim {
                    shape: PrimShape::Sphere(radius as f32),
                    rot,
                    center,
                    id,
                    color,
                    alt_color: color,
                }),
            }
        }
    }

    /// Render the current view into the simulator's frame buffer and return
    /// it (no allocation after the first call, unless [`Self::observe`] took
    /// the buffer). Advances the frame counter,
    /// which seeds the frame's noise.
    pub fn render(&mut self) -> &Frame {
        self.build_prims();
        self.frame_index += 1;
        let pose = self.camera_pose();
        let rot: Matrix3<f64> = *pose.rotation.to_rotation_matrix().matrix();
        let key = self.layout.seed ^ self.frame_index.wrapping_mul(0xA24B_AED4_963E_E407);
        self.renderer.render(&rot, &pose.translation.vector, &self.prims, &self.noise, key, &mut self.frame);
        self.pixel_counts.fill(0);
        // Count runs of equal ids (rows are long runs of one id): one counter
        // update per run instead of a read-modify-write per pixel.
        let ids = &self.frame.ids;
        let mut i = 0;
        while let Some(&cur) = ids.get(i) {
            let j = crate::render::run_end(ids, i);
            if let Some(c) = self.pixel_counts.get_mut(cur as usize) {
                *c += (j - i) as u32;
            }
            i = j;
        }
        &self.frame
    }

    /// The label table: instance id → entity (id 0 is "nothing").
    pub fn labels(&self) -> Vec<Label> {
        self.entities
            .iter()
            .enumerate()
            .map(|(i, e)| Label {
                instance: (i + 1) as u16,
                entity: e.info.id.clone(),
                category: e.info.category.clone(),
                phrases: e.info.phrases.clone(),
            })
            .collect()
    }

    /// Proprioception only (no rendering).
    pub fn robot_state(&self) -> RobotObservation {
        let hand = |i: usize| HandObservation {
            pose: self.body.hand_pose(i),
            closure: self.body.closure[i],
            holding: self.holding[i].map(|(e, _)| self.entities[e].info.id.clone()),
        };
        RobotObservation {
            q: self.body.q,
            dq: self.body.dq,
            base_pose: self.body.pelvis(),
            base_velocity: self.body.vel,
            gait_id: self.body.gait,
            hands: [hand(0), hand(1)],
            camera_pitch: self.body.camera_pitch,
            collision: self.collision.clone(),
            estopped: self.estopped,
        }
    }

    /// Render and report everything the body senses. The frame is moved
    /// out, not copied: the simulator's frame buffer is left empty and the
    /// next render allocates a new one, unless buffers are handed back
    /// first ([`Self::recycle_frame`]).
    pub fn observe(&mut self) -> Observation {
        self.render();
        Observation {
            stamp: self.time,
            frame_index: self.frame_index,
            camera: CameraInfo { intrinsics: self.renderer.intrinsics(), pose: self.camera_pose(), depth_scale: 0.001 },
            frame: std::mem::take(&mut self.frame),
            labels: self.labels(),
            robot: self.robot_state(),
        }
    }

    /// Hands back the buffers of a frame an observer is done with (from
    /// [`Self::observe`]): the next render writes into them in place, where
    /// an empty buffer would be allocated and zero-filled (2.1 MB a frame at
    /// 640×480). Each image's buffer is taken only where the simulator has
    /// none; whatever they hold is overwritten, every pixel of every image
    /// (a frame rendered into them is the frame rendered afresh, bit for
    /// bit; a test checks it).
    pub fn recycle_frame(&mut self, frame: Frame) {
        let Frame { rgb, depth, ids, .. } = frame;
        let own = &mut self.frame;
        if own.rgb.capacity() == 0 {
            own.rgb = rgb;
        }
        if own.depth.capacity() == 0 {
            own.depth = depth;
        }
        if own.ids.capacity() == 0 {
            own.ids = ids;
        }
    }

    /// True poses and boxes of every entity (floor and walls included).
    pub fn ground_truth(&self) -> Vec<TrueEntity> {
        self.entities
            .iter()
            .enumerate()
            .map(|(i, e)| {
                let obb = Obb::new(e.pose.translation.vector, e.info.shape.half_extents(), e.pose.rotation);
                let aabb = self.entity_aabb(i);
                TrueEntity {
                    id: e.info.id.clone(),
                    instance: (i + 1) as u16,
                    category: e.info.category.clone(),
                    kind: e.info.kind,
                    pose: e.pose,
                    obb,
                    aabb,
                    holder: e.holder,
                }
            })
            .collect()
    }

    /// World-aligned box of an entity (tight for cylinders and spheres).
    pub(crate) fn entity_aabb(&self, i: usize) -> Aabb {
        let e = &self.entities[i];
        let c = e.pose.translation.vector;
        match e.info.shape {
            Shape::Box { half } => Obb::new(c, half, e.pose.rotation).aabb(),
            Shape::Sphere { radius } => Aabb::from_center_half_extents(c, Vector3::repeat(radius)),
            Shape::Cylinder { radius, half_height } => {
                let a = e.pose.rotation * Vector3::z();
                let ext =
                    Vector3::from_fn(|k, _| a[k].abs() * half_height + radius * (1.0 - a[k] * a[k]).max(0.0).sqrt());
                Aabb::from_center_half_extents(c, ext)
            }
        }
    }

    /// Instance-id pixel count of an entity in the latest rendered frame.
    pub fn visible_pixels(&self, id: &str) -> u32 {
        self.entity_index(id).and_then(|i| self.pixel_counts.get(i + 1).copied()).unwrap_or(0)
    }

    /// The pelvis pose (convenience).
    pub fn base_pose(&self) -> Isometry3<f64> {
        self.body.pelvis()
    }

    /// Current joint angles (29-DoF order).
    pub fn joint_positions(&self) -> [f64; cybo_g1::NUM_MOTORS] {
        self.body.q
    }

    /// The receiving-hand point of a person by id.
    pub fn person_hand_point(&self, id: &str) -> Option<Vector3<f64>> {
        self.people.iter().find(|p| self.entities[p.entity].info.id == id).map(|p| self.person_hand(p))
    }

    /// Move an entity (testing and scripted set-ups): teleports its body and
    /// stops it. Held objects are let go first.
    pub fn set_entity_pose(&mut self, id: &str, pose: Isometry3<f64>) -> Result<(), SimError> {
        let ei =
            self.entity_index(id).ok_or_else(|| crate::error::bad_query("id", format!("unknown entity {id:?}")))?;
        for h in 0..2 {
            if self.holding[h].map(|(e, _)| e) == Some(ei) {
                self.release(h);
            }
        }
        self.entities[ei].pose = pose;
        if let Some(b) = self.entities[ei].body.and_then(|b| self.phys.bodies.get_mut(b)) {
            b.set_position(to_f32(&pose), true);
            b.set_linvel(rp::Vector::zeros(), true);
            b.set_angvel(rp::Vector::zeros(), true);
        }
        Ok(())
    }

    /// Noise parameters in force.
    pub fn noise(&self) -> NoiseParams {
        self.noise
    }

    /// Replace the noise parameters (e.g. to render noiseless frames).
    pub fn set_noise(&mut self, noise: NoiseParams) {
        self.noise = noise;
    }
}
