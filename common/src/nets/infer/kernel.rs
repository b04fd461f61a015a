//! The products of [`super::FastActor`]: `y[rows, out] (+)= x[rows, inp] w[out, inp]^T`.
//!
//! Up to [`FEW_ROWS`] rows (an actor's envs, one state's tokens) run on a hand-written kernel
//! that reads each weight row once against 4 rows of `x` at a time, with AVX2 and FMA where
//! the CPU has them (detected at run time) and plain loops elsewhere. Hand-written because
//! `gemm` packs the whole weight matrix on every call: at 4 rows the LSTM's `[1024, 256]`
//! recurrence ran at about 12 GFLOP/s there, below one row's matrix-vector rate. More rows
//! (a first window, new weights) run on `gemm`.

/// The most rows the hand-written kernel takes.
pub(super) const FEW_ROWS: usize = 16;

/// `y[rows, out] (+)= x[rows, inp] w[out, inp]^T`: `acc` adds to `y`.
pub(super) fn matmul_t(
    x: &[f32],
    rows: usize,
    inp: usize,
    w: &[f32],
    out: usize,
    y: &mut [f32],
    acc: bool,
) {
    if rows == 0 || out == 0 {
        return;
    }
    assert!(x.len() >= rows * inp && w.len() >= out * inp && y.len() >= rows * out);
    if rows <= FEW_ROWS {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
        {
            // SAFETY: the CPU has AVX2 and FMA (checked just above).
            unsafe { few_rows_avx2(x, rows, inp, w, out, y, acc) };
            return;
        }
        few_rows(x, rows, inp, w, out, y, acc);
        return;
    }
    // SAFETY: the assert keeps every index the strides reach inside the slices (`x` row-major
    // `[rows, inp]`, `w` row-major `[out, inp]` read as its transpose, `y` row-major
    // `[rows, out]`), and `y` is borrowed mutably, so it aliases neither input.
    unsafe {
        gemm::gemm(
            rows,
            out,
            inp,
            y.as_mut_ptr(),
            1,
            out as isize,
            acc,
            x.as_ptr(),
            1,
            inp as isize,
            w.as_ptr(),
            inp as isize,
            1,
            1.0f32,
            1.0f32,
            false,
            false,
            false,
            gemm::Parallelism::None,
        );
    }
}

/// The portable kernel: a dot product per output, in 8 lanes.
fn few_rows(x: &[f32], rows: usize, inp: usize, w: &[f32], out: usize, y: &mut [f32], acc: bool) {
    for r in 0..rows {
        let xr = &x[r * inp..(r + 1) * inp];
        for j in 0..out {
            let wr = &w[j * inp..(j + 1) * inp];
            let mut lanes = [0.0f32; 8];
            let (xc, wc) = (xr.chunks_exact(8), wr.chunks_exact(8));
            let (xt, wt) = (xc.remainder(), wc.remainder());
            for (a, b) in xc.zip(wc) {
                for l in 0..8 {
                    lanes[l] += a[l] * b[l];
                }
            }
            let mut s: f32 = lanes.iter().sum();
            s += xt.iter().zip(wt).map(|(a, b)| a * b).sum::<f32>();
            let o = &mut y[r * out + j];
            *o = if acc { *o + s } else { s };
        }
    }
}

/// The AVX2 kernel: blocks of up to 4 rows of `x` against 2 to 4 weight rows at a time (8 or
/// 4 accumulators, enough to hide FMA's latency; one row is bound by loading the weights),
/// each weight row read once per block.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn few_rows_avx2(
    x: &[f32],
    rows: usize,
    inp: usize,
    w: &[f32],
    out: usize,
    y: &mut [f32],
    acc: bool,
) {
    let mut r0 = 0;
    while r0 < rows {
        let b = Block {
            x,
            r0,
            inp,
            w,
            out,
            acc,
        };
        match rows - r0 {
            1 => block::<1, 4>(b, y),
            2 => block::<2, 4>(b, y),
            3 => block::<3, 2>(b, y),
            _ => block::<4, 2>(b, y),
        }
        r0 += 4;
    }
}

/// Rows `r0..r0 + R` of a product.
#[cfg(target_arch = "x86_64")]
struct Block<'a> {
    x: &'a [f32],
    r0: usize,
    inp: usize,
    w: &'a [f32],
    out: usize,
    acc: bool,
}

