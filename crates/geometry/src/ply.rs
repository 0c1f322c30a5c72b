//! PLY meshes and point clouds (ascii, binary little- and big-endian).
//!
//! Writers emit `float x, y, z`, optional `uchar red, green, blue` and, for meshes, faces as
//! `list uchar int vertex_indices`. Readers accept any scalar type for vertex properties and
//! polygon faces (triangulated by fan).

use std::path::Path;

use nalgebra::Vector3;

use crate::mesh::TriMesh;

/// Errors of the PLY readers and writers.
#[derive(Debug, thiserror::Error)]
pub enum PlyError {
    /// The file could not be read.
    #[error("cannot read {path}: {source}")]
    Read {
        path: String,
        source: std::io::Error,
    },
    /// The file could not be written.
    #[error("cannot write {path}: {source}")]
    Write {
        path: String,
        source: std::io::Error,
    },
    /// The file is not valid PLY, or lacks what the reader needs, or the data to write is
    /// inconsistent.
    #[error("{path}: {message}")]
    Invalid { path: String, message: String },
}

/// A point cloud with optional colours and named per-point scalars (for example
/// `track_length`, `reprojection_error`, `label`).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct PointCloud {
    pub positions: Vec<Vector3<f64>>,
    pub colors: Option<Vec<[u8; 3]>>,
    /// Extra per-point properties, in file order; each has one value per point.
    pub scalars: Vec<(String, Vec<f64>)>,
}

impl PointCloud {
    /// Every position multiplied by `s` (the scalars stay).
    pub fn scale(&mut self, s: f64) {
        for p in &mut self.positions {
            *p *= s;
        }
    }

    /// A cloud of positions only.
    pub fn new(positions: Vec<Vector3<f64>>) -> Self {
        Self {
            positions,
            colors: None,
            scalars: Vec::new(),
        }
    }

    /// The same cloud with per-point colours.
    pub fn with_colors(mut self, colors: Vec<[u8; 3]>) -> Self {
        self.colors = Some(colors);
        self
    }

    /// The same cloud with a scalar property added (or replaced, if the name exists).
    /// [`write_points`] stores `label`, `track_length` and names ending in `_id` or `_count`
    /// as `int`, everything else as `float`.
    pub fn with_scalar(mut self, name: impl Into<String>, values: Vec<f64>) -> Self {
        let name = name.into();
        if let Some(entry) = self.scalars.iter_mut().find(|(n, _)| *n == name) {
            entry.1 = values;
        } else {
            self.scalars.push((name, values));
        }
        self
    }

    /// The values of a scalar property, if present.
    pub fn scalar(&self, name: &str) -> Option<&[f64]> {
        self.scalars
            .iter()
            .find(|(n, _)| n == name)
            .map(|(_, v)| v.as_slice())
    }

    /// Number of points.
    pub fn len(&self) -> usize {
        self.positions.len()
    }

    /// Whether the cloud has no points.
    pub fn is_empty(&self) -> bool {
        self.positions.is_empty()
    }

    /// The points whose `keep` entry is true, with their colours and scalars.
    pub fn select(&self, keep: &[bool]) -> PointCloud {
        let pick = |i: usize| keep.get(i).copied().unwrap_or(false);
        PointCloud {
            positions: (0..self.len())
                .filter(|&i| pick(i))
                .map(|i| self.positions[i])
                .collect(),
            colors: self.colors.as_ref().map(|c| {
                c.iter()
                    .enumerate()
                    .filter(|(i, _)| pick(*i))
                    .map(|(_, c)| *c)
                    .collect()
            }),
            scalars: self
                .scalars
                .iter()
                .map(|(n, v)| {
                    let kept = v
                        .iter()
                        .enumerate()
                        .filter(|(i, _)| pick(*i))
                        .map(|(_, x)| *x)
                        .collect();
                    (n.clone(), kept)
                })
                .collect(),
        }
    }
}

/// Whether [`write_points`] stores a scalar of this name as `int`.
pub fn is_int_scalar(name: &str) -> bool {
    matches!(name, "label" | "track_length") || name.ends_with("_id") || name.ends_with("_count")
}

