//! Scalar and vector aliases shared by the geometry modules.
//!
//! Everything is `f32` (the precision of scans and of the network's inputs); `f64` appears only
//! inside algorithms that need it, with a comment saying why.

/// The real type of the core.
pub type Real = f32;
/// A point in metres.
pub type Point = parry3d::na::Point3<Real>;
/// A direction or displacement.
pub type Vector = parry3d::na::Vector3<Real>;
