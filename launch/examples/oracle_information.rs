//! A research tool: is the oracle's decision a function of what the policy observes, and if
//! not, what is missing? The choice clone (`clone_oracle_choice`) fits only 74% of the
//! oracle's choices on its own data. Either the oracle's choices are near-ties (any of several
//! first actions scores alike, so the label is noise), or they depend on what the `relative`
//! observation does not carry: the arm's posture, which the planner simulates.
//!
//! This tool records the oracle on training scenes (its own action, or with probability
//! EPSILON a random one of the 28 choices, so that the states cover more than its own path),
//! and at every state the score of each of the 28 first actions (steer, or a point of
//! {-1, 0, 1}^3; the best of a choice's candidates). Then it fits the same classifier
//! (in -> 512 -> 256 -> 28, cross entropy) on three inputs: the observation (30 floats); the
//! observation and the 7 joint angles; and those and the wrist and hand bodies' positions from
//! the tool centre point (9 more). Every fifth episode is held out. For each it prints the
//! accuracy on the fitted and the held-out states, the held-out share of choices within 0.05
//! of the best score ("tolerant": a near-tie counts as right), and the held-out mean regret
//! (best score minus the chosen choice's). Inputs are standardised with the fitted states'
//! mean and spread. Each input set is fitted twice: to the oracle's choice (cross entropy),
//! and to every choice's score less the best (squared error, acting on the highest predicted
//! score, which a near-tie does not make noisy), and each fit then acts on the evaluation
//! scenes of `alsac eval --seed 900001` (50 episodes), so that its success and safety compare
//! with RESULTS.md.
//!
//! `cargo run --release -p alsac-launch --example oracle_information -- [WEIGHT] [EPISODES]
//! [EPSILON] [EPOCHS] [EVAL_EPISODES]` (defaults 1.0, 60, 0.3, 100, 50).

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
use choices::{action_of, choice_of, grid_action, steer_of, CHOICES};

const TOLERANCE: f32 = 0.05;

/// The observation, the 7 joint angles, and the last three bodies' positions from the tool
/// centre point.
fn features(env: &mut PandaEnv, obs: &[f32; OBS_DIM]) -> Vec<f32> {
    let mut f = obs.to_vec();
    f.extend_from_slice(env.joint_positions());
    let tcp = env.arm().tcp_pose().translation;
    let bodies = env.arm().body_count();
    for b in bodies.saturating_sub(3)..bodies {
        f.extend_from_slice(&(env.arm().body_pose(b).translation - tcp).to_array());
    }
    f
}

/// One recorded state.
struct Sample {
    episode: usize,
    features: Vec<f32>,
    scores: [f32; CHOICES],
    label: usize,
}

fn standardise(samples: &[&Sample], dim: usize) -> (Vec<f32>, Vec<f32>) {
    let n = samples.len().max(1) as f32;
    let mut mean = vec![0.0f32; dim];
    let mut var = vec![0.0f32; dim];
    for s in samples {
        for (m, f) in mean.iter_mut().zip(&s.features) {
            *m += f / n;
        }
    }
    for s in samples {
        for ((v, m), f) in var.iter_mut().zip(&mean).zip(&s.features) {
            *v += (f - m).powi(2) / n;
        }
    }
    (mean, var.iter().map(|v| v.sqrt().max(1e-6)).collect())
}

fn batch(
    samples: &[&Sample],
    idx: &[usize],
    dim: usize,
    norm: &(Vec<f32>, Vec<f32>),
) -> Result<Tensor> {
    let x: Vec<f32> = idx
        .iter()
        .flat_map(|&j| (0..dim).map(move |k| (samples[j].features[k] - norm.0[k]) / norm.1[k]))
        .collect();
    Ok(Tensor::from_vec(x, (idx.len(), dim), &Device::Cpu)?)
}

fn predict(
    net: &Mlp,
    samples: &[&Sample],
    dim: usize,
    norm: &(Vec<f32>, Vec<f32>),
) -> Result<Vec<usize>> {
    let all: Vec<usize> = (0..samples.len()).collect();
    let mut out = Vec::with_capacity(samples.len());
    for chunk in all.chunks(1024) {
        let x = batch(samples, chunk, dim, norm)?;
        let p = net.forward(&x)?.argmax(D::Minus1)?.to_vec1::<u32>()?;
        out.extend(p.into_iter().map(|c| c as usize));
    }
    Ok(out)
}

