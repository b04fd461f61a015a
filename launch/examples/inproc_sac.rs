//! A research tool: SAC on the Panda task in one process (VecEnv, a plain uniform replay of
//! K+1 windows, the learner's `Algorithm`, one update per env step), to tell the algorithm's
//! behaviour on the task from the distributed system's. Not the system: `alsac train` is.
//!
//! `cargo run --release --example inproc_sac -- CONFIG.toml ENV_STEPS SEED`

use alsac_actor::sim::{RobotModel, VecEnv};
use alsac_common::config::RunConfig;
use alsac_common::nets::candle::{Device, Tensor};
use alsac_common::rng::Rng;
use alsac_common::wire::{ActorId, ACTION_DIM, OBS_DIM};
use alsac_learner::algorithm::TrainBatch;
use alsac_learner::build;
use anyhow::{Context, Result};

/// `OBS=relative`: target and obstacle positions as offsets from the end effector (the same
/// information, linearly re-expressed).
fn transform(o: &mut [f32]) {
    if std::env::var("OBS").as_deref() == Ok("relative") {
        for s in [6usize, 12, 18, 24] {
            for k in 0..3 {
                o[s + k] -= o[k];
            }
        }
    }
}

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let config = RunConfig::from_toml_file(std::path::Path::new(
        args.get(1).context("usage: CONFIG ENV_STEPS SEED")?,
    ))?;
    let steps: usize = args.get(2).map_or(Ok(30_000), |s| s.parse())?;
    let seed: u64 = args.get(3).map_or(Ok(1), |s| s.parse())?;
    let k = config.nets.history_len as usize;
    let e = 8usize;
    let b = config.learner.batch_size as usize;
    let warmup = 5000usize;
    let model = RobotModel::from_file(&config.env.urdf)?;
    let mut envs = VecEnv::new(&config.env, &model, e, seed, ActorId(0))?;
    let mut algo =
        build(&config.learner, &config.nets, seed).map_err(|e| anyhow::anyhow!("{e}"))?;
    let mut rng = Rng::new(seed ^ 77);
    let width = (k + 1) * OBS_DIM;
    // Per env: its episode's observations so far.
    let mut hist: Vec<Vec<[f32; OBS_DIM]>> = (0..e)
        .map(|i| {
            let mut o = [0.0; OBS_DIM];
            o.copy_from_slice(&envs.obs[i * OBS_DIM..(i + 1) * OBS_DIM]);
            transform(&mut o);
            vec![o]
        })
        .collect();
    let (mut rs, mut rm, mut ra, mut rr, mut rt) = (vec![], vec![], vec![], vec![], vec![]);
    let (mut states, mut mask) = (vec![0.0f32; b * width], vec![0.0f32; b * (k + 1)]);
    let (mut actions, mut rewards, mut terms) =
        (vec![0.0f32; b * 3], vec![0.0f32; b], vec![0.0f32; b]);
    let weights = vec![1.0f32; b];
    let window = |h: &[[f32; OBS_DIM]], n: usize, s: &mut [f32], m: &mut [f32]| {
        s.fill(0.0);
        m.fill(0.0);
        let c = h.len().min(n);
        for (j, o) in h[h.len() - c..].iter().enumerate() {
            let slot = n - c + j;
            s[slot * OBS_DIM..(slot + 1) * OBS_DIM].copy_from_slice(o);
            m[slot] = 1.0;
        }
    };
    let mut done_eps: Vec<(f32, f32, f64)> = Vec::new();
    let mut t = 0usize;
    let start = std::time::Instant::now();
    let (mut ws, mut wm) = (vec![0.0f32; width], vec![0.0f32; k + 1]);
    let mut act = vec![0.0f32; e * ACTION_DIM];
    while t < steps {
        if t < warmup {
            for a in act.iter_mut() {
                *a = rng.next_f64() as f32 * 2.0 - 1.0;
            }
        } else {
            let (mut s, mut m) = (vec![0.0f32; e * k * OBS_DIM], vec![0.0f32; e * k]);
            for i in 0..e {
                window(
                    &hist[i],
                    k,
                    &mut s[i * k * OBS_DIM..(i + 1) * k * OBS_DIM],
                    &mut m[i * k..(i + 1) * k],
                );
            }
            let dev = Device::Cpu;
            let st = Tensor::from_vec(s, (e, k, OBS_DIM), &dev)?;
            let mt = Tensor::from_vec(m, (e, k), &dev)?;
            let a = algo.explore(&st, &mt).map_err(|e| anyhow::anyhow!("{e}"))?;
            act.copy_from_slice(&a.flatten_all()?.to_vec1::<f32>()?);
        }
        envs.step(&act)?;
        for i in 0..e {
            let mut next = [0.0; OBS_DIM];
            next.copy_from_slice(&envs.next_obs[i * OBS_DIM..(i + 1) * OBS_DIM]);
            transform(&mut next);
            hist[i].push(next);
            window(&hist[i], k + 1, &mut ws, &mut wm);
            rs.extend_from_slice(&ws);
            rm.extend_from_slice(&wm);
            ra.extend_from_slice(&act[i * 3..i * 3 + 3]);
            let o = envs.outcomes[i];
            rr.push(o.reward * config.learner.reward_scale as f32);
            rt.push(f32::from(u8::from(o.terminal)));
            if let Some(s) = envs.finished[i] {
                done_eps.push((s.success_rate, s.safety_rate, s.episode_return));
                let mut o0 = [0.0; OBS_DIM];
                o0.copy_from_slice(&envs.obs[i * OBS_DIM..(i + 1) * OBS_DIM]);
                transform(&mut o0);
                hist[i] = vec![o0];
            }
        }
        for _ in 0..e {
            t += 1;
            if t >= warmup {
                let n = rr.len() as u64;
                for j in 0..b {
                    let x = rng.below(n) as usize;
                    states[j * width..(j + 1) * width]
                        .copy_from_slice(&rs[x * width..(x + 1) * width]);
                    mask[j * (k + 1)..(j + 1) * (k + 1)]
                        .copy_from_slice(&rm[x * (k + 1)..(x + 1) * (k + 1)]);
                    actions[j * 3..j * 3 + 3].copy_from_slice(&ra[x * 3..x * 3 + 3]);
                    rewards[j] = rr[x];
                    terms[j] = rt[x];
                }
                algo.update(&TrainBatch {
                    batch_size: b,
                    history_len: k,
                    states: &states,
                    mask: &mask,
                    actions: &actions,
                    rewards: &rewards,
                    terminals: &terms,
                    weights: &weights,
                    cost: None,
                })
                .map_err(|e| anyhow::anyhow!("{e}"))?;
            }
        }
        if t % 5000 < e && done_eps.len() >= 40 {
            let last = &done_eps[done_eps.len() - 40..];
            let n = last.len() as f32;
            println!(
                "t {t} ({:.0} s): episodes {} last 40: success {:.3} safety {:.3} return {:.1}",
                start.elapsed().as_secs_f64(),
                done_eps.len(),
                last.iter().map(|x| x.0).sum::<f32>() / n,
                last.iter().map(|x| x.1).sum::<f32>() / n,
                last.iter().map(|x| x.2).sum::<f64>() / n as f64
            );
        }
    }
    Ok(())
}
