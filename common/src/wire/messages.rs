//! The plain messages: [`Transition`] (actor -> replay), [`EpisodeSummary`] (actor ->
//! launcher), and the replay server's and learner's statistics.

use bytemuck::{Pod, Zeroable};

use super::{ActorId, EnvId, EpisodeId, PolicyVersion, ACTION_DIM, OBS_DIM};
use iceoryx2::prelude::ZeroCopySend;

/// One environment step `(s, a, r, s')`, as an actor saw it.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend, Pod, Zeroable)]
#[type_name("alsac::Transition")]
pub struct Transition {
    /// Observation before the action.
    pub obs: [f32; OBS_DIM],
    /// The action taken, in `[-1, 1]^3`.
    pub action: [f32; ACTION_DIM],
    /// The reward received.
    pub reward: f32,
    /// Observation after the action.
    pub next_obs: [f32; OBS_DIM],
    /// The actor that stepped the environment.
    pub actor: ActorId,
    /// The environment within that actor.
    pub env: EnvId,
    /// The episode within that environment.
    pub episode: EpisodeId,
    /// The step index within the episode, from 0.
    pub step: u32,
    /// 1 when `next_obs` is a true terminal state (no bootstrap), else 0.
    pub terminal: u8,
    /// 1 when the episode was cut by the time limit after this step (bootstrap still applies).
    pub truncated: u8,
    /// 1 when the step collided (an arm link within the collision distance of an obstacle):
    /// the cost of the safety constraint (`learner.lagrangian`), else 0.
    pub cost: u8,
    /// Reserved, zero.
    pub reserved: u8,
    /// The policy version that chose `action` (0 for warm-up random actions).
    pub policy_version: PolicyVersion,
}

impl Default for Transition {
    fn default() -> Self {
        Self {
            obs: [0.0; OBS_DIM],
            action: [0.0; ACTION_DIM],
            reward: 0.0,
            next_obs: [0.0; OBS_DIM],
            actor: ActorId(0),
            env: EnvId(0),
            episode: EpisodeId(0),
            step: 0,
            terminal: 0,
            truncated: 0,
            cost: 0,
            reserved: 0,
            policy_version: PolicyVersion(0),
        }
    }
}

impl Transition {
    /// True when every float (observations, action, reward) is finite.
    pub fn is_finite(&self) -> bool {
        self.obs.iter().all(|v| v.is_finite())
            && self.next_obs.iter().all(|v| v.is_finite())
            && self.action.iter().all(|v| v.is_finite())
            && self.reward.is_finite()
    }

    /// The episode ended here: terminal or truncated.
    pub fn ends_episode(&self) -> bool {
        self.terminal != 0 || self.truncated != 0
    }
}

/// The metrics of one finished episode (SPEC §2, eq. 18-19).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("alsac::EpisodeSummary")]
pub struct EpisodeSummary {
    /// The actor that ran it.
    pub actor: ActorId,
    /// The environment within that actor.
    pub env: EnvId,
    /// The episode within that environment.
    pub episode: EpisodeId,
    /// Undiscounted sum of rewards.
    pub episode_return: f64,
    /// Steps with d_t < delta, divided by the episode's step limit.
    pub success_rate: f32,
    /// 1 - steps with d_o < the collision distance, divided by the step limit.
    pub safety_rate: f32,
    /// Steps in collision.
    pub collision_steps: u32,
    /// Steps taken.
    pub length_steps: u32,
    /// End-effector-to-target distance at the last step, metres.
    pub final_distance_m: f32,
    /// Times the simulation diverged (non-finite state) and was reset during this episode.
    pub diverged_resets: u32,
}

/// What the replay server reports about itself, for the launcher.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("alsac::ReplayStats")]
pub struct ReplayStats {
    /// Items held now.
    pub size: u64,
    /// Items the table can hold.
    pub capacity: u64,
    /// Transitions inserted since the run began (snapshots included).
    pub inserted_total: u64,
    /// Transitions sampled since the run began.
    pub sampled_total: u64,
    /// Recent insert rate, transitions per second.
    pub inserts_per_sec: f32,
    /// Recent sample rate, transitions per second.
    pub samples_per_sec: f32,
    /// 1 while the rate limiter holds inserts back.
    pub inserts_blocked: u32,
    /// 1 while the rate limiter holds samples back.
    pub samples_blocked: u32,
    /// Transitions dropped because they held NaN or infinite values.
    pub rejected_non_finite: u64,
    /// Messages rejected by header validation.
    pub rejected_wire: u64,
}

/// What the learner reports about itself, for the launcher.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("alsac::LearnerStats")]
pub struct LearnerStats {
    /// Updates done since the run began.
    pub updates: u64,
    /// Recent update rate.
    pub updates_per_sec: f32,
    /// Last critic loss.
    pub critic_loss: f32,
    /// Last actor loss.
    pub actor_loss: f32,
    /// Current entropy temperature alpha.
    pub alpha: f32,
    /// Mean policy entropy estimate of the last batch.
    pub entropy: f32,
    /// Mean Q of the last batch.
    pub mean_q: f32,
}
