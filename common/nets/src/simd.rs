//! The vector units the hand-written kernels (the fused Adam step, the octree CNN's CPU
//! kernels) are compiled for, chosen at run time.
//!
//! [`kernel!`] compiles one body three times — plain x86-64 (SSE2), AVX2 with FMA, and
//! AVX-512F — and gives a function that takes the [`Isa`] to run as its first argument. Kernels
//! call it with [`Isa::best`]; tests call it with every entry of [`Isa::supported`], so each
//! path the processor can run is checked against the plain one on whatever machine runs the
//! tests, not only the path it would pick. Rust never fuses or reorders floating-point
//! operations, so a body whose lanes do the same IEEE operations in the same order gives the
//! same bits on all three; an explicit `mul_add` is one exactly rounded operation everywhere
//! (an instruction with FMA, a library call on the plain path).

use std::sync::OnceLock;

/// An instruction set a kernel can be compiled for.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Isa {
    /// x86-64's SSE2 (or the target's own baseline elsewhere).
    Baseline,
    Avx2,
    Avx512,
}

impl Isa {
    /// Whether this processor runs it.
    pub fn is_supported(self) -> bool {
        match self {
            Isa::Baseline => true,
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2 => {
                std::arch::is_x86_feature_detected!("avx2")
                    && std::arch::is_x86_feature_detected!("fma")
            }
            #[cfg(target_arch = "x86_64")]
            Isa::Avx512 => std::arch::is_x86_feature_detected!("avx512f"),
            #[cfg(not(target_arch = "x86_64"))]
            _ => false,
        }
    }

    /// Every instruction set this processor runs, narrowest first.
    pub fn supported() -> Vec<Isa> {
        [Isa::Baseline, Isa::Avx2, Isa::Avx512]
            .into_iter()
            .filter(|i| i.is_supported())
            .collect()
    }

    /// The widest one this processor runs: what the kernels use.
    pub fn best() -> Isa {
        static BEST: OnceLock<Isa> = OnceLock::new();
        *BEST.get_or_init(|| {
            *Isa::supported()
                .last()
                .expect("baseline is always supported")
        })
    }
}

/// `kernel! { fn name(a: A, b: B) { body } }` defines `fn name(isa: Isa, a: A, b: B)`, which runs
/// `body` compiled for `isa`. Panics if the processor does not run `isa`.
#[macro_export]
macro_rules! kernel {
    ($(#[$meta:meta])* $vis:vis fn $name:ident($($arg:ident: $ty:ty),* $(,)?) $body:block) => {
        $(#[$meta])*
        #[allow(clippy::too_many_arguments)]
        $vis fn $name(isa: $crate::simd::Isa, $($arg: $ty),*) {
            #[inline(always)]
            fn body($($arg: $ty),*) $body
            #[cfg(target_arch = "x86_64")]
            #[target_feature(enable = "avx2,fma")]
            fn avx2($($arg: $ty),*) { body($($arg),*) }
            #[cfg(target_arch = "x86_64")]
            #[target_feature(enable = "avx512f")]
            fn avx512($($arg: $ty),*) { body($($arg),*) }
            assert!(isa.is_supported(), "{isa:?} is not supported by this processor");
            match isa {
                // SAFETY: the processor runs `isa` (asserted above).
                #[cfg(target_arch = "x86_64")]
                $crate::simd::Isa::Avx2 => unsafe { avx2($($arg),*) },
                #[cfg(target_arch = "x86_64")]
                $crate::simd::Isa::Avx512 => unsafe { avx512($($arg),*) },
                _ => body($($arg),*),
            }
        }
    };
}
pub use crate::kernel;

#[cfg(test)]
mod tests {
    use super::*;

    kernel! {
        fn axpy(a: f32, x: &[f32], y: &mut [f32]) {
            for (y, &x) in y.iter_mut().zip(x) {
                *y += a * x;
            }
        }
    }

    #[test]
    fn every_supported_path_gives_the_plain_result() {
        let x: Vec<f32> = (0..1001).map(|i| (i as f32 * 0.37).sin()).collect();
        let mut plain = vec![0.5f32; x.len()];
        axpy(Isa::Baseline, 1.7, &x, &mut plain);
        for isa in Isa::supported() {
            let mut y = vec![0.5f32; x.len()];
            axpy(isa, 1.7, &x, &mut y);
            assert_eq!(y, plain, "{isa:?}");
        }
        assert_eq!(Isa::supported()[0], Isa::Baseline);
        assert!(Isa::best().is_supported());
    }
}
