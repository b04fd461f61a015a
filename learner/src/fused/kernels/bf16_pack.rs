//! Packing fp32 operands into the bf16 tiles of [`super::bf16`] with AVX512-BF16: one
//! `vcvtne2ps2bf16` rounds 32 floats (to nearest, ties to even, as [`super::bf16::bf16`]),
//! `vpermw` pairs two rows into the 32-bit words `tdpbf16ps` reads, and a 16 x 16 transpose of
//! words (four rounds of unpacks and lane shuffles) turns rows into tile columns.
//!
//! Every CPU with AMX tiles has AVX512-BF16, so the tile kernel would always pack here, the
//! scalar loops in `bf16.rs` serving the edge tiles (which [`pack_a`] and [`pack_b`] fill by
//! hand) and CPUs without it. Measured before this file (BENCHMARKS.md, issue 15): packing was
//! 27% of an AL-SAC update in bf16, the scalar rounding about one value a cycle.
//!
//! **Not dispatched yet.** This file was written on a machine without AVX512-BF16, where its
//! tests skip; the transpose's shuffles were checked against the instructions' documented
//! semantics by a model of them (`research/transpose16_model.py`), not by a CPU. `mm_bf16`
//! keeps `bf16.rs`'s scalar packers until the two tests
//! (`every_tile_shape_packs_the_scalar_roundings_in_the_tile_order` here and
//! `avx512_packing_lays_out_the_scalar_packers_tiles` in `bf16_tests.rs`) pass on a CPU with
//! the instructions and the kernel bench shows the gain; then `bf16.rs`'s `pack_a` and
//! `pack_b` call these.
//!
//! One difference from the scalar rounding: the instruction treats denormal inputs (below
//! 1.2e-38 in size) as zero, where [`super::bf16::bf16`] rounds them. Both are well inside a
//! bf16 product's error (the denormal's contribution is below any sum's rounding).

#[cfg(target_arch = "x86_64")]
use std::arch::x86_64::*;

use super::bf16::{bf16, TILE};

/// Whether this CPU packs with AVX512-BF16 (asked once: `is_x86_feature_detected` caches).
pub(super) fn available() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx512f")
            && std::arch::is_x86_feature_detected!("avx512bw")
            && std::arch::is_x86_feature_detected!("avx512bf16")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// How a full tile's values are read from a row-major fp32 matrix whose rows are `stride`
/// floats apart, starting at `src`.
#[derive(Clone, Copy, PartialEq, Eq, Debug)]
pub(super) enum Shape {
    /// Tile row r is 32 consecutive values of source row r (A stored `[m, k]`).
    Rows,
    /// Tile row r pairs source rows 2r and 2r + 1, 16 columns (B stored `[k, n]`).
    Pairs,
    /// Tile column c is 32 consecutive values of source row c, in pairs (B stored `[n, k]`).
    RowsT,
    /// Tile row r is column r of 32 source rows, in pairs (A stored `[k, m]`).
    PairsT,
}

/// Packs one full tile (512 bf16 values) into `out`.
///
/// # Safety
/// [`available`] said yes, and `src` reaches every value the shape reads: 16 rows of 32 floats
/// (`Rows`, `RowsT`) or 32 rows of 16 floats (`Pairs`, `PairsT`), rows `stride` floats apart.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw,avx512bf16")]
pub(super) unsafe fn tile(shape: Shape, src: *const f32, stride: usize, out: &mut [u16; 512]) {
    let mut w = [_mm512_setzero_si512(); 16];
    // SAFETY: the caller's contract bounds every read; the stores are to `out`, 16 x 64 bytes.
    unsafe {
        match shape {
            Shape::Rows | Shape::RowsT => {
                for (r, v) in w.iter_mut().enumerate() {
                    *v = conv32(src.add(r * stride));
                }
            }
            Shape::Pairs | Shape::PairsT => {
                for (r, v) in w.iter_mut().enumerate() {
                    *v = pairs16(src.add(2 * r * stride), src.add((2 * r + 1) * stride));
                }
            }
        }
        if matches!(shape, Shape::RowsT | Shape::PairsT) {
            transpose16(&mut w);
        }
        for (r, v) in w.iter().enumerate() {
            _mm512_storeu_si512(out.as_mut_ptr().add(32 * r) as *mut _, *v);
        }
    }
}

