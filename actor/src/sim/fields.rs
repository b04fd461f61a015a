//! The two hand-written actions of the baselines, shared with the residual policies of
//! `env.base_action`: steering at the target's next position, and the potential field's push
//! away from the obstacles. In action units, before clipping. No allocation: the residual runs
//! on every env step.

use alsac_common::config::TaskConfig;
use rapier3d::glamx::Vec3;

use super::arm::Arm;

/// Distance from an obstacle's surface where the potential field's push starts, m (the
/// `apf` baseline's default and the residual's).
pub const INFLUENCE_M: f32 = 0.15;

/// The action that takes the tool centre point `tcp` to where the target will be after one
/// control period.
pub fn steer(cfg: &TaskConfig, tcp: Vec3, target: Vec3, target_velocity: Vec3) -> Vec3 {
    let period = cfg.physics_dt_secs * cfg.substeps as f32;
    (target + target_velocity * period - tcp) / cfg.action_scale_m
}

/// The potential field's push: for each control point on the arm (the tool centre point and
/// the origins of the last three bodies, the forearm and wrist that meet the obstacles when the
/// hand tracks a low target) within `influence_m` of an obstacle's surface, a push away from
/// that obstacle's centre growing linearly from 0 at `influence_m` to `gain` at contact.
/// `obstacles` yields each obstacle's centre and radius.
pub fn repulsion<I>(arm: &Arm, obstacles: I, gain: f32, influence_m: f32) -> Vec3
where
    I: Iterator<Item = (Vec3, f32)> + Clone,
{
    let bodies = arm.body_count();
    let points = std::iter::once(arm.tcp_pose().translation)
        .chain((bodies.saturating_sub(3)..bodies).map(|b| arm.body_pose(b).translation));
    let mut push = Vec3::ZERO;
    for p in points {
        for (centre, radius) in obstacles.clone() {
            let away = p - centre;
            let length = away.length();
            if length <= 1e-6 {
                continue;
            }
            let surface = length - radius;
            if surface < influence_m {
                let strength = gain * (1.0 - surface.max(0.0) / influence_m);
                push += away / length * strength;
            }
        }
    }
    push
}

/// `a` clipped to the action box.
pub fn clip(a: Vec3) -> [f32; 3] {
    [a.x, a.y, a.z].map(|v| v.clamp(-1.0, 1.0))
}
