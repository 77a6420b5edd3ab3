//! The few vector operations the hand kernels need, behind one trait so each kernel is written once and
//! instantiated per instruction set. Implementations are `#[inline(always)]`: they only become real
//! instructions once inlined into a `#[target_feature]` entry point (see [`Isa`]), which is what lets
//! a portable binary use AVX-512 when the CPU has it.

/// The instruction sets the kernels are written for.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum IsaKind {
    Avx512,
    Avx2,
    /// Plain Rust; the compiler vectorises what it can for the build target (SSE2, NEON).
    Portable,
}

/// Proof that this CPU runs one [`IsaKind`]: the kernels dispatch on it to `#[target_feature]` code,
/// so the field is private and only CPU detection makes one. A safe caller cannot ask for AVX-512 on a
/// CPU that lacks it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Isa(IsaKind);

impl Isa {
    /// Plain Rust, on every CPU.
    pub const PORTABLE: Isa = Isa(IsaKind::Portable);

    /// The widest instruction set this CPU has.
    pub fn detect() -> Isa {
        Isa::available().pop().unwrap_or(Isa::PORTABLE)
    }

    /// Every instruction set this CPU runs, narrowest first (always starting with portable): what
    /// tests and benchmarks walk.
    pub fn available() -> Vec<Isa> {
        let mut v = vec![Isa::PORTABLE];
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx2")
                && std::arch::is_x86_feature_detected!("fma")
            {
                v.push(Isa(IsaKind::Avx2));
                // Inside the AVX2 test: an AVX-512 token also proves AVX2+FMA, so kernels with no
                // 16-lane variant may run their AVX2 code on it.
                if std::arch::is_x86_feature_detected!("avx512f") {
                    v.push(Isa(IsaKind::Avx512));
                }
            }
        }
        v
    }

    /// `kind`, if this CPU runs it.
    pub fn new(kind: IsaKind) -> Option<Isa> {
        Isa::available().into_iter().find(|i| i.0 == kind)
    }

    pub fn kind(self) -> IsaKind {
        self.0
    }

    pub fn is_portable(self) -> bool {
        self.0 == IsaKind::Portable
    }

    pub fn name(self) -> &'static str {
        self.0.name()
    }
}

impl IsaKind {
    pub const ALL: [IsaKind; 3] = [IsaKind::Portable, IsaKind::Avx2, IsaKind::Avx512];

    pub fn name(self) -> &'static str {
        match self {
            IsaKind::Avx512 => "avx512",
            IsaKind::Avx2 => "avx2+fma",
            IsaKind::Portable => "portable",
        }
    }
}

/// Which kernel paths a test on this CPU runs, and which it cannot: printed by every test that walks
/// [`Isa::available`], so a pass on an AVX2-only CPU does not read as AVX-512 coverage.
pub fn coverage_line() -> String {
    let have = Isa::available();
    let ran: Vec<&str> = have.iter().map(|i| i.name()).collect();
    let missing: Vec<&str> = IsaKind::ALL
        .iter()
        .filter(|k| !have.iter().any(|i| i.kind() == **k))
        .filter(|k| cfg!(target_arch = "x86_64") || **k == IsaKind::Portable)
        .map(|k| k.name())
        .collect();
    if missing.is_empty() {
        format!("kernel paths exercised: {}", ran.join(", "))
    } else {
        format!(
            "kernel paths exercised: {}; NOT exercised (this CPU lacks them): {}",
            ran.join(", "),
            missing.join(", ")
        )
    }
}

