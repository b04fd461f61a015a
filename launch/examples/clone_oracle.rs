//! A research tool: can SAC's network hold a policy beyond the scripted line? Behaviour-clones
//! the oracle (the privileged 5-step planner of `actor::sim::baselines`) into SAC's actor (the
//! default config's MLP 512x256 on the `relative` observation), then runs DAgger (Ross et al.
//! 2011): the clone acts, the oracle labels every state the clone visits, the data set grows
//! and the clone is trained again. The result is written as a policy folder, so the same
//! `alsac eval --policy-dir DIR --episodes 50 --seed 900001` measures it on the evaluation
//! scenes. Training scenes come from seeds 700,000 and up (never the evaluation's).
//!
//! `cargo run --release -p alsac-launch --example clone_oracle -- OUT_DIR [WEIGHT] [EPISODES]
//! [ROUNDS] [EPOCHS]` (defaults 1.0, 20 episodes per round, 4 rounds, 30 epochs).

use std::path::PathBuf;

use alsac_actor::sim::baselines::{Baseline, Controller, OracleOptions};
use alsac_actor::sim::{PandaEnv, RobotModel};
use alsac_common::config::{EncoderKind, RunConfig};
use alsac_common::nets::adam::Adam;
use alsac_common::nets::candle::{DType, Device, Tensor};
use alsac_common::nets::candle_nn::{VarBuilder, VarMap};
use alsac_common::nets::{export_safetensors, init_seeded, GaussianPolicy};
use alsac_common::rng::Rng;
use alsac_common::wire::{ActorId, EnvId, ACTION_DIM, OBS_DIM};
use anyhow::{bail, Context, Result};

/// The clone's action for one observation (the MLP reads only the window's last state).
fn clone_action(policy: &GaussianPolicy, k: usize, obs: &[f32; OBS_DIM]) -> Result<[f32; 3]> {
    let dev = Device::Cpu;
    let mut window = vec![0.0f32; k * OBS_DIM];
    window[(k - 1) * OBS_DIM..].copy_from_slice(obs);
    let mut mask = vec![0.0f32; k];
    mask[k - 1] = 1.0;
    let s = Tensor::from_vec(window, (1, k, OBS_DIM), &dev)?;
    let m = Tensor::from_vec(mask, (1, k), &dev)?;
    let a: Vec<f32> = policy.act(&s, &m)?.flatten_all()?.to_vec1()?;
    Ok([a[0], a[1], a[2]])
}

