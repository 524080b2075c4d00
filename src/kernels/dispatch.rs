//! The one place that decides which code the kernels run: the CPU's vector instruction set,
//! detected once, and the `POSEGNN_KERNELS` choice. No kernel detects the CPU itself; each one
//! asks [`isa`] (or [`vector`]) and picks its backend from the answer.
//!
//! The crate is compiled for baseline x86-64 (SSE2) so one binary runs on any CPU; the kernels
//! are written once over [`super::simd`] and compiled per backend (`#[target_feature]`), called
//! only where this module has seen the CPU report it.

use std::sync::OnceLock;

use super::simd::Vector;

/// The vector instruction set the kernels may use, ordered: a backend for one level runs on
/// every level above it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Isa {
    /// None of our vector kernels (not x86-64, or a CPU without AVX2 + FMA, or forced): the
    /// networks run on candle's own path.
    Scalar,
    /// AVX2 with FMA (AMD Zen 2/3, Intel Haswell and later): 8-lane f32 registers.
    Avx2,
    /// AVX-512 F and VL with FMA (Intel Skylake-SP and later, AMD Zen 4): 16-lane registers.
    Avx512,
}

impl Isa {
    /// The name `POSEGNN_ISA` takes, the logs and `posegnn_build_info` print.
    pub fn name(self) -> &'static str {
        match self {
            Isa::Scalar => "scalar",
            Isa::Avx2 => "avx2",
            Isa::Avx512 => "avx512",
        }
    }

    /// The vector backend of this level, if it has one.
    pub fn vector(self) -> Option<Vector> {
        match self {
            Isa::Scalar => None,
            Isa::Avx2 => Some(Vector::Avx2),
            Isa::Avx512 => Some(Vector::Avx512),
        }
    }
}

/// Environment variable forcing the kernels' backend (`avx512`, `avx2`, `scalar`): one
/// machine can then test every path it can run. A backend the CPU lacks is refused
/// ([`check`]); unset, the best one the CPU has is used.
pub const ISA_ENV: &str = "POSEGNN_ISA";

/// Why `POSEGNN_ISA` cannot be honoured.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum IsaError {
    /// Not a backend name.
    #[error("{ISA_ENV}={0}: expected avx512, avx2, scalar (or neon on aarch64)")]
    Unknown(String),
    /// A backend this CPU (or this build) cannot run.
    #[error("{ISA_ENV}={wanted}: this CPU has no {wanted} (the best it has is {best})")]
    Unavailable {
        /// The backend asked for.
        wanted: String,
        /// The best one this CPU has.
        best: &'static str,
    },
}

/// The level `POSEGNN_ISA` asks for on a CPU whose best level is `detected`.
fn choose(var: Option<&str>, detected: Isa) -> Result<Isa, IsaError> {
    let wanted = match var {
        None | Some("") => return Ok(detected),
        Some("avx512") => Isa::Avx512,
        Some("avx2") => Isa::Avx2,
        Some("scalar" | "baseline") => Isa::Scalar,
        // No NEON backend is written (nothing here can build or test aarch64, see `simd`).
        Some("neon") => {
            return Err(IsaError::Unavailable {
                wanted: "neon".into(),
                best: detected.name(),
            });
        }
        Some(other) => return Err(IsaError::Unknown(other.into())),
    };
    if wanted > detected {
        return Err(IsaError::Unavailable {
            wanted: wanted.name().into(),
            best: detected.name(),
        });
    }
    Ok(wanted)
}

fn choice() -> &'static Result<Isa, IsaError> {
    static CHOICE: OnceLock<Result<Isa, IsaError>> = OnceLock::new();
    CHOICE.get_or_init(|| choose(std::env::var(ISA_ENV).ok().as_deref(), detect()))
}

/// Refuses a `POSEGNN_ISA` this CPU cannot honour; the binaries call it first and exit with
/// its message. Returns the level in use.
pub fn check() -> Result<Isa, IsaError> {
    choice().clone()
}

/// The instruction set the kernels use: the best this CPU has, or the one `POSEGNN_ISA`
/// forces (checked once). A refused `POSEGNN_ISA` (see [`check`]) is logged and the CPU's
/// best level used, for library users that never called [`check`].
pub fn isa() -> Isa {
    match choice() {
        Ok(isa) => *isa,
        Err(e) => {
            static LOGGED: OnceLock<()> = OnceLock::new();
            LOGGED.get_or_init(|| tracing::error!("{e}; using {}", detect().name()));
            detect()
        }
    }
}