/// A vector of `LANES` f32.
///
/// # Safety
/// Every method is `unsafe`: loads and stores take raw pointers that must be valid for `LANES` floats,
/// and the x86 implementations may only run on CPUs with their instruction set (an [`Isa`] of that kind
/// proves it).
#[allow(clippy::missing_safety_doc)] // one contract for all methods, stated above
pub trait Simd: Copy {
    type V: Copy;
    const LANES: usize;
    unsafe fn zero() -> Self::V;
    unsafe fn splat(x: f32) -> Self::V;
    unsafe fn load(p: *const f32) -> Self::V;
    unsafe fn store(p: *mut f32, v: Self::V);
    /// `a * b + c`, fused where the hardware has it.
    unsafe fn fma(a: Self::V, b: Self::V, c: Self::V) -> Self::V;
    unsafe fn add(a: Self::V, b: Self::V) -> Self::V;
    unsafe fn sub(a: Self::V, b: Self::V) -> Self::V;
    unsafe fn mul(a: Self::V, b: Self::V) -> Self::V;
    unsafe fn relu(a: Self::V) -> Self::V;
    unsafe fn max(a: Self::V, b: Self::V) -> Self::V;
    /// Where `v > best`: `best = v` and `index = class`. Strictly greater, so the first maximum wins, as
    /// ONNX ArgMax and torch.argmax do.
    unsafe fn argmax_step(
        best: Self::V,
        index: Self::V,
        v: Self::V,
        class: Self::V,
    ) -> (Self::V, Self::V);
}

#[cfg(target_arch = "x86_64")]
pub use x86::{Avx2, Avx512};

