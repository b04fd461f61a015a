//! The layers of `common::nets` with hand-written backward passes over flat parameter storage.
//!
//! Every layer reads its parameters from one flat `&[f32]` (offsets found by name in a
//! [`super::layout::Layout`]) and adds its gradients into a flat buffer of the same layout.
//! Activations live in tapes that keep their memory from one update to the next, so a hot loop
//! allocates nothing after the first update. Rows are row-major; matrices are `[rows, cols]`.
//!
//! Each forward pass computes exactly what the candle composition in `common::nets` computes
//! (same formulas, same order of the big reductions where it matters), so the two agree to float
//! rounding; `learner/tests/fused.rs` checks that, gradient by gradient.
//!
//! The files: `matmul` ([`mm`], [`Threads`]), `math` (the element-wise loops and functions
//! every layer shares), one per layer (`linear`, `mlp`, `lstm`, `attention`), each with its tape
//! and its own element-wise passes.

/// Compiles `fn name(args) body` three times: for AVX-512, for AVX2, and for the baseline
/// x86-64 (or any other target), and picks the best the CPU has at run time. The bodies are
/// plain loops over slices that the compiler vectorises for each; no floating-point
/// contraction is enabled, so all three give the same bits.
macro_rules! multiversion {
    ($(#[$m:meta])* $vis:vis fn $name:ident($($arg:ident : $ty:ty),* $(,)?) $body:block) => {
        $(#[$m])*
        #[allow(clippy::too_many_arguments)]
        $vis fn $name($($arg: $ty),*) {
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f,avx512vl,avx2,fma")]
                #[allow(clippy::too_many_arguments)]
                unsafe fn v4($($arg: $ty),*) $body
                #[target_feature(enable = "avx2,fma")]
                #[allow(clippy::too_many_arguments)]
                unsafe fn v3($($arg: $ty),*) $body
                if std::arch::is_x86_feature_detected!("avx512f")
                    && std::arch::is_x86_feature_detected!("avx512vl")
                {
                    // SAFETY: the CPU has the features `v4` was compiled for.
                    return unsafe { v4($($arg),*) };
                }
                if std::arch::is_x86_feature_detected!("avx2")
                    && std::arch::is_x86_feature_detected!("fma")
                {
                    // SAFETY: the CPU has the features `v3` was compiled for.
                    return unsafe { v3($($arg),*) };
                }
            }
            #[allow(clippy::too_many_arguments)]
            fn base($($arg: $ty),*) $body
            base($($arg),*)
        }
    };
}

mod attention;
pub mod bf16;
mod bf16_cpu;
mod bf16_dot;
// Not dispatched until its tests have run on a CPU with AVX512-BF16 (its module doc).
#[cfg_attr(not(test), allow(dead_code))]
mod bf16_pack;
mod linear;
mod lstm;
mod math;
mod matmul;
mod mlp;

pub use attention::{Attention, AttentionTape, TOKENS};
pub use linear::Linear;
pub use lstm::{Lstm, LstmInput, LstmTape};
pub use math::{adam_update, add_rows, ensure, exp, polyak, relu_back, sigmoid, tanh};
pub use matmul::{mm, mm_w, Threads};
pub use mlp::{Mlp, MlpTape};
