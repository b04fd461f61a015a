//! The paper's dynamic tracking task (SPEC.md section 2): the Panda's tool centre point follows
//! a target moving along world Y among three moving obstacle spheres.
//!
//! Just over 600 lines: the scene, observation, reward and metrics of one step read best
//! together; `VecEnv` at the end is the seam to move out when it grows.

use alsac_common::config::{BaseAction, ObservationKind, RewardWeights, TaskConfig};
use alsac_common::rng::Rng;
use alsac_common::wire::{ActorId, EnvId, EpisodeId, EpisodeSummary, ACTION_DIM, OBS_DIM};
use rapier3d::glamx::{Quat, Vec3};
use rapier3d::math::Pose;

use super::arm::{Arm, ArmState};
use super::fields;
use super::model::RobotModel;
pub use super::reward::{reward, reward_with};
use super::SimError;

/// Link whose frame, moved along its z, is the tool centre point.
pub const TCP_LINK: &str = "panda_hand";
/// Hand frame to tool centre point, m (between the fingertips).
pub const TCP_OFFSET_M: f64 = 0.1034;

/// One moving obstacle sphere.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Obstacle {
    /// Centre, m.
    pub position: Vec3,
    /// Velocity, m/s.
    pub velocity: Vec3,
    /// Radius, m.
    pub radius: f32,
}

/// What one step did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepOutcome {
    /// The reward (eq. 11-14).
    pub reward: f32,
    /// The episode ended in a true terminal state (collision with `terminate_on_collision`).
    pub terminal: bool,
    /// The episode was cut: time limit, or a diverged simulation.
    pub truncated: bool,
    /// End-effector-to-target distance after the step, m.
    pub distance_to_target_m: f32,
    /// Shortest arm-to-obstacle-surface distance after the step, m (0 when penetrating).
    pub distance_to_obstacles_m: f32,
    /// That distance is under `env.collision_distance_m`: the step counts against safety.
    pub collided: bool,
    /// The simulation diverged during this step (the state was not finite) and was abandoned.
    pub diverged: bool,
}

impl StepOutcome {
    /// The episode is over.
    pub fn done(&self) -> bool {
        self.terminal || self.truncated
    }
}

/// Everything of a [`PandaEnv`] that a step reads or changes but its random generator: a
/// planner copies it into its own env to try actions ahead (`actor::baselines::Oracle`).
#[derive(Debug, Clone, Default)]
pub struct EnvState {
    arm: ArmState,
    episode: EpisodeId,
    step: u32,
    target: Vec3,
    target_velocity: Vec3,
    obstacles: Vec<Obstacle>,
    prev_distance: f32,
    last_obs: Vec<f32>,
    episode_return: f64,
    success_steps: u32,
    collision_steps: u32,
    diverged: u32,
}

/// One Panda tracking environment.
pub struct PandaEnv {
    cfg: TaskConfig,
    weights: RewardWeights,
    arm: Arm,
    rng: Rng,
    actor: ActorId,
    id: EnvId,
    episode: EpisodeId,
    step: u32,
    target: Vec3,
    target_velocity: Vec3,
    obstacles: [Obstacle; 3],
    down: Quat,
    prev_distance: f32,
    last_obs: [f32; OBS_DIM],
    episode_return: f64,
    success_steps: u32,
    collision_steps: u32,
    diverged: u32,
    q: Vec<f32>,
    q_target: Vec<f32>,
}

impl PandaEnv {
    /// An environment for `cfg` with the arm of `model`, seeded with `seed`. Call
    /// [`PandaEnv::reset`] before the first step.
    pub fn new(
        cfg: &TaskConfig,
        model: &RobotModel,
        seed: u64,
        actor: ActorId,
        id: EnvId,
    ) -> Result<Self, SimError> {
        let mut arm = Arm::new(
            model,
            TCP_LINK,
            TCP_OFFSET_M,
            cfg.physics_dt_secs,
            cfg.ik_damping,
        )?;
        if arm.dofs() != cfg.ready_pose_rad.len() {
            return Err(SimError::Robot {
                path: model.source.clone(),
                reason: format!("{} actuated joints, the task drives 7", arm.dofs()),
            });
        }
        arm.set_configuration(&cfg.ready_pose_rad);
        arm.set_rest_posture(&cfg.ready_pose_rad);
        let down = arm.tcp_pose().rotation;
        let dofs = arm.dofs();
        Ok(Self {
            cfg: cfg.clone(),
            weights: cfg.reward_weights(),
            arm,
            rng: Rng::new(seed),
            actor,
            id,
            episode: EpisodeId(0),
            step: 0,
            target: Vec3::ZERO,
            target_velocity: Vec3::ZERO,
            obstacles: [Obstacle {
                position: Vec3::ZERO,
                velocity: Vec3::ZERO,
                radius: 0.0,
            }; 3],
            down,
            prev_distance: 0.0,
            last_obs: [0.0; OBS_DIM],
            episode_return: 0.0,
            success_steps: 0,
            collision_steps: 0,
            diverged: 0,
            q: vec![0.0; dofs],
            q_target: vec![0.0; dofs],
        })
    }

