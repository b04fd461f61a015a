//! Learning is tested by learning: SAC on a small continuous-control task that a random or
//! broken learner cannot solve.

use alsac_common::config::{EncoderKind, LearnerConfig, NetsConfig};
use alsac_common::nets::candle::{Device, Tensor};
use alsac_common::rng::Rng;
use alsac_common::wire::OBS_DIM;
use alsac_learner::sac::{Sac, TrainBatch};

/// Move a point to a goal in 3-D: the point is obs[0..3], the goal obs[6..9]; an action moves
/// the point by 0.1 a; the reward is minus the distance; 25 steps per episode.
struct PointToGoal {
    rng: Rng,
    point: [f32; 3],
    goal: [f32; 3],
    step: u32,
}

const EPISODE: u32 = 25;

/// (s, a, r, s') as the test's plain replay buffer stores it.
type Stored = ([f32; OBS_DIM], [f32; 3], f32, [f32; OBS_DIM]);

impl PointToGoal {
    fn reset(&mut self) -> [f32; OBS_DIM] {
        for k in 0..3 {
            self.point[k] = self.rng.next_f64() as f32 * 2.0 - 1.0;
            self.goal[k] = self.rng.next_f64() as f32 * 2.0 - 1.0;
        }
        self.step = 0;
        self.obs()
    }
    fn obs(&self) -> [f32; OBS_DIM] {
        let mut o = [0.0; OBS_DIM];
        o[0..3].copy_from_slice(&self.point);
        o[6..9].copy_from_slice(&self.goal);
        o
    }
    fn step(&mut self, a: [f32; 3]) -> ([f32; OBS_DIM], f32, bool) {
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

fn evaluate(mut policy: impl FnMut(&[f32; OBS_DIM]) -> [f32; 3], episodes: usize) -> f32 {
    let mut env = PointToGoal {
        rng: Rng::new(99),
        point: [0.0; 3],
        goal: [0.0; 3],
        step: 0,
    };
    let mut total = 0.0;
    for _ in 0..episodes {
        let mut obs = env.reset();
        loop {
            let (next, r, done) = env.step(policy(&obs));
            total += r;
            obs = next;
            if done {
                break;
            }
        }
    }
    total / episodes as f32
}

/// Trains SAC from `seed` and returns the deterministic policy's mean return.
fn train_and_evaluate(seed: u64) -> (f32, f32) {
    let nets = NetsConfig {
        encoder: EncoderKind::Mlp,
        history_len: 1,
        hidden: vec![64, 64],
        ..NetsConfig::default()
    };
    let learner = LearnerConfig {
        actor_lr: 1e-3,
        critic_lr: 1e-3,
        alpha_lr: 1e-3,
        initial_alpha: 0.2,
        gamma: 0.95,
        batch_size: 64,
        ..LearnerConfig::default()
    };
    let mut sac = Sac::new(&learner, &nets, seed).expect("sac");
    let mut rng = Rng::new(3);
    let mut random = Rng::new(4);
    let random_return = evaluate(
        |_| [0, 1, 2].map(|_| random.next_f64() as f32 * 2.0 - 1.0),
        20,
    );

    // A plain replay buffer of (s, a, r, s'); windows of K + 1 = 2 states.
    let mut buffer: Vec<Stored> = Vec::new();
    let mut env = PointToGoal {
        rng: Rng::new(5),
        point: [0.0; 3],
        goal: [0.0; 3],
        step: 0,
    };
    let mut obs = env.reset();
    let b = 64;
    let (mut states, mut mask) = (vec![0.0f32; b * 2 * OBS_DIM], vec![1.0f32; b * 2]);
    let (mut actions, mut rewards) = (vec![0.0f32; b * 3], vec![0.0f32; b]);
    let (terminals, weights) = (vec![0.0f32; b], vec![1.0f32; b]);
    let device = Device::Cpu;
    for t in 0..4000 {
        let a = if t < 500 {
            [0, 1, 2].map(|_| rng.next_f64() as f32 * 2.0 - 1.0)
        } else {
            let s = Tensor::from_slice(&obs, (1, 1, OBS_DIM), &device).expect("s");
            let m =
                Tensor::ones((1, 1), alsac_common::nets::candle::DType::F32, &device).expect("m");
            let v = sac
                .explore(&s, &m)
                .expect("explore")
                .flatten_all()
                .expect("flat")
                .to_vec1::<f32>()
                .expect("v");
            [v[0], v[1], v[2]]
        };
        let (next, r, done) = env.step(a);
        buffer.push((obs, a, r, next));
        obs = if done { env.reset() } else { next };
        if t >= 500 {
            for i in 0..b {
                let (s, a, r, s2) = &buffer[rng.below(buffer.len() as u64) as usize];
                states[i * 2 * OBS_DIM..(i * 2 + 1) * OBS_DIM].copy_from_slice(s);
                states[(i * 2 + 1) * OBS_DIM..(i * 2 + 2) * OBS_DIM].copy_from_slice(s2);
                actions[i * 3..i * 3 + 3].copy_from_slice(a);
                rewards[i] = *r;
            }
            mask.fill(1.0);
            sac.update(&TrainBatch {
                batch_size: b,
                history_len: 1,
                states: &states,
                mask: &mask,
                actions: &actions,
                rewards: &rewards,
                terminals: &terminals,
                weights: &weights,
            })
            .expect("update");
        }
    }
    let learned_return = evaluate(
        |o| {
            let s = Tensor::from_slice(o, (1, 1, OBS_DIM), &device).expect("s");
            let m =
                Tensor::ones((1, 1), alsac_common::nets::candle::DType::F32, &device).expect("m");
            let v = sac
                .actor()
                .act(&s, &m)
                .expect("act")
                .flatten_all()
                .expect("flat")
                .to_vec1::<f32>()
                .expect("v");
            [v[0], v[1], v[2]]
        },
        20,
    );
    eprintln!(
        "random {random_return}, learned {learned_return}, alpha {}",
        sac.alpha().expect("alpha")
    );
    (random_return, learned_return)
}

#[test]
fn sac_learns_to_reach_the_goal_and_the_same_seed_learns_the_same() {
    let (random_return, learned_return) = train_and_evaluate(7);
    assert!(
        learned_return > 0.5 * random_return,
        "learned {learned_return} vs random {random_return}"
    );
    let (_, again) = train_and_evaluate(7);
    assert_eq!(
        learned_return.to_bits(),
        again.to_bits(),
        "a fixed seed gives a fixed result"
    );
}
