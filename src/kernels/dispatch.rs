//! The one place that decides which code the kernels run: the CPU's vector instruction set,
//! detected once, and the `POSEGNN_KERNELS` choice. No kernel detects the CPU itself; each one
//! asks [`isa`] and picks its backend from the answer, so a new backend (say, AVX2 versions of
//! the AVX-512 products) is one more arm in each kernel's match, not another detection.
//!
//! The crate is compiled for baseline x86-64 (SSE2) so one binary runs on any CPU; the faster
//! backends are functions compiled for their instruction set (`#[target_feature]`) and called
//! only where this module has seen the CPU report it.

use std::sync::OnceLock;

/// The vector instruction set the kernels may use, ordered: a backend for one level runs on
/// every level above it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Isa {
    /// No detection (or not x86-64): plain Rust, as the compiler vectorises it for the target.
    Baseline,
    /// AVX2 with FMA (AMD Zen 2/3, Intel Haswell and later): 8-lane f32 registers.
    Avx2,
    /// AVX-512 F and VL with FMA (Intel Skylake-SP and later, AMD Zen 4): 16-lane registers.
    Avx512,
}

impl Isa {
    /// The name `POSEGNN_ISA` takes and the benchmarks print.
    pub fn name(self) -> &'static str {
        match self {
            Isa::Baseline => "baseline",
            Isa::Avx2 => "avx2",
            Isa::Avx512 => "avx512",
        }
    }
}

/// Environment variable that caps the instruction set (`avx2`, `baseline`): the kernels then
/// run the backend they would run on a lesser CPU, so one machine can test every path. It never
/// raises the level above what the CPU has.
pub const ISA_ENV: &str = "POSEGNN_ISA";

/// The best instruction set this CPU has, capped by `POSEGNN_ISA` (checked once).
pub fn isa() -> Isa {
    static ISA: OnceLock<Isa> = OnceLock::new();
    *ISA.get_or_init(|| {
        let detected = detect();
        let cap = match std::env::var(ISA_ENV).as_deref() {
            Err(_) | Ok("") => Isa::Avx512,
            Ok("avx512") => Isa::Avx512,
            Ok("avx2") => Isa::Avx2,
            Ok("baseline") => Isa::Baseline,
            Ok(other) => {
                tracing::warn!("{ISA_ENV}={other}: expected avx512, avx2 or baseline; ignored");
                Isa::Avx512
            }
        };
        detected.min(cap)
    })
}

fn detect() -> Isa {
    #[cfg(target_arch = "x86_64")]
    {
        use std::arch::is_x86_feature_detected as has;
        if has!("avx512f") && has!("avx512vl") && has!("avx2") && has!("fma") {
            return Isa::Avx512;
        }
        if has!("avx2") && has!("fma") {
            return Isa::Avx2;
        }
    }
    Isa::Baseline
}

/// Whether AMX-BF16 is present and this process may use it (Linux lends the tile state only to
/// a process that asks for it; asked once). Never true below [`Isa::Avx512`].
pub fn amx() -> bool {
    static OK: OnceLock<bool> = OnceLock::new();
    *OK.get_or_init(|| {
        if isa() < Isa::Avx512 {
            return false;
        }
        #[cfg(all(target_arch = "x86_64", target_os = "linux"))]
        {
            // CPUID leaf 7: EDX bit 22 AMX-BF16, bit 24 AMX-TILE (the std detection macro does
            // not know AMX on stable Rust yet).
            let edx = std::arch::x86_64::__cpuid_count(7, 0).edx;
            if edx & (1 << 22) == 0 || edx & (1 << 24) == 0 {
                return false;
            }
            const ARCH_REQ_XCOMP_PERM: libc::c_long = 0x1023;
            const XFEATURE_XTILEDATA: libc::c_long = 18;
            // SAFETY: arch_prctl with these arguments only asks the kernel to allow the AMX
            // state for this process; it touches no memory of ours.
            let rc = unsafe {
                libc::syscall(
                    libc::SYS_arch_prctl,
                    ARCH_REQ_XCOMP_PERM,
                    XFEATURE_XTILEDATA,
                )
            };
            rc == 0
        }
        #[cfg(not(all(target_arch = "x86_64", target_os = "linux")))]
        {
            false
        }
    })
}

/// Whether the AVX512-BF16 conversion and the AVX-512BW stores of the AMX path's helpers can
/// run (checked once; never true below [`Isa::Avx512`]).
pub fn avx512_bf16() -> bool {
    static OK: OnceLock<bool> = OnceLock::new();
    *OK.get_or_init(|| {
        if isa() < Isa::Avx512 {
            return false;
        }
        #[cfg(target_arch = "x86_64")]
        {
            std::arch::is_x86_feature_detected!("avx512bf16")
                && std::arch::is_x86_feature_detected!("avx512bw")
        }
        #[cfg(not(target_arch = "x86_64"))]
        {
            false
        }
    })
}

/// Which kernels the dense convolutions use, from `POSEGNN_KERNELS`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kernels {
    /// Candle's matmul everywhere (`stock`): for comparisons and as a way out.
    Stock,
    /// Our own products where the CPU has a backend for them (`fast`, the default).
    Fast,
    /// `fast` with ResNet50's 3x3 layers on the direct kernel rather than Winograd (`direct`):
    /// for comparisons.
    Direct,
    /// `sgemm::amx` in bf16 where the CPU has AMX (`bf16-amx`): faster, the features change
    /// slightly (BENCHMARKS.md measures by how much), never on unless asked.
    Bf16Amx,
}

/// Environment variable choosing [`Kernels`].
pub const KERNELS_ENV: &str = "POSEGNN_KERNELS";

/// The kernels chosen by `POSEGNN_KERNELS` (read once).
pub fn kernels() -> Kernels {
    static CHOICE: OnceLock<Kernels> = OnceLock::new();
    *CHOICE.get_or_init(|| match std::env::var(KERNELS_ENV).as_deref() {
        Ok("stock") => Kernels::Stock,
        Ok("bf16-amx") if amx() => Kernels::Bf16Amx,
        Ok("bf16-amx") => {
            tracing::warn!(
                "{KERNELS_ENV}=bf16-amx: no AMX on this CPU (or not permitted), using f32"
            );
            Kernels::Fast
        }
        Ok("fast") | Err(_) => Kernels::Fast,
        Ok("direct") => Kernels::Direct,
        Ok(other) => {
            tracing::warn!(
                "{KERNELS_ENV}={other}: expected fast, direct, bf16-amx or stock; using fast"
            );
            Kernels::Fast
        }
    })
}

/// Whether the packed products (`sgemm`) and the blocked layout (`nchwc`, `winograd`) have a
/// backend on this CPU: AVX-512 only, so far.
pub fn avx512_products() -> bool {
    isa() >= Isa::Avx512
}

/// Whether the dense convolutions of ResNet50 run on the blocked layout (`nchwc`): the default
/// `fast` kernels on a CPU with a backend for it.
pub fn nchwc_enabled() -> bool {
    matches!(kernels(), Kernels::Fast | Kernels::Direct) && avx512_products()
}

/// A one-line description of the CPU and the kernels in use, for benchmark output.
pub fn describe() -> String {
    format!(
        "isa {}, kernels {:?}{}",
        isa().name(),
        kernels(),
        if amx() { ", amx" } else { "" }
    )
}
