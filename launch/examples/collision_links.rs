//! Research probe: which arm bodies meet the obstacles while a baseline tracks?
//! `cargo run --release -p alsac-launch --example collision_links -- [POLICY] [EPISODES]`
//! (POLICY a baseline name, default `scripted`). Per arm body: the share of steps on which it
//! is within the collision distance of an obstacle, on the evaluation scenes (seed 900001).
use alsac_actor::sim::baselines::{Baseline, Controller};
use alsac_actor::sim::{PandaEnv, RobotModel};
use alsac_common::config::RunConfig;
use alsac_common::wire::{ActorId, EnvId, OBS_DIM};

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let name = args.get(1).map_or("scripted", |s| s.as_str());
    let policy = Baseline::parse(name).ok_or_else(|| anyhow::anyhow!("no baseline {name}"))?;
    let episodes: u64 = args.get(2).map_or(Ok(50), |s| s.parse())?;
    let config = RunConfig::embedded();
    let model = RobotModel::from_file(&config.env.urdf)?;
    let mut env = PandaEnv::new(&config.env, &model, 0, ActorId(0), EnvId(0))?;
    let mut ctl = Controller::new(policy, &env, &model, 900_001)?;
    let collision = config.env.collision_distance_m;
    let bodies = env.arm().body_count();
    let mut hits = vec![0u64; bodies];
    let mut dist = vec![0.0f32; bodies];
    let (mut steps, mut colliding) = (0u64, 0u64);
    let mut obs = [0.0f32; OBS_DIM];
    for i in 0..episodes {
        env.reseed(alsac_launch::eval::episode_seed(900_001, i));
        env.reset(&mut obs);
        loop {
            let a = ctl.act(&env)?;
            let out = env.step(a, &mut obs)?;
            steps += 1;
            if out.distance_to_obstacles_m < collision {
                colliding += 1;
                let mut touched = vec![false; bodies];
                let (_, obstacles) = env.scene();
                for o in obstacles {
                    env.arm()
                        .body_distances_to_sphere(o.position, o.radius, &mut dist);
                    for (t, d) in touched.iter_mut().zip(&dist) {
                        *t |= *d < collision;
                    }
                }
                for (h, t) in hits.iter_mut().zip(touched) {
                    *h += u64::from(t);
                }
            }
            if out.done() {
                break;
            }
        }
    }
    println!(
        "{policy:?}: {episodes} episodes, {steps} steps, {:.1}% of steps in collision",
        100.0 * colliding as f64 / steps as f64
    );
    for (b, h) in hits.iter().enumerate() {
        if *h > 0 {
            println!(
                "body {b}: in {:.1}% of colliding steps",
                100.0 * *h as f64 / colliding.max(1) as f64
            );
        }
    }
    Ok(())
}