/// Writes a triangle mesh: `float x, y, z`, `uchar red, green, blue` when the mesh has
/// colours, faces as `list uchar int vertex_indices`.
pub fn write_mesh(path: &Path, mesh: &TriMesh, binary: bool) -> Result<(), PlyError> {
    if let Some(c) = &mesh.colors
        && c.len() != mesh.vertices.len()
    {
        return Err(invalid(
            path,
            format!("{} colours for {} vertices", c.len(), mesh.vertices.len()),
        ));
    }
    if let Some(n) = &mesh.normals
        && n.len() != mesh.vertices.len()
    {
        return Err(invalid(
            path,
            format!("{} normals for {} vertices", n.len(), mesh.vertices.len()),
        ));
    }
    let mut props = vec![("x", Ty::F32), ("y", Ty::F32), ("z", Ty::F32)];
    if mesh.normals.is_some() {
        props.extend([("nx", Ty::F32), ("ny", Ty::F32), ("nz", Ty::F32)]);
    }
    if mesh.colors.is_some() {
        props.extend([("red", Ty::U8), ("green", Ty::U8), ("blue", Ty::U8)]);
    }
    let mut out = Writer::new(binary);
    out.header(mesh.vertices.len(), &props, Some(mesh.faces.len()));
    for (i, v) in mesh.vertices.iter().enumerate() {
        out.row_start();
        out.value(Ty::F32, v.x);
        out.value(Ty::F32, v.y);
        out.value(Ty::F32, v.z);
        if let Some(n) = &mesh.normals {
            for v in n[i].iter() {
                out.value(Ty::F32, *v);
            }
        }
        if let Some(c) = &mesh.colors {
            for ch in c[i] {
                out.value(Ty::U8, f64::from(ch));
            }
        }
        out.row_end();
    }
    for f in &mesh.faces {
        out.row_start();
        out.value(Ty::U8, 3.0);
        for &ix in f {
            out.value(Ty::I32, f64::from(ix));
        }
        out.row_end();
    }
    std::fs::write(path, out.bytes).map_err(|source| PlyError::Write {
        path: path.display().to_string(),
        source,
    })
}

/// Reads a mesh (ascii or binary; float or double coordinates; polygon faces triangulated
/// by fan). Colours are read from `red`, `green`, `blue` and normals from `nx`, `ny`, `nz`
/// when all three are present.
pub fn read_mesh(path: &Path) -> Result<TriMesh, PlyError> {
    let data = read_ply(path)?;
    let positions = data.positions(path)?;
    let colors = data.colors();
    let normals = data.normals();
    Ok(TriMesh {
        vertices: positions,
        faces: data.faces,
        colors,
        normals,
    })
}

/// Writes a point cloud: `float x, y, z`, optional `uchar red, green, blue`, then every
/// scalar (see [`PointCloud::with_scalar`] for which are written as `int`).
pub fn write_points(path: &Path, cloud: &PointCloud, binary: bool) -> Result<(), PlyError> {
    let n = cloud.positions.len();
    if let Some(c) = &cloud.colors
        && c.len() != n
    {
        return Err(invalid(path, format!("{} colours for {n} points", c.len())));
    }
    for (name, values) in &cloud.scalars {
        if values.len() != n {
            return Err(invalid(
                path,
                format!("scalar {name} has {} values for {n} points", values.len()),
            ));
        }
        if name.is_empty() || name.chars().any(|c| c.is_whitespace()) {
            return Err(invalid(path, format!("bad property name {name:?}")));
        }
    }
    let mut props = vec![("x", Ty::F32), ("y", Ty::F32), ("z", Ty::F32)];
    if cloud.colors.is_some() {
        props.extend([("red", Ty::U8), ("green", Ty::U8), ("blue", Ty::U8)]);
    }
    let kinds: Vec<Ty> = cloud
        .scalars
        .iter()
        .map(|(name, _)| {
            if is_int_scalar(name) {
                Ty::I32
            } else {
                Ty::F32
            }
        })
        .collect();
    props.extend(
        cloud
            .scalars
            .iter()
            .zip(&kinds)
            .map(|((name, _), ty)| (name.as_str(), *ty)),
    );
    let mut out = Writer::new(binary);
    out.header(n, &props, None);
    for (i, p) in cloud.positions.iter().enumerate() {
        out.row_start();
        out.value(Ty::F32, p.x);
        out.value(Ty::F32, p.y);
        out.value(Ty::F32, p.z);
        if let Some(c) = &cloud.colors {
            for ch in c[i] {
                out.value(Ty::U8, f64::from(ch));
            }
        }
        for ((_, values), ty) in cloud.scalars.iter().zip(&kinds) {
            out.value(*ty, values[i]);
        }
        out.row_end();
    }
    std::fs::write(path, out.bytes).map_err(|source| PlyError::Write {
        path: path.display().to_string(),
        source,
    })
}

