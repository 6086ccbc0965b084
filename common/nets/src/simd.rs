//! The vector units the hand-written kernels (the fused Adam step, the octree CNN's CPU
//! kernels) are compiled for, chosen at run time.
//!
//! [`kernel!`] compiles one body three times — plain x86-64 (SSE2), AVX2 with FMA, and
//! AVX-512F — and gives a function that takes the [`Isa`] to run as its first argument. Kernels
//! call it with [`Isa::best`]; tests call it with every entry of [`Isa::supported`] (through
//! [`Isa::coverage`], which prints the units covered and those this processor lacks), so each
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

    /// Every instruction set a kernel is compiled for, narrowest first.
    pub const ALL: [Isa; 3] = [Isa::Baseline, Isa::Avx2, Isa::Avx512];

    /// Every instruction set this processor runs, narrowest first.
    pub fn supported() -> Vec<Isa> {
        Isa::ALL.into_iter().filter(|i| i.is_supported()).collect()
    }

    /// For a test of a kernel against [`Isa::Baseline`]: what it covers on this processor. It
    /// prints (visible with `--nocapture`) which instruction sets the test covers and which
    /// this processor lacks, so a pass never hides the paths it could not run; show the
    /// returned value in the test's assertion messages too. `LG_REQUIRE_ISA` (a
    /// comma-separated list of `avx2`, `avx512`) makes a missing one fail the test instead.
    pub fn coverage(test: &str) -> Coverage {
        let (covered, missing): (Vec<Isa>, Vec<Isa>) =
            Isa::ALL.into_iter().partition(|i| i.is_supported());
        let c = Coverage { covered, missing };
        eprintln!("{test}: {c}");
        let required = std::env::var("LG_REQUIRE_ISA").unwrap_or_default();
        for name in required.split(',').map(str::trim).filter(|n| !n.is_empty()) {
            let isa = Isa::ALL
                .into_iter()
                .find(|i| i.name() == name)
                .unwrap_or_else(|| panic!("LG_REQUIRE_ISA: unknown instruction set `{name}`"));
            assert!(
                isa.is_supported(),
                "{test}: LG_REQUIRE_ISA names {name}, which this processor lacks ({c})"
            );
        }
        c
    }

    /// Its lower-case name (`baseline`, `avx2`, `avx512`).
    pub fn name(self) -> &'static str {
        match self {
            Isa::Baseline => "baseline",
            Isa::Avx2 => "avx2",
            Isa::Avx512 => "avx512",
        }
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

/// The instruction sets a kernel test covers on this processor ([`Isa::coverage`]).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Coverage {
    /// Run by this processor, [`Isa::Baseline`] first: the test compares each with it.
    pub covered: Vec<Isa>,
    /// Not run by this processor: untested here.
    pub missing: Vec<Isa>,
}

impl std::fmt::Display for Coverage {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let names = |v: &[Isa]| match v {
            [] => "none".to_string(),
            v => v.iter().map(|i| i.name()).collect::<Vec<_>>().join(", "),
        };
        write!(
            f,
            "vector units covered: {}; not covered (this processor lacks them): {}",
            names(&self.covered),
            names(&self.missing)
        )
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
        let units = Isa::coverage("simd axpy");
        for &isa in &units.covered {
            let mut y = vec![0.5f32; x.len()];
            axpy(isa, 1.7, &x, &mut y);
            assert_eq!(y, plain, "{isa:?} ({units})");
        }
        assert_eq!(units.covered, Isa::supported());
        assert_eq!(units.covered[0], Isa::Baseline);
        assert_eq!(units.covered.len() + units.missing.len(), Isa::ALL.len());
        assert!(Isa::best().is_supported());
    }

    #[test]
    fn coverage_names_the_units_covered_and_missing() {
        let c = Coverage {
            covered: vec![Isa::Baseline, Isa::Avx2],
            missing: vec![Isa::Avx512],
        };
        assert_eq!(
            c.to_string(),
            "vector units covered: baseline, avx2; not covered (this processor lacks them): avx512"
        );
        let all = Coverage {
            covered: Isa::ALL.to_vec(),
            missing: vec![],
        };
        assert!(all.to_string().ends_with("lacks them): none"), "{all}");
    }
}
