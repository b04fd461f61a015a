//! Inverse kinematics of a serial arm: damped least squares on the analytic Jacobian of the
//! tool centre point (position and orientation), a posture term in the Jacobian's null space,
//! a bounded step per iteration and joint limits kept inside a margin.
//!
//! Hand-written, not rapier's `Multibody::inverse_kinematics`: that solver knows no joint
//! limits and no posture. Its solution was clamped to the limits afterwards, which breaks the
//! pose it solved for; from there on each solve started from an inconsistent configuration,
//! the orientation drifted away from "pointing down" and the hand left the workspace (measured:
//! after 70 random actions, steering at the target tracked it on 62% of the following steps
//! instead of 100%, with wrists at their limits and the hand below the table). Kinematics
//! here are in f64 on the URDF's own frames, so the solver needs no simulation state.

use rapier3d::glamx::{DQuat, DVec3};

use super::model::Frame;

/// The solver's knobs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IkOptions {
    /// Damping lambda of the least squares (m, and rad for the orientation rows).
    pub damping: f64,
    /// Iterations per solve at most.
    pub max_iters: usize,
    /// Position error that ends the iterations, m.
    pub tolerance_m: f64,
    /// Orientation error that ends the iterations, rad.
    pub tolerance_rad: f64,
    /// Fraction of the way to the rest posture asked for per iteration.
    pub posture_gain: f64,
    /// Weight mu of that request against the task (rows in m and rad).
    pub posture_weight: f64,
    /// Largest change of any joint per iteration, rad.
    pub max_step_rad: f64,
    /// Distance kept from each joint limit, rad.
    pub limit_margin_rad: f64,
}

impl Default for IkOptions {
    fn default() -> Self {
        Self {
            damping: 0.05,
            max_iters: 10,
            tolerance_m: 1e-4,
            tolerance_rad: 1e-3,
            posture_gain: 0.1,
            posture_weight: 0.1,
            max_step_rad: 0.2,
            limit_margin_rad: 0.02,
        }
    }
}

/// A serial chain of revolute joints from a fixed base to the tool centre point.
#[derive(Debug, Clone)]
pub struct Chain {
    /// Per joint: the fixed transform from the previous joint's moving frame (or the base)
    /// to this joint's frame, and the joint axis in that frame.
    joints: Vec<(Frame, DVec3)>,
    /// The tool centre point in the last joint's moving frame.
    tcp: Frame,
    lower: Vec<f64>,
    upper: Vec<f64>,
    // Scratch, so that a solve allocates nothing.
    origins: Vec<DVec3>,
    axes: Vec<DVec3>,
    jac: Vec<[f64; 6]>,
    normal: Vec<f64>,
    q: Vec<f64>,
    dq: Vec<f64>,
}

/// Solves `a x = b` in place (`b` becomes `x`) for a symmetric positive definite `n x n`
/// row-major `a`, which is overwritten by its Cholesky factor.
fn cholesky_solve(a: &mut [f64], b: &mut [f64], n: usize) {
    for i in 0..n {
        for j in 0..=i {
            let mut s = a[i * n + j];
            for k in 0..j {
                s -= a[i * n + k] * a[j * n + k];
            }
            a[i * n + j] = if i == j {
                s.max(1e-300).sqrt()
            } else {
                s / a[j * n + j]
            };
        }
    }
    for i in 0..n {
        let mut s = b[i];
        for k in 0..i {
            s -= a[i * n + k] * b[k];
        }
        b[i] = s / a[i * n + i];
    }
    for i in (0..n).rev() {
        let mut s = b[i];
        for k in i + 1..n {
            s -= a[k * n + i] * b[k];
        }
        b[i] = s / a[i * n + i];
    }
}

impl Chain {
    /// A chain of `joints` (fixed transform, axis) ending at `tcp`, with joint limits.
    pub fn new(joints: Vec<(Frame, DVec3)>, tcp: Frame, lower: Vec<f64>, upper: Vec<f64>) -> Self {
        let n = joints.len();
        Self {
            joints,
            tcp,
            lower,
            upper,
            origins: vec![DVec3::ZERO; n],
            axes: vec![DVec3::ZERO; n],
            jac: vec![[0.0; 6]; n],
            normal: vec![0.0; n * n],
            q: vec![0.0; n],
            dq: vec![0.0; n],
        }
    }

    /// Joints.
    pub fn dofs(&self) -> usize {
        self.joints.len()
    }

