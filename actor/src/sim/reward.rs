//! The reward of one step (SPEC section 2, eq. 11-14, and our additive preset), a pure
//! function of the distances, so that tests and tools compute it without an env.

use alsac_common::config::{RewardWeights, TaskConfig};

/// The reward of one step under `cfg`'s preset and overrides, given the distances.
pub fn reward(cfg: &TaskConfig, d_t: f32, d_prev: f32, d_o: f32) -> f32 {
    reward_with(
        &cfg.reward_weights(),
        cfg.delta_m(),
        cfg.collision_distance_m,
        d_t,
        d_prev,
        d_o,
    )
}

/// The reward of one step (SPEC section 2), given the distances: the paper's branches, or
/// every term added (`RewardWeights::additive`).
pub fn reward_with(
    w: &RewardWeights,
    delta_m: f32,
    collision_m: f32,
    d_t: f32,
    d_prev: f32,
    d_o: f32,
) -> f32 {
    let goal = d_t < delta_m;
    let collided = d_o < collision_m;
    let measure = |d: f32| {
        if w.distance_outside_goal {
            (d - delta_m).max(0.0)
        } else {
            d
        }
    };
    let shaped = || {
        w.distance * measure(d_t)
            + w.progress * (measure(d_prev) - measure(d_t))
            + w.obstacle * (1.0 / (1.0 + d_o)).powf(w.obstacle_exponent)
    };
    if w.additive {
        shaped() + if goal { w.goal } else { 0.0 } + if collided { w.collision } else { 0.0 }
    } else if goal {
        w.goal
    } else if collided {
        w.collision
    } else {
        shaped()
    }
}
