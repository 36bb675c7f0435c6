//! Synthetic scenes for tests and benchmarks: a small seeded RNG, random cameras looking into a
//! workspace, depth of a bumpy surface with holes and invalid readings, random descriptor maps,
//! and query points that cover the cases that matter (near surfaces, behind cameras, unseen,
//! close to image borders).
//!
//! [`tabletop`] renders a table with objects for tracking tests, benchmarks and soak runs.
//!
//! **May import:** host data (`camera`, `frame`, `rng`) and `kernel::common` (the map
//! convention) only.

pub mod tabletop;

use glam::{Vec2, Vec3};

use crate::camera::{Camera, Intrinsics};
use crate::frame::{AttributeMap, DepthImage, Frame, InstanceMask, MaskInstance, View};

use crate::rng::Rng;

/// Lower corner of the synthetic workspace.
pub const WORKSPACE_LO: Vec3 = Vec3::new(-0.3, -0.3, 0.0);
/// Upper corner of the synthetic workspace.
pub const WORKSPACE_HI: Vec3 = Vec3::new(0.3, 0.3, 0.2);

/// Shape of a random scene.
#[derive(Clone, Copy, Debug)]
pub struct SceneSpec {
    /// Number of cameras.
    pub views: usize,
    /// Image width.
    pub width: u32,
    /// Image height.
    pub height: u32,
    /// Descriptor map (width, height) and channels; None for no descriptors.
    pub features: Option<(u32, u32, usize)>,
    /// Whether views have instance masks.
    pub masks: bool,
    /// Whether views have colour.
    pub color: bool,
}

/// Random cameras on a sphere around the workspace looking at it; depth of a bumpy ground
/// surface with random holes, NaN and negative readings; random descriptor maps.
pub fn random_frame(rng: &mut Rng, spec: SceneSpec) -> Frame {
    let mut views = Vec::new();
    for _ in 0..spec.views {
        let az = rng.range(0.0, std::f32::consts::TAU);
        let el = rng.range(0.5, 1.2);
        let r = rng.range(0.6, 1.0);
        let eye = Vec3::new(r * el.cos() * az.cos(), r * el.cos() * az.sin(), r * el.sin());
        let target = rng.vec3(Vec3::new(-0.05, -0.05, 0.0), Vec3::new(0.05, 0.05, 0.05));
        let f = rng.range(0.8, 1.2) * spec.width as f32;
        let intr = Intrinsics::new([
            f as f64,
            f as f64 * rng.range(0.95, 1.05) as f64,
            spec.width as f64 / 2.0 - 0.5,
            spec.height as f64 / 2.0 - 0.5,
        ])
        .expect("positive focal length");
        let camera =
            Camera::look_at(eye, target, Vec3::Z, intr, spec.width, spec.height).expect("eye differs from target");
        let (w, h) = (spec.width as usize, spec.height as usize);
        let bump = (rng.range(5.0, 15.0), rng.range(5.0, 15.0), rng.range(0.0, 0.04));
        let mut depth = vec![0.0f32; w * h];
        for v in 0..h {
            for u in 0..w {
                // Intersect the pixel ray with the plane z = height(x, y), by two fixed-point steps.
                let uv = Vec2::new(u as f32, v as f32);
                let o = camera.center();
                let dir = camera.back_project(uv, 1.0) - o;
                let mut zc = 0.0f32;
                for _ in 0..3 {
                    let t = (zc - o.z) / dir.z;
                    let p = o + dir * t;
                    zc = bump.2 * (bump.0 * p.x).sin() * (bump.1 * p.y).cos();
                }
                let t = (zc - o.z) / dir.z;
                let roll = rng.f32();
                depth[v * w + u] = if t <= 0.0 || roll < 0.08 {
                    0.0
                } else if roll < 0.09 {
                    f32::NAN
                } else if roll < 0.10 {
                    -1.0
                } else {
                    t + rng.range(-0.002, 0.002)
                };
            }
        }
        let features = spec.features.map(|(fw, fh, c)| AttributeMap {
            width: fw,
            height: fh,
            channels: c,
            data: (0..fw as usize * fh as usize * c).map(|_| rng.range(-1.0, 1.0)).collect(),
        });
        let color = spec.color.then(|| AttributeMap {
            width: spec.width,
            height: spec.height,
            channels: 3,
            data: (0..w * h * 3).map(|_| rng.below(256) as f32 / 255.0).collect(),
        });
        let mask = spec.masks.then(|| InstanceMask {
            width: spec.width,
            height: spec.height,
            labels: (0..w * h)
                .map(|i| if (i / 7 + i / w / 5) % 4 == 0 { 0 } else { ((i / 11) % 3 + 1) as u8 })
                .collect(),
            instances: (1..=3).map(|id| MaskInstance { id, label: "thing".into(), confidence: 0.9 }).collect(),
        });
        views.push(View { camera, depth: DepthImage::new(spec.width, spec.height, depth), color, features, mask });
    }
    Frame::new(views).expect("consistent synthetic views")
}

/// Query points covering the cases that matter: random in and around the workspace, on and
/// near observed surfaces (within and beyond mu), behind cameras, far away (unseen), and
/// projecting close to image borders.
pub fn random_points(rng: &mut Rng, frame: &Frame, n: usize) -> Vec<Vec3> {
    let views = frame.views();
    (0..n)
        .map(|_| {
            let v = &views[rng.below(views.len())];
            let cam = &v.camera;
            match rng.below(10) {
                0..=1 => rng.vec3(WORKSPACE_LO - 0.1, WORKSPACE_HI + 0.1),
                2..=5 => {
                    // Near an observed surface point of some view.
                    let (u, vv) = (rng.below(cam.width() as usize), rng.below(cam.height() as usize));
                    let d = v.depth.data[vv * cam.width() as usize + u];
                    let d = if d > 0.0 { d } else { 0.8 };
                    let z = d + rng.range(-0.04, 0.04);
                    cam.back_project(Vec2::new(u as f32 + rng.range(-0.5, 0.5), vv as f32 + rng.range(-0.5, 0.5)), z)
                }
                6 => cam.center() + (cam.center() - Vec3::ZERO).normalize() * rng.range(0.01, 0.5), // behind
                7 => rng.vec3(Vec3::splat(5.0), Vec3::splat(9.0)),                                  // unseen
                _ => {
                    // Close to the image border (within a pixel of the edge).
                    let edge = rng.below(4);
                    let along = rng.range(0.0, 1.0);
                    let off = rng.range(-0.49, 0.9);
                    let (w, h) = (cam.width() as f32, cam.height() as f32);
                    let uv = match edge {
                        0 => Vec2::new(-off, along * h),
                        1 => Vec2::new(w - 1.0 + off, along * h),
                        2 => Vec2::new(along * w, -off),
                        _ => Vec2::new(along * w, h - 1.0 + off),
                    };
                    cam.back_project(uv, rng.range(0.4, 1.2))
                }
            }
        })
        .collect()
}
