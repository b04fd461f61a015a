//! The tracking task: collisions and rewards by hand, scene motion, determinism, and that the
//! task is neither trivial nor impossible.

use std::path::Path;

use alsac_actor::sim::env::{reward, Obstacle};
use alsac_actor::sim::{PandaEnv, RobotModel};
use alsac_common::config::{RewardVariant, Task, TaskConfig};
use alsac_common::rng::Rng;
use alsac_common::wire::{ActorId, EnvId, OBS_DIM};
use rapier3d::glamx::Vec3;

fn panda() -> RobotModel {
    RobotModel::from_file(&Path::new(env!("CARGO_MANIFEST_DIR")).join("../assets/panda/panda.urdf"))
        .expect("the shipped Panda loads")
}

/// The default task with the paper's world-frame observation, which these tests read
/// positions from (the default observation is `relative`).
fn paper_frame() -> TaskConfig {
    TaskConfig {
        observation: alsac_common::config::ObservationKind::Paper,
        ..TaskConfig::default()
    }
}

fn env_with(cfg: &TaskConfig, seed: u64) -> PandaEnv {
    let mut env = PandaEnv::new(cfg, &panda(), seed, ActorId(0), EnvId(0)).expect("env builds");
    let mut obs = [0.0; OBS_DIM];
    env.reset(&mut obs);
    env
}

fn far_obstacles() -> [Obstacle; 3] {
    [0.1f32, 0.2, 0.3].map(|r| Obstacle {
        position: Vec3::new(1.1 - r, 0.7 - r, 1.1 - r),
        velocity: Vec3::ZERO,
        radius: r,
    })
}

fn paper() -> TaskConfig {
    TaskConfig {
        reward: RewardVariant::Paper,
        ..paper_frame()
    }
}

#[test]
fn reward_branches_match_hand_computed_values() {
    let mut cfg = paper();
    // Goal: +15 whatever else.
    assert_eq!(reward(&cfg, 0.05, 0.2, 0.0), 15.0);
    // Collision: -30.
    assert_eq!(reward(&cfg, 0.3, 0.3, 0.005), -30.0);
    // Shaped: w1 d_t + w3 (d_prev - d_t) + w2 (1 / (1 + d_o))^p.
    let expected = -800.0 * 0.3 + 1500.0 * (0.32 - 0.3) - 25.0 * (1.0f64 / 1.2).powf(35.0);
    assert!(
        (reward(&cfg, 0.3, 0.32, 0.2) as f64 - expected).abs() < 1e-3,
        "{expected}"
    );
    // The baseline variant drops r_diff.
    cfg.reward = RewardVariant::EuclideanSparse;
    let expected = -800.0 * 0.3 - 25.0 * (1.0f64 / 1.2).powf(35.0);
    assert!((reward(&cfg, 0.3, 0.32, 0.2) as f64 - expected).abs() < 1e-3);
    // Env2's tighter goal.
    cfg.task = Task::Env2;
    assert_ne!(reward(&cfg, 0.07, 0.07, 1.0), 15.0);
    assert_eq!(reward(&cfg, 0.04, 0.07, 1.0), 15.0);
}

#[test]
fn the_additive_reward_pays_every_term_on_every_step() {
    let cfg = paper_frame();
    assert_eq!(cfg.reward, RewardVariant::Additive);
    let w = cfg.reward_weights();
    let shaped = |d_t: f64, d_prev: f64, d_o: f64| {
        w.distance as f64 * d_t
            + w.progress as f64 * (d_prev - d_t)
            + w.obstacle as f64 * (1.0 / (1.0 + d_o)).powf(w.obstacle_exponent as f64)
    };
    let close = |a: f32, b: f64| assert!((a as f64 - b).abs() < 1e-5, "{a} vs {b}");
    // Far from everything: the shaped terms alone.
    close(reward(&cfg, 0.3, 0.32, 0.2), shaped(0.3, 0.32, 0.2));
    // In the goal: the bonus on top of the shaped terms, not instead of them.
    close(
        reward(&cfg, 0.05, 0.06, 0.2),
        shaped(0.05, 0.06, 0.2) + w.goal as f64,
    );
    // In collision and in the goal: both.
    close(
        reward(&cfg, 0.05, 0.06, 0.0),
        shaped(0.05, 0.06, 0.0) + (w.goal + w.collision) as f64,
    );
    // No colliding step pays more than a safe step at the same distance from the target
    // (the paper's branches break this: -30 against -800 d_t).
    for d_t in [0.02f32, 0.1, 0.3, 0.8] {
        let touching = reward(&cfg, d_t, d_t, 0.0);
        let clear = reward(&cfg, d_t, d_t, 0.05);
        assert!(touching < clear, "d_t {d_t}: {touching} vs {clear}");
        let paper = paper();
        if d_t > 0.1 {
            assert!(reward(&paper, d_t, d_t, 0.0) > reward(&paper, d_t, d_t, 0.05));
        }
    }
    // An override replaces one constant of the preset.
    let heavier = TaskConfig {
        reward_collision: Some(-4.0),
        ..paper_frame()
    };
    close(reward(&heavier, 0.3, 0.3, 0.0), shaped(0.3, 0.3, 0.0) - 4.0);
}

