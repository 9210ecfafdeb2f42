//! The one table of kernels, built once per process, as tract-linalg's `ops()` is: every kernel
//! family (the packed products, the docking's layer mix, the norms, the activations, the softmax,
//! RoPE) picks its variant here from what the CPU has, and every kernel of this crate asks the
//! table which variant to run. A process logs the table once at start-up ([`log`]);
//! `WAM_KERNEL=portable` forces the portable body of every family (so that every path runs on one
//! machine), `WAM_KERNEL=avx512` the AVX-512 bodies (AVX512-BF16 for the bf16 products), and
//! `WAM_KERNEL=amx` or `avx512bf16` that bf16 product kernel (each an error where the CPU lacks
//! it).
//!
//! Every variant of every family is tested against the literal f64 references of
//! [`crate::reference`] by this module's tests, on every variant the test machine can run
//! ([`Variant::available`]).

use std::sync::OnceLock;

/// One body of a kernel family.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Variant {
    /// Plain Rust compiled for the build's baseline (x86-64: SSE2, 4 lanes).
    Portable,
    /// AVX2 + FMA (8 lanes): the CPUs without AVX-512 (AMD Zen 1 to 3, many laptops). The
    /// packed products, the mix and the bf16 store have micro-kernels of their own; the
    /// element-wise loops are the portable bodies compiled again with AVX2 and FMA enabled.
    Avx2,
    /// AVX-512F: the packed product's and the mix's own micro-kernels; the element-wise loops
    /// compiled again with AVX-512 enabled (16 lanes).
    Avx512,
}

impl Variant {
    /// Every variant, in the order of preference (best last).
    pub const ALL: [Variant; 3] = [Variant::Portable, Variant::Avx2, Variant::Avx512];

    /// Whether this CPU runs it.
    pub fn available(self) -> bool {
        match self {
            Variant::Portable => true,
            Variant::Avx2 => cpu_has_avx2_fma(),
            Variant::Avx512 => cpu_has_avx512f(),
        }
    }

    /// The variants this CPU runs.
    pub fn available_all() -> impl Iterator<Item = Variant> {
        Self::ALL.into_iter().filter(|v| v.available())
    }

    /// The name in logs and in `WAM_KERNEL`.
    pub fn name(self) -> &'static str {
        match self {
            Variant::Portable => "portable",
            Variant::Avx2 => "avx2",
            Variant::Avx512 => "avx512",
        }
    }

    fn best() -> Self {
        Self::available_all().last().unwrap_or(Variant::Portable)
    }

    /// What the CPU needs to run it, as Linux's `/proc/cpuinfo` names the flags.
    pub fn needs(self) -> &'static str {
        match self {
            Variant::Portable => "nothing",
            Variant::Avx2 => "avx2 and fma",
            Variant::Avx512 => "avx512f",
        }
    }

    /// The variants a test of `what` runs on this CPU; says on stderr which it runs and which it
    /// cannot, with the flags they need.
    pub fn tested(what: &str) -> Vec<Variant> {
        report_tested(what, &Self::ALL, |v| (v.available(), v.name(), v.needs()))
    }
}

/// The `available` ones of `all`, with a line on stderr naming them and the others.
fn report_tested<V: Copy>(
    what: &str,
    all: &[V],
    info: impl Fn(V) -> (bool, &'static str, &'static str),
) -> Vec<V> {
    let (run, skipped): (Vec<V>, Vec<V>) = all.iter().partition(|v| info(**v).0);
    let names = |vs: &[V]| -> Vec<String> {
        vs.iter()
            .map(|v| {
                let (_, name, needs) = info(*v);
                if info(*v).0 {
                    name.to_string()
                } else {
                    format!("{name} (needs {needs})")
                }
            })
            .collect()
    };
    eprintln!(
        "{what}: ran {}; not on this CPU: {}",
        names(&run).join(", "),
        if skipped.is_empty() {
            "none".to_string()
        } else {
            names(&skipped).join(", ")
        }
    );
    run
}

impl std::fmt::Display for Variant {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

fn cpu_has_avx2_fma() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

fn cpu_has_avx512f() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx512f")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// One body of the bf16 product family ([`crate::bf16`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Bf16Variant {
    /// Plain Rust over the packed layout.
    Portable,
    /// AVX2 + FMA: each bf16 pair widened exactly to f32 in registers (a shift and a mask), f32
    /// FMAs: the same sums as `VDPBF16PS` on CPUs without AVX512-BF16.
    Avx2,
    /// AVX512-BF16 (`VDPBF16PS`).
    Avx512Bf16,
    /// AMX-BF16 tiles (`TDPBF16PS`), the tile state granted by Linux.
    Amx,
}

