//! Which device a worker trains on, and the wgpu device when it is a GPU.

use std::fmt;
use std::str::FromStr;
use std::sync::Arc;

use serde::{Deserialize, Serialize};

use crate::error::GpuError;

/// `AUTORECON_DEVICE`: `auto` takes a hardware GPU when there is one and the CPU otherwise;
/// `gpu` takes a hardware GPU, or a software adapter (lavapipe) when there is none; `cpu`
/// opens no adapter at all.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DeviceChoice {
    #[default]
    Auto,
    Cpu,
    Gpu,
}

impl DeviceChoice {
    pub const ENV: &'static str = "AUTORECON_DEVICE";

    /// The choice in `AUTORECON_DEVICE`, `auto` when it is unset or empty.
    pub fn from_env() -> Result<Self, GpuError> {
        match std::env::var(Self::ENV) {
            Ok(value) if !value.trim().is_empty() => value.parse(),
            _ => Ok(Self::Auto),
        }
    }

    pub fn as_str(self) -> &'static str {
        match self {
            Self::Auto => "auto",
            Self::Cpu => "cpu",
            Self::Gpu => "gpu",
        }
    }
}

impl FromStr for DeviceChoice {
    type Err = GpuError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s.trim().to_ascii_lowercase().as_str() {
            "auto" => Ok(Self::Auto),
            "cpu" => Ok(Self::Cpu),
            "gpu" => Ok(Self::Gpu),
            _ => Err(GpuError::UnknownDevice(s.to_owned())),
        }
    }
}

impl fmt::Display for DeviceChoice {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// What an adapter says of itself, as the worker logs it and a job's report records it.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct AdapterInfo {
    pub name: String,
    /// `vulkan`, `metal`, ...
    pub backend: String,
    /// `discrete`, `integrated`, `virtual`, `cpu` (a software adapter) or `other`.
    pub device_type: String,
    pub driver: String,
}

impl AdapterInfo {
    fn of(info: &wgpu::AdapterInfo) -> Self {
        let device_type = match info.device_type {
            wgpu::DeviceType::DiscreteGpu => "discrete",
            wgpu::DeviceType::IntegratedGpu => "integrated",
            wgpu::DeviceType::VirtualGpu => "virtual",
            wgpu::DeviceType::Cpu => "cpu",
            wgpu::DeviceType::Other => "other",
        };
        let driver = [info.driver.as_str(), info.driver_info.as_str()]
            .into_iter()
            .filter(|s| !s.is_empty())
            .collect::<Vec<_>>()
            .join(" ");
        Self {
            name: info.name.clone(),
            backend: info.backend.to_str().to_owned(),
            device_type: device_type.to_owned(),
            driver,
        }
    }
}

impl fmt::Display for AdapterInfo {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{} ({}, {})", self.name, self.backend, self.device_type)
    }
}

/// An open wgpu device for compute.
pub struct Gpu {
    pub(crate) device: wgpu::Device,
    pub(crate) queue: wgpu::Queue,
    info: AdapterInfo,
    float_atomics: bool,
}

impl fmt::Debug for Gpu {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Gpu")
            .field("adapter", &self.info)
            .field("float_atomics", &self.float_atomics)
            .finish()
    }
}

/// Where the heavy work of a stage runs.
#[derive(Debug, Clone)]
pub enum Compute {
    Cpu,
    Gpu(Arc<Gpu>),
}

impl Compute {
    /// Opens the device `choice` asks for: `auto` falls back to the CPU, `gpu` fails when
    /// there is no adapter at all.
    pub fn select(choice: DeviceChoice) -> Result<Self, GpuError> {
        if choice == DeviceChoice::Cpu {
            return Ok(Self::Cpu);
        }
        let instance = wgpu::Instance::new(wgpu::InstanceDescriptor::new_without_display_handle());
        let mut adapters = pollster::block_on(instance.enumerate_adapters(wgpu::Backends::all()));
        adapters.sort_by_key(|adapter| rank(&adapter.get_info()));
        let chosen = adapters.into_iter().find(|adapter| {
            let info = adapter.get_info();
            info.device_type != wgpu::DeviceType::Cpu || choice == DeviceChoice::Gpu
        });
        match chosen {
            Some(adapter) => Ok(Self::Gpu(Arc::new(Gpu::open(adapter)?))),
            None if choice == DeviceChoice::Gpu => Err(GpuError::NoAdapter),
            None => Ok(Self::Cpu),
        }
    }