/// What the classifier is fitted to.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Target {
    /// The oracle's choice (cross entropy).
    Choice,
    /// Every choice's score less the best (squared error); it acts on the highest.
    Scores,
}

/// A fitted network with its input standardisation.
struct Fitted {
    net: Mlp,
    norm: (Vec<f32>, Vec<f32>),
    dim: usize,
}

fn fit(train: &[&Sample], dim: usize, epochs: usize, target: Target) -> Result<Fitted> {
    let dev = Device::Cpu;
    let vars = VarMap::new();
    let net = Mlp::new(
        dim,
        &[512, 256, CHOICES],
        false,
        VarBuilder::from_varmap(&vars, DType::F32, &dev),
    )?;
    init_seeded(&vars, 11)?;
    let mut opt = Adam::new(&vars, 1e-3)?;
    let mut rng = Rng::new(5);
    let norm = standardise(train, dim);
    let mut order: Vec<usize> = (0..train.len()).collect();
    for _ in 0..epochs {
        for i in (1..order.len()).rev() {
            order.swap(i, rng.below(i as u64 + 1) as usize);
        }
        for chunk in order.chunks(256) {
            let x = batch(train, chunk, dim, &norm)?;
            let out = net.forward(&x)?;
            let l = match target {
                Target::Choice => {
                    let y: Vec<u32> = chunk.iter().map(|&j| train[j].label as u32).collect();
                    loss::cross_entropy(&out, &Tensor::from_vec(y, chunk.len(), &dev)?)?
                }
                Target::Scores => {
                    let y: Vec<f32> = chunk
                        .iter()
                        .flat_map(|&j| {
                            let s = &train[j].scores;
                            let best = s[train[j].label];
                            s.map(|v| v - best)
                        })
                        .collect();
                    loss::mse(&out, &Tensor::from_vec(y, (chunk.len(), CHOICES), &dev)?)?
                }
            };
            opt.step(&l.backward()?)?;
        }
    }
    Ok(Fitted { net, norm, dim })
}

/// Accuracy on `set`, and the share of near-best choices and the mean regret.
fn measure(f: &Fitted, set: &[&Sample]) -> Result<(f64, f64, f64)> {
    let p = predict(&f.net, set, f.dim, &f.norm)?;
    let (mut right, mut tolerant, mut regret) = (0usize, 0usize, 0.0f64);
    for (s, &c) in set.iter().zip(&p) {
        let best = s.scores[s.label];
        right += usize::from(c == s.label);
        tolerant += usize::from(s.scores[c] >= best - TOLERANCE);
        regret += f64::from(best - s.scores[c]);
    }
    let n = set.len().max(1) as f64;
    Ok((right as f64 / n, tolerant as f64 / n, regret / n))
}

