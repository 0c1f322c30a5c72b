//! Geometry every stage shares: pinhole cameras and poses in the OpenCV/COLMAP convention,
//! the on-disk result formats (`cameras.json`, `box.json`), meshes and point clouds, and the
//! algorithms on them.
//!
//! Pure computation on values and paths: no network, database or async.

pub mod camera;
pub mod format;
pub mod mesh;
pub mod obb;

pub use camera::{Intrinsics, Pose};
pub use format::{BoxFile, CamerasFile, FormatError, FrameEntry};
pub use mesh::TriMesh;
pub use obb::OrientedBox;

pub use nalgebra::{Matrix3, Matrix4, Point3, Vector2, Vector3};
