//! The baselines: names parse, a copied env continues as the original does (what the oracle
//! relies on), the potential field pushes away from a near obstacle, and the oracle, which sees
//! the obstacles coming, collides less than steering does on the same scenes; a residual
//! policy's zero action on `env.base_action` is its baseline, step for step.

use alsac_actor::sim::baselines::{Apf, Baseline, Controller, OracleOptions};
use alsac_actor::sim::env::{EnvState, Obstacle, PandaEnv};
use alsac_actor::sim::model::RobotModel;
use alsac_common::config::{BaseAction, TaskConfig};
use alsac_common::rng::Rng;
use alsac_common::wire::{ActorId, EnvId, OBS_DIM};
use rapier3d::glamx::Vec3;

fn model() -> RobotModel {
    let urdf = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../assets/panda/panda.urdf");
    RobotModel::from_file(&urdf).expect("the Panda loads")
}

#[test]
fn baseline_names_parse_and_bad_ones_are_refused() {
    assert_eq!(Baseline::parse("random"), Some(Baseline::Random));
    assert_eq!(Baseline::parse("scripted"), Some(Baseline::Scripted));
    assert_eq!(Baseline::parse("apf"), Some(Baseline::Apf(Apf::default())));
    match Baseline::parse("apf:2.5") {
        Some(Baseline::Apf(a)) => assert_eq!(a.repulsion_gain, 2.5),
        other => panic!("{other:?}"),
    }
    match Baseline::parse("oracle:3") {
        Some(Baseline::Oracle(o)) => {
            assert_eq!(o.collision_weight, 3.0);
            assert_eq!(o.horizon_steps, OracleOptions::default().horizon_steps);
        }
        other => panic!("{other:?}"),
    }
    match Baseline::parse("oracle:1.05:10") {
        Some(b @ Baseline::Oracle(o)) => {
            assert_eq!((o.collision_weight, o.horizon_steps), (1.05, 10));
            assert_eq!(b.name(), "oracle(collision_weight=1.05, horizon_steps=10)");
        }
        other => panic!("{other:?}"),
    }
    let bad_oracles = [
        "oracle:x",
        "oracle:1:0",
        "oracle:1:101",
        "oracle:1:-2",
        "oracle:1:",
    ];
    for bad in ["", "apf:", "apf:-1", "apf:nan", "ppo"]
        .into_iter()
        .chain(bad_oracles)
    {
        assert_eq!(Baseline::parse(bad), None, "{bad:?}");
    }
}

#[test]
fn an_env_restored_from_a_saved_state_continues_like_the_original() {
    let cfg = TaskConfig::default();
    let model = model();
    let mut a = PandaEnv::new(&cfg, &model, 5, ActorId(0), EnvId(0)).expect("env");
    let mut b = PandaEnv::new(&cfg, &model, 99, ActorId(0), EnvId(1)).expect("env");
    let mut obs = [0.0f32; OBS_DIM];
    a.reset(&mut obs);
    b.reset(&mut obs);
    let mut rng = Rng::new(3);
    let mut action = || [0, 1, 2].map(|_| rng.next_f64() as f32 * 2.0 - 1.0);
    // Mid-motion: the arm moving, the scene somewhere else than at reset.
    for _ in 0..7 {
        a.step(action(), &mut obs).expect("step");
    }
    let mut saved = EnvState::default();
    a.save_state(&mut saved);
    b.restore_state(&saved);
    assert_eq!(b.observation(), a.observation());
    assert_eq!(b.position(), a.position());
    let mut oa = [0.0f32; OBS_DIM];
    let mut ob = [0.0f32; OBS_DIM];
    for step in 0..10 {
        let act = action();
        let ra = a.step(act, &mut oa).expect("step");
        let rb = b.step(act, &mut ob).expect("step");
        for (x, y) in oa.iter().zip(&ob) {
            assert!((x - y).abs() < 1e-3, "step {step}: {oa:?} vs {ob:?}");
        }
        assert!((ra.distance_to_target_m - rb.distance_to_target_m).abs() < 1e-3);
        assert!((ra.reward - rb.reward).abs() < 1e-2, "{ra:?} vs {rb:?}");
    }
    // The copy's scene and the original's also move on the same way after the copy is used.
    let (ta, _) = a.scene();
    let (tb, _) = b.scene();
    assert!((ta - tb).length() < 1e-5);
}

