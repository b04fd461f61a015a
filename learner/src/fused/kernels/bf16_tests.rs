//! The bf16 products against exact sums and fp32, on every kernel this machine runs.

use super::*;

/// The backends this machine runs; a test without one says it is skipped.
fn backends() -> Vec<Backend> {
    let b: Vec<_> = [Backend::Amx, Backend::Avx512]
        .into_iter()
        .filter(|b| runs(*b))
        .collect();
    if b.is_empty() {
        eprintln!("SKIPPED: this CPU has neither AMX bf16 nor AVX512-BF16");
    }
    b
}

/// Seeded values in [-2, 2).
fn values(n: usize, seed: u64) -> Vec<f32> {
    let mut s = seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) | 1;
    (0..n)
        .map(|_| {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            ((s >> 40) as f32 / (1u64 << 24) as f32) * 4.0 - 2.0
        })
        .collect()
}

#[test]
fn bf16_products_are_the_sums_of_the_rounded_inputs_for_every_transpose_and_size() {
    let shapes = [
        (37, 45, 70),
        (64, 32, 32),
        (100, 17, 300),
        (33, 70, 5),
        (130, 64, 33),
    ];
    for backend in backends() {
        for (case, &(m, n, k)) in shapes.iter().enumerate() {
            let a = values(m * k, 2 * case as u64 + 1);
            let b = values(k * n, 2 * case as u64 + 2);
            let c0 = values(m * n, 99);
            for (ta, tb, acc, threads) in
                (0..16).map(|x| (x & 1 != 0, x & 2 != 0, x & 4 != 0, 1 + (x >> 3)))
            {
                let at = |i: usize, p: usize| if ta { a[p * m + i] } else { a[i * k + p] };
                let bt = |p: usize, j: usize| if tb { b[j * k + p] } else { b[p * n + j] };
                let mut c = c0.clone();
                c.push(7.0); // past m * n: must stay as it is
                mm_bf16(m, n, k, &a, ta, &b, tb, &mut c, acc, threads, backend);
                assert_eq!(c[m * n], 7.0);
                for i in 0..m {
                    for j in 0..n {
                        let (mut want, mut size) = (0f64, 0f64);
                        for p in 0..k {
                            let t = f32_of(bf16(at(i, p))) as f64 * f32_of(bf16(bt(p, j))) as f64;
                            want += t;
                            size += t.abs();
                        }
                        if acc {
                            want += c0[i * n + j] as f64;
                            size += (c0[i * n + j] as f64).abs();
                        }
                        let got = c[i * n + j] as f64;
                        assert!(
                            (got - want).abs() <= 1e-6 * size + 1e-6,
                            "{backend:?} {m}x{n}x{k} ta {ta} tb {tb} acc {acc} threads \
                             {threads} at ({i}, {j}): {got} vs {want}"
                        );
                    }
                }
            }
        }
    }
}

#[test]
fn a_cached_weight_packing_gives_the_plain_product_and_follows_changes() {
    for backend in backends() {
        let (m, n, k) = (64, 48, 40);
        let a = values(m * k, 11);
        let mut w = values(n * k, 12);
        let run = |w: &[f32], cached: bool| {
            let mut c = vec![0f32; m * n];
            if cached {
                mm_bf16_weights(m, n, k, &a, false, w, true, &mut c, false, 1, backend);
            } else {
                mm_bf16(m, n, k, &a, false, w, true, &mut c, false, 1, backend);
            }
            c
        };
        weights_changed();
        let first = run(&w, true);
        assert_eq!(
            first,
            run(&w, false),
            "{backend:?}: the cached packing, the same product"
        );
        for x in &mut w {
            *x = -*x;
        }
        // Announced, the change is packed again (other tests may announce changes too, so
        // the reuse itself is not asserted here: it only ever saves work).
        weights_changed();
        let flipped = run(&w, true);
        assert_eq!(flipped, run(&w, false), "{backend:?}");
        assert_eq!(
            flipped,
            first.iter().map(|x| -x).collect::<Vec<_>>(),
            "{backend:?}"
        );
    }
}

#[test]
fn bf16_products_are_within_bf16_rounding_of_the_fp32_ones() {
    for backend in backends() {
        let (m, n, k) = (256, 256, 512);
        let (a, b) = (values(m * k, 5), values(k * n, 6));
        let mut want = vec![0f32; m * n];
        super::super::mm(
            m,
            n,
            k,
            &a,
            false,
            &b,
            true,
            &mut want,
            false,
            super::super::Threads::ONE,
        );
        let mut got = vec![0f32; m * n];
        mm_bf16(m, n, k, &a, false, &b, true, &mut got, false, 1, backend);
        // Each input's relative rounding is at most 2^-9; the sum of |terms| bounds the error.
        let worst = (0..m * n)
            .map(|x| {
                let (i, j) = (x / n, x % n);
                let size: f32 = (0..k).map(|p| (a[i * k + p] * b[j * k + p]).abs()).sum();
                (got[x] - want[x]).abs() / size
            })
            .fold(0f32, f32::max);
        assert!(
            worst > 0.0,
            "{backend:?}: bf16 equals fp32: the inputs were not rounded"
        );
        assert!(
            worst <= 2.0 * 2f32.powi(-9),
            "{backend:?}: relative error {worst}"
        );
    }
}

#[test]
fn avx512_packing_lays_out_the_scalar_packers_tiles() {
    use super::super::bf16_pack as fast;
    if !fast::available() {
        eprintln!("SKIPPED: this CPU has no AVX512-BF16");
        return;
    }
    // Full tiles only, edges only, both, and several k blocks.
    for (case, &(m, k)) in [(64, 64), (96, 128), (37, 70), (130, 33), (16, 32), (5, 300)]
        .iter()
        .enumerate()
    {
        let (mp, kp) = (padded(m), padded(k));
        let a = values(m * k, 40 + case as u64);
        for ta in [false, true] {
            let mut want = vec![1u16; mp * kp];
            let mut got = vec![2u16; mp * kp];
            pack_a(m, k, &a, ta, mp, kp, &mut want);
            fast::pack_a(m, k, &a, ta, mp, kp, &mut got);
            assert!(want == got, "A [{m}, {k}] ta {ta}");
            // The same values as B [k, n = m].
            let (n, np) = (m, mp);
            let mut want = vec![1u16; np * kp];
            let mut got = vec![2u16; np * kp];
            pack_b(k, n, &a, ta, kp, np, &mut want);
            fast::pack_b(k, n, &a, ta, kp, np, &mut got);
            assert!(want == got, "B [{k}, {n}] tb {ta}");
        }
    }
}