/// The vector backend the kernels run on, `None` on the scalar level.
pub fn vector() -> Option<Vector> {
    isa().vector()
}

/// Every vector backend this CPU has at or below the level in use: what the kernels' own
/// tests run each kernel on.
pub fn supported_vectors() -> Vec<Vector> {
    [Isa::Avx2, Isa::Avx512]
        .into_iter()
        .filter(|&l| l <= isa())
        .filter_map(Isa::vector)
        .collect()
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
    Isa::Scalar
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

/// Whether AVX512-BF16's conversions and dot products (and the AVX-512BW permutes beside
/// them) can run: the bf16 kernels' engine without AMX (checked once; never true below
/// [`Isa::Avx512`]).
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

/// One core's L2 cache in bytes, as CPUID leaf 0x80000006 reports it (AMD and Intel alike;
/// Zen 3 512 KB, Zen 4 and 5 1 MB, Sapphire Rapids 2 MB), else 512 KB. Read once.
pub fn l2_bytes() -> usize {
    static BYTES: OnceLock<usize> = OnceLock::new();
    *BYTES.get_or_init(|| {
        #[cfg(target_arch = "x86_64")]
        {
            // ECX bits 31..16: the L2 size in KB (0 where the leaf is not implemented).
            if std::arch::x86_64::__cpuid(0x8000_0000).eax >= 0x8000_0006 {
                let kb = (std::arch::x86_64::__cpuid(0x8000_0006).ecx >> 16) as usize;
                if kb > 0 {
                    return kb << 10;
                }
            }
        }
        512 << 10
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
    /// bf16 products where the CPU has AMX or AVX512-BF16 (`bf16`; `bf16-amx`, its first
    /// name, is taken too): the blocked layers on `nchwc`'s bf16 tiles (AVX512-BF16), the
    /// other dense layers on `sgemm::bf16`; the features change slightly (BENCHMARKS.md
    /// measures by how much), never on unless asked.
    Bf16,
}

impl Kernels {
    /// The name `POSEGNN_KERNELS` takes.
    pub fn name(self) -> &'static str {
        match self {
            Kernels::Stock => "stock",
            Kernels::Fast => "fast",
            Kernels::Direct => "direct",
            Kernels::Bf16 => "bf16",
        }
    }
}

/// Environment variable choosing [`Kernels`].
pub const KERNELS_ENV: &str = "POSEGNN_KERNELS";

/// The kernels chosen by `POSEGNN_KERNELS` (read once).
pub fn kernels() -> Kernels {
    static CHOICE: OnceLock<Kernels> = OnceLock::new();
    *CHOICE.get_or_init(|| {
        let value = std::env::var(KERNELS_ENV).ok();
        let (choice, warning) = choose_kernels(value.as_deref(), amx() || avx512_bf16());
        if let Some(w) = warning {
            tracing::warn!("{w}");
        }
        choice
    })
}

/// [`kernels`]' rule: the choice for a `POSEGNN_KERNELS` value where the CPU has (`bf16`) a
/// bf16 engine or not, and why a value was not taken as it is.
fn choose_kernels(value: Option<&str>, bf16: bool) -> (Kernels, Option<String>) {
    match value {
        Some("stock") => (Kernels::Stock, None),
        Some("bf16" | "bf16-amx") if bf16 => (Kernels::Bf16, None),
        Some(v @ ("bf16" | "bf16-amx")) => (
            Kernels::Fast,
            Some(format!(
                "{KERNELS_ENV}={v}: neither AMX nor AVX512-BF16 on this CPU (or at this \
                 POSEGNN_ISA), using f32"
            )),
        ),
        Some("fast") | None => (Kernels::Fast, None),
        Some("direct") => (Kernels::Direct, None),
        Some(other) => (
            Kernels::Fast,
            Some(format!(
                "{KERNELS_ENV}={other}: expected fast, direct, bf16 or stock; using fast"
            )),
        ),
    }
}

/// The vector backend of the packed products (`sgemm`) and the blocked layout (`nchwc`,
/// `winograd`): the level's, unless `POSEGNN_KERNELS=stock` keeps candle's matmul.
pub fn products() -> Option<Vector> {
    if kernels() == Kernels::Stock {
        return None;
    }
    vector()
}

/// Whether the dense convolutions of ResNet50 (and XFeat's deep blocks) run on the blocked
/// layout (`nchwc`): our own kernels on a CPU with a vector backend, `fast` or `direct`, or
/// `bf16` where its engine is AVX512-BF16 (the blocked layers then take bf16 tiles). Where the
/// CPU has AMX, `bf16` keeps every dense layer on `sgemm::bf16`'s tiles: on the Sapphire
/// Rapids machine `vdpbf16ps` ran below the f32 FMA, and AMX is what paid there.
pub fn nchwc_enabled() -> bool {
    let ours = match kernels() {
        Kernels::Fast | Kernels::Direct => true,
        Kernels::Bf16 => !amx(),
        Kernels::Stock => false,
    };
    ours && vector().is_some()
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

/// Logs the kernels' backend once at start-up (every binary that runs a network calls it
/// after [`check`]): which code a process runs, and what the CPU offered.
pub fn log_choice() {
    tracing::info!(
        kernels = isa().name(),
        best = detect().name(),
        choice = kernels().name(),
        amx = amx(),
        "compute kernels"
    );
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The L2 size the whole-depth rule reads is a cache's size on any CPU, from the 256 KB of
    /// older cores to the 2 MB of Sapphire Rapids, with room either side.
    #[test]
    fn the_l2_size_is_a_plausible_cache() {
        let bytes = l2_bytes();
        assert!(
            (64 << 10..=64 << 20).contains(&bytes) && bytes.is_multiple_of(1 << 10),
            "L2 of {bytes} bytes"
        );
        // Linux's own reading of the same cache, where it has one, beside it in the log.
        if let Ok(text) = std::fs::read_to_string("/sys/devices/system/cpu/cpu0/cache/index2/size")
        {
            eprintln!("L2: CPUID {} KB, sysfs {}", bytes >> 10, text.trim());
        }
    }

    #[test]
    fn posegnn_isa_lowers_the_level_and_refuses_what_the_cpu_lacks() {
        assert_eq!(choose(None, Isa::Avx2), Ok(Isa::Avx2));
        assert_eq!(choose(Some(""), Isa::Avx512), Ok(Isa::Avx512));
        assert_eq!(choose(Some("avx2"), Isa::Avx512), Ok(Isa::Avx2));
        assert_eq!(choose(Some("scalar"), Isa::Avx2), Ok(Isa::Scalar));
        assert_eq!(choose(Some("avx512"), Isa::Avx512), Ok(Isa::Avx512));
        let refused = choose(Some("avx512"), Isa::Avx2).unwrap_err();
        assert_eq!(
            refused.to_string(),
            "POSEGNN_ISA=avx512: this CPU has no avx512 (the best it has is avx2)"
        );
        assert!(matches!(
            choose(Some("avx2"), Isa::Scalar),
            Err(IsaError::Unavailable { .. })
        ));
        assert!(matches!(
            choose(Some("neon"), Isa::Avx2),
            Err(IsaError::Unavailable { .. })
        ));
        assert!(matches!(
            choose(Some("sse9"), Isa::Avx2),
            Err(IsaError::Unknown(_))
        ));
        assert_eq!(Isa::Avx2.vector(), Some(Vector::Avx2));
        assert_eq!(Isa::Scalar.vector(), None);
    }

    #[test]
    fn posegnn_kernels_takes_bf16_only_where_an_engine_runs_it() {
        assert_eq!(choose_kernels(None, true), (Kernels::Fast, None));
        assert_eq!(choose_kernels(Some("direct"), false).0, Kernels::Direct);
        assert_eq!(choose_kernels(Some("stock"), true).0, Kernels::Stock);
        for name in ["bf16", "bf16-amx"] {
            assert_eq!(choose_kernels(Some(name), true), (Kernels::Bf16, None));
            let (choice, warning) = choose_kernels(Some(name), false);
            assert_eq!(choice, Kernels::Fast);
            assert!(warning.is_some_and(|w| w.contains("neither AMX nor AVX512-BF16")));
        }
        let (choice, warning) = choose_kernels(Some("fp8"), true);
        assert_eq!(choice, Kernels::Fast);
        assert!(warning.is_some_and(|w| w.contains("POSEGNN_KERNELS=fp8")));
        assert_eq!(Kernels::Bf16.name(), "bf16");
    }
}
