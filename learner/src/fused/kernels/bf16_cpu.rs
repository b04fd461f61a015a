//! Which bf16 kernel this CPU and OS run: CPUID leaf 7 for AMX-TILE and AMX-BF16, then Linux's
//! permission for the tile state (`arch_prctl(ARCH_REQ_XCOMP_PERM, XFEATURE_XTILEDATA)`,
//! without which the first tile instruction is SIGILL), else AVX512-BF16. Asked once per
//! process; nothing in `bf16` or `bf16_dot` runs an instruction the answer does not allow.

use std::sync::OnceLock;

/// Which bf16 kernel runs the products.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Backend {
    /// AMX tiles (`tdpbf16ps`): Sapphire Rapids and later.
    Amx,
    /// AVX512-BF16 (`vdpbf16ps`): Cooper Lake, Zen 4 and later.
    Avx512,
}

impl Backend {
    /// Its name in the learner's start line.
    pub fn name(self) -> &'static str {
        match self {
            Backend::Amx => "AMX tiles",
            Backend::Avx512 => "AVX512-BF16",
        }
    }
}

/// The best bf16 kernel this CPU and OS run, if any (asked once per process).
pub fn backend() -> Option<Backend> {
    static B: OnceLock<Option<Backend>> = OnceLock::new();
    *B.get_or_init(|| {
        if amx_allowed() {
            Some(Backend::Amx)
        } else if avx512_bf16() {
            Some(Backend::Avx512)
        } else {
            None
        }
    })
}

/// Whether the AVX512-BF16 kernel runs here (true also where AMX does, on every CPU so far).
pub fn avx512_bf16() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx512f")
            && std::arch::is_x86_feature_detected!("avx512bf16")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// Whether `backend` can run here.
pub fn runs(backend: Backend) -> bool {
    match backend {
        Backend::Amx => self::backend() == Some(Backend::Amx),
        Backend::Avx512 => avx512_bf16(),
    }
}

#[cfg(all(target_arch = "x86_64", target_os = "linux"))]
fn amx_allowed() -> bool {
    use std::arch::x86_64::__cpuid_count;
    // SAFETY: CPUID exists on every x86-64 CPU; leaf 7 is read only when leaf 0 lists it.
    #[allow(unused_unsafe)]
    let (max, edx) = unsafe {
        let max = __cpuid_count(0, 0).eax;
        (max, if max >= 7 { __cpuid_count(7, 0).edx } else { 0 })
    };
    let (tile, bf16) = (edx & (1 << 24) != 0, edx & (1 << 22) != 0);
    if max < 7 || !tile || !bf16 {
        return false;
    }
    const ARCH_REQ_XCOMP_PERM: libc::c_long = 0x1023;
    const XFEATURE_XTILEDATA: libc::c_long = 18;
    // SAFETY: this request only adds the tile data to the state the kernel saves for this
    // process; it reads and writes no memory of ours. It fails (non-zero) on kernels without
    // AMX support, and then no tile instruction is ever run.
    let r = unsafe {
        libc::syscall(
            libc::SYS_arch_prctl,
            ARCH_REQ_XCOMP_PERM,
            XFEATURE_XTILEDATA,
        )
    };
    r == 0
}

#[cfg(not(all(target_arch = "x86_64", target_os = "linux")))]
fn amx_allowed() -> bool {
    false
}
