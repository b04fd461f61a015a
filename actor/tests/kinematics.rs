//! The shipped Panda against Franka's published kinematic model, the motors and the IK.

use std::f64::consts::{FRAC_PI_2, FRAC_PI_4};
use std::path::{Path, PathBuf};

use alsac_actor::sim::arm::Arm;
use alsac_actor::sim::env::{TCP_LINK, TCP_OFFSET_M};
use alsac_actor::sim::RobotModel;
use rapier3d::glamx::{DMat4, DVec3, Quat, Vec3};
use rapier3d::math::Pose;

fn panda_path() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../assets/panda/panda.urdf")
}

fn panda() -> RobotModel {
    RobotModel::from_file(&panda_path()).expect("the shipped Panda loads")
}

/// Franka's modified (Craig) DH table: (a_{i-1}, d_i, alpha_{i-1}) for joints 1..7 and the
/// flange, from the Franka Control Interface documentation.
const DH: [(f64, f64, f64); 8] = [
    (0.0, 0.333, 0.0),
    (0.0, 0.0, -FRAC_PI_2),
    (0.0, 0.316, FRAC_PI_2),
    (0.0825, 0.0, FRAC_PI_2),
    (-0.0825, 0.384, -FRAC_PI_2),
    (0.0, 0.0, FRAC_PI_2),
    (0.088, 0.0, FRAC_PI_2),
    (0.0, 0.107, 0.0),
];

fn dh_frames(q: &[f64; 7]) -> Vec<DMat4> {
    let mut t = DMat4::IDENTITY;
    let mut out = Vec::new();
    for (i, (a, d, alpha)) in DH.iter().enumerate() {
        let theta = if i < 7 { q[i] } else { 0.0 };
        t = t
            * DMat4::from_rotation_x(*alpha)
            * DMat4::from_translation(DVec3::new(*a, 0.0, 0.0))
            * DMat4::from_rotation_z(theta)
            * DMat4::from_translation(DVec3::new(0.0, 0.0, *d));
        out.push(t);
    }
    out
}

/// IK calls (10 damped-least-squares iterations each) per target, applied kinematically.
const ROUNDS: usize = 10;
const READY: [f64; 7] = [
    0.0,
    -FRAC_PI_4,
    0.0,
    -3.0 * FRAC_PI_4,
    0.0,
    FRAC_PI_2,
    FRAC_PI_4,
];

#[test]
fn forward_kinematics_matches_frankas_dh_model_within_a_millimetre() {
    let model = panda();
    let configs: [[f64; 7]; 5] = [
        [0.0; 7],
        READY,
        [0.5, -0.3, 0.8, -1.9, 0.4, 1.2, -0.7],
        [-1.2, 0.6, -0.4, -0.5, 2.0, 3.0, 2.5],
        [2.8, 1.7, 2.8, -3.0, -2.8, 0.0, -2.8],
    ];
    for q in configs {
        let frames = model.forward_kinematics(&q).expect("7 values");
        let dh = dh_frames(&q);
        for (i, name) in [
            "panda_link1",
            "panda_link2",
            "panda_link3",
            "panda_link4",
            "panda_link5",
            "panda_link6",
            "panda_link7",
            "panda_link8",
        ]
        .iter()
        .enumerate()
        {
            let f = frames[model.link(name).expect("link exists")];
            let p = dh[i].w_axis.truncate();
            assert!(
                (f.translation - p).length() < 1e-3,
                "{name} at {q:?}: {:?} vs {p:?}",
                f.translation
            );
            // Orientation too: every axis within 1e-6.
            for (axis, col) in [
                (DVec3::X, dh[i].x_axis),
                (DVec3::Y, dh[i].y_axis),
                (DVec3::Z, dh[i].z_axis),
            ] {
                assert!(
                    (f.rotation * axis - col.truncate()).length() < 1e-6,
                    "{name} axes at {q:?}"
                );
            }
        }
    }
}

#[test]
fn the_ready_pose_puts_the_tool_centre_point_where_franka_says() {
    let model = panda();
    let frames = model.forward_kinematics(&READY).expect("7 values");
    let hand = frames[model.link("panda_hand").expect("hand")];
    let tcp = hand.point(DVec3::new(0.0, 0.0, TCP_OFFSET_M));
    assert!(
        (tcp - DVec3::new(0.3069, 0.0, 0.4869)).length() < 2e-3,
        "{tcp:?}"
    );
    // Pointing down.
    assert!((hand.rotation * DVec3::Z - DVec3::NEG_Z).length() < 1e-6);
    let tcp_frame = frames[model.link("panda_hand_tcp").expect("tcp frame")];
    assert!((tcp_frame.translation - tcp).length() < 1e-9);
}

#[test]
fn a_wrong_number_of_joint_values_is_an_error() {
    let err = panda().forward_kinematics(&[0.0; 6]).expect_err("6 of 7");
    assert!(err.to_string().contains("7 actuated joints"), "{err}");
}

fn arm() -> Arm {
    Arm::new(&panda(), TCP_LINK, TCP_OFFSET_M, 1.0 / 240.0, 0.01).expect("arm builds")
}

