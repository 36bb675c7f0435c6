//! # d3fields
//!
//! A GPU compute engine for D³Fields: dynamic 3D descriptor fields for zero-shot
//! rearrangement. Several fixed RGB-D cameras watch a tabletop; each view brings a depth
//! image, a colour image, a 2D descriptor map (DINOv2-like, hundreds to a thousand channels)
//! and instance masks. The engine fuses them into a field that can be evaluated at any 3D point
//! or on a voxel grid: truncated distance to the surface, validity, fused descriptors, instance
//! probabilities and colour (SPEC §2).
//!
//! Fusion runs as WGSL compute shaders on wgpu ([`gpu`]); a CPU reference ([`cpu`]) implements
//! the same formulas, file for file, and tests hold the two equal. Without a hardware GPU the
//! default backend is the CPU one, which on a few cores is faster than a software adapter.
//!
//! Data flows one way: files ([`scene`]) → a [`Frame`] of views → uploaded to a backend
//! ([`Field::upload`]) → queried ([`Field::query`], [`Field::query_grid`]) → outputs
//! ([`FieldOutput`]) → files ([`output`]).
//!
//! ```no_run
//! use d3fields::{BackendChoice, Field, FieldParams, Outputs, Scene};
//! use glam::Vec3;
//!
//! let scene = Scene::open("data/tabletop")?;
//! let frame = scene.frame(0)?;
//! let mut field = Field::new(BackendChoice::Auto, FieldParams::default())?;
//! field.upload(&frame)?;
//! let out = field.query(&[Vec3::new(0.0, 0.0, 0.05)], Outputs::ALL)?;
//! println!("d = {:?}, valid = {:?}", out.dist, out.valid);
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

pub mod association;
pub mod camera;
pub mod correspond;
pub mod cpu;
pub mod demo;
pub mod field;
pub mod frame;
pub mod gpu;
pub mod keypoints;
pub mod mesh;
pub mod output;
pub mod plan;
pub mod rng;
pub mod scene;
pub mod sequence;
pub mod synthetic;
pub mod tracking;

pub use camera::{Camera, GeometryError, Intrinsics};
pub use field::{
    Backend, BackendChoice, Field, FieldError, FieldOutput, FieldParams, FrameInfo, Normalization, Outputs, Projection,
    VoxelGrid, FAR,
};
pub use frame::{AttributeMap, DepthImage, Frame, FrameError, InstanceMask, MaskInstance, View};
pub use gpu::GpuError;
pub use scene::{Goal, Scene, SceneError};
