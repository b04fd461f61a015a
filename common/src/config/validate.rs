//! [`RunConfig::validate`]: every range and cross-field rule of the `[run]`, actor, replay,
//! learner, nets and transport sections, and the calls into the task, PPO and remote
//! sections' own rules. Each error names the file and the field.

use std::path::Path;

use super::check::Fields;
use super::{ConfigError, RunConfig};

impl RunConfig {
    /// Checks every range and cross-field rule; `origin` names the file in errors.
    // The negated comparisons are deliberate: `!(x >= 0.0)` also refuses NaN.
    #[allow(clippy::neg_cmp_op_on_partial_ord)]
    pub fn validate(&self, origin: &Path) -> Result<(), ConfigError> {
        let f = Fields::new(origin, "");

        let r = &self.run;
        if !r.name.is_empty() {
            crate::RunId::new(&r.name).map_err(|e| f.invalid("run.name", e.to_string()))?;
        }
        // A learner host that takes actors of other hosts may run none itself.
        if self.remote.listen.is_none() {
            f.at_least("run.actors", r.actors as u64, 1)?;
        }
        f.at_least("run.episodes", r.episodes, 1)?;
        f.at_least("run.restart_window_secs", r.restart_window_secs, 1)?;
        if r.max_restarts > 10_000 {
            return Err(f.invalid(
                "run.max_restarts",
                format!("must be at most 10000, got {}", r.max_restarts),
            ));
        }
        if r.restart_backoff_ms > 600_000 {
            return Err(f.invalid(
                "run.restart_backoff_ms",
                format!(
                    "must be at most 600000 (10 min), got {}",
                    r.restart_backoff_ms
                ),
            ));
        }

        let e = &self.env;
        f.positive("env.goal_threshold_m", e.delta_m() as f64)?;
        if e.goal_threshold_m < 0.0 {
            return Err(f.invalid(
                "env.goal_threshold_m",
                "must not be negative (0 = the task's)",
            ));
        }
        f.at_least("env.episode_steps", e.episode_steps as u64, 1)?;
        f.positive("env.physics_dt_secs", e.physics_dt_secs as f64)?;
        f.at_least("env.substeps", e.substeps as u64, 1)?;
        f.positive("env.action_scale_m", e.action_scale_m as f64)?;
        f.positive("env.target_radius_m", e.target_radius_m as f64)?;
        if !(e.target_speed_m_per_s >= 0.0) {
            return Err(f.invalid("env.target_speed_m_per_s", "must not be negative"));
        }
        if !(e.obstacle_speed_m_per_s >= 0.0) {
            return Err(f.invalid("env.obstacle_speed_m_per_s", "must not be negative"));
        }
        for (i, radius) in e.obstacle_radii_m.iter().enumerate() {
            f.positive(&format!("env.obstacle_radii_m[{i}]"), *radius as f64)?;
        }
        for axis in 0..3 {
            if !(e.workspace_min_m[axis] < e.workspace_max_m[axis]) {
                return Err(f.invalid(
                    "env.workspace_max_m",
                    format!("must exceed workspace_min_m on axis {axis}"),
                ));
            }
            let margin = e.obstacle_radii_m.iter().cloned().fold(0.0, f32::max);
            if !(e.obstacle_box_max_m[axis] - e.obstacle_box_min_m[axis] > 2.0 * margin) {
                return Err(f.invalid(
                    "env.obstacle_box_max_m",
                    format!("the box must be wider than the largest obstacle on axis {axis}"),
                ));
            }
        }
        if !(e.target_x_range_m[0] <= e.target_x_range_m[1]) {
            return Err(f.invalid("env.target_x_range_m", "must be [low, high]"));
        }
        if !(e.target_z_range_m[0] <= e.target_z_range_m[1]) {
            return Err(f.invalid("env.target_z_range_m", "must be [low, high]"));
        }
        f.positive("env.target_y_limit_m", e.target_y_limit_m as f64)?;
        if !(e.collision_distance_m >= 0.0) {
            return Err(f.invalid("env.collision_distance_m", "must not be negative"));
        }
        f.positive("env.ik_damping", e.ik_damping as f64)?;
        if !(0.0..=100.0).contains(&e.base_repulsion_gain) {
            return Err(f.invalid(
                "env.base_repulsion_gain",
                format!("{} is not in [0, 100]", e.base_repulsion_gain),
            ));
        }
        for (field, v) in [
            ("env.reward_goal", e.reward_goal),
            ("env.reward_collision", e.reward_collision),
            ("env.reward_collision_final", e.reward_collision_final),
            (
                "env.reward_obstacle_weight_final",
                e.reward_obstacle_weight_final,
            ),
            ("env.reward_distance_weight", e.reward_distance_weight),
            ("env.reward_obstacle_weight", e.reward_obstacle_weight),
            ("env.reward_progress_weight", e.reward_progress_weight),
            ("env.reward_obstacle_exponent", e.reward_obstacle_exponent),
        ] {
            if let Some(v) = v.filter(|v| !v.is_finite()) {
                return Err(f.invalid(field, format!("must be a finite number, got {v}")));
            }
        }
        let [ramp_a, ramp_b] = e.reward_ramp_updates;
        if ramp_a > ramp_b {
            return Err(f.invalid(
                "env.reward_ramp_updates",
                format!("must be [start, end] with start <= end, got [{ramp_a}, {ramp_b}]"),
            ));
        }
        if e.reward_obstacle_exponent.is_some_and(|p| p < 0.0) {
            return Err(f.invalid("env.reward_obstacle_exponent", "must not be negative"));
        }
        if e.urdf.as_os_str().is_empty() {
            return Err(f.invalid("env.urdf", "must name a URDF file"));
        }

        let a = &self.actor;
        f.at_least("actor.envs_per_actor", a.envs_per_actor as u64, 1)?;
        f.at_least(
            "actor.publish_batch_transitions",
            a.publish_batch_transitions as u64,
            1,
        )?;

        let rp = &self.replay;
        f.at_least("replay.capacity", rp.capacity, 1)?;
        if rp.min_size > rp.capacity {
            return Err(f.invalid(
                "replay.min_size",
                format!("{} exceeds replay.capacity {}", rp.min_size, rp.capacity),
            ));
        }
        if !(rp.priority_exponent >= 0.0) {
            return Err(f.invalid("replay.priority_exponent", "must not be negative"));
        }
        if !(0.0..=1.0).contains(&rp.importance_beta_start) {
            return Err(f.invalid("replay.importance_beta_start", "must lie in [0, 1]"));
        }
        if !(rp.samples_per_insert >= 0.0 && rp.samples_per_insert.is_finite()) {
            return Err(f.invalid(
                "replay.samples_per_insert",
                format!("must be 0 (off) or positive, got {}", rp.samples_per_insert),
            ));
        }
        if rp.samples_per_insert > 0.0 {
            let needed = rp.samples_per_insert.max(self.learner.batch_size as f64);
            if !(rp.samples_per_insert_error_buffer >= needed) {
                return Err(f.invalid(
                    "replay.samples_per_insert_error_buffer",
                    format!(
                        "must be at least max(samples_per_insert, learner.batch_size) = {needed}, \
                         got {}: a smaller buffer deadlocks the rate limiter",
                        rp.samples_per_insert_error_buffer
                    ),
                ));
            }
        }

        self.ppo.validate(origin)?;
        self.remote.validate(origin)?;
        let l = &self.learner;
        f.positive("learner.actor_lr", l.actor_lr)?;
        // The actor's schedules are SAC's and TD3's: PPO has its own rate and no average.
        let off_policy_only = |table: &str, why: &str| {
            if l.algorithm == super::AlgorithmKind::Ppo {
                Err(f.invalid(table, why))
            } else {
                Ok(())
            }
        };
        if let Some(a) = &l.actor_lr_anneal {
            off_policy_only(
                "learner.actor_lr_anneal",
                "PPO's rate is ppo.learning_rate; the anneal is SAC's and TD3's actor's",
            )?;
            a.validate(&Fields::new(origin, "learner.actor_lr_anneal."))?;
        }
        if let Some(a) = &l.actor_average {
            off_policy_only(
                "learner.actor_average",
                "PPO keeps no averaged actor; the average is SAC's and TD3's",
            )?;
            a.validate(&Fields::new(origin, "learner.actor_average."))?;
        }
        f.positive("learner.critic_lr", l.critic_lr)?;
        f.positive("learner.alpha_lr", l.alpha_lr)?;
        f.positive("learner.initial_alpha", l.initial_alpha)?;
        if !(l.gamma > 0.0 && l.gamma <= 1.0) {
            return Err(f.invalid(
                "learner.gamma",
                format!("must lie in (0, 1], got {}", l.gamma),
            ));
        }
        if !(l.tau > 0.0 && l.tau <= 1.0) {
            return Err(f.invalid("learner.tau", format!("must lie in (0, 1], got {}", l.tau)));
        }
        if !(l.reward_scale > 0.0 && l.reward_scale.is_finite()) {
            return Err(f.invalid(
                "learner.reward_scale",
                format!("must be a positive number, got {}", l.reward_scale),
            ));
        }
        f.at_least("learner.batch_size", l.batch_size as u64, 1)?;
        if let Some(lag) = &l.lagrangian {
            if l.algorithm == super::AlgorithmKind::Ppo {
                return Err(f.invalid(
                    "learner.lagrangian",
                    "PPO's constraint is [ppo.lagrangian]; [learner.lagrangian] is SAC's and TD3's",
                ));
            }
            lag.validate(&Fields::new(origin, "learner.lagrangian."))?;
        }
        if l.cost_critic && (l.lagrangian.is_none() || l.algorithm != super::AlgorithmKind::Sac) {
            return Err(f.invalid(
                "learner.cost_critic",
                "the cost critic is SAC-Lagrangian's: it needs learner.algorithm = \"sac\" and \
                 a [learner.lagrangian] table",
            ));
        }
        if l.batch_size > self.transport.max_batch {
            return Err(f.invalid(
                "learner.batch_size",
                format!(
                    "{} exceeds transport.max_batch {}",
                    l.batch_size, self.transport.max_batch
                ),
            ));
        }
        if l.batch_size as u64 > rp.capacity {
            return Err(f.invalid("learner.batch_size", "exceeds replay.capacity"));
        }
        f.at_least("learner.td3_policy_delay", l.td3_policy_delay as u64, 1)?;
        f.at_least("learner.publish_every_updates", l.publish_every_updates, 1)?;
        f.at_least(
            "learner.checkpoint_every_updates",
            l.checkpoint_every_updates,
            1,
        )?;
        f.at_least("learner.keep_checkpoints", l.keep_checkpoints as u64, 1)?;
        f.at_least("learner.threads", l.threads as u64, 1)?;

        let n = &self.nets;
        f.at_least("nets.history_len", n.history_len as u64, 1)?;
        f.at_least("nets.embed_dim", n.embed_dim as u64, 1)?;
        f.at_least("nets.lstm_hidden", n.lstm_hidden as u64, 1)?;
        if n.hidden.is_empty() || n.hidden.contains(&0) {
            return Err(f.invalid("nets.hidden", "must list at least one non-zero layer width"));
        }
        if !(n.log_std_min < n.log_std_max) {
            return Err(f.invalid("nets.log_std_max", "must exceed nets.log_std_min"));
        }

        let t = &self.transport;
        f.at_least(
            "transport.transitions_buffer",
            t.transitions_buffer as u64,
            1,
        )?;
        f.at_least("transport.episodes_buffer", t.episodes_buffer as u64, 1)?;
        f.at_least("transport.max_batch", t.max_batch as u64, 1)?;
        f.at_least(
            "transport.weights_initial_bytes",
            t.weights_initial_bytes,
            1,
        )?;
        f.at_least("transport.send_timeout_secs", t.send_timeout_secs, 1)?;
        f.at_least(
            "transport.cleanup_interval_secs",
            t.cleanup_interval_secs,
            1,
        )?;
        Ok(())
    }
}
