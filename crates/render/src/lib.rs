//! Headless rendering with wgpu: the job's `preview.png`, a picture of the model from a few
//! viewpoints around it (textured, or with its vertex colours) with its oriented box drawn as
//! lines.
//!
//! Any adapter wgpu finds will do, a GPU or a CPU one (Mesa's lavapipe Vulkan driver on
//! machines without a GPU). Each view renders into its own offscreen texture with a depth
//! buffer; the views are read back and tiled into one RGB image.

use std::f64::consts::PI;

use autorecon_geometry::{Matrix4, OrientedBox, TriMesh, Vector3};
use image::RgbImage;
use wgpu::util::DeviceExt;

#[derive(Debug, thiserror::Error)]
pub enum RenderError {
    #[error("no graphics adapter: {0} (install mesa-vulkan-drivers for a CPU one)")]
    NoAdapter(String),
    #[error("cannot open the graphics device: {0}")]
    Device(String),
    #[error("reading the rendered image back failed: {0}")]
    Readback(String),
    #[error("nothing to render: {0}")]
    Empty(&'static str),
    #[error("the surface cannot be drawn: {0}")]
    InvalidSurface(&'static str),
}

/// How the preview is laid out.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PreviewOptions {
    /// Size of one view in pixels.
    pub view_width: u32,
    pub view_height: u32,
    /// Views around the object, tiled two per row.
    pub views: u32,
    /// Camera elevation above the ground plane, degrees.
    pub elevation_deg: f64,
}

impl Default for PreviewOptions {
    fn default() -> Self {
        Self {
            view_width: 480,
            view_height: 360,
            views: 4,
            elevation_deg: 25.0,
        }
    }
}

const BACKGROUND: [f64; 3] = [0.93, 0.94, 0.96];
const BOX_COLOR: [f32; 3] = [0.9, 0.15, 0.1];
const MESH_GREY: [f32; 3] = [0.7, 0.7, 0.7];
const COLOR_FORMAT: wgpu::TextureFormat = wgpu::TextureFormat::Rgba8Unorm;
const DEPTH_FORMAT: wgpu::TextureFormat = wgpu::TextureFormat::Depth32Float;

/// What is drawn of the mesh.
#[derive(Debug, Clone, Copy)]
pub enum Surface<'a> {
    /// Its vertex colours (grey without them), flat-shaded.
    Coloured(&'a TriMesh),
    /// A base-colour texture over texture coordinates (one per vertex, v down), shaded with
    /// the mesh's normals.
    Textured {
        mesh: &'a TriMesh,
        uvs: &'a [[f32; 2]],
        texture: &'a RgbImage,
    },
}

impl Surface<'_> {
    fn mesh(&self) -> &TriMesh {
        match self {
            Surface::Coloured(mesh) | Surface::Textured { mesh, .. } => mesh,
        }
    }
}

/// Light that reaches faces turned away from it; baked textures hold their own shading,
/// so they get more.
const AMBIENT_COLOURED: f32 = 0.35;
const AMBIENT_TEXTURED: f32 = 0.7;

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct Vertex {
    position: [f32; 3],
    /// Zero for lines, which are drawn unlit.
    normal: [f32; 3],
    color: [f32; 3],
    uv: [f32; 2],
}

const SHADER: &str = r#"
struct View {
    view_proj: mat4x4<f32>,
    light: vec4<f32>,
};
@group(0) @binding(0) var<uniform> view: View;
@group(0) @binding(1) var base_color: texture_2d<f32>;
@group(0) @binding(2) var base_sampler: sampler;

struct Out {
    @builtin(position) clip: vec4<f32>,
    @location(0) normal: vec3<f32>,
    @location(1) color: vec3<f32>,
    @location(2) uv: vec2<f32>,
};

@vertex
fn vs_main(@location(0) position: vec3<f32>, @location(1) normal: vec3<f32>,
           @location(2) color: vec3<f32>, @location(3) uv: vec2<f32>) -> Out {
    var out: Out;
    out.clip = view.view_proj * vec4<f32>(position, 1.0);
    out.normal = normal;
    out.color = color;
    out.uv = uv;
    return out;
}