impl Bf16Variant {
    /// Every variant, in the order of preference (best last).
    pub const ALL: [Bf16Variant; 4] = [
        Bf16Variant::Portable,
        Bf16Variant::Avx2,
        Bf16Variant::Avx512Bf16,
        Bf16Variant::Amx,
    ];

    /// Whether this CPU (and, for AMX, Linux) runs it.
    pub fn available(self) -> bool {
        match self {
            Bf16Variant::Portable => true,
            Bf16Variant::Avx2 => cpu_has_avx2_fma(),
            Bf16Variant::Avx512Bf16 => cpu_has_avx512bf16(),
            Bf16Variant::Amx => amx_granted(),
        }
    }

    /// The variants this CPU runs.
    pub fn available_all() -> impl Iterator<Item = Bf16Variant> {
        Self::ALL.into_iter().filter(|v| v.available())
    }

    /// The name in logs and in `WAM_KERNEL`.
    pub fn name(self) -> &'static str {
        match self {
            Bf16Variant::Portable => "portable",
            Bf16Variant::Avx2 => "avx2",
            Bf16Variant::Avx512Bf16 => "avx512bf16",
            Bf16Variant::Amx => "amx",
        }
    }

    /// What the CPU (and, for AMX, Linux) needs to run it, as `/proc/cpuinfo` names the flags.
    pub fn needs(self) -> &'static str {
        match self {
            Bf16Variant::Portable => "nothing",
            Bf16Variant::Avx2 => "avx2 and fma",
            Bf16Variant::Avx512Bf16 => "avx512_bf16",
            Bf16Variant::Amx => "amx_bf16 and Linux's grant of the tile state",
        }
    }

    /// [`Variant::tested`] of the bf16 product family.
    pub fn tested(what: &str) -> Vec<Bf16Variant> {
        report_tested(what, &Self::ALL, |v| (v.available(), v.name(), v.needs()))
    }

    fn best() -> Self {
        Self::available_all()
            .last()
            .unwrap_or(Bf16Variant::Portable)
    }
}

impl std::fmt::Display for Bf16Variant {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Bf16Variant::Amx => f.write_str("amx-bf16"),
            v => f.write_str(v.name()),
        }
    }
}

/// One body of the int8 product family ([`crate::int8`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Int8Variant {
    /// Plain Rust: i32 sums per block.
    Portable,
    /// AVX2 + FMA: `vpmaddwd` on the values widened to i16, 6 rows × 16 outputs a step.
    Avx2,
}

impl Int8Variant {
    /// Every variant, in the order of preference (best last).
    pub const ALL: [Int8Variant; 2] = [Int8Variant::Portable, Int8Variant::Avx2];

    /// Whether this CPU runs it.
    pub fn available(self) -> bool {
        match self {
            Int8Variant::Portable => true,
            Int8Variant::Avx2 => cpu_has_avx2_fma(),
        }
    }

    /// The variants this CPU runs.
    pub fn available_all() -> impl Iterator<Item = Int8Variant> {
        Self::ALL.into_iter().filter(|v| v.available())
    }

    /// The name in logs and in `WAM_KERNEL`.
    pub fn name(self) -> &'static str {
        match self {
            Int8Variant::Portable => "portable",
            Int8Variant::Avx2 => "avx2",
        }
    }

    /// What the CPU needs to run it, as `/proc/cpuinfo` names the flags.
    pub fn needs(self) -> &'static str {
        match self {
            Int8Variant::Portable => "nothing",
            Int8Variant::Avx2 => "avx2 and fma",
        }
    }

    /// [`Variant::tested`] of the int8 product family.
    pub fn tested(what: &str) -> Vec<Int8Variant> {
        report_tested(what, &Self::ALL, |v| (v.available(), v.name(), v.needs()))
    }

    fn best() -> Self {
        Self::available_all()
            .last()
            .unwrap_or(Int8Variant::Portable)
    }
}