#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::Simd;
    use std::arch::x86_64::*;

    #[derive(Clone, Copy)]
    pub struct Avx512;

    impl Simd for Avx512 {
        type V = __m512;
        const LANES: usize = 16;
        #[inline(always)]
        unsafe fn zero() -> __m512 {
            // SAFETY: the trait's contract: the CPU has AVX-512F (the caller holds an `Isa` of this kind).
            unsafe { _mm512_setzero_ps() }
        }
        #[inline(always)]
        unsafe fn splat(x: f32) -> __m512 {
            // SAFETY: the trait's contract: the CPU has AVX-512F (the caller holds an `Isa` of this kind).
            unsafe { _mm512_set1_ps(x) }
        }
        #[inline(always)]
        unsafe fn load(p: *const f32) -> __m512 {
            // SAFETY: the trait's contract: `p` is valid for 16 floats and the CPU has AVX-512F.
            unsafe { _mm512_loadu_ps(p) }
        }
        #[inline(always)]
        unsafe fn store(p: *mut f32, v: __m512) {
            // SAFETY: the trait's contract: `p` is valid for 16 floats and the CPU has AVX-512F.
            unsafe { _mm512_storeu_ps(p, v) }
        }
        #[inline(always)]
        unsafe fn fma(a: __m512, b: __m512, c: __m512) -> __m512 {
            // SAFETY: the trait's contract: the CPU has AVX-512F (the caller holds an `Isa` of this kind).
            unsafe { _mm512_fmadd_ps(a, b, c) }
        }
        #[inline(always)]
        unsafe fn add(a: __m512, b: __m512) -> __m512 {
            // SAFETY: the trait's contract: the CPU has AVX-512F (the caller holds an `Isa` of this kind).
            unsafe { _mm512_add_ps(a, b) }
        }
        #[inline(always)]
        unsafe fn sub(a: __m512, b: __m512) -> __m512 {
            // SAFETY: the trait's contract: the CPU has AVX-512F (the caller holds an `Isa` of this kind).
            unsafe { _mm512_sub_ps(a, b) }
        }
        #[inline(always)]
        unsafe fn mul(a: __m512, b: __m512) -> __m512 {
            // SAFETY: the trait's contract: the CPU has AVX-512F (the caller holds an `Isa` of this kind).
            unsafe { _mm512_mul_ps(a, b) }
        }
        #[inline(always)]
        unsafe fn relu(a: __m512) -> __m512 {
            // SAFETY: the trait's contract: the CPU has AVX-512F (the caller holds an `Isa` of this kind).
            unsafe { _mm512_max_ps(a, _mm512_setzero_ps()) }
        }
        #[inline(always)]
        unsafe fn max(a: __m512, b: __m512) -> __m512 {
            // SAFETY: the trait's contract: the CPU has AVX-512F (the caller holds an `Isa` of this kind).
            unsafe { _mm512_max_ps(a, b) }
        }
        #[inline(always)]
        unsafe fn argmax_step(
            best: __m512,
            index: __m512,
            v: __m512,
            class: __m512,
        ) -> (__m512, __m512) {
            // SAFETY: the trait's contract: the CPU has AVX-512F (the caller holds an `Isa` of this kind).
            unsafe {
                let gt = _mm512_cmp_ps_mask::<_CMP_GT_OQ>(v, best);
                (
                    _mm512_mask_blend_ps(gt, best, v),
                    _mm512_mask_blend_ps(gt, index, class),
                )
            }
        }
    }

    #[derive(Clone, Copy)]
    pub struct Avx2;

    impl Simd for Avx2 {
        type V = __m256;
        const LANES: usize = 8;
        #[inline(always)]
        unsafe fn zero() -> __m256 {
            // SAFETY: the trait's contract: the CPU has AVX2 and FMA (the caller holds an `Isa` of this kind).
            unsafe { _mm256_setzero_ps() }
        }
        #[inline(always)]
        unsafe fn splat(x: f32) -> __m256 {
            // SAFETY: the trait's contract: the CPU has AVX2 and FMA (the caller holds an `Isa` of this kind).
            unsafe { _mm256_set1_ps(x) }
        }
        #[inline(always)]
        unsafe fn load(p: *const f32) -> __m256 {
            // SAFETY: the trait's contract: `p` is valid for 8 floats and the CPU has AVX2 and FMA.
            unsafe { _mm256_loadu_ps(p) }
        }
        #[inline(always)]
        unsafe fn store(p: *mut f32, v: __m256) {
            // SAFETY: the trait's contract: `p` is valid for 8 floats and the CPU has AVX2 and FMA.
            unsafe { _mm256_storeu_ps(p, v) }
        }
        #[inline(always)]
        unsafe fn fma(a: __m256, b: __m256, c: __m256) -> __m256 {
            // SAFETY: the trait's contract: the CPU has AVX2 and FMA (the caller holds an `Isa` of this kind).
            unsafe { _mm256_fmadd_ps(a, b, c) }
        }
        #[inline(always)]
        unsafe fn add(a: __m256, b: __m256) -> __m256 {
            // SAFETY: the trait's contract: the CPU has AVX2 and FMA (the caller holds an `Isa` of this kind).
            unsafe { _mm256_add_ps(a, b) }
        }
        #[inline(always)]
        unsafe fn sub(a: __m256, b: __m256) -> __m256 {
            // SAFETY: the trait's contract: the CPU has AVX2 and FMA (the caller holds an `Isa` of this kind).
            unsafe { _mm256_sub_ps(a, b) }
        }
        #[inline(always)]
        unsafe fn mul(a: __m256, b: __m256) -> __m256 {
            // SAFETY: the trait's contract: the CPU has AVX2 and FMA (the caller holds an `Isa` of this kind).
            unsafe { _mm256_mul_ps(a, b) }
        }
        #[inline(always)]
        unsafe fn relu(a: __m256) -> __m256 {
            // SAFETY: the trait's contract: the CPU has AVX2 and FMA (the caller holds an `Isa` of this kind).
            unsafe { _mm256_max_ps(a, _mm256_setzero_ps()) }
        }
        #[inline(always)]
        unsafe fn max(a: __m256, b: __m256) -> __m256 {
            // SAFETY: the trait's contract: the CPU has AVX2 and FMA (the caller holds an `Isa` of this kind).
            unsafe { _mm256_max_ps(a, b) }
        }
        #[inline(always)]
        unsafe fn argmax_step(
            best: __m256,
            index: __m256,
            v: __m256,
            class: __m256,
        ) -> (__m256, __m256) {
            // SAFETY: the trait's contract: the CPU has AVX2 and FMA (the caller holds an `Isa` of this kind).
            unsafe {
                let gt = _mm256_cmp_ps::<_CMP_GT_OQ>(v, best);
                (
                    _mm256_blendv_ps(best, v, gt),
                    _mm256_blendv_ps(index, class, gt),
                )
            }
        }
    }
}

