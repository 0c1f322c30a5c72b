//! Wavefront OBJ with its material library and texture, and a zip of the three.

use std::fmt::Write as _;
use std::io::Write as _;
use std::path::{Path, PathBuf};

use crate::glb::ROUGHNESS;
use crate::placement::Placement;
use crate::{AssetError, TextureFormat, TexturedMesh};

/// The files [`write_obj`] wrote.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ObjFiles {
    pub obj: PathBuf,
    pub mtl: PathBuf,
    pub texture: PathBuf,
    /// The three in one archive, as the asset is useless without any of them.
    pub zip: PathBuf,
}

/// Writes `STEM.obj` (`v`, `vt` with v up as OBJ has it, `vn`, faces `a/a/a`), `STEM.mtl`
/// (one material, its `map_Kd` the texture) and `STEM.png` or `STEM.jpg` into `dir`, and
/// `STEM.obj.zip` holding the three. Each file appears whole or not at all.
pub fn write_obj(
    dir: &Path,
    stem: &str,
    mesh: &TexturedMesh,
    placement: &Placement,
    format: TextureFormat,
) -> Result<ObjFiles, AssetError> {
    mesh.check()?;
    let texture_name = format!("{stem}.{}", format.extension());
    let mtl_name = format!("{stem}.mtl");
    let obj_name = format!("{stem}.obj");
    let texture = format.encode(&mesh.texture)?;
    let mut mtl = String::new();
    let _ = writeln!(mtl, "# autorecon\nnewmtl captured");
    let _ = writeln!(mtl, "Ka 1 1 1\nKd 1 1 1\nKs 0 0 0\nNs 10\nd 1\nillum 1");
    let _ = writeln!(mtl, "Pr {ROUGHNESS}\nPm 0\nmap_Kd {texture_name}");
    let mut obj = String::with_capacity(mesh.positions.len() * 80 + mesh.faces.len() * 40);
    let _ = writeln!(obj, "# autorecon\nmtllib {mtl_name}\no object");
    for p in &mesh.positions {
        let [x, y, z] = placement.point(p);
        let _ = writeln!(obj, "v {x} {y} {z}");
    }
    for [u, v] in &mesh.uvs {
        let _ = writeln!(obj, "vt {u} {}", 1.0 - v);
    }
    for n in &mesh.normals {
        let [x, y, z] = placement.direction(n);
        let _ = writeln!(obj, "vn {x} {y} {z}");
    }
    let _ = writeln!(obj, "usemtl captured\ns 1");
    for f in &mesh.faces {
        let [a, b, c] = f.map(|i| i + 1);
        let _ = writeln!(obj, "f {a}/{a}/{a} {b}/{b}/{b} {c}/{c}/{c}");
    }
    let files = ObjFiles {
        obj: dir.join(&obj_name),
        mtl: dir.join(&mtl_name),
        texture: dir.join(&texture_name),
        zip: dir.join(format!("{obj_name}.zip")),
    };
    write_whole(&files.texture, &texture)?;
    write_whole(&files.mtl, mtl.as_bytes())?;
    write_whole(&files.obj, obj.as_bytes())?;
    let entries: [(&str, &[u8]); 3] = [
        (&obj_name, obj.as_bytes()),
        (&mtl_name, mtl.as_bytes()),
        (&texture_name, &texture),
    ];
    write_whole(&files.zip, &zip_of(&entries, &files.zip)?)?;
    Ok(files)
}

/// A deflated zip of the entries.
fn zip_of(entries: &[(&str, &[u8])], path: &Path) -> Result<Vec<u8>, AssetError> {
    let zip_error = |source| AssetError::Zip {
        path: path.display().to_string(),
        source,
    };
    let mut zip = zip::ZipWriter::new(std::io::Cursor::new(Vec::new()));
    let options = zip::write::SimpleFileOptions::default()
        .compression_method(zip::CompressionMethod::Deflated);
    for (name, bytes) in entries {
        zip.start_file(*name, options).map_err(zip_error)?;
        zip.write_all(bytes).map_err(|e| zip_error(e.into()))?;
    }
    Ok(zip.finish().map_err(zip_error)?.into_inner())
}

/// Writes `bytes` beside `path` and renames them into place.
pub fn write_whole(path: &Path, bytes: &[u8]) -> Result<(), AssetError> {
    let error = |source| AssetError::Write {
        path: path.display().to_string(),
        source,
    };
    let mut partial = path.as_os_str().to_owned();
    partial.push(".partial");
    let partial = PathBuf::from(partial);
    std::fs::write(&partial, bytes).map_err(error)?;
    std::fs::rename(&partial, path).map_err(|e| {
        let _ = std::fs::remove_file(&partial);
        error(e)
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::textured_square;
    use std::io::Read;

    #[test]
    fn writes_the_obj_its_material_its_texture_and_their_zip() {
        let dir = tempfile::tempdir().unwrap();
        let mesh = textured_square();
        let placement = Placement {
            origin: autorecon_geometry::Vector3::zeros(),
            axes: autorecon_geometry::Matrix3::identity(),
            scale: 1.0,
        };
        let files = write_obj(dir.path(), "mesh", &mesh, &placement, TextureFormat::Png).unwrap();
        let obj = std::fs::read_to_string(&files.obj).unwrap();
        assert!(obj.contains("mtllib mesh.mtl\n"));
        // The object frame's (1, 1, 0) is (1, 0, -1) with y up.
        assert!(obj.contains("\nv 1 0 -1\n"), "{obj}");
        assert!(obj.contains("\nvn 0 1 0\n"));
        assert!(obj.contains("\nf 1/1/1 2/2/2 3/3/3\n"));
        // glTF's top-left origin becomes OBJ's bottom-left: v = 0 is 1.
        assert!(obj.contains("\nvt 0 1\n"));
        let mtl = std::fs::read_to_string(&files.mtl).unwrap();
        assert!(mtl.contains("map_Kd mesh.png"));
        assert_eq!(image::open(&files.texture).unwrap().to_rgb8(), mesh.texture);
        let mut zip = zip::ZipArchive::new(std::fs::File::open(&files.zip).unwrap()).unwrap();
        let mut names: Vec<String> = zip.file_names().map(|n| n.unwrap().into_owned()).collect();
        names.sort();
        assert_eq!(names, ["mesh.mtl", "mesh.obj", "mesh.png"]);
        let mut inner = String::new();
        zip.by_name("mesh.obj")
            .unwrap()
            .read_to_string(&mut inner)
            .unwrap();
        assert_eq!(inner, obj);
        let leftovers = std::fs::read_dir(dir.path())
            .unwrap()
            .filter(|e| {
                e.as_ref()
                    .unwrap()
                    .path()
                    .to_string_lossy()
                    .ends_with(".partial")
            })
            .count();
        assert_eq!(leftovers, 0);
    }
}
