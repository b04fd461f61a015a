//! The arm in rapier: a multibody with a fixed base, one body per actuated link (fixed children
//! such as the flange, hand and fingers are merged into their link), position motors with
//! effort limits on every joint, gravity compensated as Franka's controller does, joint
//! limits, self-contacts off and no colliders in the
//! physics pipeline: the obstacles never push the arm, and contact is measured with parry
//! distance queries against each link's shapes.

use rapier3d::glamx::{DQuat, DVec3};
use rapier3d::math::{Pose, Vector};
use rapier3d::prelude::*;

use super::ik::{Chain, IkOptions};
use super::model::{Frame, JointKind, RobotModel};
use super::SimError;

/// How far [`Arm::nearest_point_to_sphere`] looks, m: beyond any scene the arm reaches.
pub const NEAREST_SEARCH_M: f32 = 10.0;

/// Joint motor gains: acceleration-based, critically damped at `OMEGA` rad/s.
const OMEGA: f32 = 200.0;
const STIFFNESS: f32 = OMEGA * OMEGA;
const DAMPING: f32 = 2.0 * OMEGA;
/// Solver substeps per physics step.
const SOLVER_ITERATIONS: usize = 1;

/// One collision shape attached to an arm body.
#[derive(Clone)]
pub struct ArmShape {
    /// Index of the arm body (0 = base, 1.. = actuated links).
    pub body: usize,
    /// Pose of the shape in the body frame.
    pub local: Pose,
    /// The shape.
    pub shape: SharedShape,
}

/// The arm's dynamic state: enough to continue its motion elsewhere (a planner's copy).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ArmState {
    /// Joint angles, rad.
    pub q: Vec<f32>,
    /// The multibody's generalised velocities, rad/s.
    pub velocity: Vec<f32>,
    /// Motor targets, rad.
    pub targets: Vec<f32>,
    /// Linear and angular velocity of every body, for the observation's end-effector velocity.
    pub body_velocities: Vec<(Vector, Vector)>,
}

/// The simulated arm.
pub struct Arm {
    world: PhysicsWorld,
    /// Base body then one body per actuated joint.
    bodies: Vec<RigidBodyHandle>,
    joints: Vec<MultibodyJointHandle>,
    /// The multibody link index of each joint's child body.
    links: Vec<usize>,
    lower: Vec<f32>,
    upper: Vec<f32>,
    /// The tool centre point in the last body's frame.
    tcp_local: Pose,
    shapes: Vec<ArmShape>,
    /// World poses of the shapes, refreshed by [`Arm::refresh_shapes`].
    shape_poses: Vec<Pose>,
    chain: Chain,
    ik_options: IkOptions,
    /// The posture the IK prefers in its null space, rad.
    rest: Vec<f64>,
    ik_start: Vec<f64>,
    ik_out: Vec<f64>,
    targets: Vec<f32>,
    /// What the arm was built from, to rebuild it after the state went non-finite.
    recipe: Recipe,
}

#[derive(Clone)]
struct Recipe {
    model: RobotModel,
    tcp_link: String,
    tcp_offset_m: f64,
    dt: f32,
    ik_damping: f32,
}