/// The fitted network acting on the evaluation scenes of `alsac eval --seed 900001`: mean
/// success and safety.
fn evaluate(
    env: &mut PandaEnv,
    f: &Fitted,
    episodes: u64,
    period: f32,
    scale: f32,
) -> Result<(f64, f64)> {
    let (mut success, mut safety) = (0.0f64, 0.0f64);
    for i in 0..episodes {
        env.reseed(alsac_launch::eval::episode_seed(900_001, i));
        let mut obs = [0.0f32; OBS_DIM];
        env.reset(&mut obs);
        loop {
            let x: Vec<f32> = features(env, &obs)[..f.dim]
                .iter()
                .zip(f.norm.0.iter().zip(&f.norm.1))
                .map(|(v, (m, sd))| (v - m) / sd)
                .collect();
            let x = Tensor::from_vec(x, (1, f.dim), &Device::Cpu)?;
            let c = f.net.forward(&x)?.argmax(D::Minus1)?.to_vec1::<u32>()?[0] as usize;
            let a = action_of(c, &obs, period, scale);
            if env.step(a, &mut obs)?.done() {
                let s = env.summary();
                success += f64::from(s.success_rate);
                safety += f64::from(s.safety_rate);
                break;
            }
        }
    }
    Ok((success / episodes as f64, safety / episodes as f64))
}

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let weight: f32 = args.get(1).map_or(Ok(1.0), |s| s.parse())?;
    let episodes: usize = args.get(2).map_or(Ok(60), |s| s.parse())?;
    let epsilon: f64 = args.get(3).map_or(Ok(0.3), |s| s.parse())?;
    let epochs: usize = args.get(4).map_or(Ok(100), |s| s.parse())?;
    let eval_episodes: u64 = args.get(5).map_or(Ok(50), |s| s.parse())?;

    let config = RunConfig::embedded();
    if config.env.observation != ObservationKind::Relative {
        bail!("this tool reads the `relative` observation");
    }
    let period = config.env.physics_dt_secs * config.env.substeps as f32;
    let scale = config.env.action_scale_m;
    let urdf = alsac_launch::tools::resolve_asset(&config.env.urdf)?;
    let model = RobotModel::from_file(&urdf)?;
    let mut env = PandaEnv::new(&config.env, &model, 710_000, ActorId(0), EnvId(0))?;
    let mut oracle = Controller::new(
        Baseline::Oracle(OracleOptions {
            collision_weight: weight,
            ..OracleOptions::default()
        }),
        &env,
        &model,
        1,
    )?;
    let mut rng = Rng::new(17);
    let mut samples = Vec::new();
    let (mut success, mut safety) = (0.0f64, 0.0f64);
    for episode in 0..episodes {
        env.reseed(710_000 + episode as u64);
        let mut obs = [0.0f32; OBS_DIM];
        env.reset(&mut obs);
        loop {
            let steer = steer_of(&obs, period, scale);
            let scored = oracle
                .oracle_scores(&env)?
                .context("the oracle scores its candidates")?;
            let mut scores = [f32::NEG_INFINITY; CHOICES];
            let mut label = (f32::NEG_INFINITY, 0usize);
            for (a, s) in scored {
                let c = choice_of(a, steer);
                scores[c] = scores[c].max(s);
                if s > label.0 {
                    label = (s, c);
                }
            }
            for c in 1..CHOICES {
                // A grid point equal to the steering action was scored as steering.
                if scores[c] == f32::NEG_INFINITY {
                    scores[c] = scores[0];
                }
            }
            let features = features(&mut env, &obs);
            samples.push(Sample {
                episode,
                features,
                scores,
                label: label.1,
            });
            let c = if rng.next_f64() < epsilon {
                rng.below(CHOICES as u64) as usize
            } else {
                label.1
            };
            let a = if c == 0 { steer } else { grid_action(c) };
            if env.step(a, &mut obs)?.done() {
                let s = env.summary();
                success += f64::from(s.success_rate);
                safety += f64::from(s.safety_rate);
                break;
            }
        }
    }
    let near_ties = samples
        .iter()
        .filter(|s| {
            let best = s.scores[s.label];
            s.scores
                .iter()
                .enumerate()
                .any(|(c, &v)| c != s.label && v >= best - TOLERANCE)
        })
        .count();
    let steer_share = samples.iter().filter(|s| s.label == 0).count();
    println!(
        "# {} states from {episodes} episodes (epsilon {epsilon}, success {:.3}, safety {:.3}); \
         labels steering: {:.3}; states with a second choice within {TOLERANCE} of the best: {:.3}",
        samples.len(),
        success / episodes as f64,
        safety / episodes as f64,
        steer_share as f64 / samples.len().max(1) as f64,
        near_ties as f64 / samples.len().max(1) as f64,
    );
    let train: Vec<&Sample> = samples.iter().filter(|s| s.episode % 5 != 4).collect();
    let test: Vec<&Sample> = samples.iter().filter(|s| s.episode % 5 == 4).collect();
    println!("target,inputs,dim,train_accuracy,test_accuracy,test_tolerant,test_regret,eval_success,eval_safety");
    for target in [Target::Choice, Target::Scores] {
        for (name, dim) in [
            ("observation", OBS_DIM),
            ("observation+joints", OBS_DIM + 7),
            ("observation+joints+wrist", OBS_DIM + 16),
        ] {
            let f = fit(&train, dim, epochs, target)?;
            let (train_accuracy, _, _) = measure(&f, &train)?;
            let (accuracy, tolerant, regret) = measure(&f, &test)?;
            let (success, safety) = evaluate(&mut env, &f, eval_episodes, period, scale)?;
            println!(
                "{target:?},{name},{dim},{train_accuracy:.3},{accuracy:.3},{tolerant:.3},{regret:.4},{success:.3},{safety:.3}"
            );
        }
    }
    Ok(())
}
