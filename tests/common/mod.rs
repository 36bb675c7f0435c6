//! Shared test helpers: a seeded RNG, random scenes, the GPU backend (which must exist when
//! `D3F_REQUIRE_GPU=1`), and float comparisons that report what differed.
#![allow(dead_code, reason = "each test file uses its own subset of the helpers")]
#![allow(unreachable_pub, reason = "helpers shared by test crates, public within each")]

use d3fields::gpu::{AdapterPreference, GpuBackend};
use d3fields::{AttributeMap, Camera, DepthImage, Frame, InstanceMask, Intrinsics, MaskInstance, View};
use glam::{Vec2, Vec3};

/// SplitMix64: small, seedable, good enough for test data.
pub struct Rng(u64);

impl Rng {
    pub fn new(seed: u64) -> Self {
        Self(seed ^ 0x5DEE_CE66_D1CE_4E5B)
    }
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    /// Uniform in [0, 1).
    pub fn f32(&mut self) -> f32 {
        (self.next_u64() >> 40) as f32 / (1u64 << 24) as f32
    }
    pub fn range(&mut self, lo: f32, hi: f32) -> f32 {
        lo + (hi - lo) * self.f32()
    }
    pub fn below(&mut self, n: usize) -> usize {
        (self.next_u64() % n as u64) as usize
    }
    pub fn vec3(&mut self, lo: Vec3, hi: Vec3) -> Vec3 {
        Vec3::new(self.range(lo.x, hi.x), self.range(lo.y, hi.y), self.range(lo.z, hi.z))
    }
}

/// A fresh seed per run (printed, so a failure can be replayed with `D3F_SEED`).
pub fn seed(test: &str) -> u64 {
    let s = std::env::var("D3F_SEED").ok().and_then(|s| s.parse().ok()).unwrap_or_else(|| {
        std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_nanos() as u64).unwrap_or(1)
    });
    eprintln!("{test}: D3F_SEED={s}");
    s
}

pub const WORKSPACE_LO: Vec3 = Vec3::new(-0.3, -0.3, 0.0);
pub const WORKSPACE_HI: Vec3 = Vec3::new(0.3, 0.3, 0.2);

/// Shape of a random scene.
#[derive(Clone, Copy, Debug)]
pub struct SceneSpec {
    pub views: usize,
    pub width: u32,
    pub height: u32,
    /// Descriptor map (width, height) and channels; None for no descriptors.
    pub features: Option<(u32, u32, usize)>,
    pub masks: bool,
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
        .unwrap();
        let camera = Camera::look_at(eye, target, Vec3::Z, intr, spec.width, spec.height).unwrap();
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
    Frame::new(views).unwrap()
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

/// The GPU backend on whatever adapter exists. Fails the test when `D3F_REQUIRE_GPU=1` and none
/// exists; otherwise returns None so the test skips its GPU half, saying why.
pub fn gpu_backend() -> Option<GpuBackend> {
    match GpuBackend::new(AdapterPreference::from_env_or_default()) {
        Ok(b) => Some(b),
        Err(e) if std::env::var("D3F_REQUIRE_GPU").as_deref() == Ok("1") => {
            panic!("D3F_REQUIRE_GPU=1 but the GPU backend could not start: {e}")
        }
        Err(e) => {
            eprintln!("skipping the GPU half: {e} (set D3F_REQUIRE_GPU=1 to make this a failure)");
            None
        }
    }
}

/// Compares two float arrays elementwise with `|a − b| <= abs + rel·|b|`, skipping rows whose
/// flag in `skip` is set; panics with the worst offenders.
pub fn assert_close(what: &str, got: &[f32], want: &[f32], row: usize, skip: &[bool], abs: f32, rel: f32) {
    assert_eq!(got.len(), want.len(), "{what}: lengths differ");
    let mut bad = Vec::new();
    for (i, (&g, &w)) in got.iter().zip(want).enumerate() {
        if skip.get(i / row.max(1)).copied().unwrap_or(false) {
            continue;
        }
        let ok = (g - w).abs() <= abs + rel * w.abs();
        if !ok || g.is_nan() != w.is_nan() {
            bad.push((i, g, w));
        }
    }
    if !bad.is_empty() {
        let shown: Vec<String> = bad
            .iter()
            .take(8)
            .map(|(i, g, w)| format!("[point {} ch {}] got {g} want {w}", i / row, i % row))
            .collect();
        panic!(
            "{what}: {} of {} values differ beyond {abs} + {rel}·|want|: {}",
            bad.len(),
            got.len(),
            shown.join(", ")
        );
    }
}

/// The bundled scene.
pub fn bundled_scene() -> std::path::PathBuf {
    std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("data/tabletop")
}

/// A temporary folder removed on drop.
pub struct TempDir(pub std::path::PathBuf);

impl TempDir {
    pub fn new(name: &str) -> Self {
        let n = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap().as_nanos();
        let p = std::env::temp_dir().join(format!("d3fields-{name}-{}-{n}", std::process::id()));
        std::fs::create_dir_all(&p).unwrap();
        Self(p)
    }
    pub fn path(&self) -> &std::path::Path {
        &self.0
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// Copies frame 0 of the bundled scene (all layers, or only the public pipeline's four) to a
/// fresh folder.
pub fn copy_frame0(name: &str, extensions: bool) -> TempDir {
    let dst = TempDir::new(name);
    let src = bundled_scene();
    std::fs::copy(src.join("scene.json"), dst.path().join("scene.json")).unwrap();
    for i in 0..4 {
        let (s, d) = (src.join(format!("camera_{i}")), dst.path().join(format!("camera_{i}")));
        let mut files = vec!["camera_params.npy", "camera_extrinsics.npy", "color/0.png", "depth/0.png"];
        if extensions {
            files.extend(["features/0.npy", "masks/0.png", "masks/0.json"]);
        }
        for f in files {
            let target = d.join(f);
            std::fs::create_dir_all(target.parent().unwrap()).unwrap();
            std::fs::copy(s.join(f), &target).unwrap();
            let mut perm = std::fs::metadata(&target).unwrap().permissions();
            #[allow(clippy::permissions_set_readonly_false, reason = "test copies of read-only data must be editable")]
            perm.set_readonly(false);
            std::fs::set_permissions(&target, perm).unwrap();
        }
    }
    dst
}