/// Reads a point cloud: every vertex property; `x, y, z` become positions, `red, green,
/// blue` colours, all others scalars (in file order). Faces, if any, are ignored.
pub fn read_points(path: &Path) -> Result<PointCloud, PlyError> {
    let data = read_ply(path)?;
    let positions = data.positions(path)?;
    let colors = data.colors();
    let skip: &[&str] = if colors.is_some() {
        &["x", "y", "z", "red", "green", "blue"]
    } else {
        &["x", "y", "z"]
    };
    let scalars = data
        .props
        .into_iter()
        .filter(|p| !skip.contains(&p.name.as_str()))
        .map(|p| (p.name, p.values))
        .collect();
    Ok(PointCloud {
        positions,
        colors,
        scalars,
    })
}

// ---------------------------------------------------------------------------------------
// Implementation.

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Ty {
    I8,
    U8,
    I16,
    U16,
    I32,
    U32,
    F32,
    F64,
}

impl Ty {
    fn parse(s: &str) -> Option<Ty> {
        Some(match s {
            "char" | "int8" => Ty::I8,
            "uchar" | "uint8" => Ty::U8,
            "short" | "int16" => Ty::I16,
            "ushort" | "uint16" => Ty::U16,
            "int" | "int32" => Ty::I32,
            "uint" | "uint32" => Ty::U32,
            "float" | "float32" => Ty::F32,
            "double" | "float64" => Ty::F64,
            _ => return None,
        })
    }

