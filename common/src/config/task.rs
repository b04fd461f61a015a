//! `[env]`: the tracking task's constants, and the reward presets.

use std::path::PathBuf;

use serde::{Deserialize, Serialize};

/// Which of the paper's two tasks.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Task {
    /// Goal threshold 0.1 m.
    Env1,
    /// Goal threshold 0.05 m.
    Env2,
}

impl Task {
    /// The task's goal threshold delta, metres.
    pub fn goal_threshold_m(self) -> f32 {
        match self {
            Task::Env1 => 0.1,
            Task::Env2 => 0.05,
        }
    }
}

/// Which reward: the paper's two forms, kept for reproduction, and ours.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum RewardVariant {
    /// The paper's eq. 11-14 exactly as SPEC section 2 gives them: `r_g` inside the goal,
    /// else `r_c` in collision, else the shaped terms `r_t + r_diff + r_o`. The branches
    /// replace one another, so touching an obstacle far from the target pays better than a
    /// safe step there (RESULTS.md).
    #[serde(alias = "dense-diff")]
    Paper,
    /// The paper's baseline "Euclidean + sparse": `paper` without `r_diff`.
    EuclideanSparse,
    /// Ours: every term on every step, added: `r_t + r_diff + r_o`, plus `r_g` inside the
    /// goal and plus `r_c` in collision. A colliding step always pays less than the same step
    /// without the collision. Its own constants (see [`RewardWeights::preset`]: goal +1,
    /// collision -1, w1 -5/m, w3 +10/m, no proximity term), chosen by experiment (RESULTS.md).
    Additive,
}

impl RewardVariant {
    /// Every preset.
    pub const ALL: [RewardVariant; 3] = [
        RewardVariant::Additive,
        RewardVariant::Paper,
        RewardVariant::EuclideanSparse,
    ];

    /// The preset named `name` (as config files write it; `dense-diff` is `paper`).
    pub fn parse(name: &str) -> Option<Self> {
        if name == "dense-diff" {
            return Some(RewardVariant::Paper);
        }
        Self::ALL.into_iter().find(|v| v.name() == name)
    }

    /// The preset's name in config files.
    pub fn name(self) -> &'static str {
        match self {
            RewardVariant::Paper => "paper",
            RewardVariant::EuclideanSparse => "euclidean-sparse",
            RewardVariant::Additive => "additive",
        }
    }
}

/// How the observation's 30 floats express positions.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ObservationKind {
    /// The paper's eq. 9: every position in the world frame.
    Paper,
    /// The same 30 floats in the same order, with the target's and each obstacle's position
    /// given relative to the end effector (`p - p_ee`); the end effector's own position and
    /// every velocity stay in the world frame. The same information, linearly re-expressed:
    /// SAC learns to track from it about three times faster (RESULTS.md).
    Relative,
    /// As `relative` for the target; each obstacle's position is given from the point of the
    /// arm nearest to it (any link, not only the hand), so that the policy sees which part of
    /// the arm an obstacle threatens. The same 30 floats and order; velocities unchanged.
    NearestLink,
}

/// What the policy's action is added to (residual policy learning: Silver et al. 2018,
/// "Residual Policy Learning"; Johannink et al. 2019, "Residual Reinforcement Learning for
/// Robot Control"). The sum is clipped to the action box; the policy, its replay and its
/// metrics see only its own action.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum BaseAction {
    /// Nothing: the policy's action is the action (the paper's).
    None,
    /// Steering at the target's next position (the `scripted` baseline).
    Steer,
    /// The artificial potential field (the `apf` baseline) with gain
    /// `base_repulsion_gain`.
    Apf,
}

/// The reward's constants in force: the preset's, with the config's overrides.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RewardWeights {
    /// The terms add up (`additive`) instead of replacing one another (the paper's branches).
    pub additive: bool,
    /// `r_g`, paid when d_t < delta.
    pub goal: f32,
    /// `r_c`, paid when d_o < the collision distance.
    pub collision: f32,
    /// w1 of `r_t = w1 * d_t`, per m.
    pub distance: f32,
    /// w2 of `r_o = w2 * (1 / (1 + d_o))^p`.
    pub obstacle: f32,
    /// w3 of `r_diff = w3 * (d_{t-1} - d_t)`, per m.
    pub progress: f32,
    /// p of `r_o`.
    pub obstacle_exponent: f32,
    /// The distance and progress terms measure the distance to the goal ball's surface,
    /// `max(0, d_t - delta)`, instead of to the target's centre: anywhere inside the ball pays
    /// alike, so the hand may give way to an obstacle without leaving it.
    pub distance_outside_goal: bool,
}