impl Arm {
    /// Builds the arm of `model` (a serial chain of `dofs` revolute joints from the root) with
    /// the tool centre point `tcp_offset` along the z axis of `tcp_link`.
    pub fn new(
        model: &RobotModel,
        tcp_link: &str,
        tcp_offset_m: f64,
        dt: f32,
        ik_damping: f32,
    ) -> Result<Self, SimError> {
        let robot_err = |reason: String| SimError::Robot {
            path: model.source.clone(),
            reason,
        };
        let actuated = model.actuated_joints();
        if actuated.is_empty() {
            return Err(robot_err("no revolute joint to drive".into()));
        }
        // Each link belongs to the body of its nearest actuated ancestor joint (or the base),
        // at a fixed offset.
        let n_links = model.links.len();
        let mut body_of = vec![usize::MAX; n_links];
        let mut in_body = vec![Frame::IDENTITY; n_links];
        body_of[model.root] = 0;
        for j in &model.joints {
            let body = if let Some(k) = actuated
                .iter()
                .position(|a| std::ptr::eq(&model.joints[*a], j))
            {
                in_body[j.child] = Frame::IDENTITY;
                k + 1
            } else {
                if j.kind == JointKind::Prismatic {
                    // Fingers: fixed at their lower limit.
                    in_body[j.child] = in_body[j.parent].then(&j.origin).then(&Frame {
                        translation: j.axis * j.lower,
                        rotation: DQuat::IDENTITY,
                    });
                } else {
                    in_body[j.child] = in_body[j.parent].then(&j.origin);
                }
                body_of[j.parent]
            };
            body_of[j.child] = body;
        }
        // A serial chain: every actuated joint's parent is the previous body.
        for (k, a) in actuated.iter().enumerate() {
            let j = &model.joints[*a];
            if body_of[j.parent] != k {
                return Err(robot_err(format!(
                    "joint {:?} does not continue the chain (not a serial arm)",
                    j.name
                )));
            }
        }
        let tcp_link_id = model.link(tcp_link).ok_or_else(|| {
            robot_err(format!(
                "no link named {tcp_link:?} for the tool centre point"
            ))
        })?;
        if body_of[tcp_link_id] != actuated.len() {
            return Err(robot_err(format!(
                "{tcp_link:?} is not carried by the last joint"
            )));
        }
        let tcp_frame = in_body[tcp_link_id].then(&Frame {
            translation: DVec3::new(0.0, 0.0, tcp_offset_m),
            rotation: DQuat::IDENTITY,
        });
        let tcp_local = tcp_frame.to_pose();

        let mut world = PhysicsWorld::new();
        world.gravity = Vector::new(0.0, 0.0, -9.81);
        world.integration_parameters.dt = dt;
        // One solver substep per physics step: each substep rebuilds the multibody's mass
        // matrix and its LU factorisation (63% of a step's time with rapier's default of 4),
        // and an arm without contacts, whose only constraints are its implicit motors and
        // limits, tracks as well with one (the motor and limit tests hold).
        world.integration_parameters.num_solver_iterations = SOLVER_ITERATIONS;

        // Mass properties per body, from the inertials of its links.
        let n_bodies = actuated.len() + 1;
        let mut mass = vec![MassProperties::default(); n_bodies];
        for (l, link) in model.links.iter().enumerate() {
            if let Some(i) = link.inertial {
                let inertia = Matrix::from_cols(
                    Vector::new(
                        i.inertia[0] as f32,
                        i.inertia[1] as f32,
                        i.inertia[2] as f32,
                    ),
                    Vector::new(
                        i.inertia[1] as f32,
                        i.inertia[3] as f32,
                        i.inertia[4] as f32,
                    ),
                    Vector::new(
                        i.inertia[2] as f32,
                        i.inertia[4] as f32,
                        i.inertia[5] as f32,
                    ),
                );
                let local =
                    MassProperties::with_inertia_matrix(Vector::ZERO, i.mass as f32, inertia);
                let frame = in_body[l].then(&Frame {
                    translation: i.com,
                    rotation: i.frame,
                });
                mass[body_of[l]] += local.transform_by(&frame.to_pose());
            }
        }

        // Bodies at the zero configuration.
        let zero = model.forward_kinematics(&vec![0.0; actuated.len()])?;
        let mut bodies = Vec::with_capacity(n_bodies);
        for b in 0..n_bodies {
            let link = if b == 0 {
                model.root
            } else {
                model.joints[actuated[b - 1]].child
            };
            let builder = if b == 0 {
                RigidBodyBuilder::fixed()
            } else {
                if mass[b].mass() <= 0.0 {
                    return Err(robot_err(format!(
                        "link {:?} has no mass: a dynamic link needs an <inertial>",
                        model.links[link].name
                    )));
                }
                // Franka's controller adds the gravity torques itself (libfranka compensates
                // gravity); a gravity scale of 0 on the links is that compensation, exactly.
                // Without it the position motors sag a little, and "move from where the hand
                // is" would drift downwards under a zero action.
                RigidBodyBuilder::dynamic()
                    .additional_mass_properties(mass[b])
                    .gravity_scale(0.0)
                    .can_sleep(false)
            };
            bodies.push(world.insert_body(builder.pose(zero[link].to_pose())));
        }

        let mut chain_joints = Vec::with_capacity(actuated.len());
        let mut joints = Vec::with_capacity(actuated.len());
        let mut lower = Vec::with_capacity(actuated.len());
        let mut upper = Vec::with_capacity(actuated.len());
        for (k, a) in actuated.iter().enumerate() {
            let j = &model.joints[*a];
            // rapier's revolute axis is the joint frame's x: align it with the URDF axis.
            let align = DQuat::from_rotation_arc(DVec3::X, j.axis);
            let frame1 = in_body[j.parent].then(&j.origin).then(&Frame {
                translation: DVec3::ZERO,
                rotation: align,
            });
            let frame2 = Frame {
                translation: DVec3::ZERO,
                rotation: align,
            };
            chain_joints.push((in_body[j.parent].then(&j.origin), j.axis));
            let (lo, hi) = if j.kind == JointKind::Continuous {
                (f32::MIN, f32::MAX)
            } else {
                (j.lower as f32, j.upper as f32)
            };
            let mut builder = GenericJointBuilder::new(JointAxesMask::LOCKED_REVOLUTE_AXES)
                .local_frame1(frame1.to_pose())
                .local_frame2(frame2.to_pose())
                .motor_position(JointAxis::AngX, 0.0, STIFFNESS, DAMPING);
            if j.kind == JointKind::Revolute {
                builder = builder.limits(JointAxis::AngX, [lo, hi]);
            }
            if j.effort > 0.0 {
                // rapier does not read URDF effort limits; the motor force is capped here.
                builder = builder.motor_max_force(JointAxis::AngX, j.effort as f32);
            }
            let handle = world
                .insert_multibody_joint(bodies[k], bodies[k + 1], builder.build())
                .ok_or_else(|| robot_err(format!("rapier refused joint {:?}", j.name)))?;
            joints.push(handle);
            lower.push(lo);
            upper.push(hi);
        }
        if let Some((mb, _)) = joints
            .first()
            .and_then(|h| world.multibody_joints.get_mut(*h))
        {
            mb.set_self_contacts_enabled(false);
        }

        let mut shapes = Vec::new();
        for (l, link) in model.links.iter().enumerate() {
            for s in &link.shapes {
                shapes.push(ArmShape {
                    body: body_of[l],
                    local: in_body[l].then(&s.origin).to_pose(),
                    shape: s.shape.clone(),
                });
            }
        }
        let dofs = actuated.len();
        let links = joints
            .iter()
            .map(|h| world.multibody_joints.get(*h).map(|(_, l)| l))
            .collect::<Option<Vec<usize>>>()
            .ok_or_else(|| robot_err("rapier lost a joint of the arm".into()))?;
        let (lower64, upper64): (Vec<f64>, Vec<f64>) = lower
            .iter()
            .zip(&upper)
            .map(|(l, h)| (f64::from(*l), f64::from(*h)))
            .unzip();
        let mut arm = Self {
            world,
            bodies,
            joints,
            links,
            lower,
            upper,
            tcp_local,
            shape_poses: vec![Pose::IDENTITY; shapes.len()],
            shapes,
            chain: Chain::new(chain_joints, tcp_frame, lower64.clone(), upper64.clone()),
            ik_options: IkOptions {
                damping: f64::from(ik_damping),
                ..IkOptions::default()
            },
            rest: lower64
                .iter()
                .zip(&upper64)
                .map(|(l, h)| 0.5 * (l.max(-1e3) + h.min(1e3)))
                .collect(),
            ik_start: vec![0.0; dofs],
            ik_out: vec![0.0; dofs],
            targets: vec![0.0; dofs],
            recipe: Recipe {
                model: model.clone(),
                tcp_link: tcp_link.to_string(),
                tcp_offset_m,
                dt,
                ik_damping,
            },
        };
        arm.refresh_shapes();
        Ok(arm)
    }

