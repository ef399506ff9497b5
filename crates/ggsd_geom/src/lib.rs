//! `ggsd_geom`: the geometry core of ggsd (Geometry Guided Self-Distillation for open-vocabulary
//! 3D segmentation).
//!
//! Pure Rust, no Python: the bindings live in `py/` behind the `python` feature.
//!
//! Entry points:
//! * [`voxelize`], [`downsample`]: voxel hashing of (batched) point clouds.
//! * [`kernel_map`], [`transposed_kernel_map`], [`kernel_offsets`]: sparse-convolution maps.
//! * [`supervoxels`] (VCCS, indoor), [`ransac_plane`] + [`euclidean_clusters`] = [`outdoor_superpoints`]
//!   (outdoor): superpoints; [`estimate_normals`]: PCA normals.
//!
//! Conventions: points are `(N, 3)` row-major slices in metres; voxel coordinates are `(M, 4)`
//! row-major `i32` `[batch, x, y, z]`; row indices are `i64`. Errors are [`GeomError`], never
//! panics on user input. Parallelism goes through [`parallel`] (`GGSD_NUM_THREADS`).

pub mod error;
pub mod hash;
pub mod kernel_map;
mod memory;
pub mod parallel;
mod simd;
mod sort;
#[cfg(test)]
mod test_rng;
pub mod types;
pub mod voxel;

#[cfg(feature = "python")]
mod py;

// Cameras: projection with occlusion test, streaming fusion, mesh depth rendering.
pub mod camera;
pub mod fusion;
pub mod mesh;
pub mod point_blocks;
pub use camera::{
    project_points, project_visible_points, Camera, Depth, DepthTest, Projection, VisiblePoints,
};
pub use fusion::{
    view_weights, FeatureMap, Fused, FusedHalf, FusionAccumulator, Layout, Sampling, ViewWeighting,
};
pub use mesh::{DepthRender, MeshRaycaster, RayHits};
pub use point_blocks::PointBlocks;
pub use simd::f32_to_f16_bits;

pub use error::{GeomError, Result};
pub use kernel_map::{kernel_map, kernel_offsets, transposed_kernel_map, KernelMap};
pub use voxel::{downsample, voxelize, Voxelization};

// Superpoints: normals, VCCS (indoor), RANSAC plane + Euclidean clustering (outdoor).
pub mod cluster;
mod grid;
pub mod normals;
pub mod ransac;
pub mod vccs;

pub use cluster::{euclidean_clusters, outdoor_superpoints, OutdoorSuperpoints};
pub use normals::estimate_normals;
pub use ransac::{ransac_plane, PlaneFit};
pub use vccs::{supervoxels, Supervoxels, VccsParams};
