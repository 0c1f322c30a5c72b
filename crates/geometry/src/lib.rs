//! Geometry every stage shares: pinhole cameras and poses in the OpenCV/COLMAP convention,
//! the on-disk result formats (`cameras.json`, `box.json`), meshes and point clouds, and the
//! algorithms on them.
//!
//! Pure computation on values and paths: no network, database or async.

pub mod bvh;
pub mod camera;
pub mod format;
pub mod knn;
pub mod mcubes;
pub mod mesh;
pub mod obb;
pub mod pca;
pub mod plane;
pub mod ply;
pub mod rotation;
pub mod sim3;

pub use bvh::{SurfacePoint, TriangleIndex, closest_point_on_triangle};
pub use camera::{Intrinsics, Pose};
pub use format::{BoxFile, CamerasFile, FormatError, FrameEntry};
pub use knn::{PointIndex, euclidean_clusters, mean_knn_distances, statistical_outlier_mask};
pub use mcubes::{largest_component, marching_cubes};
pub use mesh::TriMesh;
pub use obb::{
    EnclosingRect, OrientedBox, YawCandidate, box_intersection_volume, box_iou, convex_hull_2d,
    enclosing_rects, min_area_rect, rect_angle_distance, snap_to_plane, tight_upright_box,
    tight_upright_box_near,
};
pub use pca::{principal_axes, principal_axes_2d};
pub use plane::{Plane, fit_least_squares, ransac_plane};
pub use ply::{PlyError, PointCloud, read_mesh, read_points, write_mesh, write_points};
pub use rotation::rotation_angle_deg;
pub use sim3::{Sim3, umeyama};

pub use nalgebra::{Matrix2, Matrix3, Matrix4, Point3, Vector2, Vector3};