    /// Sets the ramped constants of the following steps for a policy of `updates` learner
    /// updates (`TaskConfig::reward_collision_final`, `reward_obstacle_weight_final`).
    pub fn set_reward_at(&mut self, updates: u64) {
        self.weights.collision = self.cfg.collision_reward_at(updates);
        self.weights.obstacle = self.cfg.obstacle_weight_at(updates);
    }

    /// Restarts the scene generator from `seed`: the next [`PandaEnv::reset`] draws the
    /// scene an env created with `seed` would draw first.
    pub fn reseed(&mut self, seed: u64) {
        self.rng = Rng::new(seed);
    }

    fn uniform(&mut self, lo: f32, hi: f32) -> f32 {
        lo + (hi - lo) * self.rng.next_f64() as f32
    }

    /// Starts a new episode and writes its first observation.
    pub fn reset(&mut self, obs: &mut [f32; OBS_DIM]) {
        if self.step > 0 || self.episode_return != 0.0 {
            self.episode.0 += 1;
        }
        self.arm.set_configuration(&self.cfg.ready_pose_rad);
        let c = self.cfg.clone();
        let x = self.uniform(c.target_x_range_m[0], c.target_x_range_m[1]);
        let z = self.uniform(c.target_z_range_m[0], c.target_z_range_m[1]);
        let y = self.uniform(-c.target_y_limit_m, c.target_y_limit_m);
        let dir = if self.rng.next_u64() & 1 == 0 {
            1.0
        } else {
            -1.0
        };
        self.target = Vec3::new(x, y, z);
        self.target_velocity = Vec3::new(0.0, dir * c.target_speed_m_per_s, 0.0);
        for i in 0..3 {
            let r = c.obstacle_radii_m[i];
            let mut placed = None;
            for _ in 0..1000 {
                let p = Vec3::new(
                    self.uniform(c.obstacle_box_min_m[0] + r, c.obstacle_box_max_m[0] - r),
                    self.uniform(c.obstacle_box_min_m[1] + r, c.obstacle_box_max_m[1] - r),
                    self.uniform(c.obstacle_box_min_m[2] + r, c.obstacle_box_max_m[2] - r),
                );
                let clear_of_arm = self.arm.distance_to_sphere(p, r) >= c.reset_clearance_m;
                let clear_of_target = (self.target - p).length() - r >= c.reset_clearance_m;
                placed = Some(p);
                if clear_of_arm && clear_of_target {
                    break;
                }
            }
            // Uniform on the unit sphere: normalised Gaussian by Box-Muller pairs.
            let mut v = Vec3::ZERO;
            while v.length() <= 1e-6 || !v.is_finite() {
                v = Vec3::new(self.gauss(), self.gauss(), self.gauss());
            }
            self.obstacles[i] = Obstacle {
                position: placed.unwrap_or(Vec3::ZERO),
                velocity: v.normalize() * c.obstacle_speed_m_per_s,
                radius: r,
            };
        }
        self.step = 0;
        self.episode_return = 0.0;
        self.success_steps = 0;
        self.collision_steps = 0;
        self.diverged = 0;
        self.prev_distance = (self.arm.tcp_pose().translation - self.target).length();
        self.observe(obs);
        self.last_obs = *obs;
    }