#[test]
fn the_potential_field_pushes_the_hand_away_from_a_near_obstacle() {
    let cfg = TaskConfig::default();
    let model = model();
    let mut env = PandaEnv::new(&cfg, &model, 1, ActorId(0), EnvId(0)).expect("env");
    let mut obs = [0.0f32; OBS_DIM];
    env.reset(&mut obs);
    let tcp = env.arm().tcp_pose().translation;
    // The target straight ahead in +x; an obstacle beside the hand (+y), 3 cm from it.
    let far = |r: f32| Obstacle {
        position: Vec3::new(1.1 - r, 0.7 - r, 1.1 - r),
        velocity: Vec3::ZERO,
        radius: r,
    };
    let near = Obstacle {
        position: tcp + Vec3::new(0.0, 0.13, 0.0),
        velocity: Vec3::ZERO,
        radius: 0.1,
    };
    env.set_scene(
        tcp + Vec3::new(0.04, 0.0, 0.0),
        Vec3::ZERO,
        [near, far(0.2), far(0.3)],
    );
    // The observation the controllers read is the env's last one: step once to refresh it.
    env.step([0.0; 3], &mut obs).expect("step");
    let mut scripted = Controller::new(Baseline::Scripted, &env, &model, 0).expect("ctl");
    let mut apf = Controller::new(
        Baseline::Apf(Apf {
            repulsion_gain: 2.0,
            influence_m: 0.15,
        }),
        &env,
        &model,
        0,
    )
    .expect("ctl");
    let s = scripted.act(&env).expect("act");
    let p = apf.act(&env).expect("act");
    assert!(
        p[1] < s[1] - 0.1,
        "pushed along -y, away from the obstacle: {p:?} vs {s:?}"
    );
    let mut off = Controller::new(
        Baseline::Apf(Apf {
            repulsion_gain: 0.0,
            influence_m: 0.15,
        }),
        &env,
        &model,
        0,
    )
    .expect("ctl");
    assert_eq!(
        off.act(&env).expect("act"),
        s,
        "no gain, no push: it is steering"
    );
}

#[test]
fn the_oracle_collides_less_than_steering_on_the_same_scenes() {
    let cfg = TaskConfig::default();
    let model = model();
    let run = |kind: Baseline| -> (f32, f32) {
        let (mut success, mut safety) = (0.0, 0.0);
        let episodes = 2;
        for e in 0..episodes {
            let mut env = PandaEnv::new(&cfg, &model, 40 + e, ActorId(0), EnvId(0)).expect("env");
            let mut obs = [0.0f32; OBS_DIM];
            env.reset(&mut obs);
            let mut ctl = Controller::new(kind, &env, &model, e).expect("ctl");
            loop {
                let a = ctl.act(&env).expect("act");
                if env.step(a, &mut obs).expect("step").done() {
                    break;
                }
            }
            success += env.summary().success_rate / episodes as f32;
            safety += env.summary().safety_rate / episodes as f32;
        }
        (success, safety)
    };
    let (steer_success, steer_safety) = run(Baseline::Scripted);
    let (oracle_success, oracle_safety) = run(Baseline::Oracle(OracleOptions {
        horizon_steps: 3,
        collision_weight: 2.0,
    }));
    eprintln!("steer {steer_success} / {steer_safety}, oracle {oracle_success} / {oracle_safety}");
    assert!(
        steer_safety < 0.95,
        "these scenes must bring obstacles to a steering arm: safety {steer_safety}"
    );
    assert!(
        oracle_safety > steer_safety + 0.05,
        "oracle safety {oracle_safety} vs steering {steer_safety}"
    );
    assert!(
        oracle_success > 0.5,
        "the oracle still tracks: {oracle_success}"
    );
}

/// The summary and last observation of one episode of `cfg` from scene `seed`, acting with
/// `act` (given the env before each step).
fn episode(
    cfg: &TaskConfig,
    model: &RobotModel,
    seed: u64,
    mut act: impl FnMut(&PandaEnv) -> [f32; 3],
) -> (f32, f32, [f32; OBS_DIM]) {
    let mut env = PandaEnv::new(cfg, model, seed, ActorId(0), EnvId(0)).expect("env");
    let mut obs = [0.0f32; OBS_DIM];
    env.reset(&mut obs);
    loop {
        let a = act(&env);
        if env.step(a, &mut obs).expect("step").done() {
            let s = env.summary();
            return (s.success_rate, s.safety_rate, obs);
        }
    }
}

#[test]
fn a_zero_residual_on_a_base_action_is_that_baseline_step_for_step() {
    let model = model();
    let plain = TaskConfig::default();
    for (base, kind) in [
        (BaseAction::Steer, Baseline::Scripted),
        (
            BaseAction::Apf,
            Baseline::Apf(Apf {
                repulsion_gain: 2.0,
                ..Apf::default()
            }),
        ),
    ] {
        let residual = TaskConfig {
            base_action: base,
            base_repulsion_gain: 2.0,
            ..TaskConfig::default()
        };
        let seed = 41;
        let probe = PandaEnv::new(&plain, &model, seed, ActorId(0), EnvId(0)).expect("env");
        let mut ctl = Controller::new(kind, &probe, &model, 0).expect("ctl");
        let by_baseline = episode(&plain, &model, seed, |env| ctl.act(env).expect("act"));
        let by_residual = episode(&residual, &model, seed, |_| [0.0; 3]);
        assert_eq!(by_baseline, by_residual, "{base:?}");
        // And the residual acts: holding +1 on x on top of steering ends elsewhere.
        let pushed = episode(&residual, &model, seed, |_| [1.0, 0.0, 0.0]);
        assert_ne!(
            pushed.2, by_residual.2,
            "{base:?}: the residual must move the hand"
        );
        assert!(
            by_residual.0 > 0.5,
            "{base:?} tracks with a zero residual: success {}",
            by_residual.0
        );
    }
}
