//! The NeuS trainer's compute kernels on the GPU, through wgpu (Vulkan on Linux, Metal on
//! macOS; Mesa's lavapipe where there is no GPU): device selection (`AUTORECON_DEVICE`),
//! and the device side of `autorecon_neus`'s custom ops, each written to give what the CPU
//! op gives: the multiresolution hash encoding and its table's gradient ([`hashgrid`]), a
//! fully fused MLP forward and backward ([`mlp`]), NeuS compositing forward and backward
//! ([`composite`]) and the Adam step with its lazy rule for hash tables ([`adam`]); and from
//! them the foreground's SDF ([`sdf`]): for the marching-cubes grid and the rays' foreground
//! opacity for the masks, and trained on the device, first as the fit of the SDF to a
//! target surface ([`fit`]), its weights stored back into the CPU field.
//!
//! Kernels record into a `wgpu::CommandEncoder` the caller submits, so that a sequence of
//! them runs without a round trip to the host; only [`Gpu::read`] copies back.
//!
//! The hash grid's backward adds into the table's gradient with float atomics where the
//! adapter has them (`SHADER_FLOAT32_ATOMIC`: NVIDIA and AMD on Vulkan, lavapipe) and with a
//! compare-and-swap loop elsewhere, so its sums are equal to the CPU's up to the order of
//! the additions.

pub mod adam;
pub mod composite;
pub mod device;
pub mod error;
pub mod fit;
pub mod hashgrid;
mod kernel;
pub mod mlp;
pub mod photometric;
pub mod sdf;

pub use adam::{Adam, AdamState, AdamStep};
pub use composite::{Compositor, Foreground, SampleRows};
pub use device::{AdapterInfo, Compute, DeviceChoice, DeviceReport, Gpu};
pub use error::GpuError;
pub use fit::{FitLosses, PriorPoints, RegulariserLosses, Regularisers, SurfaceFit};
pub use hashgrid::HashEncoding;
pub use kernel::Buffer;
pub use mlp::{Mlp, Workspace};
pub use photometric::{PhotometricLosses, PhotometricStep, RayInputs};
pub use sdf::{SdfBatch, SdfField, SdfGradient, SdfMoments, SdfStep};
pub use wgpu::CommandEncoder;

#[cfg(test)]
mod tests {
    use crate::hashgrid::specialise;

    /// Every kernel's WGSL as the pipelines compile it, with whether it needs float atomics.
    fn sources() -> Vec<(String, String, bool)> {
        let mut all = Vec::new();
        for features in [1, 2, 4, 8] {
            for float_atomics in [false, true] {
                let (forward, backward) = crate::hashgrid::sources(features, float_atomics);
                all.push((format!("hash encode f{features}"), forward, false));
                all.push((
                    format!("hash scatter f{features} atomics {float_atomics}"),
                    backward,
                    float_atomics,
                ));
            }
        }
        for (name, source, section) in [
            ("mlp forward", include_str!("shaders/mlp.wgsl"), "FORWARD"),
            ("mlp backward", include_str!("shaders/mlp.wgsl"), "BACKWARD"),
            (
                "mlp weights",
                include_str!("shaders/mlp_weights.wgsl"),
                "WEIGHTS",
            ),
            (
                "mlp reduce",
                include_str!("shaders/mlp_weights.wgsl"),
                "REDUCE",
            ),
            (
                "composite forward",
                include_str!("shaders/composite.wgsl"),
                "FORWARD",
            ),
            (
                "composite backward",
                include_str!("shaders/composite.wgsl"),
                "BACKWARD",
            ),
            ("adam", include_str!("shaders/adam.wgsl"), ""),
            ("sdf assemble", include_str!("shaders/sdf.wgsl"), "ASSEMBLE"),
            (
                "sdf assemble backward",
                include_str!("shaders/sdf.wgsl"),
                "ASSEMBLE_BACKWARD",
            ),
            ("fit loss", include_str!("shaders/fit.wgsl"), "FIT"),
            (
                "regularisers",
                include_str!("shaders/fit.wgsl"),
                "REGULARISERS",
            ),
            (
                "neus alpha",
                include_str!("shaders/photometric.wgsl"),
                "ALPHA",
            ),
            (
                "neus alpha backward",
                include_str!("shaders/photometric.wgsl"),
                "ALPHA_BACKWARD",
            ),
            (
                "colour input",
                include_str!("shaders/photometric.wgsl"),
                "COLOUR_INPUT",
            ),
            (
                "colour input backward",
                include_str!("shaders/photometric.wgsl"),
                "COLOUR_INPUT_BACKWARD",
            ),
            (
                "sigmoid",
                include_str!("shaders/photometric.wgsl"),
                "SIGMOID",
            ),
            (
                "sigmoid backward",
                include_str!("shaders/photometric.wgsl"),
                "SIGMOID_BACKWARD",
            ),
            (
                "background alpha",
                include_str!("shaders/photometric.wgsl"),
                "BACKGROUND_ALPHA",
            ),
            (
                "background alpha backward",
                include_str!("shaders/photometric.wgsl"),
                "BACKGROUND_ALPHA_BACKWARD",
            ),
            ("l1 loss", include_str!("shaders/photometric.wgsl"), "L1"),
            (
                "keep out",
                include_str!("shaders/photometric.wgsl"),
                "KEEP_OUT",
            ),
            ("block sums", include_str!("shaders/fit.wgsl"), "BLOCK_SUMS"),
            ("ray opacity", include_str!("shaders/sdf.wgsl"), "OPACITY"),
        ] {
            all.push((name.to_owned(), specialise(source, section), false));
        }
        all
    }

    /// The shaders parse and validate without an adapter, so a mistake shows on any machine.
    #[test]
    fn every_kernel_s_wgsl_parses_and_validates() {
        for (name, source, float_atomics) in sources() {
            let module = naga::front::wgsl::parse_str(&source)
                .unwrap_or_else(|e| panic!("{name}: {}", e.emit_to_string(&source)));
            let capabilities = if float_atomics {
                naga::valid::Capabilities::SHADER_FLOAT32_ATOMIC
            } else {
                naga::valid::Capabilities::empty()
            };
            naga::valid::Validator::new(naga::valid::ValidationFlags::all(), capabilities)
                .validate(&module)
                .unwrap_or_else(|e| panic!("{name}: {}", e.emit_to_string(&source)));
        }
    }
}