impl std::fmt::Display for Int8Variant {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

fn cpu_has_avx512bf16() -> bool {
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

/// Whether the CPU has AMX-BF16 and AMX-TILE (CPUID leaf 7, sub-leaf 0, EDX bits 22 and 24) and
/// Linux granted this process the tile data state (`arch_prctl(ARCH_REQ_XCOMP_PERM,
/// XFEATURE_XTILEDATA)`, kernel 5.16 or later): asked once per process; without the grant the
/// first tile instruction faults.
pub fn amx_granted() -> bool {
    static GRANTED: OnceLock<bool> = OnceLock::new();
    *GRANTED.get_or_init(|| {
        #[cfg(all(target_arch = "x86_64", target_os = "linux"))]
        {
            // Leaf 7 exists where the maximum leaf (leaf 0's EAX) reaches it.
            let has = std::arch::x86_64::__cpuid(0).eax >= 7 && {
                let edx = std::arch::x86_64::__cpuid_count(7, 0).edx;
                edx & (1 << 22) != 0 && edx & (1 << 24) != 0
            };
            const ARCH_REQ_XCOMP_PERM: libc::c_long = 0x1023;
            const XFEATURE_XTILEDATA: libc::c_long = 18;
            // SAFETY: arch_prctl with ARCH_REQ_XCOMP_PERM takes two integers and changes only
            // which XSAVE features this process may use.
            has && unsafe {
                libc::syscall(
                    libc::SYS_arch_prctl,
                    ARCH_REQ_XCOMP_PERM,
                    XFEATURE_XTILEDATA,
                ) == 0
            }
        }
        #[cfg(not(all(target_arch = "x86_64", target_os = "linux")))]
        {
            false
        }
    })
}

/// The variant of every kernel family, chosen once per process.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct KernelTable {
    /// The packed f32 products of [`crate::gemm`] (every f32 `Linear`, packed attention).
    pub products: Variant,
    /// The bf16 products of [`crate::bf16`] (every bf16 `Linear`).
    pub products_bf16: Bf16Variant,
    /// The int8 products of [`crate::int8`] (every int8 `Linear` and convolution).
    pub products_int8: Int8Variant,
    /// The docking's layer mix ([`crate::mix`]).
    pub mix: Variant,
    /// The layer mix of a bf16 cache by bf16 coefficients (a head at bf16 precision):
    /// `avx512bf16` runs `VDPBF16PS` (also where the bf16 products run on AMX: every AMX CPU has
    /// AVX512-BF16); `avx2` and `portable` the `mix` kernel of that name, widening both operands
    /// ([`crate::mix`]).
    pub mix_bf16: Bf16Variant,
    /// LayerNorm and RMSNorm ([`crate::norm`]).
    pub norms: Variant,
    /// GELU and SiLU ([`crate::act`]).
    pub activations: Variant,
    /// The row softmax ([`crate::act::softmax_rows`]).
    pub softmax: Variant,
    /// RoPE's pair rotations ([`crate::rope`]).
    pub rope: Variant,
}

/// `WAM_KERNEL` asked for something this build or this CPU cannot run.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum KernelError {
    /// The value names no variant.
    #[error(
        "WAM_KERNEL={0:?}: unknown kernel variant; known: portable, avx2, avx512, avx512bf16, amx"
    )]
    Unknown(String),
    /// The variant exists but this CPU lacks the instructions it needs.
    #[error("WAM_KERNEL={0}: this CPU does not have the instructions it needs")]
    Unavailable(&'static str),
}

impl KernelTable {
    /// Every f32 family at `v`, the bf16 products at `bf16`, the int8 products at their best
    /// unless `v` is the portable body (then theirs too).
    pub fn uniform(v: Variant, bf16: Bf16Variant) -> Self {
        Self {
            products: v,
            products_bf16: bf16,
            products_int8: match v {
                Variant::Portable => Int8Variant::Portable,
                _ => Int8Variant::best(),
            },
            mix: v,
            mix_bf16: match bf16 {
                Bf16Variant::Amx => Bf16Variant::Avx512Bf16,
                other => other,
            },
            norms: v,
            activations: v,
            softmax: v,
            rope: v,
        }
    }

    /// The best variant of every family that this CPU runs.
    pub fn detect() -> Self {
        Self::uniform(Variant::best(), Bf16Variant::best())
    }

    /// The table for a `WAM_KERNEL` value (`None`: unset, the detected table).
    pub fn for_request(request: Option<&str>) -> Result<Self, KernelError> {
        let Some(request) = request.map(str::trim).filter(|r| !r.is_empty()) else {
            return Ok(Self::detect());
        };
        let best = Self::detect();
        // `portable`: every family's portable body; `avx512`: the f32 families on AVX-512 and
        // the bf16 products on AVX512-BF16; `avx512bf16`, `amx`: that bf16 product kernel, the
        // other families at their best.
        let (f32s, bf16) = match request {
            "portable" => (Variant::Portable, Bf16Variant::Portable),
            "avx2" => (Variant::Avx2, Bf16Variant::Avx2),
            "avx512" => (Variant::Avx512, Bf16Variant::Avx512Bf16),
            "avx512bf16" => (best.products, Bf16Variant::Avx512Bf16),
            "amx" => (best.products, Bf16Variant::Amx),
            other => return Err(KernelError::Unknown(other.to_string())),
        };
        if !f32s.available() {
            return Err(KernelError::Unavailable(f32s.name()));
        }
        if !bf16.available() {
            return Err(KernelError::Unavailable(bf16.name()));
        }
        Ok(Self::uniform(f32s, bf16))
    }