/// `[e(0), .., e(7)]` for lane expression `e` of `i`, as a plain index loop: a release build
/// vectorises it as it does `std::array::from_fn`, and Miri runs it ~5x faster (it interprets
/// `from_fn`'s generic layers one call at a time, for every lane of every vector operation).
macro_rules! lanes8 {
    (|$i:ident| $e:expr) => {{
        let mut out = [0.0f32; 8];
        let mut $i = 0;
        while $i < 8 {
            out[$i] = $e;
            $i += 1;
        }
        out
    }};
}

/// Eight lanes of plain f32 arithmetic (mul + add, not fused, so no libm call on targets without FMA).
#[derive(Clone, Copy)]
pub struct Portable;

impl Simd for Portable {
    type V = [f32; 8];
    const LANES: usize = 8;
    #[inline(always)]
    unsafe fn zero() -> [f32; 8] {
        [0.0; 8]
    }
    #[inline(always)]
    unsafe fn splat(x: f32) -> [f32; 8] {
        [x; 8]
    }
    #[inline(always)]
    unsafe fn load(p: *const f32) -> [f32; 8] {
        // SAFETY: the trait's contract: `p` is valid for 8 floats (unaligned is fine).
        unsafe { std::ptr::read_unaligned(p as *const [f32; 8]) }
    }
    #[inline(always)]
    unsafe fn store(p: *mut f32, v: [f32; 8]) {
        // SAFETY: the trait's contract: `p` is valid for 8 floats (unaligned is fine).
        unsafe { std::ptr::write_unaligned(p as *mut [f32; 8], v) }
    }
    #[inline(always)]
    unsafe fn fma(a: [f32; 8], b: [f32; 8], c: [f32; 8]) -> [f32; 8] {
        lanes8!(|i| a[i] * b[i] + c[i])
    }
    #[inline(always)]
    unsafe fn add(a: [f32; 8], b: [f32; 8]) -> [f32; 8] {
        lanes8!(|i| a[i] + b[i])
    }
    #[inline(always)]
    unsafe fn sub(a: [f32; 8], b: [f32; 8]) -> [f32; 8] {
        lanes8!(|i| a[i] - b[i])
    }
    #[inline(always)]
    unsafe fn mul(a: [f32; 8], b: [f32; 8]) -> [f32; 8] {
        lanes8!(|i| a[i] * b[i])
    }
    #[inline(always)]
    unsafe fn relu(a: [f32; 8]) -> [f32; 8] {
        lanes8!(|i| a[i].max(0.0))
    }
    #[inline(always)]
    unsafe fn max(a: [f32; 8], b: [f32; 8]) -> [f32; 8] {
        lanes8!(|i| a[i].max(b[i]))
    }
    #[inline(always)]
    unsafe fn argmax_step(
        best: [f32; 8],
        index: [f32; 8],
        v: [f32; 8],
        class: [f32; 8],
    ) -> ([f32; 8], [f32; 8]) {
        let mut b = best;
        let mut i = index;
        for l in 0..8 {
            if v[l] > b[l] {
                b[l] = v[l];
                i[l] = class[l];
            }
        }
        (b, i)
    }
}

/// Treats denormal floats as zero on the calling thread (x86 FTZ + DAZ in MXCSR). Trained weights make
/// near-zero activations common, and on x86 every FMA that meets a denormal takes a microcode assist of
/// ~100 cycles. Called once on each of the engine's kernel threads; the results change by < 1e-37.
pub fn flush_denormals() {
    #[cfg(target_arch = "x86_64")]
    // SAFETY: sets only the FTZ (bit 15) and DAZ (bit 6) flags of this thread's MXCSR.
    #[allow(deprecated)]
    // the MXCSR intrinsics are deprecated in favour of inline asm, not removed
    unsafe {
        use std::arch::x86_64::{_mm_getcsr, _mm_setcsr};
        _mm_setcsr(_mm_getcsr() | 0x8040);
    }
}
