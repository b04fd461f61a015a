//! PPO's arithmetic, free of the networks: GAE over a segment, decoupled PPO's clipped
//! surrogate, the (optionally clipped) value loss, the global gradient-norm clip and the
//! explained variance of the value estimates. Each is checked against hand-computed values in
//! `learner/tests/ppo.rs`.

use alsac_common::nets::candle::{backprop::GradStore, Tensor, Var};
use alsac_common::nets::candle_nn::VarMap;

use crate::algorithm::CandleError;

/// Generalised advantage estimation over one segment of T steps, written into `advantages` and
/// `returns` (advantage + value). An episode's end cuts the recursion: after a terminal the next
/// value is 0, after a truncation it is `next_values[t]`, and after the segment's last step it
/// is `bootstrap`.
#[allow(clippy::too_many_arguments)]
pub fn gae(
    rewards: &[f32],
    values: &[f32],
    terminals: &[f32],
    truncated: &[f32],
    next_values: &[f32],
    bootstrap: f32,
    gamma: f64,
    lambda: f64,
    advantages: &mut [f32],
    returns: &mut [f32],
) {
    let t_len = rewards.len();
    let mut carry = 0.0f64;
    for t in (0..t_len).rev() {
        let (next_value, continues) = if terminals[t] > 0.5 {
            (0.0, false)
        } else if truncated[t] > 0.5 {
            (f64::from(next_values[t]), false)
        } else if t + 1 == t_len {
            (f64::from(bootstrap), false)
        } else {
            (f64::from(values[t + 1]), true)
        };
        let delta = f64::from(rewards[t]) + gamma * next_value - f64::from(values[t]);
        carry = delta
            + if continues {
                gamma * lambda * carry
            } else {
                0.0
            };
        advantages[t] = carry as f32;
        returns[t] = (carry + f64::from(values[t])) as f32;
    }
}

/// Decoupled PPO's clipped surrogate, `-mean(w min(r A, clip(r, 1 - eps, 1 + eps) A))`: `r` the
/// ratio to the proximal policy, `w` the proximal over the behaviour probability (a constant),
/// all `[B]`. With every `w` 1 it is PPO's clipped surrogate.
pub fn decoupled_surrogate_loss(
    ratio: &Tensor,
    weights: &Tensor,
    advantages: &Tensor,
    clip: f64,
) -> Result<Tensor, CandleError> {
    let unclipped = (ratio * advantages)?;
    let clipped = (ratio.clamp(1.0 - clip, 1.0 + clip)? * advantages)?;
    (unclipped.minimum(&clipped)? * weights)?.mean_all()?.neg()
}

/// The value loss, `0.5 mean((v - R)^2)`, or with a clip `c` around the collecting value,
/// `0.5 mean(max((v - R)^2, (v_old + clip(v - v_old, -c, c) - R)^2))`.
pub fn value_loss(
    values: &Tensor,
    old_values: &Tensor,
    returns: &Tensor,
    clip: Option<f64>,
) -> Result<Tensor, CandleError> {
    let unclipped = (values - returns)?.sqr()?;
    let per_item = match clip {
        None => unclipped,
        Some(c) => {
            let clipped_v = (old_values + (values - old_values)?.clamp(-c, c)?)?;
            unclipped.maximum(&(clipped_v - returns)?.sqr()?)?
        }
    };
    per_item.mean_all()? * 0.5
}

/// Scales every gradient of `vars` so that their global L2 norm is at most `max_norm`;
/// returns the norm before clipping.
pub fn clip_grad_norm(
    vars: &VarMap,
    grads: &mut GradStore,
    max_norm: f64,
) -> Result<f64, CandleError> {
    let all: Vec<Var> = vars.all_vars();
    let mut sq = 0.0f64;
    for v in &all {
        if let Some(g) = grads.get(v.as_tensor()) {
            sq += f64::from(g.sqr()?.sum_all()?.to_scalar::<f32>()?);
        }
    }
    let norm = sq.sqrt();
    if norm > max_norm && norm.is_finite() {
        let scale = max_norm / (norm + 1e-6);
        for v in &all {
            if let Some(g) = grads.remove(v.as_tensor()) {
                grads.insert(v.as_tensor(), (g * scale)?);
            }
        }
    }
    Ok(norm)
}

/// `1 - Var(y - x) / Var(y)`; 0 when `y` does not vary.
pub fn explained_variance(y: &[f32], x: &[f32]) -> f32 {
    let n = y.len().min(x.len());
    if n < 2 {
        return 0.0;
    }
    let var = |v: &mut dyn Iterator<Item = f64>| {
        let items: Vec<f64> = v.collect();
        let mean = items.iter().sum::<f64>() / items.len() as f64;
        items.iter().map(|a| (a - mean).powi(2)).sum::<f64>() / items.len() as f64
    };
    let vy = var(&mut y[..n].iter().map(|a| f64::from(*a)));
    if vy <= 0.0 {
        return 0.0;
    }
    let vd = var(&mut y[..n].iter().zip(&x[..n]).map(|(a, b)| f64::from(a - b)));
    (1.0 - vd / vy) as f32
}
