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
//! - host data: [`camera`], [`frame`], the [`Goal`] and the [`Workspace`];
//! - [`kernel`]: the contract of each compute kernel (problem, settings, solution, checks, the
//!   math both backends share) and the [`Backend`] trait;
//! - [`io`]: the file formats (npy, PNG, PLY, safetensors, JSON), read and written whole, with
//!   one error naming the file;
//! - [`scene`] (a scene's layout → frames) and [`output`] (results → pictures and arrays);
//! - the backends: [`cpu`] (the CPU twin of every shader) and [`gpu`] (wgpu);
//! - the façade: [`engine`] (a backend and the frame-free kernels) and [`field`] (one uploaded
//!   frame: queries, grids, tracking);
//! - capabilities built on it: [`association`], [`keypoints`], [`tracking`], [`mesh`],
//!   [`correspond`], [`plan`], [`semantic`] (point observations for policy learning), [`dinov2`]
//!   (descriptor maps from colour images);
//! - [`app`]: the end-to-end runs the command line and the bindings share.
//!
//! Without a hardware GPU the default backend is the CPU one, which on a few cores is faster
//! than a software adapter.
//!
//! ```no_run
//! use d3fields::{BackendChoice, Engine, Field, Outputs, Scene};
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
pub mod camera;
pub mod correspond;
pub mod cpu;
pub mod dinov2;
pub mod engine;
pub mod field;
pub mod frame;
mod goal;
pub mod gpu;
pub mod io;
pub mod kernel;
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

pub use camera::{Camera, GeometryError, Intrinsics};
pub use engine::{Engine, Rollouts};
pub use field::VoxelGrid;
pub use field::{Field, GRID_SLAB_POINTS};
pub use frame::{AttributeMap, DepthImage, Frame, FrameError, InstanceMask, MaskError, MaskInstance, View};
pub use goal::{Goal, GoalError};
pub use kernel::{
    AdapterPreference, Backend, BackendChoice, BackendKind, ErrorKind, FieldError, FieldOutput, FieldParams, FrameInfo,
    GpuError, Normalization, Outputs, ParseError, Projection, FAR,
};
pub use scene::{Scene, SceneError};
pub use workspace::{Workspace, DEFAULT_WORKSPACE};