/// 32 floats at `src` as 32 bf16 values in order.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw,avx512bf16")]
#[inline]
unsafe fn conv32(src: *const f32) -> __m512i {
    // SAFETY: the caller's: `src` reaches 32 floats.
    unsafe {
        let lo = _mm512_loadu_ps(src);
        let hi = _mm512_loadu_ps(src.add(16));
        // The second operand fills the low half.
        std::mem::transmute::<__m512bh, __m512i>(_mm512_cvtne2ps_pbh(hi, lo))
    }
}

/// 16 words `bf16(lo[c]) | bf16(hi[c]) << 16`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw,avx512bf16")]
#[inline]
unsafe fn pairs16(lo: *const f32, hi: *const f32) -> __m512i {
    // SAFETY: the caller's: each pointer reaches 16 floats.
    unsafe {
        let v = std::mem::transmute::<__m512bh, __m512i>(_mm512_cvtne2ps_pbh(
            _mm512_loadu_ps(hi),
            _mm512_loadu_ps(lo),
        ));
        // v holds lo's 16 values, then hi's: interleave them.
        let idx = _mm512_set_epi16(
            31, 15, 30, 14, 29, 13, 28, 12, 27, 11, 26, 10, 25, 9, 24, 8, 23, 7, 22, 6, 21, 5, 20,
            4, 19, 3, 18, 2, 17, 1, 16, 0,
        );
        _mm512_permutexvar_epi16(idx, v)
    }
}

/// Transposes 16 rows of 16 words in place.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw,avx512bf16")]
#[inline]
unsafe fn transpose16(r: &mut [__m512i; 16]) {
    // Within each 128-bit lane: pairs of rows by 32 bits, then groups of four rows by 64 bits.
    // u[4g + c] then holds, in lane L, rows 4g .. 4g + 3 of column 4L + c.
    let mut t = [_mm512_setzero_si512(); 16];
    for p in 0..8 {
        let (a, b) = (r[2 * p], r[2 * p + 1]);
        t[2 * p] = _mm512_unpacklo_epi32(a, b);
        t[2 * p + 1] = _mm512_unpackhi_epi32(a, b);
    }
    let mut u = [_mm512_setzero_si512(); 16];
    for g in 0..4 {
        // Rows 4g, 4g + 1 are t[4g], t[4g + 1]; rows 4g + 2, 4g + 3 are t[4g + 2], t[4g + 3].
        let (lo01, hi01, lo23, hi23) = (t[4 * g], t[4 * g + 1], t[4 * g + 2], t[4 * g + 3]);
        u[4 * g] = _mm512_unpacklo_epi64(lo01, lo23);
        u[4 * g + 1] = _mm512_unpackhi_epi64(lo01, lo23);
        u[4 * g + 2] = _mm512_unpacklo_epi64(hi01, hi23);
        u[4 * g + 3] = _mm512_unpackhi_epi64(hi01, hi23);
    }
    // Across lanes: column 4L + c takes lane L of u[c], u[4 + c], u[8 + c], u[12 + c].
    for c in 0..4 {
        let v0 = _mm512_shuffle_i32x4::<0x88>(u[c], u[4 + c]);
        let v1 = _mm512_shuffle_i32x4::<0xdd>(u[c], u[4 + c]);
        let v2 = _mm512_shuffle_i32x4::<0x88>(u[8 + c], u[12 + c]);
        let v3 = _mm512_shuffle_i32x4::<0xdd>(u[8 + c], u[12 + c]);
        r[c] = _mm512_shuffle_i32x4::<0x88>(v0, v2);
        r[8 + c] = _mm512_shuffle_i32x4::<0xdd>(v0, v2);
        r[4 + c] = _mm512_shuffle_i32x4::<0x88>(v1, v3);
        r[12 + c] = _mm512_shuffle_i32x4::<0xdd>(v1, v3);
    }
}

/// Packs op(a) as [`super::bf16`]'s `pack_a` lays it out; the caller checked [`available`].
pub(super) fn pack_a(
    m: usize,
    k: usize,
    a: &[f32],
    ta: bool,
    mp: usize,
    kp: usize,
    out: &mut [u16],
) {
    pack(a, m, k, !ta, false, mp, kp, out);
}

/// Packs op(b) as [`super::bf16`]'s `pack_b` lays it out; the caller checked [`available`].
pub(super) fn pack_b(
    k: usize,
    n: usize,
    b: &[f32],
    tb: bool,
    kp: usize,
    np: usize,
    out: &mut [u16],
) {
    pack(b, n, k, tb, true, np, kp, out);
}

