//! bf16 matrix products with fp32 sums: on Intel's AMX tile unit, or with AVX512-BF16's
//! `vdpbf16ps` where a CPU has that and no tiles (`kernels::bf16_dot`).
//!
//! Hand-written because nothing pinned does it: `gemm` 0.19 (the kernels under candle and
//! [`super::mm`]) has no bf16 type, and its only "amx" is Apple's (`experimental-apple-amx`);
//! candle's CPU matmul goes through `gemm`. Stable Rust has no AMX intrinsics, so the tile
//! instructions are `asm!`.
//!
//! `c (=|+=) op(a) op(b)`: both operands are rounded to bf16 (to nearest, ties to even) and
//! packed into 1 KiB tiles, A as 16 rows of 32 values, B as 16 pairs of rows of 16 columns (the
//! pair order `tdpbf16ps` reads). The sums are fp32 in the tile registers, and `c` stays fp32.
//! The kernel computes 32 x 32 blocks of C with all eight tile registers (four accumulators,
//! two A and two B tiles); padding to multiples of 32 is zeros and adds nothing.
//!
//! Linux hands out the tile state only on request (`arch_prctl(ARCH_REQ_XCOMP_PERM,
//! XFEATURE_XTILEDATA)`, without which the first tile instruction is SIGILL). [`backend`]
//! asks once per process whether the CPU (CPUID leaf 7: AMX-TILE and AMX-BF16) and the kernel
//! both allow it, else whether the CPU has AVX512-BF16; nothing here runs an instruction the
//! backend it names does not have.
//!
//! The CPU and OS detection is in `bf16_cpu.rs` (re-exported here), the product tests in
//! `bf16_tests.rs`.

use std::cell::RefCell;
use std::collections::HashMap;
use std::sync::atomic::{AtomicU64, Ordering};

use rayon::prelude::*;

pub use super::bf16_cpu::{avx512_bf16, backend, runs, Backend};

/// Whether a product of these sizes is worth the tile unit: padding to 32 must not waste most
/// of it, and tiny products stay on the fp32 kernels.
pub fn worth_it(m: usize, n: usize, k: usize) -> bool {
    m >= 32 && n >= 16 && k >= 16 && m * n * k >= 1 << 17
}

/// Round to nearest, ties to even; a NaN stays a (quiet) NaN.
#[inline(always)]
pub fn bf16(x: f32) -> u16 {
    let b = x.to_bits();
    let r = (b.wrapping_add(0x7fff + ((b >> 16) & 1)) >> 16) as u16;
    if x.is_nan() {
        ((b >> 16) as u16) | 0x40
    } else {
        r
    }
}

/// The f32 a bf16 value stands for.
#[inline(always)]
pub fn f32_of(h: u16) -> f32 {
    f32::from_bits((h as u32) << 16)
}

pub(super) const TILE: usize = 512; // bf16 values in one 1 KiB tile

/// Converts 32 floats to bf16 (a fixed size the compiler vectorises).
#[inline(always)]
fn convert32(src: &[f32; 32], dst: &mut [u16; 32]) {
    for (d, s) in dst.iter_mut().zip(src) {
        *d = bf16(*s);
    }
}

