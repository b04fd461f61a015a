//! The oracle's first actions as 28 choices, shared by the research tools
//! `clone_oracle_choice` and `oracle_information`: choice 0 steers at the target's next
//! position (computed from the `relative` observation: the target's offset plus its velocity
//! over one control period), choices 1-27 are the points of {-1, 0, 1}^3.

use alsac_common::wire::OBS_DIM;

/// How many choices.
pub const CHOICES: usize = 28;

/// Steering at the target's next position, from the `relative` observation.
pub fn steer_of(obs: &[f32; OBS_DIM], period: f32, scale: f32) -> [f32; 3] {
    [0, 1, 2].map(|k| ((obs[6 + k] + obs[9 + k] * period) / scale).clamp(-1.0, 1.0))
}

/// The grid point of choice `c` (1-27).
pub fn grid_action(c: usize) -> [f32; 3] {
    let g = c - 1;
    [g / 9, (g / 3) % 3, g % 3].map(|v| v as f32 - 1.0)
}

/// The action of choice `c` for the relative observation `obs`.
pub fn action_of(c: usize, obs: &[f32; OBS_DIM], period: f32, scale: f32) -> [f32; 3] {
    if c == 0 {
        steer_of(obs, period, scale)
    } else {
        grid_action(c)
    }
}

/// The choice an action is: 0 when it equals the steering action `steer`, else the nearest
/// point of {-1, 0, 1}^3.
pub fn choice_of(action: [f32; 3], steer: [f32; 3]) -> usize {
    if (0..3).all(|k| (steer[k] - action[k]).abs() < 1e-4) {
        return 0;
    }
    let idx = |v: f32| (v.round().clamp(-1.0, 1.0) + 1.0) as usize;
    1 + idx(action[0]) * 9 + idx(action[1]) * 3 + idx(action[2])
}
