//! Buffers on the device and the plumbing every kernel shares: a compute pipeline from WGSL,
//! its bind group, and a dispatch over a one-dimensional range of invocations.

use wgpu::util::DeviceExt;

use crate::device::Gpu;
use crate::error::GpuError;

/// Invocations per workgroup in every kernel (`@workgroup_size(64)`).
pub(crate) const WORKGROUP: u32 = 64;
const MAX_GROUPS_PER_DIMENSION: u32 = 65_535;

/// A buffer of 32-bit values (f32, or u32 where a kernel says so) on the device.
#[derive(Debug)]
pub struct Buffer {
    pub(crate) raw: wgpu::Buffer,
    len: usize,
}

impl Buffer {
    /// Values it holds.
    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }
}

const STORAGE: wgpu::BufferUsages = wgpu::BufferUsages::STORAGE
    .union(wgpu::BufferUsages::COPY_SRC)
    .union(wgpu::BufferUsages::COPY_DST);

impl Gpu {
    /// A buffer holding `values`.
    pub fn upload(&self, values: &[f32]) -> Buffer {
        self.upload_bytes(bytemuck::cast_slice(values), values.len())
    }

    /// A buffer holding `values` as u32.
    pub fn upload_u32(&self, values: &[u32]) -> Buffer {
        self.upload_bytes(bytemuck::cast_slice(values), values.len())
    }

    fn upload_bytes(&self, bytes: &[u8], len: usize) -> Buffer {
        if bytes.is_empty() {
            return self.zeros(0);
        }
        let raw = self
            .device
            .create_buffer_init(&wgpu::util::BufferInitDescriptor {
                label: None,
                contents: bytes,
                usage: STORAGE,
            });
        Buffer { raw, len }
    }

    /// A buffer of `len` zeros (wgpu clears new buffers). An empty one still has room for
    /// one value, since a binding cannot be empty.
    pub fn zeros(&self, len: usize) -> Buffer {
        let raw = self.device.create_buffer(&wgpu::BufferDescriptor {
            label: None,
            size: (len.max(1) * 4) as u64,
            usage: STORAGE,
            mapped_at_creation: false,
        });
        Buffer { raw, len }
    }

    /// Overwrites the start of `buffer` with `values`.
    pub fn write(&self, buffer: &Buffer, values: &[f32]) -> Result<(), GpuError> {
        self.write_bytes(buffer, bytemuck::cast_slice(values), values.len())
    }

    /// Overwrites the start of `buffer` with `values` as u32.
    pub fn write_u32(&self, buffer: &Buffer, values: &[u32]) -> Result<(), GpuError> {
        self.write_bytes(buffer, bytemuck::cast_slice(values), values.len())
    }

    fn write_bytes(&self, buffer: &Buffer, bytes: &[u8], len: usize) -> Result<(), GpuError> {
        if len > buffer.len {
            return Err(GpuError::Shape(format!(
                "writing {len} values into a buffer of {}",
                buffer.len
            )));
        }
        self.queue.write_buffer(&buffer.raw, 0, bytes);
        Ok(())
    }

    /// Records setting every value of `buffer` to 0 into `encoder`.
    pub fn record_clear(&self, encoder: &mut wgpu::CommandEncoder, buffer: &Buffer) {
        encoder.clear_buffer(&buffer.raw, 0, None);
    }

    /// Sets every value of `buffer` to 0.
    pub fn clear(&self, buffer: &Buffer) {
        let mut encoder = self.device.create_command_encoder(&Default::default());
        encoder.clear_buffer(&buffer.raw, 0, None);
        self.queue.submit([encoder.finish()]);
    }

    /// Copies `buffer` back to the host, after everything submitted before.
    pub fn read(&self, buffer: &Buffer) -> Result<Vec<f32>, GpuError> {
        let bytes = (buffer.len * 4) as u64;
        if bytes == 0 {
            return Ok(Vec::new());
        }
        let staging = self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("readback"),
            size: bytes,
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let mut encoder = self.device.create_command_encoder(&Default::default());
        encoder.copy_buffer_to_buffer(&buffer.raw, 0, &staging, 0, bytes);
        self.queue.submit([encoder.finish()]);
        let (tx, rx) = std::sync::mpsc::channel();
        staging
            .slice(..)
            .map_async(wgpu::MapMode::Read, move |result| {
                let _ = tx.send(result);
            });
        self.wait()?;
        rx.recv()
            .expect("the map callback runs during the wait")
            .map_err(GpuError::Readback)?;
        let values = {
            let mapped = staging
                .get_mapped_range(..)
                .expect("a mapped range of a buffer just mapped");
            bytemuck::cast_slice(&mapped).to_vec()
        };
        staging.unmap();
        Ok(values)
    }