multiversion! {
    /// Packs op(a) (`[m, k]`, or stored `[k, m]` with `ta`) into tiles of 16 rows x 32 values,
    /// row blocks outer, k blocks inner: tile (rb, kb) at `(rb * kp / 32 + kb) * 512`.
    fn pack_a(m: usize, k: usize, a: &[f32], ta: bool, mp: usize, kp: usize, out: &mut [u16]) {
        let kbs = kp / 32;
        if !m.is_multiple_of(32) || !k.is_multiple_of(32) {
            out[..mp * kp].fill(0);
        }
        if !ta {
            for i in 0..m {
                let (rb, r) = (i / 16, i % 16);
                let row = &a[i * k..i * k + k];
                for kb in 0..kbs {
                    let lo = kb * 32;
                    let t = &mut out[(rb * kbs + kb) * TILE + r * 32..][..32];
                    if lo + 32 <= k {
                        let src: &[f32; 32] = row[lo..lo + 32].try_into().expect("32 values");
                        let dst: &mut [u16; 32] = t.try_into().expect("32 values");
                        convert32(src, dst);
                    } else {
                        for c in 0..k - lo {
                            t[c] = bf16(row[lo + c]);
                        }
                    }
                }
            }
        } else {
            // a is [k, m]: tile (rb, kb) is the transpose of 32 rows x 16 columns of `a`. Pair
            // the rows (p even, p odd) into 32-bit words as B's packing does, then transpose the
            // 16 x 16 words in the tile: row r of the tile is then 16 pairs along k.
            let kbs_m = m.div_ceil(16);
            let mut words = [0u32; 256];
            for kb in 0..kbs {
                for rb in 0..kbs_m {
                    let (i0, p0) = (rb * 16, kb * 32);
                    let full = i0 + 16 <= m && p0 + 32 <= k;
                    for pr in 0..16 {
                        let w: &mut [u32; 16] =
                            (&mut words[pr * 16..pr * 16 + 16]).try_into().expect("16 words");
                        let p = p0 + 2 * pr;
                        if full {
                            let lo: &[f32; 16] =
                                a[p * m + i0..p * m + i0 + 16].try_into().expect("16 values");
                            let hi: &[f32; 16] = a[(p + 1) * m + i0..(p + 1) * m + i0 + 16]
                                .try_into()
                                .expect("16 values");
                            pair16(lo, hi, w);
                        } else {
                            for r in 0..16 {
                                let i = i0 + r;
                                let at = |p: usize| if p < k && i < m { bf16(a[p * m + i]) } else { 0 };
                                w[r] = at(p) as u32 | (at(p + 1) as u32) << 16;
                            }
                        }
                    }
                    let t = &mut out[(rb * kbs + kb) * TILE..][..TILE];
                    for r in 0..16 {
                        for pr in 0..16 {
                            let w = words[pr * 16 + r];
                            t[r * 32 + 2 * pr] = w as u16;
                            t[r * 32 + 2 * pr + 1] = (w >> 16) as u16;
                        }
                    }
                }
            }
        }
    }
}

/// Pairs 16 values of row p (`lo`) and row p + 1 (`hi`) into words: bf16(lo) low, bf16(hi)
/// high (the pair order `tdpbf16ps` reads).
#[inline(always)]
fn pair16(lo: &[f32; 16], hi: &[f32; 16], out: &mut [u32; 16]) {
    for c in 0..16 {
        out[c] = bf16(lo[c]) as u32 | (bf16(hi[c]) as u32) << 16;
    }
}

multiversion! {
    /// Packs op(b) (`[k, n]`, or stored `[n, k]` with `tb`) into tiles of 16 pairs of rows x 16
    /// columns: value (p, j) of tile (cb, kb) at `r * 32 + col * 2 + t` for p = kb * 32 + 2 r + t,
    /// j = cb * 16 + col; tile (cb, kb) at `(cb * kp / 32 + kb) * 512`.
    fn pack_b(k: usize, n: usize, b: &[f32], tb: bool, kp: usize, np: usize, out: &mut [u16]) {
        let kbs = kp / 32;
        if !n.is_multiple_of(32) || !k.is_multiple_of(32) {
            out[..np * kp].fill(0);
        }
        if tb {
            // b is [n, k]: 32 values of row j along k make column j of a tile, in pairs.
            let mut h = [0u16; 32];
            for j in 0..n {
                let (cb, col) = (j / 16, j % 16);
                let row = &b[j * k..j * k + k];
                for kb in 0..kbs {
                    let p0 = kb * 32;
                    let t = &mut out[(cb * kbs + kb) * TILE + col * 2..][..TILE - col * 2];
                    if p0 + 32 <= k {
                        let src: &[f32; 32] = row[p0..p0 + 32].try_into().expect("32 values");
                        convert32(src, &mut h);
                    } else {
                        for q in 0..32 {
                            h[q] = if p0 + q < k { bf16(row[p0 + q]) } else { 0 };
                        }
                    }
                    for r in 0..16 {
                        t[r * 32] = h[2 * r];
                        t[r * 32 + 1] = h[2 * r + 1];
                    }
                }
            }
        } else {
            // b is [k, n]: a tile row is rows p and p + 1 of `b`, interleaved.
            let mut w = [0u32; 16];
            for pp in 0..kp / 2 {
                let (kb, r, p) = (pp / 16, pp % 16, 2 * pp);
                if p >= k {
                    break;
                }
                for cb in 0..n.div_ceil(16) {
                    let j0 = cb * 16;
                    if j0 + 16 <= n && p + 1 < k {
                        let lo: &[f32; 16] = b[p * n + j0..p * n + j0 + 16].try_into().expect("16");
                        let hi: &[f32; 16] =
                            b[(p + 1) * n + j0..(p + 1) * n + j0 + 16].try_into().expect("16");
                        pair16(lo, hi, &mut w);
                    } else {
                        for c in 0..16 {
                            let j = j0 + c;
                            let at = |p: usize| if p < k && j < n { bf16(b[p * n + j]) } else { 0 };
                            w[c] = at(p) as u32 | (at(p + 1) as u32) << 16;
                        }
                    }
                    let t = &mut out[(cb * kbs + kb) * TILE + r * 32..][..32];
                    for c in 0..16 {
                        t[2 * c] = w[c] as u16;
                        t[2 * c + 1] = (w[c] >> 16) as u16;
                    }
                }
            }
        }
    }
}