    /// Bodies: the base, then one per actuated joint.
    pub fn body_count(&self) -> usize {
        self.bodies.len()
    }

    /// Degrees of freedom.
    pub fn dofs(&self) -> usize {
        self.joints.len()
    }

    /// Joint limits (lower, upper), rad.
    pub fn limits(&self) -> (&[f32], &[f32]) {
        (&self.lower, &self.upper)
    }

    fn multibody(&self) -> Option<&Multibody> {
        self.world
            .multibody_joints
            .get(self.joints[0])
            .map(|(mb, _)| mb)
    }

    /// Joint angles now, rad.
    pub fn joint_positions(&self, out: &mut [f32]) {
        if let Some(mb) = self.multibody() {
            for (o, l) in out.iter_mut().zip(&self.links) {
                if let Some(link) = mb.link(*l) {
                    *o = link.joint().coords()[3];
                }
            }
        }
    }

    /// Puts the arm at `q` at rest, with its motors holding `q`. An arm whose state went
    /// non-finite is rebuilt first (a NaN cannot be displaced away).
    pub fn set_configuration(&mut self, q: &[f32]) {
        let mut current = vec![0.0; self.dofs()];
        self.joint_positions(&mut current);
        if !self.is_finite() || current.iter().any(|v| !v.is_finite()) {
            let r = self.recipe.clone();
            if let Ok(fresh) = Arm::new(&r.model, &r.tcp_link, r.tcp_offset_m, r.dt, r.ik_damping) {
                *self = fresh;
            }
            self.joint_positions(&mut current);
        }
        let Some((mb, _)) = self.world.multibody_joints.get_mut(self.joints[0]) else {
            return;
        };
        let mut disp = vec![0.0; mb.ndofs()];
        for (k, l) in self.links.iter().enumerate() {
            if let Some(link) = mb.link(*l) {
                disp[link.assembly_id()] = q[k] - current[k];
            }
        }
        mb.apply_displacements(&disp);
        mb.generalized_velocity_mut().fill(0.0);
        mb.forward_kinematics(&self.world.bodies, true);
        mb.update_rigid_bodies(&mut self.world.bodies, false);
        for b in &self.bodies {
            if let Some(body) = self.world.bodies.get_mut(*b) {
                body.set_linvel(Vector::ZERO, false);
                body.set_angvel(Vector::ZERO, false);
            }
        }
        self.set_targets(q);
        self.refresh_shapes();
    }