    fn gauss(&mut self) -> f32 {
        let u1 = self.rng.next_f64().max(1e-12);
        let u2 = self.rng.next_f64();
        ((-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()) as f32
    }

    fn observe(&self, obs: &mut [f32; OBS_DIM]) {
        let tcp = self.arm.tcp_pose().translation;
        let v = self.arm.tcp_velocity();
        obs[0..3].copy_from_slice(&tcp.to_array());
        obs[3..6].copy_from_slice(&v.to_array());
        // Positions of the other entities in the world frame, or relative to the hand.
        let kind = self.cfg.observation;
        let origin = match kind {
            ObservationKind::Paper => Vec3::ZERO,
            ObservationKind::Relative | ObservationKind::NearestLink => tcp,
        };
        obs[6..9].copy_from_slice(&(self.target - origin).to_array());
        obs[9..12].copy_from_slice(&self.target_velocity.to_array());
        for (i, o) in self.obstacles.iter().enumerate() {
            let from = match kind {
                ObservationKind::NearestLink => self
                    .arm
                    .nearest_point_to_sphere(o.position, o.radius)
                    .map_or(tcp, |(p, _)| p),
                _ => origin,
            };
            obs[12 + 6 * i..15 + 6 * i].copy_from_slice(&(o.position - from).to_array());
            obs[15 + 6 * i..18 + 6 * i].copy_from_slice(&o.velocity.to_array());
        }
    }

    fn move_scene(&mut self, dt: f32) {
        let lim = self.cfg.target_y_limit_m;
        self.target += self.target_velocity * dt;
        if self.target.y > lim {
            self.target.y = (2.0 * lim - self.target.y).max(-lim);
            self.target_velocity.y = -self.target_velocity.y.abs();
        } else if self.target.y < -lim {
            self.target.y = (-2.0 * lim - self.target.y).min(lim);
            self.target_velocity.y = self.target_velocity.y.abs();
        }
        let (lo, hi) = (self.cfg.obstacle_box_min_m, self.cfg.obstacle_box_max_m);
        for o in &mut self.obstacles {
            o.position += o.velocity * dt;
            for a in 0..3 {
                let (l, h) = (lo[a] + o.radius, hi[a] - o.radius);
                // Mirror what crossed a wall this step; never leave the box.
                if o.position[a] > h {
                    o.position[a] = (2.0 * h - o.position[a]).max(l);
                    o.velocity[a] = -o.velocity[a].abs();
                } else if o.position[a] < l {
                    o.position[a] = (2.0 * l - o.position[a]).min(h);
                    o.velocity[a] = o.velocity[a].abs();
                }
            }
        }
    }

    /// Shortest distance from the arm to any obstacle surface, m.
    pub fn obstacle_distance(&self) -> f32 {
        self.obstacles
            .iter()
            .map(|o| self.arm.distance_to_sphere(o.position, o.radius))
            .fold(f32::INFINITY, f32::min)
    }

    /// Applies `action`, advances `substeps` physics steps, writes the next observation.
    pub fn step(
        &mut self,
        action: [f32; ACTION_DIM],
        obs: &mut [f32; OBS_DIM],
    ) -> Result<StepOutcome, SimError> {
        if action.iter().any(|a| !a.is_finite()) {
            return Err(SimError::NonFiniteAction {
                actor: self.actor.0,
                env: self.id.0,
                episode: self.episode.0,
                step: self.step,
                action,
            });
        }
        if !self.arm.is_finite() {
            return Ok(self.abandon(obs));
        }
        let a = self.with_base(action).map(|v| v.clamp(-1.0, 1.0));
        let cfg = &self.cfg;
        let tcp = self.arm.tcp_pose().translation;
        let mut goal = tcp + Vec3::from_array(a) * cfg.action_scale_m;
        for k in 0..3 {
            goal[k] = goal[k].clamp(cfg.workspace_min_m[k], cfg.workspace_max_m[k]);
        }
        let target_pose = Pose::from_parts(goal, self.down);
        self.arm
            .inverse_kinematics(&target_pose, &mut self.q_target);
        let q_target = std::mem::take(&mut self.q_target);
        self.arm.set_targets(&q_target);
        self.q_target = q_target;
        let dt = cfg.physics_dt_secs;
        for _ in 0..cfg.substeps {
            self.arm.step();
            self.move_scene(dt);
        }
        self.step += 1;
        if !self.arm.is_finite() {
            return Ok(self.abandon(obs));
        }
        self.arm.refresh_shapes();
        let d_t = (self.arm.tcp_pose().translation - self.target).length();
        let d_o = self.obstacle_distance();
        let r = reward_with(
            &self.weights,
            self.cfg.delta_m(),
            self.cfg.collision_distance_m,
            d_t,
            self.prev_distance,
            d_o,
        );
        let collided = d_o < self.cfg.collision_distance_m;
        self.prev_distance = d_t;
        self.episode_return += r as f64;
        self.success_steps += u32::from(d_t < self.cfg.delta_m());
        self.collision_steps += u32::from(collided);
        self.observe(obs);
        self.last_obs = *obs;
        let terminal = collided && self.cfg.terminate_on_collision;
        Ok(StepOutcome {
            reward: r,
            terminal,
            truncated: !terminal && self.step >= self.cfg.episode_steps,
            distance_to_target_m: d_t,
            distance_to_obstacles_m: d_o,
            collided,
            diverged: false,
        })
    }

    /// `action` added to the base action of `env.base_action` (clipped to the box, as the
    /// baseline acts), or `action` itself.
    fn with_base(&self, action: [f32; ACTION_DIM]) -> [f32; ACTION_DIM] {
        let tcp = self.arm.tcp_pose().translation;
        let steer = || fields::steer(&self.cfg, tcp, self.target, self.target_velocity);
        let base = match self.cfg.base_action {
            BaseAction::None => return action,
            BaseAction::Steer => fields::clip(steer()),
            BaseAction::Apf => fields::clip(
                steer()
                    + fields::repulsion(
                        &self.arm,
                        self.obstacles.iter().map(|o| (o.position, o.radius)),
                        self.cfg.base_repulsion_gain,
                        fields::INFLUENCE_M,
                    ),
            ),
        };
        [0, 1, 2].map(|k| base[k] + action[k])
    }

    /// Ends an episode whose simulation diverged: counted, reported, the last finite
    /// observation handed back, and the caller resets.
    fn abandon(&mut self, obs: &mut [f32; OBS_DIM]) -> StepOutcome {
        self.diverged += 1;
        *obs = self.last_obs;
        StepOutcome {
            reward: 0.0,
            terminal: false,
            truncated: true,
            distance_to_target_m: self.prev_distance,
            distance_to_obstacles_m: 0.0,
            collided: false,
            diverged: true,
        }
    }

    /// The metrics of the episode so far (eq. 18-19; rates over the step limit).
    pub fn summary(&self) -> EpisodeSummary {
        let limit = self.cfg.episode_steps.max(1) as f32;
        EpisodeSummary {
            actor: self.actor,
            env: self.id,
            episode: self.episode,
            episode_return: self.episode_return,
            success_rate: self.success_steps as f32 / limit,
            safety_rate: 1.0 - self.collision_steps as f32 / limit,
            collision_steps: self.collision_steps,
            length_steps: self.step,
            final_distance_m: self.prev_distance,
            diverged_resets: self.diverged,
        }
    }

    /// Copies the state into `out` (its buffers are reused).
    pub fn save_state(&self, out: &mut EnvState) {
        self.arm.save_state(&mut out.arm);
        out.episode = self.episode;
        out.step = self.step;
        out.target = self.target;
        out.target_velocity = self.target_velocity;
        out.obstacles.clear();
        out.obstacles.extend_from_slice(&self.obstacles);
        out.prev_distance = self.prev_distance;
        out.last_obs.clear();
        out.last_obs.extend_from_slice(&self.last_obs);
        out.episode_return = self.episode_return;
        out.success_steps = self.success_steps;
        out.collision_steps = self.collision_steps;
        out.diverged = self.diverged;
    }

    /// Continues from `state`, saved from an env of the same config and robot.
    pub fn restore_state(&mut self, state: &EnvState) {
        self.arm.restore_state(&state.arm);
        self.episode = state.episode;
        self.step = state.step;
        self.target = state.target;
        self.target_velocity = state.target_velocity;
        for (o, s) in self.obstacles.iter_mut().zip(&state.obstacles) {
            *o = *s;
        }
        self.prev_distance = state.prev_distance;
        if state.last_obs.len() == OBS_DIM {
            self.last_obs.copy_from_slice(&state.last_obs);
        }
        self.episode_return = state.episode_return;
        self.success_steps = state.success_steps;
        self.collision_steps = state.collision_steps;
        self.diverged = state.diverged;
    }

    /// The current observation (as the last step or reset wrote it).
    pub fn observation(&self) -> [f32; OBS_DIM] {
        self.last_obs
    }

    /// The current episode and step.
    pub fn position(&self) -> (EpisodeId, u32) {
        (self.episode, self.step)
    }

    /// The target's velocity, m/s.
    pub fn target_velocity(&self) -> Vec3 {
        self.target_velocity
    }

    /// The target and obstacles.
    pub fn scene(&self) -> (Vec3, &[Obstacle; 3]) {
        (self.target, &self.obstacles)
    }

    /// The arm (joint angles, poses, distance queries).
    pub fn arm(&self) -> &Arm {
        &self.arm
    }

    /// The arm, for tests and tools that place it by hand.
    pub fn arm_mut(&mut self) -> &mut Arm {
        &mut self.arm
    }

    /// Overrides the scene (tests and tools that place things by hand).
    pub fn set_scene(&mut self, target: Vec3, target_velocity: Vec3, obstacles: [Obstacle; 3]) {
        self.target = target;
        self.target_velocity = target_velocity;
        self.obstacles = obstacles;
        self.prev_distance = (self.arm.tcp_pose().translation - self.target).length();
    }

    /// Joint angles now, rad.
    pub fn joint_positions(&mut self) -> &[f32] {
        let mut q = std::mem::take(&mut self.q);
        self.arm.joint_positions(&mut q);
        self.q = q;
        &self.q
    }

    /// The task config.
    pub fn config(&self) -> &TaskConfig {
        &self.cfg
    }
}

/// E environments stepped together, observations in one contiguous `[E x 30]` buffer so that
/// the policy runs once per step for all of them. Finished episodes reset automatically.
pub struct VecEnv {
    envs: Vec<PandaEnv>,
    /// `[E x 30]` observations to act on next (after automatic resets).
    pub obs: Vec<f32>,
    /// `[E x 30]` observations that followed the last actions (before resets): the
    /// transitions' `next_obs`.
    pub next_obs: Vec<f32>,
    /// `[E]` outcomes of the last step.
    pub outcomes: Vec<StepOutcome>,
    /// `[E]` the summary of each episode that ended in the last step.
    pub finished: Vec<Option<EpisodeSummary>>,
}

impl VecEnv {
    /// `n` environments; env `i` is seeded with `seed` mixed with `i`.
    pub fn new(
        cfg: &TaskConfig,
        model: &RobotModel,
        n: usize,
        seed: u64,
        actor: ActorId,
    ) -> Result<Self, SimError> {
        let mut envs = Vec::with_capacity(n);
        for i in 0..n {
            let env_seed = seed ^ (0x9e37_79b9_7f4a_7c15u64.wrapping_mul(i as u64 + 1));
            envs.push(PandaEnv::new(cfg, model, env_seed, actor, EnvId(i as u32))?);
        }
        let mut v = Self {
            envs,
            obs: vec![0.0; n * OBS_DIM],
            next_obs: vec![0.0; n * OBS_DIM],
            outcomes: Vec::with_capacity(n),
            finished: vec![None; n],
        };
        for (i, env) in v.envs.iter_mut().enumerate() {
            let mut o = [0.0; OBS_DIM];
            env.reset(&mut o);
            v.obs[i * OBS_DIM..(i + 1) * OBS_DIM].copy_from_slice(&o);
        }
        Ok(v)
    }

