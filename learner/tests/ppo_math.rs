//! PPO's arithmetic against values computed by hand: GAE across terminals, truncations and
//! the segment's end, the clipped surrogate and value losses, and the diagonal Gaussian's
//! log-density and entropy.

use alsac_common::nets::candle::{Device, Tensor};
use alsac_common::nets::onpolicy::{diag_gaussian_entropy, diag_gaussian_log_prob};
use alsac_learner::ppo::{decoupled_surrogate_loss, explained_variance, gae, value_loss};

fn close(a: f32, b: f64, what: &str) {
    assert!(
        (f64::from(a) - b).abs() < 1e-5 * (1.0 + b.abs()),
        "{what}: {a} vs {b}"
    );
}

fn t1(v: &[f32]) -> Tensor {
    Tensor::from_slice(v, v.len(), &Device::Cpu).expect("tensor")
}
#[test]
fn gae_cuts_at_terminals_truncations_and_the_segment_end() {
    // Steps 0-1 end in a terminal at 1; steps 2-3 end in a truncation at 3 (next value 5);
    // step 4 is cut by the segment's end (bootstrap 7).
    let rewards = [1.0, 2.0, 3.0, 4.0, 5.0];
    let values = [0.5, 1.5, 2.5, 3.5, 4.5];
    let terminals = [0.0, 1.0, 0.0, 0.0, 0.0];
    let truncated = [0.0, 0.0, 0.0, 1.0, 0.0];
    let next_values = [9.0, 9.0, 9.0, 5.0, 9.0];
    let (g, l) = (0.9f64, 0.8f64);
    let (mut adv, mut ret) = ([0.0f32; 5], [0.0f32; 5]);
    gae(
        &rewards,
        &values,
        &terminals,
        &truncated,
        &next_values,
        7.0,
        g,
        l,
        &mut adv,
        &mut ret,
    );
    let d4 = 5.0 + g * 7.0 - 4.5;
    let d3 = 4.0 + g * 5.0 - 3.5;
    let d2 = 3.0 + g * 3.5 - 2.5;
    let d1 = 2.0 - 1.5;
    let d0 = 1.0 + g * 1.5 - 0.5;
    let want = [d0 + g * l * d1, d1, d2 + g * l * d3, d3, d4];
    for (t, w) in want.iter().enumerate() {
        close(adv[t], *w, &format!("advantage {t}"));
        close(ret[t], *w + f64::from(values[t]), &format!("return {t}"));
    }
}

#[test]
fn the_clipped_surrogate_and_value_losses_match_hand_values() {
    let ratio = t1(&[0.5, 1.1, 1.5, 0.7]);
    let adv = t1(&[1.0, -2.0, 3.0, -1.0]);
    // min(rA, clip(r) A): 0.5 (0.8 clipped is larger), -2.2, 3.6 (1.2 clipped), -0.8 (clip 0.8).
    let want = -(0.5 - 2.2 + 3.6 - 0.8) / 4.0;
    let got = decoupled_surrogate_loss(&ratio, &t1(&[1.0; 4]), &adv, 0.2)
        .and_then(|t| t.to_scalar::<f32>())
        .expect("loss");
    close(got, want, "surrogate");
    // Weighted by pi_prox / pi_behaviour item by item, after the min.
    let w = [2.0, 0.5, 1.0, 0.25];
    let want = -(2.0 * 0.5 - 0.5 * 2.2 + 3.6 - 0.25 * 0.8) / 4.0;
    let got = decoupled_surrogate_loss(&ratio, &t1(&w), &adv, 0.2)
        .and_then(|t| t.to_scalar::<f32>())
        .expect("weighted loss");
    close(got, want, "decoupled surrogate");

    let v = t1(&[1.0, 3.0]);
    let old = t1(&[0.0, 2.9]);
    let ret = t1(&[2.0, 0.0]);
    let plain = value_loss(&v, &old, &ret, None)
        .and_then(|t| t.to_scalar::<f32>())
        .expect("plain");
    close(plain, 0.5 * (1.0 + 9.0) / 2.0, "unclipped value loss");
    // Clipped to old +- 0.5: 0.5 (error 1.5^2 > 1^2) and 3.0 (within: 9): max each.
    let clipped = value_loss(&v, &old, &ret, Some(0.5))
        .and_then(|t| t.to_scalar::<f32>())
        .expect("clipped");
    close(clipped, 0.5 * (2.25 + 9.0) / 2.0, "clipped value loss");
}

#[test]
fn the_gaussian_density_and_entropy_match_their_formulas() {
    let dev = Device::Cpu;
    let mean = Tensor::from_slice(&[0.1f32, -0.2, 0.3, 0.0, 0.5, -1.0], (2, 3), &dev).expect("m");
    let log_std = t1(&[-0.5, 0.0, 0.7]);
    let a = Tensor::from_slice(&[0.4f32, 0.4, -0.6, 1.2, 0.5, 0.0], (2, 3), &dev).expect("a");
    let got: Vec<f32> = diag_gaussian_log_prob(&mean, &log_std, &a)
        .and_then(|t| t.to_vec1())
        .expect("log prob");
    let (m, s, x) = (
        [[0.1, -0.2, 0.3], [0.0, 0.5, -1.0]],
        [-0.5f64, 0.0, 0.7],
        [[0.4, 0.4, -0.6], [1.2, 0.5, 0.0]],
    );
    for row in 0..2 {
        let want: f64 = (0..3)
            .map(|j| {
                let z = (x[row][j] - m[row][j]) / s[j].exp();
                -0.5 * z * z - s[j] - 0.5 * std::f64::consts::TAU.ln()
            })
            .sum();
        close(got[row], want, "log prob");
    }
    let h = diag_gaussian_entropy(&log_std)
        .and_then(|t| t.to_scalar::<f32>())
        .expect("entropy");
    let want: f64 = s
        .iter()
        .map(|l| l + 0.5 * (std::f64::consts::TAU * std::f64::consts::E).ln())
        .sum();
    close(h, want, "entropy");
    close(
        explained_variance(&[1.0, 2.0, 3.0], &[1.0, 2.0, 3.0]),
        1.0,
        "ev",
    );
}