#[test]
fn measured_to_the_goal_ball_every_point_inside_it_pays_alike() {
    let cfg = TaskConfig {
        reward_distance_outside_goal: Some(true),
        reward_obstacle_weight: Some(0.0),
        ..paper_frame()
    };
    let w = cfg.reward_weights();
    let delta = cfg.delta_m() as f64;
    let close = |a: f32, b: f64| assert!((a as f64 - b).abs() < 1e-5, "{a} vs {b}");
    // Inside the ball: the goal bonus only, wherever the hand is and however it moved there.
    close(reward(&cfg, 0.02, 0.08, 0.5), w.goal as f64);
    close(reward(&cfg, 0.09, 0.01, 0.5), w.goal as f64);
    // Outside: the distance to the ball's surface, and progress towards it.
    let (d_t, d_prev) = (0.3f64, 0.35f64);
    close(
        reward(&cfg, d_t as f32, d_prev as f32, 0.5),
        w.distance as f64 * (d_t - delta) + w.progress as f64 * (d_prev - d_t),
    );
    // Entering the ball pays the progress up to its surface, not to the centre.
    close(
        reward(&cfg, 0.05, 0.15, 0.5),
        w.goal as f64 + w.progress as f64 * (0.15 - delta),
    );
    // The default measures to the centre: the same two inside points pay differently.
    let centre = paper_frame();
    assert!(reward(&centre, 0.02, 0.02, 0.5) > reward(&centre, 0.09, 0.09, 0.5));
}

#[test]
fn an_obstacle_touching_a_link_gives_zero_distance_and_the_collision_reward() {
    let cfg = paper();
    let mut env = env_with(&cfg, 1);
    // A sphere inside the obstacle box, overlapping the hand (the tool centre point is at
    // x = 0.307, the box starts at 0.30 and a 0.1 m sphere's centre at 0.40).
    let tcp = env.arm().tcp_pose().translation;
    let mut obstacles = far_obstacles();
    obstacles[0] = Obstacle {
        position: Vec3::new(0.40, tcp.y, tcp.z),
        velocity: Vec3::ZERO,
        radius: 0.1,
    };
    // Target far from the hand, so the goal branch cannot apply.
    env.set_scene(Vec3::new(0.5, 0.3, 0.15), Vec3::ZERO, obstacles);
    assert_eq!(env.obstacle_distance(), 0.0);
    let mut obs = [0.0; OBS_DIM];
    let out = env.step([0.0; 3], &mut obs).expect("steps");
    assert_eq!(out.distance_to_obstacles_m, 0.0);
    assert_eq!(out.reward, -30.0);
    assert_eq!(env.summary().collision_steps, 1);
    assert!(env.summary().safety_rate < 1.0);

    // Clear of the arm: a positive distance that grows one for one as the sphere moves away.
    let mut env = env_with(&cfg, 1);
    let tcp = env.arm().tcp_pose().translation;
    let place = |env: &mut PandaEnv, x: f32| {
        let mut obstacles = far_obstacles();
        obstacles[0] = Obstacle {
            position: Vec3::new(x, tcp.y, tcp.z - 0.1),
            velocity: Vec3::ZERO,
            radius: 0.1,
        };
        env.set_scene(Vec3::new(0.5, 0.3, 0.15), Vec3::ZERO, obstacles);
        env.obstacle_distance()
    };
    let near = place(&mut env, 0.55);
    let farther = place(&mut env, 0.56);
    assert!(near > 0.0 && near < 0.2, "{near}");
    assert!((farther - near - 0.01).abs() < 2e-3, "{near} -> {farther}");
}

