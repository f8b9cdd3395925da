//! The compute backend, chosen at build time by cargo feature (`flex` by default).

pub use burn::tensor::Device;

#[cfg(not(any(feature = "flex", feature = "ndarray")))]
compile_error!(
    "mcp-learner needs a burn backend: enable the `flex` (default) or `ndarray` feature"
);

/// Name of the enabled backend, for reports.
pub fn backend_name() -> &'static str {
    if cfg!(feature = "flex") {
        "flex"
    } else {
        "ndarray"
    }
}

/// The inference device (no autodiff).
pub fn inference_device() -> Device {
    #[cfg(feature = "flex")]
    return Device::flex();
    // Deprecated upstream in 0.22 (SPEC §7); kept as the optional comparison backend.
    #[cfg(all(not(feature = "flex"), feature = "ndarray"))]
    #[allow(deprecated)]
    return Device::ndarray();
}

/// The training device (autodiff over the inference backend).
pub fn training_device() -> Device {
    inference_device().autodiff()
}