    fn name(self) -> &'static str {
        match self {
            Ty::I8 => "char",
            Ty::U8 => "uchar",
            Ty::I16 => "short",
            Ty::U16 => "ushort",
            Ty::I32 => "int",
            Ty::U32 => "uint",
            Ty::F32 => "float",
            Ty::F64 => "double",
        }
    }

    fn size(self) -> usize {
        match self {
            Ty::I8 | Ty::U8 => 1,
            Ty::I16 | Ty::U16 => 2,
            Ty::I32 | Ty::U32 | Ty::F32 => 4,
            Ty::F64 => 8,
        }
    }

    fn is_float(self) -> bool {
        matches!(self, Ty::F32 | Ty::F64)
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Format {
    Ascii,
    Little,
    Big,
}

#[derive(Debug)]
enum Prop {
    Scalar(String, Ty),
    List(String, Ty, Ty),
}

#[derive(Debug)]
struct Element {
    name: String,
    count: usize,
    props: Vec<Prop>,
}

impl Element {
    /// The fewest bytes one entry takes in the body: its scalars and list counts in binary,
    /// a digit and a separator per property in ASCII.
    fn min_bytes(&self, format: Format) -> usize {
        self.props
            .iter()
            .map(|p| match (format, p) {
                (Format::Ascii, _) => 2,
                (_, Prop::Scalar(_, ty)) => ty.size(),
                (_, Prop::List(_, count, _)) => count.size(),
            })
            .sum()
    }
}

#[derive(Debug)]
struct Column {
    name: String,
    ty: Ty,
    values: Vec<f64>,
}

#[derive(Debug)]
struct PlyData {
    vertex_count: usize,
    props: Vec<Column>,
    faces: Vec<[u32; 3]>,
}

impl PlyData {
    fn column(&self, name: &str) -> Option<&Column> {
        self.props.iter().find(|c| c.name == name)
    }

    fn positions(&self, path: &Path) -> Result<Vec<Vector3<f64>>, PlyError> {
        let (Some(x), Some(y), Some(z)) = (self.column("x"), self.column("y"), self.column("z"))
        else {
            return Err(invalid(path, "vertex element lacks x, y or z".into()));
        };
        Ok((0..self.vertex_count)
            .map(|i| Vector3::new(x.values[i], y.values[i], z.values[i]))
            .collect())
    }

    fn normals(&self) -> Option<Vec<Vector3<f64>>> {
        let (x, y, z) = (self.column("nx")?, self.column("ny")?, self.column("nz")?);
        Some(
            (0..self.vertex_count)
                .map(|i| Vector3::new(x.values[i], y.values[i], z.values[i]))
                .collect(),
        )
    }

    fn colors(&self) -> Option<Vec<[u8; 3]>> {
        let r = self.column("red")?;
        let g = self.column("green")?;
        let b = self.column("blue")?;
        let conv = |c: &Column, i: usize| {
            let v = if c.ty.is_float() {
                c.values[i] * 255.0
            } else {
                c.values[i]
            };
            v.round().clamp(0.0, 255.0) as u8
        };
        Some(
            (0..self.vertex_count)
                .map(|i| [conv(r, i), conv(g, i), conv(b, i)])
                .collect(),
        )
    }
}

fn invalid(path: &Path, message: String) -> PlyError {
    PlyError::Invalid {
        path: path.display().to_string(),
        message,
    }
}

fn read_ply(path: &Path) -> Result<PlyData, PlyError> {
    let bytes = std::fs::read(path).map_err(|source| PlyError::Read {
        path: path.display().to_string(),
        source,
    })?;
    parse_ply(&bytes).map_err(|m| invalid(path, m))
}

fn parse_ply(bytes: &[u8]) -> Result<PlyData, String> {
    // Header: text lines up to and including `end_header`.
    let mut pos = 0;
    let mut lines = Vec::new();
    loop {
        let Some(len) = bytes[pos..].iter().position(|&b| b == b'\n') else {
            return Err("header has no end_header line".into());
        };
        let line = std::str::from_utf8(&bytes[pos..pos + len])
            .map_err(|_| "header is not text".to_string())?
            .trim_end_matches('\r')
            .trim()
            .to_string();
        pos += len + 1;
        if line == "end_header" {
            break;
        }
        lines.push(line);
        if lines.len() > 10_000 {
            return Err("header is too long".into());
        }
    }
    if lines.first().map(String::as_str) != Some("ply") {
        return Err("not a ply file (no magic line)".into());
    }
    let mut format = None;
    let mut elements: Vec<Element> = Vec::new();
    for line in &lines[1..] {
        let words: Vec<&str> = line.split_ascii_whitespace().collect();
        match words.as_slice() {
            [] => {}
            ["comment", ..] | ["obj_info", ..] => {}
            ["format", f, _] => {
                format = Some(match *f {
                    "ascii" => Format::Ascii,
                    "binary_little_endian" => Format::Little,
                    "binary_big_endian" => Format::Big,
                    other => return Err(format!("unknown format {other}")),
                })
            }
            ["element", name, count] => elements.push(Element {
                name: (*name).to_string(),
                count: count
                    .parse()
                    .map_err(|_| format!("bad element count {count}"))?,
                props: Vec::new(),
            }),
            ["property", "list", ct, it, name] => {
                let el = elements.last_mut().ok_or("property before any element")?;
                let ct = Ty::parse(ct).ok_or(format!("unknown type {ct}"))?;
                let it = Ty::parse(it).ok_or(format!("unknown type {it}"))?;
                el.props.push(Prop::List((*name).to_string(), ct, it));
            }
            ["property", ty, name] => {
                let el = elements.last_mut().ok_or("property before any element")?;
                let ty = Ty::parse(ty).ok_or(format!("unknown type {ty}"))?;
                el.props.push(Prop::Scalar((*name).to_string(), ty));
            }
            _ => return Err(format!("bad header line {line:?}")),
        }
    }
    let format = format.ok_or("header has no format line")?;
    let body = &bytes[pos..];
    let mut reader = match format {
        Format::Ascii => Body::Ascii(
            std::str::from_utf8(body)
                .map_err(|_| "ascii body is not text".to_string())?
                .split_ascii_whitespace(),
        ),
        Format::Little => Body::Binary {
            bytes: body,
            pos: 0,
            big: false,
        },
        Format::Big => Body::Binary {
            bytes: body,
            pos: 0,
            big: true,
        },
    };

    // Every entry takes some bytes of the body, so no count can claim more entries than the
    // body holds: what is reserved below stays within a small multiple of the file's size.
    let mut needed = 0usize;
    for el in &elements {
        let each = el.min_bytes(format);
        needed = needed.saturating_add(el.count.saturating_mul(each));
        if each == 0 && el.count > 0 {
            return Err(format!(
                "element {} has {} entries and no properties",
                el.name, el.count
            ));
        }
    }
    if needed > body.len() + 1 {
        return Err(format!(
            "the header's element counts need at least {needed} bytes, the body has {}",
            body.len()
        ));
    }
    let mut data = PlyData {
        vertex_count: 0,
        props: Vec::new(),
        faces: Vec::new(),
    };
    let mut seen_vertex = false;
    let mut polygon = Vec::new();
    for el in &elements {
        let is_vertex = el.name == "vertex" && !seen_vertex;
        let is_face = el.name == "face";
        if is_vertex {
            seen_vertex = true;
            data.vertex_count = el.count;
            for p in &el.props {
                if let Prop::Scalar(name, ty) = p {
                    data.props.push(Column {
                        name: name.clone(),
                        ty: *ty,
                        values: Vec::with_capacity(el.count.min(1 << 26)),
                    });
                }
            }
        }
        // Which list property of a face element holds the indices.
        let index_list = el
            .props
            .iter()
            .position(|p| matches!(p, Prop::List(n, _, _) if n == "vertex_indices" || n == "vertex_index"))
            .or_else(|| el.props.iter().position(|p| matches!(p, Prop::List(..))));
        if is_face {
            data.faces.reserve(el.count.min(1 << 26));
        }
        for _ in 0..el.count {
            let mut col = 0;
            for (pi, p) in el.props.iter().enumerate() {
                match p {
                    Prop::Scalar(_, ty) => {
                        let v = reader.next(*ty)?;
                        if is_vertex {
                            data.props[col].values.push(v);
                            col += 1;
                        }
                    }
                    Prop::List(_, ct, it) => {
                        let n = reader.next(*ct)?;
                        if !(0.0..=1e6).contains(&n) {
                            return Err(format!("bad list length {n}"));
                        }
                        let n = n as usize;
                        let keep = is_face && Some(pi) == index_list;
                        polygon.clear();
                        for _ in 0..n {
                            let v = reader.next(*it)?;
                            if keep {
                                polygon.push(v);
                            }
                        }
                        if keep {
                            push_polygon(&polygon, &mut data.faces)?;
                        }
                    }
                }
            }
        }
    }
    if !seen_vertex {
        return Err("no vertex element".into());
    }
    let n = data.vertex_count;
    if let Some(bad) = data.faces.iter().flatten().find(|&&i| i as usize >= n) {
        return Err(format!("face index {bad} out of range for {n} vertices"));
    }
    Ok(data)
}

fn push_polygon(polygon: &[f64], faces: &mut Vec<[u32; 3]>) -> Result<(), String> {
    let mut idx = Vec::with_capacity(polygon.len());
    for &v in polygon {
        if !(0.0..=f64::from(u32::MAX)).contains(&v) || v.fract() != 0.0 {
            return Err(format!("bad vertex index {v}"));
        }
        idx.push(v as u32);
    }
    for k in 1..idx.len().saturating_sub(1) {
        faces.push([idx[0], idx[k], idx[k + 1]]);
    }
    Ok(())
}

enum Body<'a> {
    Ascii(std::str::SplitAsciiWhitespace<'a>),
    Binary {
        bytes: &'a [u8],
        pos: usize,
        big: bool,
    },
}

impl Body<'_> {
    fn next(&mut self, ty: Ty) -> Result<f64, String> {
        match self {
            Body::Ascii(words) => {
                let w = words.next().ok_or("file ends early")?;
                w.parse::<f64>().map_err(|_| format!("bad number {w:?}"))
            }
            Body::Binary { bytes, pos, big } => {
                let size = ty.size();
                let Some(b) = bytes.get(*pos..*pos + size) else {
                    return Err("file ends early".into());
                };
                *pos += size;
                let mut a = [0u8; 8];
                a[..size].copy_from_slice(b);
                if *big {
                    a[..size].reverse();
                }
                Ok(match ty {
                    Ty::I8 => f64::from(a[0] as i8),
                    Ty::U8 => f64::from(a[0]),
                    Ty::I16 => f64::from(i16::from_le_bytes([a[0], a[1]])),
                    Ty::U16 => f64::from(u16::from_le_bytes([a[0], a[1]])),
                    Ty::I32 => f64::from(i32::from_le_bytes([a[0], a[1], a[2], a[3]])),
                    Ty::U32 => f64::from(u32::from_le_bytes([a[0], a[1], a[2], a[3]])),
                    Ty::F32 => f64::from(f32::from_le_bytes([a[0], a[1], a[2], a[3]])),
                    Ty::F64 => f64::from_le_bytes(a),
                })
            }
        }
    }
}