#[test]
fn a_step_rewards_with_its_own_distances() {
    let cfg = paper_frame();
    let mut env = env_with(&cfg, 3);
    let mut obs = [0.0; OBS_DIM];
    let mut prev = {
        let tcp = Vec3::from_slice(&obs[0..3]);
        let _ = tcp;
        env.summary().final_distance_m
    };
    let mut rng = Rng::new(5);
    for _ in 0..50 {
        let a = [0, 1, 2].map(|_| rng.next_f64() as f32 * 2.0 - 1.0);
        let out = env.step(a, &mut obs).expect("steps");
        let ee = Vec3::from_slice(&obs[0..3]);
        let target = Vec3::from_slice(&obs[6..9]);
        let d_t = (ee - target).length();
        assert!((d_t - out.distance_to_target_m).abs() < 1e-5);
        let expected = reward(&cfg, d_t, prev, out.distance_to_obstacles_m);
        assert!(
            (out.reward - expected).abs() < 1e-3,
            "{} vs {expected}",
            out.reward
        );
        prev = d_t;
    }
}

#[test]
fn target_and_obstacles_move_at_their_speed_and_stay_in_their_box() {
    let cfg = paper_frame();
    let mut env = env_with(&cfg, 11);
    let mut obs = [0.0; OBS_DIM];
    let mut rng = Rng::new(2);
    let mut bounced = [false; 4];
    let mut last = [0.0f32; OBS_DIM];
    for episode in 0..3 {
        env.reset(&mut obs);
        last.copy_from_slice(&obs);
        for _ in 0..100 {
            let a = [0, 1, 2].map(|_| rng.next_f64() as f32 * 2.0 - 1.0);
            env.step(a, &mut obs).expect("steps");
            let tv = Vec3::from_slice(&obs[9..12]);
            assert!((tv.length() - 0.25).abs() < 1e-5 && tv.x == 0.0 && tv.z == 0.0);
            assert!(obs[7].abs() <= 0.30 + 1e-5, "target y {}", obs[7]);
            bounced[0] |= tv.y != last[10];
            for i in 0..3 {
                let base = 12 + 6 * i;
                let p = Vec3::from_slice(&obs[base..base + 3]);
                let v = Vec3::from_slice(&obs[base + 3..base + 6]);
                let r = cfg.obstacle_radii_m[i];
                assert!(
                    (v.length() - 0.25).abs() < 1e-4,
                    "obstacle {i} speed {}",
                    v.length()
                );
                for a in 0..3 {
                    assert!(
                        p[a] >= cfg.obstacle_box_min_m[a] + r - 1e-5
                            && p[a] <= cfg.obstacle_box_max_m[a] - r + 1e-5,
                        "episode {episode} obstacle {i} axis {a} at {}",
                        p[a]
                    );
                }
                bounced[i + 1] |= v != Vec3::from_slice(&last[base + 3..base + 6]);
            }
            last.copy_from_slice(&obs);
        }
    }
    assert!(
        bounced.iter().all(|b| *b),
        "every mover bounced at least once: {bounced:?}"
    );
}

fn rollout(seed: u64, steps: usize) -> Vec<[f32; OBS_DIM]> {
    let cfg = paper_frame();
    let mut env = env_with(&cfg, seed);
    let mut rng = Rng::new(seed + 1);
    let mut obs = [0.0; OBS_DIM];
    let mut out = Vec::new();
    for _ in 0..steps {
        let a = [0, 1, 2].map(|_| rng.next_f64() as f32 * 2.0 - 1.0);
        let o = env.step(a, &mut obs).expect("steps");
        out.push(obs);
        if o.done() {
            env.reset(&mut obs);
            out.push(obs);
        }
    }
    out
}

