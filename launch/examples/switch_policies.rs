//! A research tool: do the two places PPO reaches (the tracking basin, about 96% / 70%, and
//! the Lagrangian's safe basin, about 75% / 85%) hold complementary behaviour? Runs a
//! composite of two trained runs on the evaluation scenes: the safe policy acts while an
//! obstacle is near the hand, the tracking policy everywhere else. "Near" is read from the
//! observation alone (each obstacle's offset from the end effector less its radius, looked
//! `HORIZON` seconds ahead at the current relative velocity), so the composite is a function
//! of what one network sees and could be distilled into one. One row per clearance threshold;
//! a threshold of 0 is the tracking policy alone whenever nothing touches the hand, a large one
//! the safe policy alone.
//!
//! `cargo run --release -p alsac-launch --example switch_policies -- TRACK_RUN SAFE_RUN
//! [THRESHOLDS, comma-separated m] [HORIZON s] [EPISODES] [SEED]` (defaults
//! 0,0.05,0.1,0.15,0.2,0.3,10, 0, 50 episodes, seed 900001: the evaluation scenes).

use std::path::{Path, PathBuf};

use alsac_actor::sim::{PandaEnv, RobotModel};
use alsac_common::config::RunConfig;
use alsac_common::nets::candle::{Device, Tensor};
use alsac_common::nets::candle_nn::VarMap;
use alsac_common::nets::{import_safetensors, ActingPolicy};
use alsac_common::wire::{ActorId, EnvId, OBS_DIM};
use alsac_launch::eval::{episode_seed, load_trained, PolicySource};
use anyhow::{bail, Context, Result};

/// One run's deterministic policy (the newest checkpoint) and its config.
struct Loaded {
    policy: ActingPolicy,
    config: RunConfig,
}

/// The window the policy reads: `history_len` states, the newest (the only one an MLP reads)
/// last.
fn window(k: usize, obs: &[f32; OBS_DIM]) -> (Vec<f32>, Vec<f32>) {
    let mut w = vec![0.0f32; k * OBS_DIM];
    w[(k - 1) * OBS_DIM..].copy_from_slice(obs);
    let mut m = vec![0.0f32; k];
    m[k - 1] = 1.0;
    (w, m)
}

fn load(run: &Path) -> Result<Loaded> {
    let trained = load_trained(&PolicySource::Run(run.to_path_buf()), false)?
        .with_context(|| format!("{}: not a trained run", run.display()))?;
    let config = trained.config;
    if config.nets.encoder != alsac_common::config::EncoderKind::Mlp {
        bail!(
            "{}: an MLP policy is needed (it reads the newest state only)",
            run.display()
        );
    }
    let varmap = VarMap::new();
    let policy = ActingPolicy::new(config.learner.algorithm, 0.0, &config.nets, &varmap)?;
    import_safetensors(&varmap, &trained.weights)
        .with_context(|| format!("{}", trained.origin.display()))?;
    Ok(Loaded { policy, config })
}

fn act(l: &Loaded, obs: &[f32; OBS_DIM]) -> Result<[f32; 3]> {
    let dev = Device::Cpu;
    let k = l.config.nets.history_len as usize;
    let (w, m) = window(k, obs);
    let s = Tensor::from_vec(w, (1, k, OBS_DIM), &dev)?;
    let m = Tensor::from_vec(m, (1, k), &dev)?;
    let policy = &l.policy;
    let a: Vec<f32> = policy.act(&s, &m)?.flatten_all()?.to_vec1()?;
    Ok([a[0], a[1], a[2]])
}

/// The smallest clearance between the end effector and an obstacle's surface over the next
/// `horizon` seconds at the current relative velocity (`relative` observation: obstacle
/// positions are offsets from the end effector; velocities are in the world frame).
fn clearance(obs: &[f32; OBS_DIM], radii: &[f32], horizon: f32) -> f32 {
    let ee_vel = [obs[3], obs[4], obs[5]];
    let mut best = f32::INFINITY;
    for (i, r) in radii.iter().enumerate() {
        let b = 12 + 6 * i;
        let p = [obs[b], obs[b + 1], obs[b + 2]];
        let v = [
            obs[b + 3] - ee_vel[0],
            obs[b + 4] - ee_vel[1],
            obs[b + 5] - ee_vel[2],
        ];
        let vv: f32 = v.iter().map(|x| x * x).sum();
        let pv: f32 = p.iter().zip(&v).map(|(a, b)| a * b).sum();
        // The closest approach of p + v t for t in [0, horizon].
        let t = if vv > 0.0 {
            (-pv / vv).clamp(0.0, horizon)
        } else {
            0.0
        };
        let d = (0..3)
            .map(|k| (p[k] + v[k] * t).powi(2))
            .sum::<f32>()
            .sqrt()
            - r;
        best = best.min(d);
    }
    best
}

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let usage =
        "usage: switch_policies TRACK_RUN SAFE_RUN [THRESHOLDS] [HORIZON] [EPISODES] [SEED]";
    let track = load(&PathBuf::from(args.get(1).context(usage)?))?;
    let safe = load(&PathBuf::from(args.get(2).context(usage)?))?;
    let thresholds: Vec<f32> = args
        .get(3)
        .map_or("0,0.05,0.1,0.15,0.2,0.3,10", String::as_str)
        .split(',')
        .map(str::parse)
        .collect::<Result<_, _>>()
        .context("THRESHOLDS")?;
    let horizon: f32 = args.get(4).map_or(Ok(0.0), |s| s.parse())?;
    let episodes: u64 = args.get(5).map_or(Ok(50), |s| s.parse())?;
    let seed: u64 = args.get(6).map_or(Ok(900_001), |s| s.parse())?;

    let env_cfg = &safe.config.env;
    if env_cfg.observation != alsac_common::config::ObservationKind::Relative
        || track.config.env.observation != env_cfg.observation
    {
        bail!("both runs must use the relative observation");
    }
    let urdf = alsac_launch::tools::resolve_asset(&env_cfg.urdf)?;
    let model = RobotModel::from_file(&urdf)?;
    let radii = env_cfg.obstacle_radii_m;
    println!("threshold_m,horizon_s,success,safety,safe_share");
    for th in thresholds {
        let mut env = PandaEnv::new(env_cfg, &model, 0, ActorId(0), EnvId(0))?;
        let (mut success, mut safety, mut safe_steps, mut steps) = (0.0f64, 0.0f64, 0u64, 0u64);
        let mut obs = [0.0f32; OBS_DIM];
        for i in 0..episodes {
            env.reseed(episode_seed(seed, i));
            env.reset(&mut obs);
            loop {
                let near = clearance(&obs, &radii, horizon) < th;
                safe_steps += u64::from(near);
                steps += 1;
                let a = act(if near { &safe } else { &track }, &obs)?;
                if env.step(a, &mut obs)?.done() {
                    let s = env.summary();
                    success += f64::from(s.success_rate);
                    safety += f64::from(s.safety_rate);
                    break;
                }
            }
        }
        let n = episodes as f64;
        println!(
            "{th},{horizon},{:.4},{:.4},{:.3}",
            success / n,
            safety / n,
            safe_steps as f64 / steps.max(1) as f64
        );
    }
    Ok(())
}