@fragment
fn fs_main(in: Out) -> @location(0) vec4<f32> {
    if (length(in.normal) < 0.5) {
        return vec4<f32>(in.color, 1.0);
    }
    let base = in.color * textureSample(base_color, base_sampler, in.uv).rgb;
    let n = normalize(in.normal);
    let diffuse = abs(dot(n, normalize(view.light.xyz)));
    let ambient = view.light.w;
    return vec4<f32>(base * (ambient + (1.0 - ambient) * diffuse), 1.0);
}
"#;

/// A wgpu device ready to render previews; opening one takes a while, so keep it for
/// several pictures.
pub struct Renderer {
    device: wgpu::Device,
    queue: wgpu::Queue,
    triangles: wgpu::RenderPipeline,
    lines: wgpu::RenderPipeline,
    layout: wgpu::BindGroupLayout,
    sampler: wgpu::Sampler,
    adapter: String,
}

impl Renderer {
    /// Opens the first adapter wgpu finds (GPU preferred, a CPU adapter otherwise).
    pub fn new() -> Result<Self, RenderError> {
        let instance = wgpu::Instance::new(wgpu::InstanceDescriptor::new_without_display_handle());
        let adapter = pollster::block_on(instance.request_adapter(&wgpu::RequestAdapterOptions {
            power_preference: wgpu::PowerPreference::HighPerformance,
            force_fallback_adapter: false,
            compatible_surface: None,
            apply_limit_buckets: false,
        }))
        .map_err(|e| RenderError::NoAdapter(e.to_string()))?;
        let info = adapter.get_info();
        let name = format!("{} ({:?}, {:?})", info.name, info.device_type, info.backend);
        let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
            label: Some("autorecon-render"),
            required_limits: wgpu::Limits::downlevel_defaults().using_resolution(adapter.limits()),
            ..Default::default()
        }))
        .map_err(|e| RenderError::Device(e.to_string()))?;
        let module = device.create_shader_module(wgpu::ShaderModuleDescriptor {
            label: Some("preview"),
            source: wgpu::ShaderSource::Wgsl(SHADER.into()),
        });
        let layout = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
            label: Some("view"),
            entries: &[
                wgpu::BindGroupLayoutEntry {
                    binding: 0,
                    visibility: wgpu::ShaderStages::VERTEX_FRAGMENT,
                    ty: wgpu::BindingType::Buffer {
                        ty: wgpu::BufferBindingType::Uniform,
                        has_dynamic_offset: false,
                        min_binding_size: None,
                    },
                    count: None,
                },
                wgpu::BindGroupLayoutEntry {
                    binding: 1,
                    visibility: wgpu::ShaderStages::FRAGMENT,
                    ty: wgpu::BindingType::Texture {
                        sample_type: wgpu::TextureSampleType::Float { filterable: true },
                        view_dimension: wgpu::TextureViewDimension::D2,
                        multisampled: false,
                    },
                    count: None,
                },
                wgpu::BindGroupLayoutEntry {
                    binding: 2,
                    visibility: wgpu::ShaderStages::FRAGMENT,
                    ty: wgpu::BindingType::Sampler(wgpu::SamplerBindingType::Filtering),
                    count: None,
                },
            ],
        });
        let pipeline_layout = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
            label: Some("preview"),
            bind_group_layouts: &[Some(&layout)],
            immediate_size: 0,
        });
        let pipeline = |topology, bias: i32| {
            device.create_render_pipeline(&wgpu::RenderPipelineDescriptor {
                label: Some("preview"),
                layout: Some(&pipeline_layout),
                vertex: wgpu::VertexState {
                    module: &module,
                    entry_point: Some("vs_main"),
                    compilation_options: Default::default(),
                    buffers: &[Some(wgpu::VertexBufferLayout {
                        array_stride: std::mem::size_of::<Vertex>() as u64,
                        step_mode: wgpu::VertexStepMode::Vertex,
                        attributes: &wgpu::vertex_attr_array![0 => Float32x3, 1 => Float32x3, 2 => Float32x3, 3 => Float32x2],
                    })],
                },
                primitive: wgpu::PrimitiveState {
                    topology,
                    cull_mode: None,
                    ..Default::default()
                },
                depth_stencil: Some(wgpu::DepthStencilState {
                    format: DEPTH_FORMAT,
                    depth_write_enabled: Some(true),
                    depth_compare: Some(wgpu::CompareFunction::LessEqual),
                    stencil: Default::default(),
                    bias: wgpu::DepthBiasState {
                        constant: bias,
                        ..Default::default()
                    },
                }),
                multisample: Default::default(),
                fragment: Some(wgpu::FragmentState {
                    module: &module,
                    entry_point: Some("fs_main"),
                    compilation_options: Default::default(),
                    targets: &[Some(COLOR_FORMAT.into())],
                }),
                multiview_mask: None,
                cache: None,
            })
        };
        let triangles = pipeline(wgpu::PrimitiveTopology::TriangleList, 0);
        let lines = pipeline(wgpu::PrimitiveTopology::LineList, 0);
        let sampler = device.create_sampler(&wgpu::SamplerDescriptor {
            label: Some("base colour"),
            mag_filter: wgpu::FilterMode::Linear,
            min_filter: wgpu::FilterMode::Linear,
            ..Default::default()
        });
        tracing::debug!(adapter = %name, "renderer ready");
        Ok(Self {
            device,
            queue,
            triangles,
            lines,
            layout,
            sampler,
            adapter: name,
        })
    }

    /// The adapter in use, e.g. `llvmpipe (LLVM 15.0.6, 256 bits) (Cpu, Vulkan)`.
    pub fn adapter(&self) -> &str {
        &self.adapter
    }

    /// The surface and the box from `options.views` directions around the vertical axis,
    /// tiled two views per row.
    pub fn preview(
        &self,
        surface: Surface<'_>,
        obox: Option<&OrientedBox>,
        options: &PreviewOptions,
    ) -> Result<RgbImage, RenderError> {
        let mesh = surface.mesh();
        if mesh.faces.is_empty() && obox.is_none() {
            return Err(RenderError::Empty(
                "the mesh has no faces and there is no box",
            ));
        }
        let (w, h) = (options.view_width.max(16), options.view_height.max(16));
        let views = options.views.max(1);
        let columns = views.min(2);
        let rows = views.div_ceil(columns);
        let mut out = RgbImage::new(w * columns, h * rows);
        let (triangles, ambient) = match surface {
            Surface::Coloured(mesh) => (mesh_vertices(mesh), AMBIENT_COLOURED),
            Surface::Textured { mesh, uvs, .. } => {
                if uvs.len() != mesh.vertices.len() {
                    return Err(RenderError::InvalidSurface(
                        "one texture coordinate per vertex is needed",
                    ));
                }
                (textured_vertices(mesh, uvs), AMBIENT_TEXTURED)
            }
        };
        let texture = match surface {
            Surface::Coloured(_) => {
                self.upload_texture(&RgbImage::from_pixel(1, 1, image::Rgb([255, 255, 255])))
            }
            Surface::Textured { texture, .. } => self.upload_texture(texture),
        };
        let lines = obox.map(box_lines).unwrap_or_default();
        let (center, radius) = framing(mesh, obox);
        let buffer = |data: &[Vertex]| {
            (!data.is_empty()).then(|| {
                self.device
                    .create_buffer_init(&wgpu::util::BufferInitDescriptor {
                        label: Some("vertices"),
                        contents: bytemuck::cast_slice(data),
                        usage: wgpu::BufferUsages::VERTEX,
                    })
            })
        };
        let triangle_buffer = buffer(&triangles);
        let line_buffer = buffer(&lines);
        for view in 0..views {
            let azimuth = PI / 4.0 + 2.0 * PI * f64::from(view) / f64::from(views);
            let mut camera = orbit_camera(center, radius, azimuth, options.elevation_deg, w, h);
            camera.light[3] = ambient;
            let pixels = self.render_view(
                &camera,
                &texture,
                w,
                h,
                triangle_buffer
                    .as_ref()
                    .map(|b| (b, triangles.len() as u32)),
                line_buffer.as_ref().map(|b| (b, lines.len() as u32)),
            )?;
            let (x0, y0) = ((view % columns) * w, (view / columns) * h);
            for y in 0..h {
                for x in 0..w {
                    let i = ((y * w + x) * 4) as usize;
                    out.put_pixel(
                        x0 + x,
                        y0 + y,
                        image::Rgb([pixels[i], pixels[i + 1], pixels[i + 2]]),
                    );
                }
            }
        }
        Ok(out)
    }

    /// The image as a filtered texture (its sRGB bytes as they are, as vertex colours are).
    fn upload_texture(&self, image: &RgbImage) -> wgpu::TextureView {
        let size = wgpu::Extent3d {
            width: image.width(),
            height: image.height(),
            depth_or_array_layers: 1,
        };
        let rgba: Vec<u8> = image
            .pixels()
            .flat_map(|p| [p[0], p[1], p[2], 255])
            .collect();
        let texture = self.device.create_texture_with_data(
            &self.queue,
            &wgpu::TextureDescriptor {
                label: Some("base colour"),
                size,
                mip_level_count: 1,
                sample_count: 1,
                dimension: wgpu::TextureDimension::D2,
                format: wgpu::TextureFormat::Rgba8Unorm,
                usage: wgpu::TextureUsages::TEXTURE_BINDING | wgpu::TextureUsages::COPY_DST,
                view_formats: &[],
            },
            wgpu::util::TextureDataOrder::LayerMajor,
            &rgba,
        );
        texture.create_view(&Default::default())
    }

    fn render_view(
        &self,
        camera: &ViewUniform,
        texture: &wgpu::TextureView,
        w: u32,
        h: u32,
        triangles: Option<(&wgpu::Buffer, u32)>,
        lines: Option<(&wgpu::Buffer, u32)>,
    ) -> Result<Vec<u8>, RenderError> {
        let size = wgpu::Extent3d {
            width: w,
            height: h,
            depth_or_array_layers: 1,
        };
        let target = |format, usage| {
            self.device.create_texture(&wgpu::TextureDescriptor {
                label: None,
                size,
                mip_level_count: 1,
                sample_count: 1,
                dimension: wgpu::TextureDimension::D2,
                format,
                usage,
                view_formats: &[],
            })
        };
        let color = target(
            COLOR_FORMAT,
            wgpu::TextureUsages::RENDER_ATTACHMENT | wgpu::TextureUsages::COPY_SRC,
        );
        let depth = target(DEPTH_FORMAT, wgpu::TextureUsages::RENDER_ATTACHMENT);
        let color_view = color.create_view(&Default::default());
        let depth_view = depth.create_view(&Default::default());
        let uniform = self
            .device
            .create_buffer_init(&wgpu::util::BufferInitDescriptor {
                label: Some("view"),
                contents: bytemuck::bytes_of(camera),
                usage: wgpu::BufferUsages::UNIFORM,
            });
        let bind_group = self.device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some("view"),
            layout: &self.layout,
            entries: &[
                wgpu::BindGroupEntry {
                    binding: 0,
                    resource: uniform.as_entire_binding(),
                },
                wgpu::BindGroupEntry {
                    binding: 1,
                    resource: wgpu::BindingResource::TextureView(texture),
                },
                wgpu::BindGroupEntry {
                    binding: 2,
                    resource: wgpu::BindingResource::Sampler(&self.sampler),
                },
            ],
        });
        let row_bytes = (w * 4).div_ceil(wgpu::COPY_BYTES_PER_ROW_ALIGNMENT)
            * wgpu::COPY_BYTES_PER_ROW_ALIGNMENT;
        let readback = self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("readback"),
            size: u64::from(row_bytes * h),
            usage: wgpu::BufferUsages::COPY_DST | wgpu::BufferUsages::MAP_READ,
            mapped_at_creation: false,
        });
        let mut encoder = self.device.create_command_encoder(&Default::default());
        {
            let mut pass = encoder.begin_render_pass(&wgpu::RenderPassDescriptor {
                label: Some("preview"),
                color_attachments: &[Some(wgpu::RenderPassColorAttachment {
                    view: &color_view,
                    depth_slice: None,
                    resolve_target: None,
                    ops: wgpu::Operations {
                        load: wgpu::LoadOp::Clear(wgpu::Color {
                            r: BACKGROUND[0],
                            g: BACKGROUND[1],
                            b: BACKGROUND[2],
                            a: 1.0,
                        }),
                        store: wgpu::StoreOp::Store,
                    },
                })],
                depth_stencil_attachment: Some(wgpu::RenderPassDepthStencilAttachment {
                    view: &depth_view,
                    depth_ops: Some(wgpu::Operations {
                        load: wgpu::LoadOp::Clear(1.0),
                        store: wgpu::StoreOp::Store,
                    }),
                    stencil_ops: None,
                }),
                timestamp_writes: None,
                occlusion_query_set: None,
                multiview_mask: None,
            });
            pass.set_bind_group(0, &bind_group, &[]);
            if let Some((buffer, count)) = triangles {
                pass.set_pipeline(&self.triangles);
                pass.set_vertex_buffer(0, buffer.slice(..));
                pass.draw(0..count, 0..1);
            }
            if let Some((buffer, count)) = lines {
                pass.set_pipeline(&self.lines);
                pass.set_vertex_buffer(0, buffer.slice(..));
                pass.draw(0..count, 0..1);
            }
        }
        encoder.copy_texture_to_buffer(
            wgpu::TexelCopyTextureInfo {
                texture: &color,
                mip_level: 0,
                origin: wgpu::Origin3d::ZERO,
                aspect: wgpu::TextureAspect::All,
            },
            wgpu::TexelCopyBufferInfo {
                buffer: &readback,
                layout: wgpu::TexelCopyBufferLayout {
                    offset: 0,
                    bytes_per_row: Some(row_bytes),
                    rows_per_image: Some(h),
                },
            },
            size,
        );
        self.queue.submit([encoder.finish()]);
        let (tx, rx) = std::sync::mpsc::channel();
        readback
            .slice(..)
            .map_async(wgpu::MapMode::Read, move |result| {
                let _ = tx.send(result);
            });
        self.device
            .poll(wgpu::PollType::wait_indefinitely())
            .map_err(|e| RenderError::Readback(e.to_string()))?;
        rx.recv()
            .map_err(|e| RenderError::Readback(e.to_string()))?
            .map_err(|e| RenderError::Readback(e.to_string()))?;
        let mapped = readback
            .get_mapped_range(..)
            .map_err(|e| RenderError::Readback(e.to_string()))?;
        let mut pixels = Vec::with_capacity((w * h * 4) as usize);
        for y in 0..h {
            let start = (y * row_bytes) as usize;
            pixels.extend_from_slice(&mapped[start..start + (w * 4) as usize]);
        }
        drop(mapped);
        readback.unmap();
        Ok(pixels)
    }
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct ViewUniform {
    view_proj: [[f32; 4]; 4],
    light: [f32; 4],
}

