//! `--device cpu | cuda | cuda:N`, and loading libtorch's CUDA backend for it.
//!
//! PyTorch splits libtorch into a CPU library and a CUDA one (`libtorch_cuda.so`) that registers
//! the CUDA backend from its static initialisers. Nothing here calls into it directly, so the
//! linker's `--as-needed` drops it from the binaries (tch-rs#980), and CUDA would look absent.
//! It is opened at run time instead, where the binary's RUNPATH or `LD_LIBRARY_PATH` finds
//! libtorch — and only when CUDA is asked for, so CPU runs never map its gigabytes.

use anyhow::{bail, Context, Result};
use tch::Device;

/// The libtorch library that registers the CUDA backend.
const CUDA_LIBRARY: &str = "libtorch_cuda.so";

/// Parses `cpu`, `cuda` (device 0) or `cuda:N`; a CUDA device must exist.
pub fn parse(s: &str) -> Result<Device> {
    let ordinal = match s {
        "cpu" => return Ok(Device::Cpu),
        "cuda" => 0,
        other => match other.strip_prefix("cuda:").map(str::parse::<usize>) {
            Some(Ok(n)) => n,
            _ => bail!("unknown device `{other}` (cpu, cuda or cuda:N)"),
        },
    };
    load_cuda_backend().with_context(|| format!("--device {s}"))?;
    let count = tch::Cuda::device_count();
    if ordinal as i64 >= count {
        bail!(
            "--device {s}: {count} CUDA device(s) visible (libtorch's CUDA backend is loaded; \
             check nvidia-smi and CUDA_VISIBLE_DEVICES)"
        );
    }
    Ok(Device::Cuda(ordinal))
}

/// Opens `libtorch_cuda.so` for good (its initialisers register the backend); a no-op when the
/// binary already links it.
fn load_cuda_backend() -> Result<()> {
    use libloading::os::unix::{Library, RTLD_GLOBAL, RTLD_NOW};
    // SAFETY: loading libtorch's own CUDA library runs its static initialisers, which only
    // register the backend with the libtorch already loaded; it is never unloaded.
    let library = unsafe { Library::open(Some(CUDA_LIBRARY), RTLD_NOW | RTLD_GLOBAL) }
        .with_context(|| {
            format!(
                "this libtorch has no CUDA backend ({CUDA_LIBRARY} could not be loaded: a \
                 CPU-only libtorch, or CUDA's libraries missing beside it)"
            )
        })?;
    std::mem::forget(library);
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cpu_and_malformed_names() {
        assert_eq!(parse("cpu").unwrap(), Device::Cpu);
        for bad in ["gpu", "cuda:", "cuda:x", "cuda:-1", "CPU"] {
            let e = parse(bad).unwrap_err().to_string();
            assert!(e.contains("unknown device"), "{bad}: {e}");
        }
    }

    /// On a machine without a GPU (CI), asking for CUDA fails with a reason, never a panic; with
    /// one, `cuda` is device 0 and an ordinal past the last device is refused.
    #[test]
    fn cuda_is_loaded_and_checked() {
        match parse("cuda") {
            Ok(d) => {
                assert_eq!(d, Device::Cuda(0));
                let e = parse("cuda:4096").unwrap_err();
                assert!(format!("{e:#}").contains("CUDA device(s) visible"), "{e:#}");
            }
            Err(e) => {
                let e = format!("{e:#}");
                assert!(
                    e.contains("CUDA device(s) visible") || e.contains("no CUDA backend"),
                    "{e}"
                );
            }
        }
    }
}
