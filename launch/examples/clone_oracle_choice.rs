//! A research tool, the companion of `clone_oracle`: the oracle's decision as a choice, not a
//! regression. The oracle picks one of 28 first actions (steer at the target's next position,
//! or one of the 27 points of {-1, 0, 1}^3); a squared-error clone averages them, and an
//! average of "dodge left" and "dodge right" is "go straight". Here an MLP (30 -> 512 -> 256 ->
//! 28, the size of SAC's actor) classifies the observation into those 28 choices (cross
//! entropy), and acts with the chosen one (steering computed from the `relative` observation:
//! the target's offset plus its velocity over one control period). DAgger as in
//! `clone_oracle`; at the end the clone runs on the evaluation scenes of `alsac eval --seed
//! 900001`, so its success and safety compare with the table in RESULTS.md.
//!
//! `cargo run --release -p alsac-launch --example clone_oracle_choice -- [WEIGHT] [EPISODES]
//! [ROUNDS] [EPOCHS] [EVAL_EPISODES]` (defaults 1.0, 30, 4, 30, 50).

use alsac_actor::sim::baselines::{Baseline, Controller, OracleOptions};
use alsac_actor::sim::{PandaEnv, RobotModel};
use alsac_common::config::{ObservationKind, RunConfig};
use alsac_common::nets::adam::Adam;
use alsac_common::nets::candle::{DType, Device, Module, Tensor, D};
use alsac_common::nets::candle_nn::{loss, VarBuilder, VarMap};
use alsac_common::nets::{init_seeded, Mlp};
use alsac_common::rng::Rng;
use alsac_common::wire::{ActorId, EnvId, OBS_DIM};
use anyhow::{bail, Context, Result};

#[path = "shared/choices.rs"]
mod choices;
use choices::{action_of, choice_of, steer_of, CHOICES};

fn choose(net: &Mlp, obs: &[f32; OBS_DIM]) -> Result<usize> {
    let x = Tensor::from_slice(obs, (1, OBS_DIM), &Device::Cpu)?;
    Ok(net.forward(&x)?.argmax(D::Minus1)?.to_vec1::<u32>()?[0] as usize)
}

fn fit(
    net: &Mlp,
    opt: &mut Adam,
    obs: &[[f32; OBS_DIM]],
    labels: &[u32],
    epochs: usize,
    rng: &mut Rng,
) -> Result<(f32, f32)> {
    let dev = Device::Cpu;
    let n = obs.len();
    let mut order: Vec<usize> = (0..n).collect();
    let (mut last, mut acc) = (0.0, 0.0);
    for _ in 0..epochs {
        for i in (1..n).rev() {
            order.swap(i, rng.below(i as u64 + 1) as usize);
        }
        let (mut sum, mut right, mut batches) = (0.0f32, 0usize, 0);
        for chunk in order.chunks(256) {
            let x: Vec<f32> = chunk.iter().flat_map(|&j| obs[j]).collect();
            let y: Vec<u32> = chunk.iter().map(|&j| labels[j]).collect();
            let x = Tensor::from_vec(x, (chunk.len(), OBS_DIM), &dev)?;
            let y = Tensor::from_vec(y, chunk.len(), &dev)?;
            let logits = net.forward(&x)?;
            let l = loss::cross_entropy(&logits, &y)?;
            right += logits
                .argmax(D::Minus1)?
                .eq(&y)?
                .to_dtype(DType::F32)?
                .sum_all()?
                .to_scalar::<f32>()? as usize;
            sum += l.to_scalar::<f32>()?;
            batches += 1;
            opt.step(&l.backward()?)?;
        }
        last = sum / batches.max(1) as f32;
        acc = right as f32 / n.max(1) as f32;
    }
    Ok((last, acc))
}

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let weight: f32 = args.get(1).map_or(Ok(1.0), |s| s.parse())?;
    let episodes: usize = args.get(2).map_or(Ok(30), |s| s.parse())?;
    let rounds: usize = args.get(3).map_or(Ok(4), |s| s.parse())?;
    let epochs: usize = args.get(4).map_or(Ok(30), |s| s.parse())?;
    let eval_episodes: u64 = args.get(5).map_or(Ok(50), |s| s.parse())?;

    let config = RunConfig::embedded();
    if config.env.observation != ObservationKind::Relative {
        bail!("the choice clone reads the `relative` observation");
    }
    let period = config.env.physics_dt_secs * config.env.substeps as f32;
    let scale = config.env.action_scale_m;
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
    let net = Mlp::new(
        OBS_DIM,
        &[512, 256, CHOICES],
        false,
        VarBuilder::from_varmap(&vars, DType::F32, &Device::Cpu),
    )?;
    init_seeded(&vars, 11)?;
    let mut opt = Adam::new(&vars, 1e-3)?;
    let mut rng = Rng::new(5);
    let (mut data_obs, mut data_y): (Vec<[f32; OBS_DIM]>, Vec<u32>) = (vec![], vec![]);
    let mut scene = 0u64;
    println!("round,actor,episodes,success,safety,dataset,steer_share,fit_loss,fit_accuracy");
    for round in 0..=rounds {
        let (mut success, mut safety) = (0.0f64, 0.0f64);
        for _ in 0..episodes {
            env.reseed(700_000 + scene);
            scene += 1;
            let mut obs = [0.0f32; OBS_DIM];
            env.reset(&mut obs);
            loop {
                let label = choice_of(oracle.act(&env)?, steer_of(&obs, period, scale)) as u32;
                data_obs.push(obs);
                data_y.push(label);
                let c = if round == 0 {
                    label as usize
                } else {
                    choose(&net, &obs)?
                };
                let o = env.step(action_of(c, &obs, period, scale), &mut obs)?;
                if o.done() {
                    let s = env.summary();
                    success += f64::from(s.success_rate);
                    safety += f64::from(s.safety_rate);
                    break;
                }
            }
        }
        let (l, acc) = fit(&net, &mut opt, &data_obs, &data_y, epochs, &mut rng)?;
        let steer = data_y.iter().filter(|y| **y == 0).count() as f64 / data_y.len() as f64;
        println!(
            "{round},{},{episodes},{:.3},{:.3},{},{steer:.3},{l:.4},{acc:.3}",
            if round == 0 { "oracle" } else { "clone" },
            success / episodes as f64,
            safety / episodes as f64,
            data_y.len()
        );
    }
    // The evaluation scenes of `alsac eval --seed 900001`.
    let (mut success, mut safety) = (0.0f64, 0.0f64);
    for i in 0..eval_episodes {
        env.reseed(alsac_launch::eval::episode_seed(900_001, i));
        let mut obs = [0.0f32; OBS_DIM];
        env.reset(&mut obs);
        loop {
            let c = choose(&net, &obs).context("the clone")?;
            if env
                .step(action_of(c, &obs, period, scale), &mut obs)?
                .done()
            {
                let s = env.summary();
                success += f64::from(s.success_rate);
                safety += f64::from(s.safety_rate);
                break;
            }
        }
    }
    println!(
        "eval,clone,{eval_episodes},{:.3},{:.3}",
        success / eval_episodes as f64,
        safety / eval_episodes as f64
    );
    Ok(())
}