#[test]
fn the_same_seed_gives_the_same_trajectory_bit_for_bit() {
    let a = rollout(42, 150);
    let b = rollout(42, 150);
    assert!(a
        .iter()
        .zip(&b)
        .all(|(x, y)| x.iter().zip(y).all(|(u, v)| u.to_bits() == v.to_bits())));
    let c = rollout(43, 150);
    assert_ne!(a[0][6..], c[0][6..], "another seed, another scene");
}

#[test]
fn a_non_finite_action_is_an_error_naming_the_env_and_step() {
    let cfg = paper_frame();
    let mut env = PandaEnv::new(&cfg, &panda(), 0, ActorId(3), EnvId(2)).expect("env");
    let mut obs = [0.0; OBS_DIM];
    env.reset(&mut obs);
    env.step([0.0; 3], &mut obs).expect("a normal step");
    let before = obs;
    let err = env
        .step([0.0, f32::NAN, 0.0], &mut obs)
        .expect_err("NaN refused");
    let msg = err.to_string();
    assert!(
        msg.contains("actor 3") && msg.contains("env 2") && msg.contains("step 1"),
        "{msg}"
    );
    assert_eq!(obs, before, "the simulation was not touched");
    assert!(
        env.step([0.1, 0.0, 0.0], &mut obs).is_ok(),
        "and it goes on"
    );
}

/// Mean success and safety rate over `episodes` episodes of a policy.
fn evaluate(
    cfg: &TaskConfig,
    episodes: usize,
    mut policy: impl FnMut(&[f32; OBS_DIM]) -> [f32; 3],
) -> (f32, f32) {
    let mut env = env_with(cfg, 7);
    let mut obs = [0.0; OBS_DIM];
    let (mut success, mut safety) = (0.0, 0.0);
    for _ in 0..episodes {
        env.reset(&mut obs);
        loop {
            let a = policy(&obs);
            if env.step(a, &mut obs).expect("steps").done() {
                break;
            }
        }
        let s = env.summary();
        success += s.success_rate;
        safety += s.safety_rate;
    }
    (success / episodes as f32, safety / episodes as f32)
}

#[test]
fn random_actions_rarely_succeed_and_sometimes_collide_while_steering_at_the_target_succeeds() {
    let cfg = paper_frame();
    let mut rng = Rng::new(9);
    let (random_success, random_safety) = evaluate(&cfg, 100, |_| {
        [0, 1, 2].map(|_| rng.next_f64() as f32 * 2.0 - 1.0)
    });
    eprintln!("random: success {random_success}, safety {random_safety}");
    assert!(random_success < 0.3, "random success {random_success}");
    assert!(
        random_safety < 1.0,
        "random policy never collided: the obstacles never reach the arm"
    );

    // Steer straight at where the target will be after this control period.
    let scripted = |obs: &[f32; OBS_DIM]| {
        let ee = Vec3::from_slice(&obs[0..3]);
        let target = Vec3::from_slice(&obs[6..9]) + Vec3::from_slice(&obs[9..12]) * (10.0 / 240.0);
        let a = (target - ee) / 0.05;
        [a.x, a.y, a.z].map(|v| v.clamp(-1.0, 1.0))
    };
    let (success, _) = evaluate(&cfg, 20, scripted);
    eprintln!("scripted: success {success}");
    assert!(success > 0.6, "scripted success {success}");
}

#[test]
fn a_zero_action_holds_the_hand_still() {
    let cfg = paper_frame();
    let mut env = env_with(&cfg, 4);
    let start = env.arm().tcp_pose().translation;
    let mut obs = [0.0; OBS_DIM];
    for _ in 0..99 {
        env.step([0.0; 3], &mut obs).expect("steps");
    }
    let drift = (env.arm().tcp_pose().translation - start).length();
    assert!(
        drift < 1e-3,
        "the hand drifted {drift} m in 99 steps of doing nothing"
    );
}