/// Flat-shaded triangles: one normal per face, so no smoothing is needed for a mesh of any
/// quality.
fn mesh_vertices(mesh: &TriMesh) -> Vec<Vertex> {
    let mut out = Vec::with_capacity(mesh.faces.len() * 3);
    for face in &mesh.faces {
        let p = face.map(|i| mesh.vertices[i as usize]);
        let n = (p[1] - p[0]).cross(&(p[2] - p[0]));
        let n = if n.norm() > 0.0 {
            n.normalize()
        } else {
            Vector3::z()
        };
        for (k, &vi) in face.iter().enumerate() {
            let color = match &mesh.colors {
                Some(c) => c[vi as usize].map(|v| f32::from(v) / 255.0),
                None => MESH_GREY,
            };
            out.push(Vertex {
                position: to_f32(&p[k]),
                normal: to_f32(&n),
                color,
                uv: [0.0; 2],
            });
        }
    }
    out
}

/// Textured triangles, smooth-shaded with the mesh's normals (the faces' where it has none).
fn textured_vertices(mesh: &TriMesh, uvs: &[[f32; 2]]) -> Vec<Vertex> {
    let normals = mesh
        .normals
        .clone()
        .unwrap_or_else(|| mesh.face_normals_at_vertices());
    mesh.faces
        .iter()
        .flat_map(|face| face.map(|v| v as usize))
        .map(|v| Vertex {
            position: to_f32(&mesh.vertices[v]),
            normal: to_f32(&normals[v]),
            color: [1.0; 3],
            uv: uvs[v],
        })
        .collect()
}

