//! Research probe: random actions for N steps, then steering; does steering still track?
use alsac_actor::sim::baselines::{Baseline, Controller};
use alsac_actor::sim::{PandaEnv, RobotModel};
use alsac_common::config::RunConfig;
use alsac_common::rng::Rng;
use alsac_common::wire::{ActorId, EnvId, OBS_DIM};
fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let config = RunConfig::from_toml_file(std::path::Path::new(&args[1]))?;
    let random_steps: u32 = args[2].parse()?;
    let model = RobotModel::from_file(&config.env.urdf)?;
    let mut env = PandaEnv::new(&config.env, &model, 3, ActorId(0), EnvId(0))?;
    let mut ctl = Controller::new(Baseline::Scripted, &env, &model, 0)?;
    let mut rng = Rng::new(1);
    let mut obs = [0.0f32; OBS_DIM];
    let (mut succ_after, mut n_after) = (0u32, 0u32);
    for _ in 0..50 {
        env.reset(&mut obs);
        let mut s = 0;
        loop {
            let (_, step) = env.position();
            let a = if step < random_steps {
                [0, 1, 2].map(|_| rng.next_f64() as f32 * 2.0 - 1.0)
            } else {
                ctl.act(&env)?
            };
            let o = env.step(a, &mut obs)?;
            if step >= random_steps + 15 {
                n_after += 1;
                if o.distance_to_target_m < 0.1 {
                    succ_after += 1;
                }
            }
            if step == 99 && o.distance_to_target_m > 0.1 && std::env::var("SHOW").is_ok() {
                let (lo, hi) = env.arm().limits();
                let (lo, hi) = (lo.to_vec(), hi.to_vec());
                let q = env.joint_positions().to_vec();
                let ee = env.arm().tcp_pose();
                println!(
                    "stuck: d_t {:.3} q {:?} lo {:?} hi {:?} ee {:?} rot {:?}",
                    o.distance_to_target_m,
                    q.iter()
                        .map(|v| (v * 100.0).round() / 100.0)
                        .collect::<Vec<_>>(),
                    lo,
                    hi,
                    ee.translation,
                    ee.rotation
                );
            }
            s += 1;
            if o.done() {
                break;
            }
        }
        let _ = s;
    }
    println!(
        "random {random_steps} steps then steer: success after 15 steer steps {:.3}",
        succ_after as f32 / n_after.max(1) as f32
    );
    Ok(())
}