/// The tile configuration: palette 1, all eight tiles 16 rows x 64 bytes.
#[repr(C, align(64))]
struct TileConfig([u8; 64]);

static CONFIG: TileConfig = {
    let mut c = [0u8; 64];
    c[0] = 1;
    let mut t = 0;
    while t < 8 {
        c[16 + 2 * t] = 64; // bytes per row (u16, little end first)
        c[48 + t] = 16; // rows
        t += 1;
    }
    TileConfig(c)
};

/// One 32 x 32 block of C at `out` (rows `stride` bytes apart): the sum over `kbs` k blocks of
/// A tiles `a0` (rows 0-15), `a1` (16-31) by B tiles `b0` (columns 0-15), `b1` (16-31), added
/// to what `out` holds when `load`, else written over it.
///
/// # Safety
/// [`runs`]`(Amx)` said yes, the tile configuration is loaded on this thread, each pointer
/// reaches `kbs` consecutive tiles, and `out` reaches 32 rows of 32 floats `stride` bytes
/// apart.
#[cfg(target_arch = "x86_64")]
unsafe fn block(
    a0: *const u16,
    a1: *const u16,
    b0: *const u16,
    b1: *const u16,
    kbs: usize,
    out: *mut f32,
    stride: usize,
    load: bool,
) {
    // SAFETY: the caller's contract; the tile loads read 16 rows of 64 bytes at a stride of 64
    // (one tile), C's loads and stores 16 rows of 64 bytes at `stride`.
    unsafe {
        if load {
            std::arch::asm!(
                "tileloadd tmm0, [{o} + {os}*1]",
                "add {o}, 64",
                "tileloadd tmm1, [{o} + {os}*1]",
                "lea {o}, [{o} + {os}*8 - 64]",
                "lea {o}, [{o} + {os}*8]",
                "tileloadd tmm2, [{o} + {os}*1]",
                "add {o}, 64",
                "tileloadd tmm3, [{o} + {os}*1]",
                o = inout(reg) out => _,
                os = in(reg) stride,
                options(nostack, readonly),
            );
        } else {
            std::arch::asm!(
                "tilezero tmm0",
                "tilezero tmm1",
                "tilezero tmm2",
                "tilezero tmm3",
                options(nostack, nomem),
            );
        }
        std::arch::asm!(
            "2:",
            "tileloadd tmm4, [{a0} + {s}*1]",
            "tileloadd tmm6, [{b0} + {s}*1]",
            "tdpbf16ps tmm0, tmm4, tmm6",
            "tileloadd tmm7, [{b1} + {s}*1]",
            "tdpbf16ps tmm1, tmm4, tmm7",
            "tileloadd tmm5, [{a1} + {s}*1]",
            "tdpbf16ps tmm2, tmm5, tmm6",
            "tdpbf16ps tmm3, tmm5, tmm7",
            "add {a0}, 1024",
            "add {a1}, 1024",
            "add {b0}, 1024",
            "add {b1}, 1024",
            "dec {n}",
            "jnz 2b",
            "tilestored [{o} + {os}*1], tmm0",
            "add {o}, 64",
            "tilestored [{o} + {os}*1], tmm1",
            "lea {o}, [{o} + {os}*8 - 64]",
            "lea {o}, [{o} + {os}*8]",
            "tilestored [{o} + {os}*1], tmm2",
            "add {o}, 64",
            "tilestored [{o} + {os}*1], tmm3",
            a0 = inout(reg) a0 => _,
            a1 = inout(reg) a1 => _,
            b0 = inout(reg) b0 => _,
            b1 = inout(reg) b1 => _,
            n = inout(reg) kbs => _,
            o = inout(reg) out => _,
            s = in(reg) 64usize,
            os = in(reg) stride,
            options(nostack),
        );
    }
}

/// A packed weight's identity: its storage's address, k, n and whether it is stored `[n, k]`.
type WeightKey = (usize, usize, usize, bool);