/// Packs an operand of `len` rows of A (or columns of B, `is_b`) by `k` into tiles: tile (x, kb)
/// at `(x * kp / 32 + kb) * 512` for x < `lenp / 16`. `x_major`: stored `[len, k]` (A as it
/// is, B transposed), else `[k, len]`. Full tiles go to [`tile`], edge tiles are filled here,
/// zeros included.
#[allow(clippy::too_many_arguments)]
fn pack(
    src: &[f32],
    len: usize,
    k: usize,
    x_major: bool,
    is_b: bool,
    lenp: usize,
    kp: usize,
    out: &mut [u16],
) {
    let value = |x: usize, p: usize| {
        if x_major {
            src[x * k + p]
        } else {
            src[p * len + x]
        }
    };
    let kbs = kp / 32;
    for xb in 0..lenp / 16 {
        for kb in 0..kbs {
            let t: &mut [u16; TILE] = (&mut out[(xb * kbs + kb) * TILE..][..TILE])
                .try_into()
                .expect("one tile");
            let (x0, p0) = (16 * xb, 32 * kb);
            if x0 + 16 <= len && p0 + 32 <= k {
                let (shape, at, stride) = match (x_major, is_b) {
                    (true, false) => (Shape::Rows, x0 * k + p0, k),
                    (true, true) => (Shape::RowsT, x0 * k + p0, k),
                    (false, false) => (Shape::PairsT, p0 * len + x0, len),
                    (false, true) => (Shape::Pairs, p0 * len + x0, len),
                };
                let reach = if x_major {
                    15 * stride + 32
                } else {
                    31 * stride + 16
                };
                assert!(
                    src.len() >= at + reach,
                    "a full tile lies inside its operand"
                );
                #[cfg(target_arch = "x86_64")]
                // SAFETY: the caller checked `available()`; the assert bounds every read.
                unsafe {
                    tile(shape, src[at..].as_ptr(), stride, t)
                };
                continue;
            }
            for r in 0..16 {
                for q in 0..32 {
                    // Tile row r, position q: A's row x0 + r at p0 + q; B's pair r of column
                    // x0 + q / 2.
                    let (x, p) = if is_b {
                        (x0 + q / 2, p0 + 2 * r + q % 2)
                    } else {
                        (x0 + r, p0 + q)
                    };
                    t[r * 32 + q] = if x < len && p < k {
                        bf16(value(x, p))
                    } else {
                        0
                    };
                }
            }
        }
    }
}

#[cfg(all(test, target_arch = "x86_64"))]
mod tests {
    use super::*;

    /// The value (tile row, position) each shape puts there, by the scalar rounding.
    fn want(shape: Shape, src: &[f32], stride: usize, r: usize, q: usize) -> u16 {
        let (c, t) = (q / 2, q % 2);
        bf16(match shape {
            Shape::Rows => src[r * stride + q],
            Shape::Pairs => src[(2 * r + t) * stride + c],
            Shape::RowsT => src[c * stride + 2 * r + t],
            Shape::PairsT => src[q * stride + r],
        })
    }

    #[test]
    fn every_tile_shape_packs_the_scalar_roundings_in_the_tile_order() {
        if !available() {
            eprintln!("SKIPPED: this CPU has no AVX512-BF16");
            return;
        }
        let stride = 37;
        // Distinct values whose bf16 roundings differ, ties among them.
        let src: Vec<f32> = (0..40 * stride)
            .map(|x| (x as f32 - 600.0) * (1.0 + 1.0 / 256.0) / 7.0)
            .collect();
        for shape in [Shape::Rows, Shape::Pairs, Shape::RowsT, Shape::PairsT] {
            let mut out = [0u16; 512];
            // SAFETY: available() said yes; 40 rows of 37 floats cover 32 rows of 32 values
            // (RowsT reads 16 rows of 32 values, Pairs 32 rows of 16).
            unsafe { tile(shape, src.as_ptr(), stride, &mut out) };
            for r in 0..16 {
                for q in 0..32 {
                    assert_eq!(
                        out[r * 32 + q],
                        want(shape, &src, stride, r, q),
                        "{shape:?} tile row {r} position {q}"
                    );
                }
            }
        }
    }
}