/// `R` rows of `x` against `J` weight rows at a time.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn block<const R: usize, const J: usize>(b: Block, y: &mut [f32]) {
    use std::arch::x86_64::*;
    let Block {
        x,
        r0,
        inp,
        w,
        out,
        acc,
    } = b;
    let chunks = inp / 8;
    let tail = chunks * 8;
    let hsum = |v: __m256| -> f32 {
        let s = _mm_add_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps(v, 1));
        let s = _mm_add_ps(s, _mm_movehl_ps(s, s));
        _mm_cvtss_f32(_mm_add_ss(s, _mm_shuffle_ps(s, s, 1)))
    };
    let xr: [&[f32]; R] = std::array::from_fn(|i| &x[(r0 + i) * inp..(r0 + i + 1) * inp]);
    let mut j = 0;
    while j < out {
        let nj = (out - j).min(J);
        // Fewer than J outputs left: the last weight row is repeated and its sums dropped.
        let wr: [&[f32]; J] = std::array::from_fn(|q| {
            let jj = j + q.min(nj - 1);
            &w[jj * inp..(jj + 1) * inp]
        });
        let mut a = [[_mm256_setzero_ps(); R]; J];
        for c in 0..chunks {
            // SAFETY: `c * 8 + 8 <= inp`, the length of every row slice here.
            let wv: [__m256; J] =
                std::array::from_fn(|q| unsafe { _mm256_loadu_ps(wr[q].as_ptr().add(c * 8)) });
            let xv: [__m256; R] =
                std::array::from_fn(|i| unsafe { _mm256_loadu_ps(xr[i].as_ptr().add(c * 8)) });
            for q in 0..J {
                for i in 0..R {
                    a[q][i] = _mm256_fmadd_ps(xv[i], wv[q], a[q][i]);
                }
            }
        }
        for (q, aq) in a.iter().enumerate().take(nj) {
            for (i, v) in aq.iter().enumerate() {
                let mut s = hsum(*v);
                for t in tail..inp {
                    s += xr[i][t] * wr[q][t];
                }
                let o = &mut y[(r0 + i) * out + j + q];
                *o = if acc { *o + s } else { s };
            }
        }
        j += J;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `x w^T` in f64, the reference.
    fn reference(x: &[f32], rows: usize, inp: usize, w: &[f32], out: usize) -> Vec<f64> {
        let mut y = vec![0.0f64; rows * out];
        for r in 0..rows {
            for j in 0..out {
                y[r * out + j] = (0..inp)
                    .map(|i| x[r * inp + i] as f64 * w[j * inp + i] as f64)
                    .sum();
            }
        }
        y
    }

    #[test]
    fn every_kernel_computes_x_times_w_transposed_for_every_shape() {
        let mut rng = crate::rng::Rng::new(4);
        // Odd sizes reach every remainder: rows not a multiple of 4, outputs odd, inputs not a
        // multiple of 8; 17 and 40 rows go to gemm.
        for (rows, inp, out) in [
            (1, 30, 7),
            (2, 17, 6),
            (3, 13, 5),
            (4, 256, 1024),
            (5, 6, 9),
            (16, 9, 3),
            (17, 33, 11),
            (40, 64, 8),
        ] {
            let x: Vec<f32> = (0..rows * inp)
                .map(|_| rng.next_f64() as f32 - 0.5)
                .collect();
            let w: Vec<f32> = (0..out * inp)
                .map(|_| rng.next_f64() as f32 - 0.5)
                .collect();
            let want = reference(&x, rows, inp, &w, out);
            let check = |y: &[f32], what: &str, base: f64| {
                for (i, (a, b)) in y.iter().zip(&want).enumerate() {
                    assert!(
                        (*a as f64 - base - b).abs() < 1e-4,
                        "{what} {rows}x{inp}x{out}, element {i}: {a} vs {}",
                        b + base
                    );
                }
            };
            let mut y = vec![1.0f32; rows * out];
            matmul_t(&x, rows, inp, &w, out, &mut y, false);
            check(&y, "dispatched", 0.0);
            let mut y = vec![1.0f32; rows * out];
            matmul_t(&x, rows, inp, &w, out, &mut y, true);
            check(&y, "dispatched, accumulating", 1.0);
            if rows <= FEW_ROWS {
                let mut y = vec![1.0f32; rows * out];
                few_rows(&x, rows, inp, &w, out, &mut y, true);
                check(&y, "portable", 1.0);
            }
        }
    }
}