thread_local! {
    /// This thread's packed operands of its last product. They are taken out while in use (a
    /// nested product, should rayon run one on this thread meanwhile, packs into its own) and
    /// put back after; they grow and are never freed.
    static PACKED_A: RefCell<Vec<u16>> = const { RefCell::new(Vec::new()) };
    static PACKED_B: RefCell<Vec<u16>> = const { RefCell::new(Vec::new()) };
    /// Packed weight operands of this thread by (address, k, n, tb), with the generation they
    /// were packed in.
    static WEIGHTS: RefCell<HashMap<WeightKey, (u64, Vec<u16>)>> = RefCell::new(HashMap::new());
}

/// Bumped whenever parameters may have changed; a weight packed in an older one is stale.
static GENERATION: AtomicU64 = AtomicU64::new(0);

/// Says that parameter storage may have changed (an optimiser step, a Polyak average, the start
/// of an update): every weight [`mm_bf16_weights`] packed is packed again at its next use.
pub fn weights_changed() {
    GENERATION.fetch_add(1, Ordering::AcqRel);
}

/// Rows of 32 of C each worker takes at a time.
const ROW_BLOCKS_PER_TASK: usize = 2;

fn padded(x: usize) -> usize {
    x.div_ceil(32) * 32
}

/// `c[m, n] (=|+=) op(a) op(b)` in bf16 with fp32 sums; the arguments mean what they mean for
/// [`super::mm`]. `threads` > 1 splits C's rows among rayon's workers.
///
/// # Panics
/// If `backend` cannot run here ([`runs`]; a caller bug: its instructions would be illegal) or
/// a slice is shorter than its sizes say.
#[allow(clippy::too_many_arguments)]
pub fn mm_bf16(
    m: usize,
    n: usize,
    k: usize,
    a: &[f32],
    ta: bool,
    b: &[f32],
    tb: bool,
    c: &mut [f32],
    acc: bool,
    threads: usize,
    backend: Backend,
) {
    assert!(
        runs(backend),
        "the {} bf16 kernel called on a CPU without it",
        backend.name()
    );
    assert!(a.len() >= m * k && b.len() >= k * n && c.len() >= m * n);
    if m == 0 || n == 0 {
        return;
    }
    let mut pb = PACKED_B.take();
    pb.resize(pb.len().max(padded(n) * padded(k)), 0);
    pack_b(k, n, b, tb, padded(k), padded(n), &mut pb);
    product(m, n, k, a, ta, &pb, c, acc, threads, backend);
    PACKED_B.set(pb);
}

/// [`mm_bf16`] where `b` is a weight: parameter storage that changes only where
/// [`weights_changed`] is called. Its packing is kept, per thread, until then.
#[allow(clippy::too_many_arguments)]
pub fn mm_bf16_weights(
    m: usize,
    n: usize,
    k: usize,
    a: &[f32],
    ta: bool,
    b: &[f32],
    tb: bool,
    c: &mut [f32],
    acc: bool,
    threads: usize,
    backend: Backend,
) {
    assert!(
        runs(backend),
        "the {} bf16 kernel called on a CPU without it",
        backend.name()
    );
    assert!(a.len() >= m * k && b.len() >= k * n && c.len() >= m * n);
    if m == 0 || n == 0 {
        return;
    }
    let generation = GENERATION.load(Ordering::Acquire);
    let key = (b.as_ptr() as usize, k, n, tb);
    let (g, mut pb) = WEIGHTS
        .with_borrow_mut(|w| w.remove(&key))
        .unwrap_or((u64::MAX, Vec::new()));
    if g != generation {
        pb.resize(padded(n) * padded(k), 0);
        pack_b(k, n, b, tb, padded(k), padded(n), &mut pb);
    }
    product(m, n, k, a, ta, &pb, c, acc, threads, backend);
    WEIGHTS.with_borrow_mut(|w| {
        if w.len() >= 512 {
            // Storage that went away (an engine dropped) leaves stale entries behind.
            w.retain(|_, (g, _)| *g == generation);
        }
        w.insert(key, (generation, pb))
    });
}

/// Packs A and multiplies it by the packed B `pb` into C.
#[allow(clippy::too_many_arguments)]
fn product(
    m: usize,
    n: usize,
    k: usize,
    a: &[f32],
    ta: bool,
    pb: &[u16],
    c: &mut [f32],
    acc: bool,
    threads: usize,
    backend: Backend,
) {
    let (mp, np, kp) = (padded(m), padded(n), padded(k));
    let mut pa = PACKED_A.take();
    pa.resize(pa.len().max(mp * kp), 0);
    pack_a(m, k, a, ta, mp, kp, &mut pa);
    let rows =
        |blk: usize, chunk: &mut [f32]| rows_of(blk, chunk, m, n, kp, np, &pa, pb, acc, backend);
    let chunk_rows = 32 * ROW_BLOCKS_PER_TASK;
    let c = &mut c[..m * n];
    if threads > 1 && mp > chunk_rows {
        c.par_chunks_mut(chunk_rows * n)
            .enumerate()
            .for_each(|(t, ch)| rows(t * ROW_BLOCKS_PER_TASK, ch));
    } else {
        rows(0, c);
    }
    PACKED_A.set(pa);
}

