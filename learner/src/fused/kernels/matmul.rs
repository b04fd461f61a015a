//! Matrix products on the `gemm` crate (AVX-512 when present) or, with bf16 on, the AMX tile
//! kernels of [`super::bf16`]; and how many threads they use.

use super::bf16::{self, Backend};

/// How matrix products run: on how many threads (1: the calling thread, more: rayon), and
/// whether their inputs may be rounded to bf16 for the AMX kernel (sums stay fp32).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Threads {
    /// Threads of one product.
    pub count: usize,
    /// Products big enough ([`bf16::worth_it`]) run in bf16 on this kernel. Set only to one
    /// that [`bf16::runs`] here.
    pub bf16: Option<Backend>,
}

impl Threads {
    /// One thread, fp32.
    pub const ONE: Self = Self {
        count: 1,
        bf16: None,
    };

    /// `count` threads, fp32.
    pub fn fp32(count: usize) -> Self {
        Self { count, bf16: None }
    }

    /// `count` threads, bf16 on the best kernel here ([`bf16::backend`]; fp32 without one).
    pub fn bf16(count: usize) -> Self {
        Self {
            count,
            bf16: bf16::backend(),
        }
    }

    /// The same precision on one thread.
    pub fn single(self) -> Self {
        Self { count: 1, ..self }
    }

    fn parallelism(self) -> gemm::Parallelism {
        if self.count > 1 {
            gemm::Parallelism::Rayon(self.count)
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
    if let Some(backend) = th.bf16.filter(|_| bf16::worth_it(m, n, k)) {
        bf16::mm_bf16(m, n, k, a, ta, b, tb, c, acc, th.count, backend);
        return;
    }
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

/// [`mm`] where `b` is a weight (parameter storage, changed only where
/// [`bf16::weights_changed`] is called): with bf16 on, its packing is reused until then.
#[allow(clippy::too_many_arguments)]
pub fn mm_w(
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
    if let Some(backend) = th.bf16.filter(|_| bf16::worth_it(m, n, k)) {
        bf16::mm_bf16_weights(m, n, k, a, ta, b, tb, c, acc, th.count, backend);
    } else {
        mm(m, n, k, a, ta, b, tb, c, acc, th);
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
                mm(2, 2, 3, a, ta, b, tb, &mut c, false, Threads::ONE);
                assert_eq!(c, want, "ta {ta} tb {tb}");
                mm(2, 2, 3, a, ta, b, tb, &mut c, true, Threads::ONE);
                assert_eq!(c, want.map(|x| 2.0 * x), "accumulate, ta {ta} tb {tb}");
            }
        }
    }
}