struct Writer {
    binary: bool,
    bytes: Vec<u8>,
    first: bool,
}

impl Writer {
    fn new(binary: bool) -> Self {
        Self {
            binary,
            bytes: Vec::new(),
            first: true,
        }
    }

    fn header(&mut self, vertices: usize, props: &[(&str, Ty)], faces: Option<usize>) {
        let format = if self.binary {
            "binary_little_endian"
        } else {
            "ascii"
        };
        let mut h =
            format!("ply\nformat {format} 1.0\ncomment autorecon\nelement vertex {vertices}\n");
        for (name, ty) in props {
            h.push_str(&format!("property {} {name}\n", ty.name()));
        }
        if let Some(f) = faces {
            h.push_str(&format!(
                "element face {f}\nproperty list uchar int vertex_indices\n"
            ));
        }
        h.push_str("end_header\n");
        self.bytes.extend_from_slice(h.as_bytes());
    }

    fn row_start(&mut self) {
        self.first = true;
    }

    fn row_end(&mut self) {
        if !self.binary {
            self.bytes.push(b'\n');
        }
    }

    fn value(&mut self, ty: Ty, v: f64) {
        if self.binary {
            match ty {
                Ty::I8 => self.bytes.push(v.round() as i8 as u8),
                Ty::U8 => self.bytes.push(v.round().clamp(0.0, 255.0) as u8),
                Ty::I16 => self.bytes.extend((v.round() as i16).to_le_bytes()),
                Ty::U16 => self.bytes.extend((v.round() as u16).to_le_bytes()),
                Ty::I32 => self.bytes.extend((v.round() as i32).to_le_bytes()),
                Ty::U32 => self.bytes.extend((v.round() as u32).to_le_bytes()),
                Ty::F32 => self.bytes.extend((v as f32).to_le_bytes()),
                Ty::F64 => self.bytes.extend(v.to_le_bytes()),
            }
        } else {
            if !self.first {
                self.bytes.push(b' ');
            }
            let s = match ty {
                Ty::F32 => format!("{}", v as f32),
                Ty::F64 => format!("{v}"),
                _ => format!("{}", v.round() as i64),
            };
            self.bytes.extend_from_slice(s.as_bytes());
        }
        self.first = false;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tetra(colors: bool) -> TriMesh {
        TriMesh {
            vertices: vec![
                Vector3::new(0.0, 0.0, 0.0),
                Vector3::new(1.0, 0.0, 0.0),
                Vector3::new(0.0, 1.5, 0.0),
                Vector3::new(0.0, 0.0, -2.25),
            ],
            faces: vec![[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]],
            colors: colors.then(|| vec![[255, 0, 0], [0, 255, 0], [0, 0, 255], [7, 8, 9]]),
            normals: None,
        }
    }

    #[test]
    fn meshes_round_trip_in_both_encodings() {
        let dir = tempfile::tempdir().unwrap();
        for binary in [false, true] {
            for colors in [false, true] {
                let mesh = tetra(colors);
                let path = dir.path().join(format!("m{binary}{colors}.ply"));
                write_mesh(&path, &mesh, binary).unwrap();
                let back = read_mesh(&path).unwrap();
                assert_eq!(back, mesh);
            }
        }
    }

    #[test]
    fn reads_polygons_doubles_and_other_index_types() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("quad.ply");
        let text = "ply\nformat ascii 1.0\ncomment hi\nelement vertex 4\nproperty double x\n\
                    property double y\nproperty double z\nproperty float red\nproperty float green\n\
                    property float blue\nelement face 1\nproperty list uchar uint vertex_index\n\
                    end_header\n0 0 0 1 0 0\n1 0 0 0 1 0\n1 1 0 0 0 1\n0 1 0.5 1 1 1\n4 0 1 2 3\n";
        std::fs::write(&path, text).unwrap();
        let m = read_mesh(&path).unwrap();
        assert_eq!(m.faces, vec![[0, 1, 2], [0, 2, 3]]);
        assert_eq!(m.vertices[3], Vector3::new(0.0, 1.0, 0.5));
        assert_eq!(m.colors.unwrap()[0], [255, 0, 0]);

        // Big-endian binary with int16 list counts and an extra element.
        let mut bytes =
            b"ply\r\nformat binary_big_endian 1.0\r\nelement vertex 3\r\nproperty float x\r\n\
property float y\r\nproperty float z\r\nelement face 1\r\nproperty uchar flags\r\n\
property list ushort int vertex_indices\r\nelement extra 1\r\nproperty int q\r\nend_header\r\n"
                .to_vec();
        for v in [0f32, 0., 0., 1., 0., 0., 0., 1., 0.] {
            bytes.extend(v.to_be_bytes());
        }
        bytes.push(9);
        bytes.extend(3u16.to_be_bytes());
        for i in [2i32, 1, 0] {
            bytes.extend(i.to_be_bytes());
        }
        bytes.extend(5i32.to_be_bytes());
        let path = dir.path().join("be.ply");
        std::fs::write(&path, bytes).unwrap();
        let m = read_mesh(&path).unwrap();
        assert_eq!(m.faces, vec![[2, 1, 0]]);
        assert_eq!(m.vertices[1], Vector3::new(1.0, 0.0, 0.0));
    }

