//! The element-wise math every layer shares: tape buffers, Adam's and Polyak's updates, the
//! ReLU's backward pass, a linear layer's bias and activation, row sums, and the vectorisable
//! `exp`, `sigmoid` and `tanh`.

/// Resizes a tape buffer; a buffer already of that length is left as it is (no zero fill).
pub fn ensure(v: &mut Vec<f32>, n: usize) {
    if v.len() != n {
        v.resize(n, 0.0);
    }
}

multiversion! {
    /// Adam's update of `p` from `g` with moments `m`, `v` in place, the reference's
    /// arithmetic: `m = b1 m + c1 g`, `v = b2 v + c2 g^2`, `p -= lr (m inv1) / (sqrt(v inv2) + eps)`.
    pub fn adam_update(
        p: &mut [f32],
        g: &[f32],
        m: &mut [f32],
        v: &mut [f32],
        b1: f32,
        c1: f32,
        b2: f32,
        c2: f32,
        inv1: f32,
        inv2: f32,
        eps: f32,
        lr: f32,
    ) {
        for (((p, g), m), v) in p.iter_mut().zip(g).zip(m.iter_mut()).zip(v.iter_mut()) {
            *m = *m * b1 + *g * c1;
            *v = *v * b2 + (*g * *g) * c2;
            let update = (*m * inv1) / ((*v * inv2).sqrt() + eps);
            *p -= update * lr;
        }
    }
}

multiversion! {
    /// `target = tau online + keep target`.
    pub fn polyak(target: &mut [f32], online: &[f32], tau: f32, keep: f32) {
        for (t, s) in target.iter_mut().zip(online) {
            *t = *s * tau + *t * keep;
        }
    }
}

multiversion! {
    /// `dy *= (y > 0)`: the ReLU's backward pass from its output.
    pub fn relu_back(dy: &mut [f32], y: &[f32]) {
        for (d, &y) in dy.iter_mut().zip(y) {
            *d = if y > 0.0 { *d } else { 0.0 };
        }
    }
}

multiversion! {
    /// `y += bias` (plus row `r % period` of `extra` on row `r`), then `max(y, 0)` when `relu`:
    /// the tail of a linear layer, in one pass.
    pub(super) fn bias_act(
        y: &mut [f32],
        bias: &[f32],
        extra: Option<(&[f32], usize)>,
        relu: bool,
    ) {
        let w = bias.len();
        for (r, row) in y.chunks_exact_mut(w).enumerate() {
            match extra {
                Some((e, period)) => {
                    let e = &e[(r % period) * w..(r % period + 1) * w];
                    for ((v, b), e) in row.iter_mut().zip(bias).zip(e) {
                        *v = *v + b + e;
                    }
                }
                None => {
                    for (v, b) in row.iter_mut().zip(bias) {
                        *v += b;
                    }
                }
            }
            if relu {
                for v in row.iter_mut() {
                    *v = v.max(0.0);
                }
            }
        }
    }
}

multiversion! {
    /// `sum[r % period] += row r` of `x[rows, w]` (period 1: the column sums, a bias gradient).
    pub fn add_rows(sum: &mut [f32], x: &[f32], w: usize, period: usize) {
        for (r, row) in x.chunks_exact(w).enumerate() {
            let s = &mut sum[(r % period) * w..(r % period + 1) * w];
            for (s, v) in s.iter_mut().zip(row) {
                *s += v;
            }
        }
    }
}

/// `e^x` for f32 without a library call, so that loops over slices vectorise: `x = n ln 2 + r`
/// with `|r| <= ln 2 / 2`, a degree-6 Taylor polynomial for `e^r` (relative error below 2e-7,
/// about one rounding step), and `2^n` built in the exponent bits.
#[inline(always)]
pub fn exp(x: f32) -> f32 {
    let x = x.clamp(-87.0, 88.0);
    // Round to nearest through the 1.5 * 2^23 trick (no branch, no library call).
    let n = (x * std::f32::consts::LOG2_E + 12_582_912.0) - 12_582_912.0;
    let r = (x - n * 0.693_145_75) - n * 1.428_606_8e-6;
    let p = 1.0
        + r * (1.0
            + r * (0.5
                + r * (1.0 / 6.0 + r * (1.0 / 24.0 + r * (1.0 / 120.0 + r * (1.0 / 720.0))))));
    let bits = ((n as i32 + 127) as u32) << 23;
    p * f32::from_bits(bits)
}

/// `1 / (1 + e^-x)`.
#[inline(always)]
pub fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + exp(-x))
}

/// `tanh x = 1 - 2 / (e^(2x) + 1)`: absolute error about 1e-7.
#[inline(always)]
pub fn tanh(x: f32) -> f32 {
    1.0 - 2.0 / (exp(2.0 * x) + 1.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exp_sigmoid_and_tanh_match_the_library_to_rounding() {
        let mut worst = (0.0f32, 0.0f32, 0.0f32);
        for i in -20_000..=20_000 {
            let x = i as f32 * 0.004; // -80 .. 80
            let e = (exp(x) - x.exp()).abs() / x.exp();
            worst.0 = worst.0.max(e);
            worst.1 = worst.1.max((sigmoid(x) - 1.0 / (1.0 + (-x).exp())).abs());
            worst.2 = worst.2.max((tanh(x) - x.tanh()).abs());
        }
        assert!(worst.0 < 5e-7, "exp relative error {}", worst.0);
        assert!(worst.1 < 2e-7, "sigmoid error {}", worst.1);
        assert!(worst.2 < 3e-7, "tanh error {}", worst.2);
        assert_eq!(exp(-1000.0), exp(-87.0));
        assert!(tanh(1000.0) == 1.0 && tanh(-1000.0) == -1.0);
    }
}