    /// The dynamic state, written into `out` (whose buffers are reused).
    pub fn save_state(&self, out: &mut ArmState) {
        out.q.resize(self.dofs(), 0.0);
        self.joint_positions(&mut out.q);
        out.velocity.clear();
        if let Some(mb) = self.multibody() {
            out.velocity.extend(mb.generalized_velocity().iter());
        }
        out.targets.clear();
        out.targets.extend_from_slice(&self.targets);
        out.body_velocities.clear();
        out.body_velocities.extend(self.bodies.iter().map(|h| {
            self.world
                .bodies
                .get(*h)
                .map_or((Vector::ZERO, Vector::ZERO), |b| (b.linvel(), b.angvel()))
        }));
    }

    /// Puts the arm in `state` (saved from an arm of the same model).
    pub fn restore_state(&mut self, state: &ArmState) {
        self.set_configuration(&state.q);
        self.set_targets(&state.targets);
        if let Some((mb, _)) = self.world.multibody_joints.get_mut(self.joints[0]) {
            let mut v = mb.generalized_velocity_mut();
            if v.len() == state.velocity.len() {
                v.copy_from_slice(&state.velocity);
            }
        }
        for (h, (lin, ang)) in self.bodies.iter().zip(&state.body_velocities) {
            if let Some(body) = self.world.bodies.get_mut(*h) {
                body.set_linvel(*lin, false);
                body.set_angvel(*ang, false);
            }
        }
    }

    /// Sets the motor targets, clamped to the joint limits.
    pub fn set_targets(&mut self, q: &[f32]) {
        for (k, t) in self.targets.iter_mut().enumerate() {
            *t = q[k].clamp(self.lower[k], self.upper[k]);
        }
        if let Some((mb, _)) = self.world.multibody_joints.get_mut(self.joints[0]) {
            for (l, t) in self.links.iter().zip(&self.targets) {
                if let Some(link) = mb.link_mut(*l) {
                    link.joint
                        .data
                        .set_motor_position(JointAxis::AngX, *t, STIFFNESS, DAMPING);
                }
            }
        }
    }

    /// The motor targets in force.
    pub fn targets(&self) -> &[f32] {
        &self.targets
    }

    /// Advances the physics by one step.
    pub fn step(&mut self) {
        self.world.step();
    }

    /// World pose of the tool centre point.
    pub fn tcp_pose(&self) -> Pose {
        self.body_pose(self.bodies.len() - 1) * self.tcp_local
    }

    /// Linear velocity of the tool centre point, m/s.
    pub fn tcp_velocity(&self) -> Vector {
        let tcp = self.tcp_pose().translation;
        self.world
            .bodies
            .get(self.bodies[self.bodies.len() - 1])
            .map_or(Vector::ZERO, |b| b.velocity_at_point(tcp))
    }

    /// World pose of arm body `b`.
    pub fn body_pose(&self, b: usize) -> Pose {
        self.world
            .bodies
            .get(self.bodies[b])
            .map_or(Pose::IDENTITY, |body| *body.position())
    }