    #[test]
    fn rejects_broken_files() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("bad.ply");
        std::fs::write(&path, "ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n1 1 1\n3 0 1 2\n").unwrap();
        let err = read_mesh(&path).unwrap_err().to_string();
        assert!(err.contains("out of range"), "{err}");
        std::fs::write(
            &path,
            "ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nend_header\n0\n",
        )
        .unwrap();
        assert!(read_mesh(&path).is_err());
        std::fs::write(&path, "hello").unwrap();
        assert!(read_mesh(&path).is_err());
        assert!(matches!(
            read_mesh(&dir.path().join("missing.ply")),
            Err(PlyError::Read { .. })
        ));
    }

    proptest::proptest! {
        /// Any bytes: an error or a cloud, never a panic.
        #[test]
        fn any_bytes_parse_or_fail_cleanly(bytes in proptest::collection::vec(proptest::num::u8::ANY, 0..4096)) {
            let _ = parse_ply(&bytes);
        }

        /// A header built from real PLY lines with random counts and types, then a random
        /// body: the reader's every branch sees hostile numbers.
        #[test]
        fn plausible_headers_over_random_bodies_parse_or_fail_cleanly(
            format in 0usize..3,
            elements in proptest::collection::vec(
                (0usize..3, 0u64..u64::MAX, proptest::collection::vec((0usize..9, proptest::bool::ANY), 0..6)),
                0..4,
            ),
            body in proptest::collection::vec(proptest::num::u8::ANY, 0..2048),
        ) {
            const TYPES: [&str; 9] = ["char", "uchar", "short", "ushort", "int", "uint", "float", "double", "int8"];
            const NAMES: [&str; 3] = ["vertex", "face", "extra"];
            const PROPS: [&str; 6] = ["x", "y", "z", "red", "label", "vertex_indices"];
            let mut text = String::from("ply\n");
            text.push_str(["format ascii 1.0\n", "format binary_little_endian 1.0\n", "format binary_big_endian 1.0\n"][format]);
            for (name, count, props) in &elements {
                let count = if count % 2 == 0 { count % 64 } else { *count };
                text.push_str(&format!("element {} {count}\n", NAMES[*name]));
                for (k, (ty, list)) in props.iter().enumerate() {
                    if *list {
                        text.push_str(&format!("property list uchar {} {}\n", TYPES[*ty], PROPS[k % 6]));
                    } else {
                        text.push_str(&format!("property {} {}\n", TYPES[*ty], PROPS[k % 6]));
                    }
                }
            }
            text.push_str("end_header\n");
            let mut bytes = text.into_bytes();
            bytes.extend_from_slice(&body);
            let _ = parse_ply(&bytes);
        }
    }

    #[test]
    fn counts_the_body_cannot_hold_are_refused_before_anything_is_reserved() {
        let mut header = String::from("ply\nformat binary_little_endian 1.0\n");
        header.push_str("element vertex 1000000000000\n");
        for i in 0..9000 {
            header.push_str(&format!("property float p{i}\n"));
        }
        header.push_str("end_header\n");
        let mut bytes = header.into_bytes();
        bytes.extend_from_slice(&[0u8; 64]);
        let err = parse_ply(&bytes).unwrap_err();
        assert!(err.contains("need at least"), "{err}");
        let ascii = "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\nend_header\n0 0 0\n";
        assert!(
            parse_ply(ascii.as_bytes())
                .unwrap_err()
                .contains("need at least")
        );
        let empty = "ply\nformat ascii 1.0\nelement blob 1000000000000\nend_header\n";
        assert!(
            parse_ply(empty.as_bytes())
                .unwrap_err()
                .contains("no properties")
        );
    }

    #[test]
    fn point_clouds_round_trip_with_scalars() {
        let dir = tempfile::tempdir().unwrap();
        let cloud = PointCloud::new(vec![
            Vector3::new(0.5, -1.0, 2.0),
            Vector3::new(3.0, 4.0, 5.25),
        ])
        .with_colors(vec![[1, 2, 3], [250, 251, 252]])
        .with_scalar("track_length", vec![3.0, 7.0])
        .with_scalar("reprojection_error", vec![0.25, 1.5])
        .with_scalar("label", vec![0.0, 1.0]);
        for binary in [false, true] {
            let path = dir.path().join(format!("p{binary}.ply"));
            write_points(&path, &cloud, binary).unwrap();
            let text = std::fs::read(&path).unwrap();
            let header = String::from_utf8_lossy(&text[..text.len().min(400)]);
            assert!(header.contains("property int track_length"));
            assert!(header.contains("property float reprojection_error"));
            assert!(header.contains("property int label"));
            let back = read_points(&path).unwrap();
            assert_eq!(back, cloud);
            assert_eq!(back.scalar("label"), Some(&[0.0, 1.0][..]));
            assert_eq!(back.scalar("nope"), None);
        }
        let bad = cloud.clone().with_scalar("label", vec![1.0]);
        assert!(write_points(&dir.path().join("x.ply"), &bad, true).is_err());
        let sel = cloud.select(&[false, true]);
        assert_eq!(sel.len(), 1);
        assert_eq!(sel.scalar("track_length"), Some(&[7.0][..]));
    }

    /// A scanned-mesh layout (float positions, `list uchar int vertex_indices`, no colours)
    /// at a real scan's size, written here byte by byte rather than by our writer.
    #[test]
    fn reads_a_large_little_endian_scan() {
        let (rings, segments) = (190_u32, 200_u32);
        let mut vertices = Vec::new();
        for r in 0..rings {
            let theta = std::f32::consts::PI * (r as f32 + 0.5) / rings as f32;
            for k in 0..segments {
                let phi = std::f32::consts::TAU * k as f32 / segments as f32;
                vertices.push([
                    theta.sin() * phi.cos(),
                    theta.sin() * phi.sin(),
                    theta.cos(),
                ]);
            }
        }
        let mut faces = Vec::new();
        for r in 0..rings - 1 {
            for k in 0..segments {
                let a = (r * segments + k) as i32;
                let b = (r * segments + (k + 1) % segments) as i32;
                let (c, d) = (a + segments as i32, b + segments as i32);
                faces.push([a, c, b]);
                faces.push([b, c, d]);
            }
        }
        let mut bytes = format!(
            "ply\nformat binary_little_endian 1.0\nelement vertex {}\nproperty float x\n\
             property float y\nproperty float z\nelement face {}\n\
             property list uchar int vertex_indices\nend_header\n",
            vertices.len(),
            faces.len()
        )
        .into_bytes();
        for v in &vertices {
            for c in v {
                bytes.extend(c.to_le_bytes());
            }
        }
        for f in &faces {
            bytes.push(3);
            for i in f {
                bytes.extend(i.to_le_bytes());
            }
        }
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("scan.ply");
        std::fs::write(&path, bytes).unwrap();

        let m = read_mesh(&path).unwrap();
        assert_eq!(m.vertices.len(), 38_000);
        assert_eq!(m.faces.len(), 75_600);
        assert!(m.colors.is_none());
        for i in [0, 12_345, 37_999] {
            let want = vertices[i].map(f64::from);
            assert_eq!(m.vertices[i], Vector3::new(want[0], want[1], want[2]));
        }
        assert_eq!(m.faces[75_599], faces[75_599].map(|i| i as u32));
    }
}
