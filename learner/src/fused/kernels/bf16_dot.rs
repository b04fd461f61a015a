//! The bf16 block kernel for CPUs with AVX512-BF16 but no AMX tiles (Cooper Lake, Zen 4):
//! `vdpbf16ps` adds, in each of 16 fp32 lanes, the products of one pair of bf16 values.
//!
//! It reads the operands [`super::bf16`] packs for the tile unit, so the two kernels share the
//! packing, the caches and the edge handling: a B tile row (64 bytes) is 16 columns' pairs
//! along k, one zmm register; an A tile row holds a row's 16 pairs, each broadcast in turn.
//! A 32 x 32 block of C is computed as four strips of 8 rows x 32 columns (16 accumulators).
//!
//! Measured here (BENCHMARKS.md): 82-91 GFLOP/s on the paper's products, about half of
//! `gemm`'s fp32 AVX-512 kernel (each `vdpbf16ps` waits on a broadcast load of A's pair), so
//! `learner.precision = "auto"` does not pick it; only an explicit `"bf16"` on a CPU without
//! AMX does. A register-blocked kernel (A pairs loaded once per strip) is the way to the 2x
//! over fp32 that the instruction allows.

#[cfg(target_arch = "x86_64")]
use std::arch::x86_64::*;

/// Values of one packed tile (16 x 32 bf16).
const TILE: usize = 512;

/// The AVX512-BF16 twin of `bf16::block`: one 32 x 32 block of C at `out` (rows `stride`
/// bytes apart) = the sum over `kbs` k blocks of A tiles `a0`, `a1` by B tiles `b0`, `b1`,
/// added to what `out` holds when `load`.
///
/// # Safety
/// The CPU has AVX512F and AVX512-BF16; each tile pointer reaches `kbs` consecutive tiles, and
/// `out` reaches 32 rows of 32 floats `stride` bytes apart.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bf16")]
#[allow(clippy::too_many_arguments)]
pub(super) unsafe fn block(
    a0: *const u16,
    a1: *const u16,
    b0: *const u16,
    b1: *const u16,
    kbs: usize,
    out: *mut f32,
    stride: usize,
    load: bool,
) {
    for strip in 0..4 {
        // Rows 8 strip .. 8 strip + 7 of the block: in tile a0 (strips 0, 1) or a1 (2, 3).
        let (a, r0) = if strip < 2 {
            (a0, 8 * strip)
        } else {
            (a1, 8 * strip - 16)
        };
        let row = |r: usize| (out as *mut u8).wrapping_add((8 * strip + r) * stride) as *mut f32;
        let mut acc = [[_mm512_setzero_ps(); 2]; 8];
        if load {
            for (r, c) in acc.iter_mut().enumerate() {
                // SAFETY: the caller's contract: row 8 strip + r of the block, 32 floats.
                unsafe {
                    c[0] = _mm512_loadu_ps(row(r));
                    c[1] = _mm512_loadu_ps(row(r).add(16));
                }
            }
        }
        for kb in 0..kbs {
            // SAFETY: tile kb of each operand lies within the caller's `kbs` tiles.
            let (at, bt0, bt1) = unsafe {
                (
                    a.add(kb * TILE + r0 * 32) as *const i32,
                    b0.add(kb * TILE),
                    b1.add(kb * TILE),
                )
            };
            for q in 0..16 {
                // SAFETY: row q of a B tile is 32 bf16 (64 bytes) at 32 q; pair q of A's row
                // r0 + r is the 32-bit word 16 (r0 + r) + q of the tile, inside it.
                unsafe {
                    let x0: __m512bh =
                        std::mem::transmute(_mm512_loadu_si512(bt0.add(32 * q) as *const _));
                    let x1: __m512bh =
                        std::mem::transmute(_mm512_loadu_si512(bt1.add(32 * q) as *const _));
                    for (r, c) in acc.iter_mut().enumerate() {
                        let pair: __m512bh =
                            std::mem::transmute(_mm512_set1_epi32(*at.add(16 * r + q)));
                        c[0] = _mm512_dpbf16_ps(c[0], pair, x0);
                        c[1] = _mm512_dpbf16_ps(c[1], pair, x1);
                    }
                }
            }
        }
        for (r, c) in acc.iter().enumerate() {
            // SAFETY: as for the loads above.
            unsafe {
                _mm512_storeu_ps(row(r), c[0]);
                _mm512_storeu_ps(row(r).add(16), c[1]);
            }
        }
    }
}