fn box_lines(b: &OrientedBox) -> Vec<Vertex> {
    const EDGES: [(usize, usize); 12] = [
        (0, 1),
        (1, 2),
        (2, 3),
        (3, 0),
        (4, 5),
        (5, 6),
        (6, 7),
        (7, 4),
        (0, 4),
        (1, 5),
        (2, 6),
        (3, 7),
    ];
    let c = b.corners();
    EDGES
        .iter()
        .flat_map(|&(i, j)| [c[i], c[j]])
        .map(|p| Vertex {
            position: to_f32(&p),
            normal: [0.0; 3],
            color: BOX_COLOR,
            uv: [0.0; 2],
        })
        .collect()
}

fn to_f32(v: &Vector3<f64>) -> [f32; 3] {
    [v.x as f32, v.y as f32, v.z as f32]
}

/// Centre and radius of what is drawn.
fn framing(mesh: &TriMesh, obox: Option<&OrientedBox>) -> (Vector3<f64>, f64) {
    let mut points: Vec<Vector3<f64>> = obox.map(|b| b.corners().to_vec()).unwrap_or_default();
    if let Some((lo, hi)) = mesh.bounds() {
        points.push(lo);
        points.push(hi);
    }
    let n = points.len().max(1) as f64;
    let center = points.iter().fold(Vector3::zeros(), |a, p| a + p) / n;
    let radius = points
        .iter()
        .map(|p| (p - center).norm())
        .fold(0.0, f64::max)
        .max(1e-6);
    (center, radius)
}