    /// A uniform buffer holding `params`.
    pub(crate) fn uniform<T: bytemuck::Pod>(&self, params: &T) -> wgpu::Buffer {
        self.device
            .create_buffer_init(&wgpu::util::BufferInitDescriptor {
                label: Some("params"),
                contents: bytemuck::bytes_of(params),
                usage: wgpu::BufferUsages::UNIFORM,
            })
    }

    /// A command encoder for kernels to record into; [`Gpu::finish`] submits it.
    pub fn begin(&self) -> wgpu::CommandEncoder {
        self.device.create_command_encoder(&Default::default())
    }

    /// Submits what `encoder` recorded; [`Gpu::read`] and [`Gpu::wait`] wait for it.
    pub fn finish(&self, encoder: wgpu::CommandEncoder) {
        self.queue.submit([encoder.finish()]);
    }
}

/// A compute pipeline whose binding 0 is a uniform and bindings 1.. are storage buffers,
/// in the order a dispatch names them.
#[derive(Debug)]
pub(crate) struct Kernel {
    pipeline: wgpu::ComputePipeline,
    layout: wgpu::BindGroupLayout,
    label: &'static str,
}

impl Kernel {
    pub(crate) fn new(gpu: &Gpu, label: &'static str, source: &str, entry: &str) -> Self {
        let module = gpu
            .device
            .create_shader_module(wgpu::ShaderModuleDescriptor {
                label: Some(label),
                source: wgpu::ShaderSource::Wgsl(source.into()),
            });
        let pipeline = gpu
            .device
            .create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
                label: Some(label),
                layout: None,
                module: &module,
                entry_point: Some(entry),
                compilation_options: Default::default(),
                cache: None,
            });
        let layout = pipeline.get_bind_group_layout(0);
        Self {
            pipeline,
            layout,
            label,
        }
    }

    /// Records `invocations` invocations of the kernel into `encoder`.
    pub(crate) fn dispatch(
        &self,
        gpu: &Gpu,
        encoder: &mut wgpu::CommandEncoder,
        params: &wgpu::Buffer,
        buffers: &[&Buffer],
        invocations: usize,
    ) {
        if invocations == 0 {
            return;
        }
        let mut entries = vec![wgpu::BindGroupEntry {
            binding: 0,
            resource: params.as_entire_binding(),
        }];
        entries.extend(
            buffers
                .iter()
                .enumerate()
                .map(|(i, buffer)| wgpu::BindGroupEntry {
                    binding: i as u32 + 1,
                    resource: buffer.raw.as_entire_binding(),
                }),
        );
        let bind_group = gpu.device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some(self.label),
            layout: &self.layout,
            entries: &entries,
        });
        let (x, y) = grid(invocations);
        let mut pass = encoder.begin_compute_pass(&wgpu::ComputePassDescriptor {
            label: Some(self.label),
            timestamp_writes: None,
        });
        pass.set_pipeline(&self.pipeline);
        pass.set_bind_group(0, &bind_group, &[]);
        pass.dispatch_workgroups(x, y, 1);
    }
}

/// Workgroups in x and y for `invocations`; the shaders number an invocation
/// `id.x + id.y * groups.x * WORKGROUP`.
fn grid(invocations: usize) -> (u32, u32) {
    let groups = invocations.div_ceil(WORKGROUP as usize) as u64;
    let x = groups.min(MAX_GROUPS_PER_DIMENSION as u64);
    (x as u32, groups.div_ceil(x) as u32)
}

/// The WGSL every kernel starts with: its invocation's index.
pub(crate) const PRELUDE: &str = "
fn invocation(id: vec3<u32>, groups: vec3<u32>) -> u32 {
    return id.x + id.y * groups.x * 64u;
}
";

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_grid_covers_every_invocation_within_the_dimension_limit() {
        for n in [1, 63, 64, 65, 4_194_240, 4_194_241, 50_000_000] {
            let (x, y) = grid(n);
            assert!(x <= MAX_GROUPS_PER_DIMENSION && y <= MAX_GROUPS_PER_DIMENSION);
            let covered = x as usize * y as usize * WORKGROUP as usize;
            assert!(covered >= n, "{n}: {x} x {y}");
            assert!(
                covered - n < x as usize * WORKGROUP as usize,
                "{n}: {x} x {y}"
            );
        }
    }
}
