use thiserror::Error;

#[derive(Debug, Error)]
pub enum GpuError {
    #[error("AUTORECON_DEVICE must be auto, cpu or gpu, not {0:?}")]
    UnknownDevice(String),
    #[error(
        "AUTORECON_DEVICE=gpu, but no gpu adapter was found (vulkan or metal; for a software one, install mesa's lavapipe)"
    )]
    NoAdapter,
    #[error("opening the gpu device on {adapter}")]
    RequestDevice {
        adapter: String,
        #[source]
        source: wgpu::RequestDeviceError,
    },
    #[error("reading a gpu buffer back")]
    Readback(#[source] wgpu::BufferAsyncError),
    #[error("waiting for the gpu: {0}")]
    Poll(#[from] wgpu::PollError),
    #[error("{0}")]
    Shape(String),
    #[error("writing the trained weights into the cpu field")]
    Store(#[source] candle_core::Error),
}