/// Row blocks from `first` on (32 rows each) of C into `chunk` (C's rows from `32 * first`).
#[allow(clippy::too_many_arguments)]
fn rows_of(
    first: usize,
    chunk: &mut [f32],
    m: usize,
    n: usize,
    kp: usize,
    np: usize,
    pa: &[u16],
    pb: &[u16],
    acc: bool,
    backend: Backend,
) {
    let kbs = kp / 32;
    let mut out = [0f32; 1024];
    let row_blocks = (chunk.len() / n).div_ceil(32);
    let amx = backend == Backend::Amx;
    #[cfg(target_arch = "x86_64")]
    if amx {
        // SAFETY: the caller checked `runs(Amx)`; the configuration is a valid palette-1 one.
        unsafe {
            std::arch::asm!("ldtilecfg [{}]", in(reg) &CONFIG, options(nostack, readonly));
        }
    }
    for rb2 in 0..row_blocks {
        let rb = 2 * (first + rb2);
        let i0 = 32 * (first + rb2);
        let full_rows = i0 + 32 <= m;
        for cb2 in 0..np / 32 {
            let cb = 2 * cb2;
            let j0 = 32 * cb2;
            let full = full_rows && j0 + 32 <= n;
            // A full block goes straight into C (added to it with `acc`); an edge block into
            // `out`, then its valid part into C.
            let (dst, stride) = if full {
                (chunk[32 * rb2 * n + j0..].as_mut_ptr(), 4 * n)
            } else {
                (out.as_mut_ptr(), 128)
            };
            #[cfg(target_arch = "x86_64")]
            // SAFETY: tile (rb, 0) .. (rb + 1, kbs - 1) lie in `pa` (mp * kp values), tiles
            // (cb, 0) .. (cb + 1, kbs - 1) in `pb` (np * kp); a full block's 32 rows of 32 floats
            // lie in `chunk` (rows 32 rb2 .. 32 rb2 + 31 < its rows, columns j0 .. j0 + 31 < n),
            // `out` holds 32 x 32; the backend runs here (checked by the caller), and for AMX
            // the configuration was loaded above on this thread.
            unsafe {
                let (a0, a1) = (
                    pa.as_ptr().add(rb * kbs * TILE),
                    pa.as_ptr().add((rb + 1) * kbs * TILE),
                );
                let (b0, b1) = (
                    pb.as_ptr().add(cb * kbs * TILE),
                    pb.as_ptr().add((cb + 1) * kbs * TILE),
                );
                if amx {
                    block(a0, a1, b0, b1, kbs, dst, stride, full && acc);
                } else {
                    super::bf16_dot::block(a0, a1, b0, b1, kbs, dst, stride, full && acc);
                }
            }
            if full {
                continue;
            }
            let cols = (n - j0).min(32);
            for r in 0..32.min(m - i0) {
                let dst = &mut chunk[(32 * rb2 + r) * n + j0..][..cols];
                let src = &out[r * 32..r * 32 + cols];
                if acc {
                    for (d, s) in dst.iter_mut().zip(src) {
                        *d += s;
                    }
                } else {
                    dst.copy_from_slice(src);
                }
            }
        }
    }
    #[cfg(target_arch = "x86_64")]
    if amx {
        // SAFETY: returns the tile state to its initial one (AMX is in use, as above).
        unsafe {
            std::arch::asm!("tilerelease", options(nostack, nomem));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bf16_rounds_to_nearest_even_and_keeps_nan() {
        assert_eq!(bf16(1.0), 0x3f80);
        // 1 + 2^-8 is halfway between 1 and 1 + 2^-7: ties go to the even one, 1.
        assert_eq!(bf16(1.0 + 1.0 / 256.0), 0x3f80);
        // 1 + 3 * 2^-8 is halfway between 1 + 2^-7 (odd) and 1 + 2^-6: up.
        assert_eq!(bf16(1.0 + 3.0 / 256.0), 0x3f82);
        assert_eq!(f32_of(bf16(-2.5)), -2.5);
        assert!(f32_of(bf16(f32::NAN)).is_nan());
        assert_eq!(f32_of(bf16(f32::INFINITY)), f32::INFINITY);
    }
}

#[cfg(test)]
#[path = "bf16_tests.rs"]
mod product_tests;