    /// Environments.
    pub fn len(&self) -> usize {
        self.envs.len()
    }

    /// True when there are none.
    pub fn is_empty(&self) -> bool {
        self.envs.is_empty()
    }

    /// The environments.
    pub fn envs(&self) -> &[PandaEnv] {
        &self.envs
    }

    /// Sets every environment's ramped reward constants for a policy of `updates` updates.
    pub fn set_reward_at(&mut self, updates: u64) {
        for env in &mut self.envs {
            env.set_reward_at(updates);
        }
    }

    /// Steps every environment with its action from `actions` (`[E x 3]`).
    pub fn step(&mut self, actions: &[f32]) -> Result<(), SimError> {
        self.outcomes.clear();
        for (i, env) in self.envs.iter_mut().enumerate() {
            let mut a = [0.0; ACTION_DIM];
            a.copy_from_slice(&actions[i * ACTION_DIM..(i + 1) * ACTION_DIM]);
            let mut o = [0.0; OBS_DIM];
            let outcome = env.step(a, &mut o)?;
            self.next_obs[i * OBS_DIM..(i + 1) * OBS_DIM].copy_from_slice(&o);
            self.finished[i] = None;
            if outcome.done() {
                self.finished[i] = Some(env.summary());
                env.reset(&mut o);
            }
            self.obs[i * OBS_DIM..(i + 1) * OBS_DIM].copy_from_slice(&o);
            self.outcomes.push(outcome);
        }
        Ok(())
    }
}
