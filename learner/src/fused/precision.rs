//! What `learner.precision` gives on this machine: which bf16 kernel (if any) runs the fused
//! engine's matrix products, and the line the learner prints about it at start.

use alsac_common::config::Precision;

use super::kernels;

/// The bf16 kernel `precision` gives on this machine, if any. `auto` takes only the AMX tiles:
/// the AVX512-BF16 kernel runs at about half of `gemm`'s fp32 rate here (BENCHMARKS.md), so it
/// serves only an explicit `bf16` on a CPU without tiles.
pub fn bf16_backend(precision: Precision) -> Option<kernels::bf16::Backend> {
    use kernels::bf16::{backend, Backend};
    match precision {
        Precision::Fp32 => None,
        Precision::Auto => backend().filter(|b| *b == Backend::Amx),
        Precision::Bf16 => backend(),
    }
}

/// Whether `precision` gives bf16 matrix products on this machine.
pub fn bf16_products(precision: Precision) -> bool {
    bf16_backend(precision).is_some()
}

/// The line a learner prints at start: what its products run in, and why.
pub fn precision_line(precision: Precision) -> String {
    match (precision, bf16_backend(precision)) {
        (_, Some(kernels::bf16::Backend::Avx512)) => "matrix products in bf16 on AVX512-BF16 \
             (fp32 sums, weights and Adam); notice: this kernel is slower than fp32 (about half \
             its rate where measured), learner.precision = auto would use fp32 here"
            .into(),
        (_, Some(b)) => format!(
            "matrix products in bf16 on {} (fp32 sums, weights and Adam)",
            b.name()
        ),
        (Precision::Fp32, None) => match kernels::bf16::backend() {
            Some(b) => format!(
                "matrix products in fp32 (learner.precision = fp32; this CPU has {}: \
                 \"auto\" runs them in bf16)",
                b.name()
            ),
            None => "matrix products in fp32 (learner.precision = fp32)".into(),
        },
        (Precision::Bf16, None) => "notice: learner.precision = bf16, but this CPU has neither \
             AMX bf16 tiles nor AVX512-BF16: matrix products in fp32"
            .into(),
        (Precision::Auto, None) => {
            "matrix products in fp32 (no AMX bf16 tiles on this CPU or kernel)".into()
        }
    }
}
