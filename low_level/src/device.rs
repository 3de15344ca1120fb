//! Where the model runs. The CPU is the default; a CUDA GPU is an option of binaries built with
//! the `cuda` cargo feature. The project's own kernels (`kernels`, `packed`, `amx`,
//! `fused_stack`, `packed_attention`) are CPU code: every call site asks [`native`] first and
//! otherwise takes the composition of candle ops, which candle runs, and differentiates, on
//! every device. `--portable-ops` makes the CPU take those compositions too, so the path a GPU
//! runs is checked against the golden tensors on machines that have none.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::OnceLock;

use candle_core::Device;

use crate::error::{Error, Result};

static PORTABLE: AtomicBool = AtomicBool::new(false);
static DEFAULT: OnceLock<Device> = OnceLock::new();

/// Whether a tensor on `dev` may take the project's CPU kernels.
#[inline]
pub fn native(dev: &Device) -> bool {
    dev.is_cpu() && !PORTABLE.load(Ordering::Relaxed)
}

/// Makes every op take the device-generic composition (process-wide; for checks).
pub fn set_portable(on: bool) {
    PORTABLE.store(on, Ordering::Relaxed);
}

pub fn portable() -> bool {
    PORTABLE.load(Ordering::Relaxed)
}

/// Refuses a CPU kernel under `--portable-ops`, as a GPU would (candle finds no CUDA
/// implementation of the op), so the portable checks prove that no call site skips [`native`].
pub(crate) fn guard_cpu_kernel(what: &str) -> candle_core::Result<()> {
    if portable() {
        candle_core::bail!("{what}: a CPU kernel was reached with portable ops on (its call site skips device::native)");
    }
    Ok(())
}

/// `cpu`, `cuda` (GPU 0) or `cuda:N`.
pub fn parse(spec: &str) -> Result<Device> {
    let spec = spec.trim();
    let ordinal = match spec {
        "cpu" => return Ok(Device::Cpu),
        "cuda" => Some(0),
        s => s
            .strip_prefix("cuda:")
            .map(|n| {
                n.parse::<usize>().map_err(|_| {
                    Error::Input(format!("device {spec:?}: {n:?} is not a GPU number"))
                })
            })
            .transpose()?,
    };
    let Some(ordinal) = ordinal else {
        return Err(Error::Input(format!(
            "device {spec:?}: expected cpu, cuda or cuda:N"
        )));
    };
    if !cfg!(feature = "cuda") {
        return Err(Error::Input(format!(
            "device {spec:?}: this binary was built without CUDA; rebuild it with \
             `cargo build --release --features cuda` (needs the CUDA toolkit's nvcc)"
        )));
    }
    open_cuda(ordinal).map_err(|why| Error::Input(format!("device {spec:?}: {why}")))
}

/// GPU `ordinal`, or why not.
fn open_cuda(ordinal: usize) -> std::result::Result<Device, String> {
    without_panics(|| Device::new_cuda(ordinal))
        .map_err(|why| format!("cannot open GPU {ordinal}: {why}"))
}

/// cudarc loads the driver's `libcuda` and CUDA's cuBLAS, cuRAND and NVRTC on first use and
/// panics when one is missing (its loader has no error path), so the panic is caught and becomes
/// an error naming the library instead of a crash.
fn without_panics(
    open: impl FnOnce() -> candle_core::Result<Device> + std::panic::UnwindSafe,
) -> std::result::Result<Device, String> {
    let hook = std::panic::take_hook();
    std::panic::set_hook(Box::new(|_| {}));
    let opened = std::panic::catch_unwind(open);
    std::panic::set_hook(hook);
    match opened {
        Ok(Ok(dev)) => Ok(dev),
        Ok(Err(e)) => Err(e.to_string()),
        Err(panic) => {
            let said = panic
                .downcast_ref::<String>()
                .map(String::as_str)
                .or_else(|| panic.downcast_ref::<&str>().copied())
                .unwrap_or("a panic without a message");
            // cudarc's message lists every file name it tried; the library's name is what helps.
            let missing = said
                .split_once("load the \"")
                .and_then(|(_, rest)| rest.split_once('"'))
                .map(|(lib, _)| format!("lib{lib}.so was not found"))
                .unwrap_or_else(|| said.to_string());
            Err(format!(
                "{missing}. A GPU needs its driver's libcuda.so and CUDA 13's cuBLAS, cuRAND and \
                 NVRTC libraries on the loader's path (LD_LIBRARY_PATH); `nvidia-smi` shows \
                 whether a driver is installed"
            ))
        }
    }
}

/// Sets the device [`default`] returns (the CLI's `--device`): once per process, since models
/// already loaded stay where they are; choosing the same device again is a no-op.
pub fn set_default(dev: Device) -> Result<()> {
    let chosen = DEFAULT.get_or_init(|| dev.clone());
    if chosen.same_device(&dev) {
        Ok(())
    } else {
        Err(Error::Input(format!(
            "device already chosen as {chosen:?}; cannot switch to {dev:?}"
        )))
    }
}

/// `ts` on `dev` (inputs made on the host, moved to a GPU model's device).
pub fn moved(
    ts: &[candle_core::Tensor],
    dev: &Device,
) -> candle_core::Result<Vec<candle_core::Tensor>> {
    ts.iter().map(|t| t.to_device(dev)).collect()
}

/// The device models are loaded on where a caller names none: the CPU unless
/// [`set_default`] chose another.
pub fn default() -> Device {
    DEFAULT.get().cloned().unwrap_or(Device::Cpu)
}

/// Waits for the device's queued work (timings on a GPU would otherwise stop early).
pub fn synchronize(dev: &Device) -> Result<()> {
    Ok(dev.synchronize()?)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn device_specs_parse_or_name_what_is_wrong() {
        assert!(parse("cpu").unwrap().is_cpu());
        for bad in ["gpu", "cuda:x", "cuda:", ""] {
            let e = parse(bad).unwrap_err().to_string();
            assert!(e.contains(&format!("{bad:?}")), "{e}");
        }
        if !cfg!(feature = "cuda") {
            let e = parse("cuda:1").unwrap_err().to_string();
            assert!(e.contains("--features cuda"), "{e}");
        }
    }

    #[test]
    fn a_missing_cuda_library_is_an_error_naming_it() {
        // The message cudarc 0.19's loader panics with when the driver is absent.
        let e = without_panics(|| {
            panic!(
                "Unable to dynamically load the \"cuda\" shared library - searched for library \
                 names: [\"libcuda.so\", \"libcuda64.so\"]. Ensure that `LD_LIBRARY_PATH` has \
                 the correct path to the installed library."
            )
        })
        .unwrap_err();
        assert!(e.starts_with("libcuda.so was not found."), "{e}");
        assert!(e.contains("nvidia-smi"), "{e}");
        let e = without_panics(|| panic!("{}", "out of luck")).unwrap_err();
        assert!(e.starts_with("out of luck."), "{e}");
        assert!(without_panics(|| Ok(Device::Cpu)).unwrap().is_cpu());
        let e = without_panics(|| Err(candle_core::Error::Msg("no GPU 3".into()))).unwrap_err();
        assert_eq!(e, "no GPU 3");
    }

    #[test]
    fn the_default_device_is_chosen_once() {
        set_default(Device::Cpu).unwrap();
        set_default(Device::Cpu).unwrap();
        assert!(default().is_cpu());
    }
}