    pub fn gpu(&self) -> Option<&Arc<Gpu>> {
        match self {
            Self::Gpu(gpu) => Some(gpu),
            Self::Cpu => None,
        }
    }
}

/// What a process asked for and what it opened: the worker logs it at start and registers
/// it for `/metrics`, and a job's report records it.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct DeviceReport {
    pub requested: DeviceChoice,
    /// `cpu` or `gpu`.
    pub device: String,
    pub adapter: Option<AdapterInfo>,
}

impl DeviceReport {
    /// The CPU, as asked for with `AUTORECON_DEVICE=cpu`.
    pub fn cpu() -> Self {
        Compute::Cpu.report(DeviceChoice::Cpu)
    }
}

impl Compute {
    pub fn report(&self, requested: DeviceChoice) -> DeviceReport {
        DeviceReport {
            requested,
            device: match self {
                Self::Cpu => "cpu",
                Self::Gpu(_) => "gpu",
            }
            .to_owned(),
            adapter: self.gpu().map(|gpu| gpu.info().clone()),
        }
    }
}

/// Hardware before software, discrete before integrated.
fn rank(info: &wgpu::AdapterInfo) -> u8 {
    match info.device_type {
        wgpu::DeviceType::DiscreteGpu => 0,
        wgpu::DeviceType::IntegratedGpu => 1,
        wgpu::DeviceType::VirtualGpu => 2,
        wgpu::DeviceType::Other => 3,
        wgpu::DeviceType::Cpu => 4,
    }
}

impl Gpu {
    fn open(adapter: wgpu::Adapter) -> Result<Self, GpuError> {
        let info = AdapterInfo::of(&adapter.get_info());
        let float_atomics = adapter
            .features()
            .contains(wgpu::Features::SHADER_FLOAT32_ATOMIC);
        let mut required_features = wgpu::Features::empty();
        if float_atomics {
            required_features |= wgpu::Features::SHADER_FLOAT32_ATOMIC;
        }
        let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
            label: Some("autorecon-neus-gpu"),
            required_features,
            required_limits: adapter.limits(),
            ..Default::default()
        }))
        .map_err(|source| GpuError::RequestDevice {
            adapter: info.to_string(),
            source,
        })?;
        tracing::debug!(adapter = %info, float_atomics, "gpu device open");
        Ok(Self {
            device,
            queue,
            info,
            float_atomics,
        })
    }

    pub fn info(&self) -> &AdapterInfo {
        &self.info
    }

    /// Whether the hash grid's backward adds floats atomically in hardware (otherwise it
    /// loops on compare-and-swap).
    pub fn float_atomics(&self) -> bool {
        self.float_atomics
    }

    /// Waits for everything submitted so far.
    pub fn wait(&self) -> Result<(), GpuError> {
        self.device.poll(wgpu::PollType::wait_indefinitely())?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn choices_parse_and_a_typo_is_an_error_that_names_the_values() {
        assert_eq!(" GPU ".parse::<DeviceChoice>().unwrap(), DeviceChoice::Gpu);
        assert_eq!("auto".parse::<DeviceChoice>().unwrap(), DeviceChoice::Auto);
        assert_eq!("cpu".parse::<DeviceChoice>().unwrap(), DeviceChoice::Cpu);
        let err = "cuda".parse::<DeviceChoice>().unwrap_err().to_string();
        assert!(
            err.contains("auto, cpu or gpu") && err.contains("cuda"),
            "{err}"
        );
    }

    #[test]
    fn hardware_ranks_before_software() {
        let info = |device_type| wgpu::AdapterInfo::new(device_type, wgpu::Backend::Vulkan);
        assert!(rank(&info(wgpu::DeviceType::DiscreteGpu)) < rank(&info(wgpu::DeviceType::Cpu)));
        assert!(rank(&info(wgpu::DeviceType::IntegratedGpu)) < rank(&info(wgpu::DeviceType::Cpu)));
    }
}
