//! What the learner tests share: the small task the learning tests learn (here), the engine
//! tests' batches and comparisons (`engines`).
#![allow(dead_code)]

pub mod engines;

use alsac_common::rng::Rng;
use alsac_common::wire::OBS_DIM;

/// Move a point to a goal in 3-D: the point is obs[0..3] (the first entity token), the goal
/// obs[6..9] (the second), so attention must relate two tokens; an action moves the point by
/// 0.1 a; the reward is minus the distance; 25 steps per episode.
pub struct PointToGoal {
    rng: Rng,
    point: [f32; 3],
    goal: [f32; 3],
    step: u32,
}

pub const EPISODE: u32 = 25;

impl PointToGoal {
    pub fn new(seed: u64) -> Self {
        Self {
            rng: Rng::new(seed),
            point: [0.0; 3],
            goal: [0.0; 3],
            step: 0,
        }
    }
    pub fn reset(&mut self) -> [f32; OBS_DIM] {
        for k in 0..3 {
            self.point[k] = self.rng.next_f64() as f32 * 2.0 - 1.0;
            self.goal[k] = self.rng.next_f64() as f32 * 2.0 - 1.0;
        }
        self.step = 0;
        self.obs()
    }
    pub fn obs(&self) -> [f32; OBS_DIM] {
        let mut o = [0.0; OBS_DIM];
        o[0..3].copy_from_slice(&self.point);
        o[6..9].copy_from_slice(&self.goal);
        o
    }
    pub fn step(&mut self, a: [f32; 3]) -> ([f32; OBS_DIM], f32, bool) {
        for (p, a) in self.point.iter_mut().zip(a) {
            *p += 0.1 * a.clamp(-1.0, 1.0);
        }
        self.step += 1;
        let d = (0..3)
            .map(|k| (self.point[k] - self.goal[k]).powi(2))
            .sum::<f32>()
            .sqrt();
        (self.obs(), -d, self.step >= EPISODE)
    }
}

/// The last `k` states of an episode as a window with its mask (zero padding before the start).
pub fn window(history: &[[f32; OBS_DIM]], k: usize, states: &mut [f32], mask: &mut [f32]) {
    states.fill(0.0);
    mask.fill(0.0);
    let n = history.len().min(k);
    for (j, s) in history[history.len() - n..].iter().enumerate() {
        let slot = k - n + j;
        states[slot * OBS_DIM..(slot + 1) * OBS_DIM].copy_from_slice(s);
        mask[slot] = 1.0;
    }
}

/// The mean return of `policy` (given each episode's history of states) over `episodes`
/// episodes of a fixed evaluation seed.
pub fn evaluate(mut policy: impl FnMut(&[[f32; OBS_DIM]]) -> [f32; 3], episodes: usize) -> f32 {
    let mut env = PointToGoal::new(99);
    let mut total = 0.0;
    for _ in 0..episodes {
        let mut history = vec![env.reset()];
        loop {
            let (next, r, done) = env.step(policy(&history));
            total += r;
            history.push(next);
            if done {
                break;
            }
        }
    }
    total / episodes as f32
}