#[test]
fn a_diverged_simulation_is_detected_reported_and_counted() {
    let cfg = paper_frame();
    let mut env = env_with(&cfg, 8);
    let mut obs = [0.0; OBS_DIM];
    env.step([0.1, 0.0, 0.0], &mut obs).expect("steps");
    let before = obs;
    // Corrupt the state as a blown-up solver would.
    env.arm_mut().set_configuration(&[f32::NAN; 7]);
    let out = env
        .step([0.0; 3], &mut obs)
        .expect("a diverged step is reported, not an error");
    assert!(out.diverged && out.truncated && !out.terminal);
    assert_eq!(obs, before, "the last finite observation is handed back");
    assert_eq!(env.summary().diverged_resets, 1);
    env.reset(&mut obs);
    assert!(obs.iter().all(|v| v.is_finite()), "reset recovers");
    assert!(env
        .step([0.0; 3], &mut obs)
        .expect("steps")
        .distance_to_target_m
        .is_finite());
}

#[test]
fn vec_env_steps_all_envs_into_one_buffer_and_resets_finished_ones() {
    use alsac_actor::sim::VecEnv;
    let cfg = TaskConfig {
        episode_steps: 5,
        ..paper_frame()
    };
    let mut venv = VecEnv::new(&cfg, &panda(), 3, 1, ActorId(2)).expect("vec env");
    assert_eq!(venv.obs.len(), 3 * OBS_DIM);
    // Different seeds per env: different targets.
    assert_ne!(venv.obs[6..9], venv.obs[OBS_DIM + 6..OBS_DIM + 9]);
    let actions = vec![0.0f32; 9];
    for step in 1..=5 {
        venv.step(&actions).expect("steps");
        assert_eq!(venv.outcomes.len(), 3);
        let done = step == 5;
        for i in 0..3 {
            assert_eq!(venv.outcomes[i].truncated, done);
            assert_eq!(venv.finished[i].is_some(), done);
        }
    }
    let s = venv.finished[1].expect("summary");
    assert_eq!((s.actor, s.env.0, s.length_steps), (ActorId(2), 1, 5));
    // After the automatic reset, obs is the new episode's first observation and next_obs the
    // last one of the old episode.
    assert_ne!(venv.obs[..OBS_DIM], venv.next_obs[..OBS_DIM]);
    assert_eq!(venv.envs()[0].position().1, 0);
}

#[test]
fn terminate_on_collision_ends_the_episode_as_a_true_terminal() {
    let cfg = TaskConfig {
        terminate_on_collision: true,
        ..paper_frame()
    };
    let mut env = env_with(&cfg, 1);
    let tcp = env.arm().tcp_pose().translation;
    let mut obstacles = far_obstacles();
    obstacles[0] = Obstacle {
        position: Vec3::new(0.40, tcp.y, tcp.z),
        velocity: Vec3::ZERO,
        radius: 0.1,
    };
    env.set_scene(Vec3::new(0.5, 0.3, 0.15), Vec3::ZERO, obstacles);
    let mut obs = [0.0; OBS_DIM];
    let out = env.step([0.0; 3], &mut obs).expect("steps");
    assert!(out.terminal && !out.truncated && out.done());
    // By default a collision is counted and the episode goes on.
    let mut env = env_with(&paper(), 1);
    env.set_scene(Vec3::new(0.5, 0.3, 0.15), Vec3::ZERO, obstacles);
    let out = env.step([0.0; 3], &mut obs).expect("steps");
    assert!(out.reward == -30.0 && !out.done());
}

/// Regression: rapier's IK, clamped to the joint limits after solving, let random actions
/// drive the arm into stretched, flipped configurations it never left (steering afterwards
/// tracked the target on 62% of the steps, the hand below the table). `sim::ik` keeps limits
/// and posture inside the solve.
#[test]
fn steering_still_tracks_after_seventy_random_actions() {
    let cfg = TaskConfig {
        obstacle_radii_m: [0.001; 3],
        ..paper_frame()
    };
    let mut env = env_with(&cfg, 3);
    let mut rng = Rng::new(1);
    let mut obs = [0.0; OBS_DIM];
    let (mut on_target, mut steps) = (0u32, 0u32);
    let down = env.arm().tcp_pose().rotation;
    for _ in 0..6 {
        env.reset(&mut obs);
        loop {
            let (_, step) = env.position();
            let a = if step < 70 {
                [0, 1, 2].map(|_| rng.next_f64() as f32 * 2.0 - 1.0)
            } else {
                let ee = Vec3::from_slice(&obs[0..3]);
                let target =
                    Vec3::from_slice(&obs[6..9]) + Vec3::from_slice(&obs[9..12]) * (10.0 / 240.0);
                let a = (target - ee) / 0.05;
                [a.x, a.y, a.z].map(|v| v.clamp(-1.0, 1.0))
            };
            let out = env.step(a, &mut obs).expect("steps");
            if step >= 85 {
                steps += 1;
                on_target += u32::from(out.distance_to_target_m < 0.1);
                let tilt = env.arm().tcp_pose().rotation.angle_between(down);
                assert!(tilt < 0.1, "the hand tilted {tilt} rad from pointing down");
            }
            if out.done() {
                break;
            }
        }
    }
    let rate = on_target as f32 / steps as f32;
    assert!(rate > 0.95, "steering tracked on {rate} of the steps");
}