/// Trains the policy's deterministic action tanh(mean) towards the labels (squared error),
/// `epochs` passes of shuffled minibatches of 256; returns the last epoch's mean loss.
fn fit(
    policy: &GaussianPolicy,
    opt: &mut Adam,
    k: usize,
    obs: &[[f32; OBS_DIM]],
    labels: &[[f32; 3]],
    epochs: usize,
    rng: &mut Rng,
) -> Result<f32> {
    let dev = Device::Cpu;
    let n = obs.len();
    let mut order: Vec<usize> = (0..n).collect();
    let mut last = 0.0;
    for _ in 0..epochs {
        for i in (1..n).rev() {
            order.swap(i, rng.below(i as u64 + 1) as usize);
        }
        let (mut sum, mut batches) = (0.0f32, 0);
        for chunk in order.chunks(256) {
            let b = chunk.len();
            let mut s = vec![0.0f32; b * k * OBS_DIM];
            let mut m = vec![0.0f32; b * k];
            let mut y = Vec::with_capacity(b * ACTION_DIM);
            for (row, &j) in chunk.iter().enumerate() {
                s[(row * k + k - 1) * OBS_DIM..(row * k + k) * OBS_DIM].copy_from_slice(&obs[j]);
                m[row * k + k - 1] = 1.0;
                y.extend(labels[j]);
            }
            let s = Tensor::from_vec(s, (b, k, OBS_DIM), &dev)?;
            let m = Tensor::from_vec(m, (b, k), &dev)?;
            let y = Tensor::from_vec(y, (b, ACTION_DIM), &dev)?;
            let loss = (policy.act(&s, &m)? - y)?.sqr()?.mean_all()?;
            sum += loss.to_scalar::<f32>()?;
            batches += 1;
            opt.step(&loss.backward()?)?;
        }
        last = sum / batches.max(1) as f32;
    }
    Ok(last)
}

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let out = PathBuf::from(
        args.get(1)
            .context("usage: clone_oracle OUT_DIR [WEIGHT] [EPISODES] [ROUNDS] [EPOCHS]")?,
    );
    let weight: f32 = args.get(2).map_or(Ok(1.0), |s| s.parse())?;
    let episodes: usize = args.get(3).map_or(Ok(20), |s| s.parse())?;
    let rounds: usize = args.get(4).map_or(Ok(4), |s| s.parse())?;
    let epochs: usize = args.get(5).map_or(Ok(30), |s| s.parse())?;

    let config = RunConfig::embedded();
    if config.nets.encoder != EncoderKind::Mlp {
        bail!(
            "the clone is SAC's MLP actor; the embedded config names {:?}",
            config.nets.encoder
        );
    }
    let k = config.nets.history_len as usize;
    let urdf = alsac_launch::tools::resolve_asset(&config.env.urdf)?;
    let model = RobotModel::from_file(&urdf)?;
    let mut env = PandaEnv::new(&config.env, &model, 700_000, ActorId(0), EnvId(0))?;
    let mut oracle = Controller::new(
        Baseline::Oracle(OracleOptions {
            collision_weight: weight,
            ..OracleOptions::default()
        }),
        &env,
        &model,
        1,
    )?;
    let vars = VarMap::new();
    let policy = GaussianPolicy::new(
        &config.nets,
        VarBuilder::from_varmap(&vars, DType::F32, &Device::Cpu),
    )?;
    init_seeded(&vars, 11)?;
    let mut opt = Adam::new(&vars, 1e-3)?;
    let mut rng = Rng::new(5);
    let (mut data_obs, mut data_act): (Vec<[f32; OBS_DIM]>, Vec<[f32; 3]>) = (vec![], vec![]);
    let mut scene = 0u64;
    println!("round,actor,episodes,success,safety,dataset,fit_loss");
    for round in 0..=rounds {
        // Round 0: the oracle acts; later rounds: the clone acts, the oracle labels.
        let (mut success, mut safety) = (0.0f64, 0.0f64);
        for _ in 0..episodes {
            env.reseed(700_000 + scene);
            scene += 1;
            let mut obs = [0.0f32; OBS_DIM];
            env.reset(&mut obs);
            loop {
                let label = oracle.act(&env)?;
                data_obs.push(obs);
                data_act.push(label.map(|a| a.clamp(-0.999, 0.999)));
                let action = if round == 0 {
                    label
                } else {
                    clone_action(&policy, k, &obs)?
                };
                let o = env.step(action, &mut obs)?;
                if o.done() {
                    let s = env.summary();
                    success += f64::from(s.success_rate);
                    safety += f64::from(s.safety_rate);
                    break;
                }
            }
        }
        let loss = fit(&policy, &mut opt, k, &data_obs, &data_act, epochs, &mut rng)?;
        println!(
            "{round},{},{episodes},{:.3},{:.3},{},{loss:.4}",
            if round == 0 { "oracle" } else { "clone" },
            success / episodes as f64,
            safety / episodes as f64,
            data_obs.len()
        );
    }

    std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
    std::fs::write(out.join("actor.safetensors"), export_safetensors(&vars)?)?;
    std::fs::write(out.join("config.toml"), config.to_toml_string()?)?;
    let manifest = alsac_launch::eval::PolicyManifest {
        algo: "sac".into(),
        env: "env1".into(),
        updates: 0,
        trained_by: format!(
            "clone_oracle {} {weight} {episodes} {rounds} {epochs} (behaviour cloning + DAgger of oracle:{weight})",
            out.display()
        ),
        config: "config.toml".into(),
        actor: "actor.safetensors".into(),
        averaged: false,
    };
    std::fs::write(
        out.join(alsac_launch::eval::POLICY_MANIFEST),
        toml::to_string_pretty(&manifest)?,
    )?;
    println!("clone written to {}", out.display());
    Ok(())
}