impl RewardWeights {
    /// The constants of a preset, before overrides.
    pub fn preset(variant: RewardVariant) -> Self {
        // The paper's eq. 11-14 constants.
        let paper = Self {
            additive: false,
            goal: 15.0,
            collision: -30.0,
            distance: -800.0,
            obstacle: -25.0,
            progress: 1500.0,
            obstacle_exponent: 35.0,
            distance_outside_goal: false,
        };
        match variant {
            RewardVariant::Paper => paper,
            RewardVariant::EuclideanSparse => Self {
                progress: 0.0,
                ..paper
            },
            // RESULTS.md: the proximity term (w2 -1) kept SAC in a haven away from the target
            // (16.3% success); without it SAC learns to track (93.2% / 57.6%).
            RewardVariant::Additive => Self {
                additive: true,
                goal: 1.0,
                collision: -1.0,
                distance: -5.0,
                obstacle: 0.0,
                progress: 10.0,
                obstacle_exponent: 35.0,
                distance_outside_goal: false,
            },
        }
    }
}

/// `[env]`: every constant of the tracking task (SPEC §2). Distances in metres, speeds in m/s.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TaskConfig {
    /// `env1` or `env2`. Default `env1`.
    pub task: Task,
    /// Goal threshold delta, m; 0 means the task's (0.1 for env1, 0.05 for env2). Default 0.
    pub goal_threshold_m: f32,
    /// The reward preset: `additive` (ours), `paper` (eq. 11-14 as SPEC gives them; the old
    /// name `dense-diff` is accepted) or `euclidean-sparse` (the paper's baseline). The
    /// `reward_*` keys below override single constants of it. Default `additive`.
    pub reward: RewardVariant,
    /// `paper` (world positions, eq. 9), `relative` (target and obstacle positions relative
    /// to the end effector) or `nearest-link` (the target from the end effector, each
    /// obstacle from the arm's point nearest to it); the same layout. Default `relative`: the
    /// paper's own floats re-expressed, with which SAC learned (RESULTS.md); `paper` for
    /// reproduction.
    pub observation: ObservationKind,
    /// URDF of the arm, relative to the working directory or absolute.
    /// Default `assets/panda/panda.urdf`.
    pub urdf: PathBuf,
    /// Actions per episode before truncation. Default 100.
    pub episode_steps: u32,
    /// Physics time step, s. Default 1/240.
    pub physics_dt_secs: f32,
    /// Physics steps per action. Default 10.
    pub substeps: u32,
    /// End-effector displacement per unit action, m. Default 0.05.
    pub action_scale_m: f32,
    /// Lower corner of the end-effector target box, m. Default (0.20, -0.50, 0.05).
    pub workspace_min_m: [f32; 3],
    /// Upper corner of the end-effector target box, m. Default (0.80, 0.50, 0.80).
    pub workspace_max_m: [f32; 3],
    /// Joint angles at reset, rad. Default the ready pose (0, -pi/4, 0, -3pi/4, 0, pi/2, pi/4).
    pub ready_pose_rad: [f32; 7],
    /// Target sphere radius, m (it never collides). Default 0.05.
    pub target_radius_m: f32,
    /// Target speed along world Y, m/s. Default 0.25.
    pub target_speed_m_per_s: f32,
    /// Range of the target's fixed x, m. Default (0.35, 0.55).
    pub target_x_range_m: [f32; 2],
    /// Range of the target's fixed z, m. Default (0.15, 0.50).
    pub target_z_range_m: [f32; 2],
    /// The target reflects at y = +-this, m. Default 0.30.
    pub target_y_limit_m: f32,
    /// Obstacle sphere radii, m. Default (0.1, 0.2, 0.3).
    pub obstacle_radii_m: [f32; 3],
    /// Obstacle speed, m/s. Default 0.25.
    pub obstacle_speed_m_per_s: f32,
    /// Lower corner of the box obstacles bounce in, m. Default (0.30, -0.70, 0.00).
    pub obstacle_box_min_m: [f32; 3],
    /// Upper corner of the box obstacles bounce in, m. Default (1.10, 0.70, 1.10).
    pub obstacle_box_max_m: [f32; 3],
    /// Clearance demanded at reset between obstacles and arm, and target and obstacles, m.
    /// Default 0.05.
    pub reset_clearance_m: f32,
    /// d_o below this counts as a collision, m. Default 0.01.
    pub collision_distance_m: f32,
    /// `r_g`, paid when d_t < delta. Default: the preset's (paper +15, additive +1).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub reward_goal: Option<f32>,
    /// `r_c`, paid in collision. Default: the preset's (paper -30, additive -1).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub reward_collision: Option<f32>,
    /// If set, the collision cost moves linearly from `reward_collision` to this over
    /// `reward_ramp_updates` (a curriculum: SAC first learns to reach the target, then to give
    /// way; RESULTS.md). Evaluations use this final value. Default: none.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub reward_collision_final: Option<f32>,
    /// If set, w2 (the proximity term's weight) moves linearly from `reward_obstacle_weight`
    /// to this over `reward_ramp_updates`, as `reward_collision_final` does for the collision
    /// cost. Evaluations use this final value. Default: none.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub reward_obstacle_weight_final: Option<f32>,
    /// The learner updates (the policy version the actor acts with) over which the ramped
    /// constants (`reward_collision_final`, `reward_obstacle_weight_final`) move: [start, end].
    /// The old name `reward_collision_ramp_updates` is accepted. Default [0, 0].
    #[serde(alias = "reward_collision_ramp_updates")]
    pub reward_ramp_updates: [u64; 2],
    /// w1, weight of the distance term `w1 * d_t`, per m. Default: the preset's (paper -800,
    /// additive -5).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub reward_distance_weight: Option<f32>,
    /// w2, weight of the obstacle term `w2 * (1 / (1 + d_o))^p`. Default: the preset's (paper
    /// -25, additive 0: the proximity term made SAC hide, RESULTS.md).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub reward_obstacle_weight: Option<f32>,
    /// w3, weight of the progress term `w3 * (d_{t-1} - d_t)`, per m. Default: the preset's
    /// (paper +1500, euclidean-sparse 0, additive +10).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub reward_progress_weight: Option<f32>,
    /// p, exponent of the obstacle term. Default: the preset's (35 in all three).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub reward_obstacle_exponent: Option<f32>,
    /// Measure the distance and progress terms to the goal ball's surface,
    /// `max(0, d_t - delta)`, so that every point inside the ball pays alike and the hand can
    /// give way to an obstacle without losing the goal (RESULTS.md). Default: the preset's
    /// (false in all three).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub reward_distance_outside_goal: Option<bool>,
    /// End the episode (a true terminal) on collision. Default false (the paper counts them).
    pub terminate_on_collision: bool,
    /// Damping of the damped-least-squares IK. Default 0.01 (rapier's 1.0 does not converge).
    pub ik_damping: f32,
    /// What the policy's action is added to: `none` (the paper's), `steer` or `apf`
    /// (a residual policy on a baseline; RESULTS.md). Default `none`.
    pub base_action: BaseAction,
    /// The potential field's repulsion gain (action units at contact) when `base_action` is
    /// `apf`, as `alsac eval --policy apf:G`. Default 2.
    pub base_repulsion_gain: f32,
}