    /// The tool centre point at `q`, recording each joint's world origin and axis.
    fn forward(&mut self, q: &[f64]) -> Frame {
        let mut t = Frame::IDENTITY;
        for (i, (fixed, axis)) in self.joints.iter().enumerate() {
            t = t.then(fixed);
            self.origins[i] = t.translation;
            self.axes[i] = t.rotation * *axis;
            t = t.then(&Frame {
                translation: DVec3::ZERO,
                rotation: DQuat::from_axis_angle(*axis, q[i]),
            });
        }
        t.then(&self.tcp)
    }

    /// The tool centre point at `q`.
    pub fn tcp(&mut self, q: &[f64]) -> Frame {
        self.forward(q)
    }

    /// Joint angles near `start` that put the tool centre point at `goal`, within the limits;
    /// `rest` is the posture preferred in the null space. Writes them into `out`.
    pub fn solve(
        &mut self,
        start: &[f64],
        goal: &Frame,
        rest: &[f64],
        o: &IkOptions,
        out: &mut [f64],
    ) {
        let n = self.dofs();
        let mut q = std::mem::take(&mut self.q);
        let mut dq = std::mem::take(&mut self.dq);
        for i in 0..n {
            q[i] = start[i].clamp(
                self.lower[i] + o.limit_margin_rad,
                self.upper[i] - o.limit_margin_rad,
            );
        }
        let lambda2 = o.damping * o.damping;
        for iter in 0..o.max_iters {
            let tcp = self.forward(&q);
            let ep = goal.translation - tcp.translation;
            // Orientation error as a rotation vector (the shorter way round).
            let mut qe = goal.rotation * tcp.rotation.conjugate();
            if qe.w < 0.0 {
                qe = -qe;
            }
            let ew = DVec3::new(qe.x, qe.y, qe.z) * 2.0;
            if ep.length() < o.tolerance_m && ew.length() < o.tolerance_rad {
                break;
            }
            let e = [ep.x, ep.y, ep.z, ew.x, ew.y, ew.z];
            for i in 0..n {
                let v = self.axes[i].cross(tcp.translation - self.origins[i]);
                let w = self.axes[i];
                self.jac[i] = [v.x, v.y, v.z, w.x, w.y, w.z];
            }
            // Regularised least squares: minimise |J dq - e|^2 + lambda^2 |dq|^2
            // + mu^2 |dq - v|^2 with v the step towards the rest posture. Unlike a strict
            // null-space projection, the posture term still acts where J loses rank, so a
            // stretched (singular) arm bends back instead of staying stuck.
            // The second half of the iterations is plain damped least squares: the posture
            // has done its work (away from singularities) and no longer biases the pose.
            let mu2 = if 2 * iter < o.max_iters {
                o.posture_weight * o.posture_weight
            } else {
                0.0
            };
            for r in 0..n {
                for c in 0..n {
                    let v: f64 = (0..6).map(|k| self.jac[r][k] * self.jac[c][k]).sum();
                    self.normal[r * n + c] = v + if r == c { lambda2 + mu2 } else { 0.0 };
                }
                let jte: f64 = (0..6).map(|k| self.jac[r][k] * e[k]).sum();
                dq[r] = jte + mu2 * o.posture_gain * (rest[r] - q[r]);
            }
            cholesky_solve(&mut self.normal, &mut dq, n);
            let largest = dq.iter().take(n).fold(0.0f64, |m, v| m.max(v.abs()));
            let scale = if largest > o.max_step_rad {
                o.max_step_rad / largest
            } else {
                1.0
            };
            for i in 0..n {
                q[i] = (q[i] + scale * dq[i]).clamp(
                    self.lower[i] + o.limit_margin_rad,
                    self.upper[i] - o.limit_margin_rad,
                );
            }
        }
        out[..n].copy_from_slice(&q[..n]);
        self.q = q;
        self.dq = dq;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_cholesky_solve_inverts_a_known_system() {
        let n = 7;
        let mut a = vec![0.0f64; n * n];
        for i in 0..n {
            for j in 0..n {
                a[i * n + j] = if i == j {
                    4.0 + i as f64
                } else {
                    0.5 / (1.0 + (i + j) as f64)
                };
            }
        }
        let x = [1.0, -2.0, 0.5, 3.0, 0.0, -1.0, 0.25];
        let mut b: Vec<f64> = (0..n)
            .map(|i| (0..n).map(|j| a[i * n + j] * x[j]).sum())
            .collect();
        cholesky_solve(&mut a, &mut b, n);
        for i in 0..n {
            assert!((b[i] - x[i]).abs() < 1e-12, "{b:?}");
        }
    }
}