    /// True while every body pose and velocity is finite.
    pub fn is_finite(&self) -> bool {
        self.bodies.iter().all(|h| {
            self.world.bodies.get(*h).is_some_and(|b| {
                b.position().is_finite() && b.linvel().is_finite() && b.angvel().is_finite()
            })
        })
    }

    /// The posture the IK prefers where the task leaves freedom (the null space), rad.
    pub fn set_rest_posture(&mut self, q: &[f32]) {
        for (r, v) in self.rest.iter_mut().zip(q) {
            *r = f64::from(*v);
        }
    }

    /// Joint targets that bring the tool centre point to `target` (`sim::ik`: damped least
    /// squares on the kinematic chain, starting from the current motor targets, with the rest
    /// posture in the null space), within the joint limits.
    pub fn inverse_kinematics(&mut self, target: &Pose, out: &mut [f32]) {
        let finite = self.targets.iter().all(|v| v.is_finite()) && target.is_finite();
        if !finite {
            out.copy_from_slice(&self.targets);
            return;
        }
        for (s, t) in self.ik_start.iter_mut().zip(&self.targets) {
            *s = f64::from(*t);
        }
        let goal = Frame {
            translation: target.translation.as_dvec3(),
            rotation: target.rotation.as_dquat(),
        };
        let (start, mut result) = (
            std::mem::take(&mut self.ik_start),
            std::mem::take(&mut self.ik_out),
        );
        self.chain
            .solve(&start, &goal, &self.rest, &self.ik_options, &mut result);
        for (o, r) in out.iter_mut().zip(&result) {
            *o = *r as f32;
        }
        self.ik_start = start;
        self.ik_out = result;
    }

    /// Recomputes the world poses of the collision shapes.
    pub fn refresh_shapes(&mut self) {
        for (i, s) in self.shapes.iter().enumerate() {
            self.shape_poses[i] = self.body_pose(s.body) * s.local;
        }
    }

    /// Each arm shape's body and its distance to a sphere, 0 when they overlap (parry
    /// queries). An unsupported shape pair is impossible here (primitives and convex hulls
    /// against a ball); it counts as touching rather than as far away.
    fn shape_distances(
        &self,
        center: Vector,
        radius: f32,
    ) -> impl Iterator<Item = (usize, f32)> + '_ {
        let ball = Ball::new(radius);
        let ball_pose = Pose::from_translation(center);
        self.shapes
            .iter()
            .zip(&self.shape_poses)
            .map(move |(s, pose)| {
                let d = parry3d::query::distance(pose, s.shape.as_ref(), &ball_pose, &ball)
                    .map_or(0.0, |d| d.distance);
                (s.body, d.max(0.0))
            })
    }

    /// Shortest distance from any arm shape to a sphere, 0 when they overlap.
    pub fn distance_to_sphere(&self, center: Vector, radius: f32) -> f32 {
        self.shape_distances(center, radius)
            .fold(f32::INFINITY, |best, (_, d)| best.min(d))
    }

    /// Per arm body, the shortest distance from its shapes to a sphere (0 when they overlap)
    /// into `out` (one entry per body; infinity for a body without shapes).
    pub fn body_distances_to_sphere(&self, center: Vector, radius: f32, out: &mut [f32]) {
        out.fill(f32::INFINITY);
        for (body, d) in self.shape_distances(center, radius) {
            if let Some(o) = out.get_mut(body) {
                *o = o.min(d);
            }
        }
    }

    /// The point of the arm's shapes nearest to a sphere (world frame) and its distance to
    /// the sphere's surface (negative when they overlap: the depth). `None` only if no shape
    /// lies within [`NEAREST_SEARCH_M`] (never in the task's scene).
    pub fn nearest_point_to_sphere(&self, center: Vector, radius: f32) -> Option<(Vector, f32)> {
        let ball = Ball::new(radius);
        let ball_pose = Pose::from_translation(center);
        let mut best: Option<(Vector, f32)> = None;
        for (s, pose) in self.shapes.iter().zip(&self.shape_poses) {
            let c = parry3d::query::contact(
                pose,
                s.shape.as_ref(),
                &ball_pose,
                &ball,
                NEAREST_SEARCH_M,
            );
            if let Ok(Some(c)) = c {
                if best.is_none_or(|b| c.dist < b.1) {
                    best = Some((c.point1, c.dist));
                }
            }
        }
        best
    }

    /// The arm's collision shapes.
    pub fn shapes(&self) -> &[ArmShape] {
        &self.shapes
    }
}