    /// One line for the log: `products avx512, mix avx512, ...`.
    pub fn describe(&self) -> String {
        format!(
            "products: {} (f32), {} (bf16), {} (int8), mix: {} (f32), {} (bf16), norms: {}, activations: {}, softmax: {}, rope: {}",
            self.products,
            self.products_bf16,
            self.products_int8,
            self.mix,
            self.mix_bf16,
            self.norms,
            self.activations,
            self.softmax,
            self.rope
        )
    }
}

static TABLE: OnceLock<KernelTable> = OnceLock::new();

/// Builds the table from the CPU and `WAM_KERNEL` (once per process; later calls return the
/// same table): processes call it at start-up so that a bad `WAM_KERNEL` stops them with a
/// clear error before any work.
pub fn init() -> Result<&'static KernelTable, KernelError> {
    if let Some(t) = TABLE.get() {
        return Ok(t);
    }
    let t = KernelTable::for_request(std::env::var("WAM_KERNEL").ok().as_deref())?;
    Ok(TABLE.get_or_init(|| t))
}

/// The process's table. A kernel that runs before [`init`] builds it; a bad `WAM_KERNEL` then
/// falls back to the detected table (the processes' own `init` has already refused it).
#[inline]
pub fn table() -> &'static KernelTable {
    // Every kernel call asks: the built table is one load away.
    if let Some(t) = TABLE.get() {
        return t;
    }
    match init() {
        Ok(t) => t,
        Err(_) => TABLE.get_or_init(KernelTable::detect),
    }
}

/// Logs the table (`kernels: products: avx512, ...`); returns it.
pub fn log() -> Result<&'static KernelTable, KernelError> {
    let t = init()?;
    tracing::info!("kernels: {}", t.describe());
    Ok(t)
}

/// Defines `fn $name` (dispatching on the table's `$family`) and `fn $name_on` (one chosen
/// variant, for the tests) over one body, compiled three times: as built (baseline x86-64: its
/// loops vectorize 4 wide), for AVX2 + FMA (8 wide) and for AVX-512 (16 wide). For the element-wise passes between the products
/// (norms, RoPE, GELU, softmax), which would otherwise run at a quarter of the products' width.
macro_rules! multiversion {
    ($family:ident: $(#[$m:meta])* $vis:vis fn $name:ident / $on:ident($($arg:ident: $ty:ty),* $(,)?) $body:block) => {
        $(#[$m])*
        #[allow(dead_code)]
        $vis fn $name($($arg: $ty),*) {
            $on($crate::table::table().$family, $($arg),*)
        }

        /// The same kernel on variant `variant` (the portable body where the CPU lacks it).
        #[allow(dead_code)]
        $vis fn $on(variant: $crate::table::Variant, $($arg: $ty),*) {
            #[inline(always)]
            fn generic($($arg: $ty),*) $body
            /// # Safety
            /// The CPU has AVX-512F.
            #[cfg(target_arch = "x86_64")]
            #[target_feature(enable = "avx512f")]
            unsafe fn avx512($($arg: $ty),*) {
                generic($($arg),*)
            }
            /// # Safety
            /// The CPU has AVX2 and FMA.
            #[cfg(target_arch = "x86_64")]
            #[target_feature(enable = "avx2,fma")]
            unsafe fn avx2($($arg: $ty),*) {
                generic($($arg),*)
            }
            #[cfg(target_arch = "x86_64")]
            {
                if variant == $crate::table::Variant::Avx512 && variant.available() {
                    // SAFETY: the CPU has AVX-512F (`available` checked it just above).
                    unsafe { avx512($($arg),*) };
                    return;
                }
                if variant == $crate::table::Variant::Avx2 && variant.available() {
                    // SAFETY: the CPU has AVX2 and FMA (`available` checked it just above).
                    unsafe { avx2($($arg),*) };
                    return;
                }
            }
            let _ = variant;
            generic($($arg),*)
        }
    };
}
pub(crate) use multiversion;

#[cfg(test)]
mod tests;