#[test]
fn the_relative_observation_is_the_papers_with_positions_taken_from_the_hand() {
    use alsac_common::config::ObservationKind;
    let paper = TaskConfig {
        observation: ObservationKind::Paper,
        ..paper_frame()
    };
    let relative = TaskConfig {
        observation: ObservationKind::Relative,
        ..paper_frame()
    };
    assert_eq!(TaskConfig::default().observation, ObservationKind::Relative);
    let (mut a, mut b) = (env_with(&paper, 8), env_with(&relative, 8));
    let (mut oa, mut ob) = ([0.0; OBS_DIM], [0.0; OBS_DIM]);
    for step in 0..5 {
        a.step([0.3, -0.2, 0.1], &mut oa).expect("steps");
        b.step([0.3, -0.2, 0.1], &mut ob).expect("steps");
        // The hand's position and every velocity are the same floats.
        for i in (0..6).chain([9, 10, 11, 15, 16, 17, 21, 22, 23, 27, 28, 29]) {
            assert_eq!(oa[i], ob[i], "step {step}, float {i}");
        }
        for s in [6usize, 12, 18, 24] {
            for k in 0..3 {
                assert!(
                    (ob[s + k] - (oa[s + k] - oa[k])).abs() < 1e-6,
                    "step {step}"
                );
            }
        }
    }
}

#[test]
fn the_nearest_link_observation_gives_each_obstacle_from_the_arm_point_nearest_to_it() {
    use alsac_common::config::ObservationKind;
    let relative = TaskConfig {
        observation: ObservationKind::Relative,
        ..paper_frame()
    };
    let nearest = TaskConfig {
        observation: ObservationKind::NearestLink,
        ..paper_frame()
    };
    let (mut a, mut b) = (env_with(&relative, 8), env_with(&nearest, 8));
    let (mut oa, mut ob) = ([0.0; OBS_DIM], [0.0; OBS_DIM]);
    let radii = nearest.obstacle_radii_m;
    let mut not_the_hand = 0;
    for step in 0..40 {
        let a_ = [0.6, -0.4, -0.3];
        a.step(a_, &mut oa).expect("steps");
        let out = b.step(a_, &mut ob).expect("steps");
        // The hand, the target and every velocity are relative's floats.
        for i in (0..12).chain([15, 16, 17, 21, 22, 23, 27, 28, 29]) {
            assert_eq!(oa[i], ob[i], "step {step}, float {i}");
        }
        let mut nearest_surface = f32::INFINITY;
        for (k, r) in radii.iter().enumerate() {
            let s = 12 + 6 * k;
            let v = glam_len(&ob[s..s + 3]);
            // The vector reaches from the arm to the centre: its length less the radius is
            // that obstacle's clearance, never more than the hand's.
            let clearance = v - r;
            assert!(
                clearance <= glam_len(&oa[s..s + 3]) - r + 1e-4,
                "step {step}"
            );
            nearest_surface = nearest_surface.min(clearance.max(0.0));
            if glam_len(&oa[s..s + 3]) - v > 0.05 {
                not_the_hand += 1;
            }
        }
        // The nearest obstacle's clearance is the step's arm-to-obstacle distance.
        assert!(
            (nearest_surface - out.distance_to_obstacles_m).abs() < 2e-3,
            "step {step}: {nearest_surface} vs {}",
            out.distance_to_obstacles_m
        );
    }
    assert!(
        not_the_hand > 0,
        "some obstacle was nearer another link than the hand"
    );
}

fn glam_len(v: &[f32]) -> f32 {
    (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt()
}
