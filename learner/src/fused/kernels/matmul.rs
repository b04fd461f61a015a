//! Matrix products on the `gemm` crate (AVX-512 when present), and their thread count.

/// Matrix-product threads: 1 runs on the calling thread, more use rayon.
#[derive(Debug, Clone, Copy)]
pub struct Threads(pub usize);

impl Threads {
    fn parallelism(self) -> gemm::Parallelism {
        if self.0 > 1 {
            gemm::Parallelism::Rayon(self.0)
        } else {
            gemm::Parallelism::None
        }
    }
}

/// `c[m, n] (=|+=) op(a) op(b)`: `a` is `[m, k]` (or, with `ta`, stored as `[k, m]`), `b` is
/// `[k, n]` (or, with `tb`, stored as `[n, k]`). `acc` adds to `c` instead of overwriting it.
#[allow(clippy::too_many_arguments)]
pub fn mm(
    m: usize,
    n: usize,
    k: usize,
    a: &[f32],
    ta: bool,
    b: &[f32],
    tb: bool,
    c: &mut [f32],
    acc: bool,
    th: Threads,
) {
    if m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        if !acc {
            c[..m * n].fill(0.0);
        }
        return;
    }
    assert!(a.len() >= m * k && b.len() >= k * n && c.len() >= m * n);
    let (a_cs, a_rs) = if ta { (m as isize, 1) } else { (1, k as isize) };
    let (b_cs, b_rs) = if tb { (k as isize, 1) } else { (1, n as isize) };
    // SAFETY: the asserts above keep every index the strides reach inside the three slices
    // (row-major `[m, k]`, `[k, n]`, `[m, n]` or their stored transposes), and `c` is borrowed
    // mutably, so it aliases neither input.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            c.as_mut_ptr(),
            1,
            n as isize,
            acc,
            a.as_ptr(),
            a_cs,
            a_rs,
            b.as_ptr(),
            b_cs,
            b_rs,
            1.0f32,
            1.0f32,
            false,
            false,
            false,
            th.parallelism(),
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mm_handles_every_transpose() {
        // a [2, 3], b [3, 2].
        let a = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0];
        let b = [1.0, 0.5, -1.0, 2.0, 0.0, 1.0];
        let want = [-1.0, 7.5, -1.0, 18.0];
        let at = [1.0, 4.0, 2.0, 5.0, 3.0, 6.0];
        let bt = [1.0, -1.0, 0.0, 0.5, 2.0, 1.0];
        for (a, ta) in [(&a, false), (&at, true)] {
            for (b, tb) in [(&b, false), (&bt, true)] {
                let mut c = [100.0f32; 4];
                mm(2, 2, 3, a, ta, b, tb, &mut c, false, Threads(1));
                assert_eq!(c, want, "ta {ta} tb {tb}");
                mm(2, 2, 3, a, ta, b, tb, &mut c, true, Threads(1));
                assert_eq!(c, want.map(|x| 2.0 * x), "accumulate, ta {ta} tb {tb}");
            }
        }
    }
}