impl Default for TaskConfig {
    fn default() -> Self {
        use std::f32::consts::FRAC_PI_4;
        Self {
            task: Task::Env1,
            goal_threshold_m: 0.0,
            reward: RewardVariant::Additive,
            observation: ObservationKind::Relative,
            urdf: PathBuf::from("assets/panda/panda.urdf"),
            episode_steps: 100,
            physics_dt_secs: 1.0 / 240.0,
            substeps: 10,
            action_scale_m: 0.05,
            workspace_min_m: [0.20, -0.50, 0.05],
            workspace_max_m: [0.80, 0.50, 0.80],
            ready_pose_rad: [
                0.0,
                -FRAC_PI_4,
                0.0,
                -3.0 * FRAC_PI_4,
                0.0,
                2.0 * FRAC_PI_4,
                FRAC_PI_4,
            ],
            target_radius_m: 0.05,
            target_speed_m_per_s: 0.25,
            target_x_range_m: [0.35, 0.55],
            target_z_range_m: [0.15, 0.50],
            target_y_limit_m: 0.30,
            obstacle_radii_m: [0.1, 0.2, 0.3],
            obstacle_speed_m_per_s: 0.25,
            obstacle_box_min_m: [0.30, -0.70, 0.00],
            obstacle_box_max_m: [1.10, 0.70, 1.10],
            reset_clearance_m: 0.05,
            collision_distance_m: 0.01,
            reward_goal: None,
            reward_collision: None,
            reward_collision_final: None,
            reward_obstacle_weight_final: None,
            reward_ramp_updates: [0, 0],
            reward_distance_weight: None,
            reward_obstacle_weight: None,
            reward_progress_weight: None,
            reward_obstacle_exponent: None,
            reward_distance_outside_goal: None,
            terminate_on_collision: false,
            ik_damping: 0.01,
            base_action: BaseAction::None,
            base_repulsion_gain: 2.0,
        }
    }
}

