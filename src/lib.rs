//! # d3fields
//!
//! A GPU compute engine for D³Fields: dynamic 3D descriptor fields for zero-shot
//! rearrangement. Several fixed RGB-D cameras watch a tabletop; each view brings a depth
//! image, a colour image, a 2D descriptor map (DINOv2-like, hundreds to a thousand channels)
//! and instance masks. The engine fuses them into a field that can be evaluated at any 3D point
//! or on a voxel grid: truncated distance to the surface, validity, fused descriptors, instance
//! probabilities and colour (SPEC §2).
//!
//! The layers, bottom to top (each imports only those below it):
//! - host data: `camera`, `frame`, the [`Goal`] and the [`Workspace`];
//! - `kernel` (crate-private, like `cpu`: what users need of them is re-exported once where it
//!   is used; the `internals` feature opens the rest to this crate's parity tests): the contract of each compute kernel (problem, settings, solution, checks, the
//!   math both backends share) and the `Backend` trait;
//! - [`io`]: the file formats (npy, PNG, PLY, safetensors, JSON), read and written whole, with
//!   one error naming the file;
//! - [`scene`] (a scene's layout → frames) and [`output`] (results → pictures and arrays);
//! - the backends: `cpu` (the CPU twin of every shader) and [`gpu`] (wgpu: the
//!   backend, its options and adapters, device-resident queries);
//! - the façade, at this crate's root: [`Engine`] (a backend and the frame-free kernels) and
//!   [`Field`] (one uploaded frame: queries, grids, tracking), with their settings and results;
//! - capabilities built on it: [`association`], [`keypoints`], [`tracking`], [`mesh`],
//!   [`correspond`], [`plan`], [`semantic`] (point observations for policy learning), [`dinov2`]
//!   (descriptor maps from colour images);
//! - [`app`]: the end-to-end runs the command line and the bindings share.
//!
//! Without a hardware GPU the default backend is the CPU one, which on a few cores is faster
//! than a software adapter.
//!
//! ```no_run
//! use d3fields::scene::Scene;
//! use d3fields::{BackendChoice, Engine, Field, Outputs};
//! use glam::Vec3;
//!
//! let scene = Scene::open("data/tabletop")?;
//! let frame = scene.frame(0)?;
//! let engine = Engine::new(BackendChoice::Auto)?;
//! let field = Field::fuse(&engine, &frame, scene.field_params())?;
//! let out = field.query(&[Vec3::new(0.0, 0.0, 0.05)], Outputs::ALL)?;
//! println!("d = {:?}, valid = {:?}", out.dist, out.valid);
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

pub mod app;
pub mod association;
mod camera;
pub mod correspond;
// The kernel contracts and the CPU twins are internals: what a user needs of them is
// re-exported once where it is used (here, `tracking`, `plan`, `rearrange`, `gpu`); `internals`
// opens the rest to this crate's own parity tests and benches.
mod cpu;
pub mod dinov2;
mod engine;
mod field;
mod frame;
mod goal;
pub mod gpu;
#[cfg(feature = "internals")]
pub mod internals;
pub mod io;
mod kernel;
pub mod keypoints;
pub mod mesh;
pub mod output;
pub mod plan;
pub mod rearrange;
pub mod rng;
pub mod scene;
pub mod semantic;
pub mod synthetic;
pub mod tracking;
mod workspace;

/// The README's Rust example, compiled and run by `cargo test` so it stays true.
#[doc = include_str!("../README.md")]
#[cfg(doctest)]
pub struct ReadmeDoctest;

/// This crate's version (recorded in the dataset job's manifests).
pub const VERSION: &str = env!("CARGO_PKG_VERSION");

/// The wgpu this crate is built on (devices and buffers shared with it must come from this one).
pub use wgpu;

pub use camera::{Camera, GeometryError, Intrinsics, MIN_DEPTH, RIGIDITY_TOLERANCE};
pub use engine::{
    device_report, DeviceObjects, DeviceReport, Engine, FpsError, GpuSummary, Rollouts, Vit, VitBatch, VitBlock,
    VitPrecision, VitShape, VitTimings, VitWeights,
};
pub use field::grid::VoxelGrid;
pub use field::{
    depth_reach, BatchesOf, DescriptorSource, Field, FrameStorage, Layers, OutputSlices, QueryTimings, Upload,
    UploadTimings, DEFAULT_MU, EPS, GRID_SLAB_POINTS,
};
pub use frame::{AttributeMap, DepthImage, Frame, FrameError, InstanceMask, MaskError, MaskInstance, Shared, View};
pub use goal::{Goal, GoalError};
pub use kernel::error::{ErrorKind, FieldError, GpuError, ParseError};
pub use kernel::fuse::{FieldOutput, FieldParams, FrameInfo, Normalization, Outputs, FAR};
pub use kernel::project_maps::Projection;
pub use kernel::vit::PATCH_VALUES;
pub use kernel::{AdapterPreference, BackendChoice, BackendKind};
pub use workspace::{Workspace, DEFAULT_WORKSPACE};