#[test]
fn motors_hold_and_track_within_a_few_milliradians() {
    let mut arm = arm();
    let ready: Vec<f32> = READY.iter().map(|v| *v as f32).collect();
    arm.set_configuration(&ready);
    let mut q = vec![0.0; 7];
    for _ in 0..240 {
        arm.step();
    }
    arm.joint_positions(&mut q);
    for k in 0..7 {
        assert!(
            (q[k] - ready[k]).abs() < 5e-3,
            "joint {k} sagged to {} from {}",
            q[k],
            ready[k]
        );
    }
    // A new target 0.2 rad away on every joint: reached and held after half a second.
    let target: Vec<f32> = ready
        .iter()
        .enumerate()
        .map(|(k, v)| v + if k % 2 == 0 { 0.2 } else { -0.2 })
        .collect();
    arm.set_targets(&target);
    for _ in 0..120 {
        arm.step();
    }
    arm.joint_positions(&mut q);
    for k in 0..7 {
        assert!(
            (q[k] - target[k]).abs() < 5e-3,
            "joint {k} at {} for {}",
            q[k],
            target[k]
        );
    }
}

#[test]
fn joint_limits_are_enforced() {
    let mut arm = arm();
    let ready: Vec<f32> = READY.iter().map(|v| *v as f32).collect();
    arm.set_configuration(&ready);
    let mut beyond = ready.clone();
    beyond[3] = 1.0; // joint 4's upper limit is -0.0698
    arm.set_targets(&beyond);
    assert!(
        (arm.targets()[3] - (-0.0698)).abs() < 1e-6,
        "targets are clamped"
    );
    for _ in 0..480 {
        arm.step();
    }
    let mut q = vec![0.0; 7];
    arm.joint_positions(&mut q);
    assert!(q[3] <= -0.0698 + 5e-3, "joint 4 went to {}", q[3]);
}

#[test]
fn ik_reaches_targets_across_the_workspace_within_a_millimetre() {
    let mut arm = arm();
    let ready: Vec<f32> = READY.iter().map(|v| *v as f32).collect();
    arm.set_configuration(&ready);
    let down: Quat = arm.tcp_pose().rotation;
    let (lower, upper) = {
        let (l, u) = arm.limits();
        (l.to_vec(), u.to_vec())
    };
    let mut q = vec![0.0; 7];
    let mut worst: f32 = 0.0;
    // The region the target moves in (SPEC section 2): corners, edges and centre.
    for x in [0.35f32, 0.45, 0.55] {
        for y in [-0.3f32, 0.0, 0.3] {
            for z in [0.15f32, 0.325, 0.5] {
                arm.set_configuration(&ready);
                let target = Pose::from_parts(Vec3::new(x, y, z), down);
                // IK from the current configuration, applied kinematically, a few rounds.
                for _ in 0..ROUNDS {
                    arm.inverse_kinematics(&target, &mut q);
                    arm.set_configuration(&q);
                }
                let err = (arm.tcp_pose().translation - target.translation).length();
                worst = worst.max(err);
                assert!(err < 1e-3, "({x}, {y}, {z}): {err} m off");
                for k in 0..7 {
                    assert!(
                        q[k] >= lower[k] - 1e-6 && q[k] <= upper[k] + 1e-6,
                        "joint {k} outside limits"
                    );
                }
            }
        }
    }
    eprintln!("worst IK error {worst} m");
}

/// Joint 7 swung 1 rad for a quarter second, with the URDF's effort limit replaced by `effort`.
fn joint7_travel(effort: &str) -> f32 {
    let text = std::fs::read_to_string(panda_path()).expect("urdf");
    let marker = "<limit lower=\"-2.8973\" upper=\"2.8973\" effort=\"12\"";
    let last = text.rfind(marker).expect("joint 7's limit");
    let mut edited = text.clone();
    edited.replace_range(
        last..last + marker.len(),
        &format!("<limit lower=\"-2.8973\" upper=\"2.8973\" effort=\"{effort}\""),
    );
    let model = RobotModel::from_str(&edited, &panda_path()).expect("edited URDF");
    let mut arm = Arm::new(&model, TCP_LINK, TCP_OFFSET_M, 1.0 / 240.0, 0.01).expect("arm");
    let ready: Vec<f32> = READY.iter().map(|v| *v as f32).collect();
    arm.set_configuration(&ready);
    let mut target = ready.clone();
    target[6] += 1.0;
    arm.set_targets(&target);
    for _ in 0..60 {
        arm.step();
    }
    let mut q = vec![0.0; 7];
    arm.joint_positions(&mut q);
    q[6] - ready[6]
}

#[test]
fn effort_limits_from_the_urdf_are_respected() {
    // With Franka's 12 N m the wrist gets there; capped at 0.05 N m it cannot accelerate its
    // inertia to follow (rapier ignores URDF efforts: the loader caps the motor force).
    let strong = joint7_travel("12");
    let weak = joint7_travel("0.05");
    assert!(strong > 0.9, "12 N m moved joint 7 by {strong} rad");
    assert!(weak < 0.5 * strong, "0.05 N m moved it by {weak} rad");
}