impl TaskConfig {
    /// The reward's constants in force: the preset's, each overridden by its key if set.
    pub fn reward_weights(&self) -> RewardWeights {
        let p = RewardWeights::preset(self.reward);
        RewardWeights {
            additive: p.additive,
            goal: self.reward_goal.unwrap_or(p.goal),
            collision: self
                .reward_collision_final
                .or(self.reward_collision)
                .unwrap_or(p.collision),
            distance: self.reward_distance_weight.unwrap_or(p.distance),
            obstacle: self
                .reward_obstacle_weight_final
                .or(self.reward_obstacle_weight)
                .unwrap_or(p.obstacle),
            progress: self.reward_progress_weight.unwrap_or(p.progress),
            obstacle_exponent: self.reward_obstacle_exponent.unwrap_or(p.obstacle_exponent),
            distance_outside_goal: self
                .reward_distance_outside_goal
                .unwrap_or(p.distance_outside_goal),
        }
    }

    /// The collision cost in force for a policy of `updates` learner updates: the ramp of
    /// `reward_collision_final`, or the constant cost.
    pub fn collision_reward_at(&self, updates: u64) -> f32 {
        let start = self
            .reward_collision
            .unwrap_or(RewardWeights::preset(self.reward).collision);
        self.ramp(start, self.reward_collision_final, updates)
    }

    /// w2 in force for a policy of `updates` learner updates: the ramp of
    /// `reward_obstacle_weight_final`, or the constant weight.
    pub fn obstacle_weight_at(&self, updates: u64) -> f32 {
        let start = self
            .reward_obstacle_weight
            .unwrap_or(RewardWeights::preset(self.reward).obstacle);
        self.ramp(start, self.reward_obstacle_weight_final, updates)
    }

    /// True when a constant of the reward changes with the learner's updates.
    pub fn reward_ramps(&self) -> bool {
        self.reward_collision_final.is_some() || self.reward_obstacle_weight_final.is_some()
    }

    fn ramp(&self, start: f32, end: Option<f32>, updates: u64) -> f32 {
        let Some(end) = end else {
            return start;
        };
        let [a, b] = self.reward_ramp_updates;
        if updates <= a {
            start
        } else if updates >= b {
            end
        } else {
            let t = (updates - a) as f64 / (b - a).max(1) as f64;
            start + (end - start) * t as f32
        }
    }

    /// Writes the preset's constants into the unset `reward_*` keys, so that a resolved
    /// config names every constant it trains with.
    pub fn resolve_reward(&mut self) {
        let w = self.reward_weights();
        self.reward_goal = Some(w.goal);
        // The start of a ramp, or the constant cost (`w.collision` is a ramp's end).
        self.reward_collision = Some(self.collision_reward_at(0));
        self.reward_distance_weight = Some(w.distance);
        self.reward_obstacle_weight = Some(self.obstacle_weight_at(0));
        self.reward_progress_weight = Some(w.progress);
        self.reward_obstacle_exponent = Some(w.obstacle_exponent);
        self.reward_distance_outside_goal = Some(w.distance_outside_goal);
    }

    /// The goal threshold delta in force, m.
    pub fn delta_m(&self) -> f32 {
        if self.goal_threshold_m > 0.0 {
            self.goal_threshold_m
        } else {
            self.task.goal_threshold_m()
        }
    }
}