/// A z-up orbit camera looking at `center` from `azimuth` (radians) and `elevation_deg`,
/// far enough that a sphere of `radius` fits the frame.
fn orbit_camera(
    center: Vector3<f64>,
    radius: f64,
    azimuth: f64,
    elevation_deg: f64,
    w: u32,
    h: u32,
) -> ViewUniform {
    let fov_y = 40f64.to_radians();
    let aspect = f64::from(w) / f64::from(h);
    let fov = fov_y.min(2.0 * ((fov_y / 2.0).tan() * aspect).atan());
    let distance = radius / (fov / 2.0).sin() * 1.05;
    let el = elevation_deg.to_radians();
    let dir = Vector3::new(el.cos() * azimuth.cos(), el.cos() * azimuth.sin(), el.sin());
    let eye = center + dir * distance;
    let view = Matrix4::look_at_rh(&eye.into(), &center.into(), &Vector3::z());
    let near = (distance - radius * 1.5).max(distance * 1e-3);
    let far = distance + radius * 1.5;
    // wgpu's clip space has depth in [0, 1].
    let f = 1.0 / (fov_y / 2.0).tan();
    let mut proj = Matrix4::zeros();
    proj[(0, 0)] = f / aspect;
    proj[(1, 1)] = f;
    proj[(2, 2)] = far / (near - far);
    proj[(2, 3)] = near * far / (near - far);
    proj[(3, 2)] = -1.0;
    let m = proj * view;
    let mut view_proj = [[0.0f32; 4]; 4];
    for (c, column) in view_proj.iter_mut().enumerate() {
        for (r, v) in column.iter_mut().enumerate() {
            *v = m[(r, c)] as f32;
        }
    }
    let light = dir + Vector3::new(0.3, -0.2, 0.6);
    ViewUniform {
        view_proj,
        light: [light.x as f32, light.y as f32, light.z as f32, 0.0],
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cube() -> TriMesh {
        let b =
            OrientedBox::axis_aligned(Vector3::new(-0.5, -0.5, 0.0), Vector3::new(0.5, 0.5, 1.0));
        let c = b.corners();
        let faces = vec![
            [0, 2, 1],
            [0, 3, 2],
            [4, 5, 6],
            [4, 6, 7],
            [0, 1, 5],
            [0, 5, 4],
            [1, 2, 6],
            [1, 6, 5],
            [2, 3, 7],
            [2, 7, 6],
            [3, 0, 4],
            [3, 4, 7],
        ];
        TriMesh {
            vertices: c.to_vec(),
            faces,
            colors: Some(vec![[40, 90, 220]; 8]),
            normals: None,
        }
    }

    #[test]
    fn the_camera_sees_the_centre_in_the_middle_of_the_frame() {
        let cam = orbit_camera(Vector3::new(1.0, 2.0, 0.5), 1.0, 0.3, 25.0, 400, 300);
        let m = cam.view_proj;
        let p = [1.0f32, 2.0, 0.5, 1.0];
        let clip: Vec<f32> = (0..4)
            .map(|r| (0..4).map(|c| m[c][r] * p[c]).sum())
            .collect();
        assert!((clip[0] / clip[3]).abs() < 1e-5 && (clip[1] / clip[3]).abs() < 1e-5);
        let depth = clip[2] / clip[3];
        assert!(depth > 0.0 && depth < 1.0, "depth {depth}");
    }

    #[test]
    fn flat_shading_gives_one_outward_normal_per_face() {
        let mesh = cube();
        let v = mesh_vertices(&mesh);
        assert_eq!(v.len(), 36);
        let bottom = &v[0..3];
        assert!(bottom.iter().all(|x| (x.normal[2] + 1.0).abs() < 1e-6));
        assert_eq!(
            box_lines(&OrientedBox::axis_aligned(
                Vector3::zeros(),
                Vector3::repeat(1.0)
            ))
            .len(),
            24
        );
    }

    /// Needs a Vulkan adapter: a GPU, or lavapipe from `mesa-vulkan-drivers`, which
    /// `scripts/setup.sh` installs.
    #[test]
    fn a_cube_and_its_box_are_drawn_from_four_sides() {
        let renderer =
            Renderer::new().expect("a graphics adapter (scripts/setup.sh installs lavapipe)");
        let mesh = cube();
        let obox =
            OrientedBox::axis_aligned(Vector3::new(-0.6, -0.6, 0.0), Vector3::new(0.6, 0.6, 1.1));
        let options = PreviewOptions {
            view_width: 160,
            view_height: 120,
            ..Default::default()
        };
        let image = renderer
            .preview(Surface::Coloured(&mesh), Some(&obox), &options)
            .unwrap();
        assert_eq!(image.dimensions(), (320, 240));
        for (x0, y0) in [(0, 0), (160, 0), (0, 120), (160, 120)] {
            let centre = image.get_pixel(x0 + 80, y0 + 60);
            assert!(
                centre[2] > centre[0] + 40,
                "the cube's blue at the centre of a view, got {centre:?}"
            );
            let corner = image.get_pixel(x0 + 2, y0 + 2);
            assert!(
                corner[0] > 200 && corner[1] > 200,
                "background at the corner, got {corner:?}"
            );
            let red = (0..120)
                .flat_map(|y| (0..160).map(move |x| (x, y)))
                .filter(|&(x, y)| {
                    let p = image.get_pixel(x0 + x, y0 + y);
                    p[0] > 150 && p[1] < 90 && p[2] < 90
                })
                .count();
            assert!(red > 50, "box edges drawn: {red} red pixels");
        }
    }

    #[test]
    fn a_textured_cube_shows_its_texture() {
        let renderer =
            Renderer::new().expect("a graphics adapter (scripts/setup.sh installs lavapipe)");
        let mut mesh = cube();
        mesh.colors = None;
        mesh.normals = Some(mesh.face_normals_at_vertices());
        // Left half of the texture green, right half blue; every vertex looks at the left.
        let texture = RgbImage::from_fn(8, 8, |x, _| {
            if x < 4 {
                image::Rgb([20, 200, 40])
            } else {
                image::Rgb([20, 40, 200])
            }
        });
        let uvs = vec![[0.2, 0.5]; mesh.vertices.len()];
        let options = PreviewOptions {
            view_width: 160,
            view_height: 120,
            views: 2,
            ..Default::default()
        };
        let surface = Surface::Textured {
            mesh: &mesh,
            uvs: &uvs,
            texture: &texture,
        };
        let image = renderer.preview(surface, None, &options).unwrap();
        for x0 in [0, 160] {
            let centre = image.get_pixel(x0 + 80, 60);
            assert!(
                centre[1] > centre[0] + 60 && centre[1] > centre[2] + 60,
                "the texture's green at the centre of a view, got {centre:?}"
            );
        }
        let short = vec![[0.0, 0.0]; 3];
        let wrong = Surface::Textured {
            mesh: &mesh,
            uvs: &short,
            texture: &texture,
        };
        assert!(renderer.preview(wrong, None, &options).is_err());
    }
}
