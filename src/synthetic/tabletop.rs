//! A synthetic tabletop for tracking tests, benchmarks and soak runs: a table plane and boxes
//! and cylinders on it, seen by fixed cameras on a ring, rendered by ray casting into depth,
//! colour, instance masks and descriptor maps, for any object poses.
//!
//! The descriptors stand in for DINOv2 patch tokens as the bundled scene's do: per channel `c`,
//! a class embedding `e[class][c]` plus smooth functions of the point's coordinates in its
//! object's own frame, `sin(k_c · x_local + φ_c)`, averaged over 2 × 2 samples of the map cell's
//! patch (a ViT token pools its patch). Parts of same-class objects therefore correspond, and the
//! descriptors move with the object. The table's descriptors use world coordinates.

use glam::{Quat, Vec2, Vec3};
use rayon::prelude::*;

use crate::camera::{Camera, Intrinsics};
use crate::frame::{AttributeMap, DepthImage, Frame, InstanceMask, MaskInstance, View};
use crate::kernel::common::map_pixel;
use crate::rng::Rng;

/// An object's shape, resting on the table (z = 0) with its base centred on its pose.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Shape {
    /// A box of these half extents (z: half the height).
    Box {
        /// Half extents.
        half: Vec3,
    },
    /// An upright cylinder.
    Cylinder {
        /// Radius.
        radius: f32,
        /// Height.
        height: f32,
    },
}

/// One object of the table.
#[derive(Debug, Clone, PartialEq)]
pub struct TableObject {
    /// Its label (its class: objects of one label share the class embedding).
    pub label: String,
    /// Its shape.
    pub shape: Shape,
    /// Its colour, RGB in [0, 1].
    pub color: [f32; 3],
}

/// An object's pose on the table: base centre (x, y) and turn about +z.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct TablePose {
    /// Base centre on the table.
    pub xy: Vec2,
    /// Turn about +z, radians.
    pub yaw: f32,
}

impl TablePose {
    /// The world position of a point given in the object's frame.
    pub fn to_world(&self, local: Vec3) -> Vec3 {
        Quat::from_rotation_z(self.yaw) * local + self.xy.extend(0.0)
    }

    /// The object-frame position of a world point.
    pub fn to_local(&self, world: Vec3) -> Vec3 {
        Quat::from_rotation_z(-self.yaw) * (world - self.xy.extend(0.0))
    }
}

/// How to render a tabletop.
#[derive(Debug, Clone, PartialEq)]
pub struct TabletopSpec {
    /// Cameras on a ring around the table.
    pub cameras: usize,
    /// Image width and height.
    pub image: (u32, u32),
    /// Descriptor map width and height (cells).
    pub map: (u32, u32),
    /// Descriptor channels.
    pub channels: usize,
    /// The objects.
    pub objects: Vec<TableObject>,
    /// Seeds the class embeddings and the descriptor functions.
    pub seed: u64,
}

impl TabletopSpec {
    /// Four cameras, 640 × 360 images, 64 × 36 maps of `channels`, and four objects: two mugs
    /// (cylinders), a box and a block.
    pub fn four_objects(channels: usize) -> Self {
        let obj = |label: &str, shape, color| TableObject { label: label.into(), shape, color };
        Self {
            cameras: 4,
            image: (640, 360),
            map: (64, 36),
            channels,
            objects: vec![
                obj("mug", Shape::Cylinder { radius: 0.04, height: 0.09 }, [0.8, 0.2, 0.2]),
                obj("mug", Shape::Cylinder { radius: 0.04, height: 0.09 }, [0.2, 0.3, 0.8]),
                obj("box", Shape::Box { half: Vec3::new(0.05, 0.035, 0.04) }, [0.9, 0.7, 0.2]),
                obj("block", Shape::Box { half: Vec3::new(0.03, 0.03, 0.03) }, [0.2, 0.7, 0.3]),
            ],
            seed: 7,
        }
    }

    /// Poses that keep the four objects of [`Self::four_objects`] apart.
    pub fn four_poses() -> Vec<TablePose> {
        vec![
            TablePose { xy: Vec2::new(-0.12, -0.08), yaw: 0.3 },
            TablePose { xy: Vec2::new(0.12, -0.09), yaw: -0.5 },
            TablePose { xy: Vec2::new(0.02, 0.13), yaw: 0.2 },
            TablePose { xy: Vec2::new(-0.14, 0.12), yaw: 0.9 },
        ]
    }
}

/// A renderer of one tabletop: its cameras and descriptor functions.
#[derive(Debug, Clone)]
pub struct Tabletop {
    spec: TabletopSpec,
    cameras: Vec<Camera>,
    /// Per class (label), the class embedding.
    classes: Vec<(String, Vec<f32>)>,
    /// Per channel, the wave vector and phase of its smooth function.
    waves: Vec<(Vec3, f32)>,
}

/// Half the side of the square table (metres).
const TABLE_HALF: f32 = 0.4;
/// Weights of the class embedding and of the smooth functions in a descriptor.
const CLASS_WEIGHT: f32 = 0.6;
const WAVE_WEIGHT: f32 = 0.8;

impl Tabletop {
    /// The renderer for `spec` (cameras at 0.75 m from the table centre, 45° above it).
    pub fn new(spec: TabletopSpec) -> Self {
        let mut rng = Rng::new(spec.seed);
        let (w, h) = spec.image;
        let f = 0.73 * w as f32;
        let intr = Intrinsics::new([f as f64, f as f64, w as f64 / 2.0 - 0.5, h as f64 / 2.0 - 0.5])
            .unwrap_or_else(|_| unreachable!("a positive focal length"));
        let cameras = (0..spec.cameras)
            .map(|i| {
                let az = std::f32::consts::TAU * (i as f32 + 0.125) / spec.cameras.max(1) as f32;
                let eye = Vec3::new(0.53 * az.cos(), 0.53 * az.sin(), 0.53);
                Camera::look_at(eye, Vec3::new(0.0, 0.0, 0.03), Vec3::Z, intr, w, h)
                    .unwrap_or_else(|_| unreachable!("the eye is off the target"))
            })
            .collect();
        let c = spec.channels;
        let embedding = |rng: &mut Rng| -> Vec<f32> {
            let v: Vec<f32> = (0..c).map(|_| rng.normal()).collect();
            let n = v.iter().map(|x| x * x).sum::<f32>().sqrt().max(1e-6);
            v.into_iter().map(|x| x / n * (c as f32).sqrt() * 0.05).collect()
        };
        let mut classes: Vec<(String, Vec<f32>)> = vec![("table".into(), embedding(&mut rng))];
        for o in &spec.objects {
            if !classes.iter().any(|(l, _)| *l == o.label) {
                classes.push((o.label.clone(), embedding(&mut rng)));
            }
        }
        let waves = (0..c)
            .map(|_| {
                let dir = Vec3::new(rng.normal(), rng.normal(), rng.normal()).normalize_or_zero();
                (dir * rng.range(10.0, 80.0), rng.range(0.0, std::f32::consts::TAU))
            })
            .collect();
        Self { spec, cameras, classes, waves }
    }

    /// The spec.
    pub fn spec(&self) -> &TabletopSpec {
        &self.spec
    }

    /// The cameras.
    pub fn cameras(&self) -> &[Camera] {
        &self.cameras
    }

    /// The descriptor of a surface point: of object `object` at `local` (its frame), or of the
    /// table at world `local` (`None`).
    pub fn descriptor(&self, object: Option<usize>, local: Vec3, out: &mut [f32]) {
        let label = object.map_or("table", |o| self.spec.objects[o].label.as_str());
        let class = &self.classes.iter().find(|(l, _)| l == label).unwrap_or(&self.classes[0]).1;
        for ((o, e), (k, phase)) in out.iter_mut().zip(class).zip(&self.waves) {
            *o = CLASS_WEIGHT * e + WAVE_WEIGHT * 0.1 * (k.dot(local) + phase).sin();
        }
    }

    /// The first surface a ray from `origin` along `dir` meets: its distance along the ray and
    /// what it is (`Some(object)` or `None` for the table).
    fn cast(&self, poses: &[TablePose], origin: Vec3, dir: Vec3) -> Option<(f32, Option<usize>)> {
        let mut best: Option<(f32, Option<usize>)> = None;
        let mut consider = |t: f32, what: Option<usize>| {
            if t > 1e-4 && best.is_none_or(|(b, _)| t < b) {
                best = Some((t, what));
            }
        };
        if dir.z.abs() > 1e-9 {
            let t = -origin.z / dir.z;
            let p = origin + dir * t;
            if p.x.abs() <= TABLE_HALF && p.y.abs() <= TABLE_HALF {
                consider(t, None);
            }
        }
        for (i, (obj, pose)) in self.spec.objects.iter().zip(poses).enumerate() {
            let o = pose.to_local(origin);
            let d = Quat::from_rotation_z(-pose.yaw) * dir;
            if let Some(t) = match obj.shape {
                Shape::Box { half } => hit_box(o - Vec3::new(0.0, 0.0, half.z), d, half),
                Shape::Cylinder { radius, height } => hit_cylinder(o, d, radius, height),
            } {
                consider(t, Some(i));
            }
        }
        best
    }

    /// Renders the objects at `poses` (one per object): every camera's depth (camera z, metres),
    /// colour, instance mask (id = object index + 1, labelled) and descriptor map.
    pub fn render(&self, poses: &[TablePose]) -> Frame {
        let views = self.cameras.iter().map(|cam| self.render_view(cam, poses)).collect();
        Frame::new(views).unwrap_or_else(|_| unreachable!("views rendered to their cameras' sizes"))
    }

    fn render_view(&self, cam: &Camera, poses: &[TablePose]) -> View {
        let (w, h) = self.spec.image;
        let eye = cam.center();
        let light = Vec3::new(0.3, -0.2, 1.0).normalize();
        let rows: Vec<(Vec<f32>, Vec<f32>, Vec<u8>)> = (0..h)
            .into_par_iter()
            .map(|v| {
                let (mut depth, mut rgb, mut labels) =
                    (vec![0.0f32; w as usize], vec![0.0f32; 3 * w as usize], vec![0u8; w as usize]);
                for u in 0..w {
                    let dir = cam.back_project(Vec2::new(u as f32, v as f32), 1.0) - eye;
                    let Some((t, what)) = self.cast(poses, eye, dir) else { continue };
                    let p = eye + dir * t;
                    depth[u as usize] = cam.to_camera(p).z;
                    let (base, shade) = match what {
                        None => ([0.55, 0.5, 0.45], 1.0),
                        Some(o) => {
                            let n = self.normal(o, poses[o], p);
                            (self.spec.objects[o].color, 0.45 + 0.55 * n.dot(light).abs())
                        }
                    };
                    for k in 0..3 {
                        rgb[3 * u as usize + k] = (base[k] * shade).clamp(0.0, 1.0);
                    }
                    labels[u as usize] = what.map_or(0, |o| (o + 1).min(255) as u8);
                }
                (depth, rgb, labels)
            })
            .collect();
        let mut depth = Vec::with_capacity((w * h) as usize);
        let mut rgb = Vec::with_capacity((w * h * 3) as usize);
        let mut labels = Vec::with_capacity((w * h) as usize);
        for (d, c, l) in rows {
            depth.extend(d);
            rgb.extend(c);
            labels.extend(l);
        }
        let mut present = [false; 256];
        labels.iter().for_each(|&l| present[l as usize] = true);
        let instances = (1..=self.spec.objects.len().min(255))
            .filter(|&id| present[id])
            .map(|id| MaskInstance { id: id as u8, label: self.spec.objects[id - 1].label.clone(), confidence: 0.95 })
            .collect();
        View {
            camera: *cam,
            depth: DepthImage::new(w, h, depth),
            color: Some(AttributeMap { width: w, height: h, channels: 3, data: rgb.into() }),
            features: Some(self.render_features(cam, poses)),
            mask: Some(InstanceMask { width: w, height: h, labels, instances }),
        }
    }

    /// The descriptor map: per cell the mean descriptor of 2 × 2 samples of its patch.
    fn render_features(&self, cam: &Camera, poses: &[TablePose]) -> AttributeMap {
        let (mw, mh) = self.spec.map;
        let c = self.spec.channels;
        let eye = cam.center();
        let image = self.spec.image;
        let patch = Vec2::new(image.0 as f32 / mw as f32, image.1 as f32 / mh as f32) * 0.25;
        let data: Vec<f32> = (0..mw * mh)
            .into_par_iter()
            .flat_map_iter(|cell| {
                let centre = map_pixel(Vec2::new((cell % mw) as f32, (cell / mw) as f32), image, (mw, mh));
                let mut acc = vec![0.0f32; c];
                let mut one = vec![0.0f32; c];
                let mut hits = 0.0f32;
                for (sx, sy) in [(-1.0, -1.0), (1.0, -1.0), (-1.0, 1.0), (1.0, 1.0)] {
                    let uv = centre + patch * Vec2::new(sx, sy);
                    let dir = cam.back_project(uv, 1.0) - eye;
                    if let Some((t, what)) = self.cast(poses, eye, dir) {
                        let p = eye + dir * t;
                        let local = what.map_or(p, |o| poses[o].to_local(p));
                        self.descriptor(what, local, &mut one);
                        acc.iter_mut().zip(&one).for_each(|(a, b)| *a += b);
                        hits += 1.0;
                    }
                }
                if hits > 0.0 {
                    acc.iter_mut().for_each(|a| *a /= hits);
                }
                acc.into_iter()
            })
            .collect();
        AttributeMap::new(mw, mh, c, data)
    }

    /// The outward normal of object `o` at the surface point `p`.
    fn normal(&self, o: usize, pose: TablePose, p: Vec3) -> Vec3 {
        let l = pose.to_local(p);
        let n = match self.spec.objects[o].shape {
            Shape::Box { half } => {
                let q = (l - Vec3::new(0.0, 0.0, half.z)) / half;
                let a = q.abs();
                if a.x >= a.y && a.x >= a.z {
                    Vec3::X * q.x.signum()
                } else if a.y >= a.z {
                    Vec3::Y * q.y.signum()
                } else {
                    Vec3::Z * q.z.signum()
                }
            }
            Shape::Cylinder { radius, height } => {
                let side = Vec2::new(l.x, l.y).length();
                if (l.z - height).abs() < 1e-4 || (side < radius * 0.999 && l.z > height * 0.5) {
                    Vec3::Z
                } else {
                    Vec3::new(l.x, l.y, 0.0).normalize_or_zero()
                }
            }
        };
        Quat::from_rotation_z(pose.yaw) * n
    }
}

/// Ray (origin `o`, direction `d`) against the axis-aligned box `[-half, half]`: the entry
/// distance, if it hits from outside.
fn hit_box(o: Vec3, d: Vec3, half: Vec3) -> Option<f32> {
    let (mut t0, mut t1) = (f32::NEG_INFINITY, f32::INFINITY);
    for k in 0..3 {
        if d[k].abs() < 1e-12 {
            if o[k].abs() > half[k] {
                return None;
            }
            continue;
        }
        let (a, b) = ((-half[k] - o[k]) / d[k], (half[k] - o[k]) / d[k]);
        t0 = t0.max(a.min(b));
        t1 = t1.min(a.max(b));
    }
    (t0 <= t1 && t0 > 0.0).then_some(t0)
}

/// Ray against the upright cylinder of `radius` from z = 0 to `height` (side and top).
fn hit_cylinder(o: Vec3, d: Vec3, radius: f32, height: f32) -> Option<f32> {
    let mut best: Option<f32> = None;
    let (a, b, c) = (d.x * d.x + d.y * d.y, 2.0 * (o.x * d.x + o.y * d.y), o.x * o.x + o.y * o.y - radius * radius);
    if a > 1e-12 {
        let disc = b * b - 4.0 * a * c;
        if disc >= 0.0 {
            let t = (-b - disc.sqrt()) / (2.0 * a);
            let z = o.z + t * d.z;
            if t > 0.0 && (0.0..=height).contains(&z) {
                best = Some(t);
            }
        }
    }
    if d.z.abs() > 1e-12 {
        let t = (height - o.z) / d.z;
        let p = o + d * t;
        if t > 0.0 && p.x * p.x + p.y * p.y <= radius * radius && best.is_none_or(|b| t < b) {
            best = Some(t);
        }
    }
    best
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rays_hit_boxes_and_cylinders_where_expected() {
        assert_eq!(hit_box(Vec3::new(0.0, 0.0, 1.0), Vec3::NEG_Z, Vec3::splat(0.5)), Some(0.5));
        assert_eq!(hit_box(Vec3::new(2.0, 0.0, 1.0), Vec3::NEG_Z, Vec3::splat(0.5)), None);
        let t = hit_cylinder(Vec3::new(1.0, 0.0, 0.5), Vec3::NEG_X, 0.25, 1.0).unwrap();
        assert!((t - 0.75).abs() < 1e-6);
        let t = hit_cylinder(Vec3::new(0.0, 0.0, 2.0), Vec3::NEG_Z, 0.25, 1.0).unwrap();
        assert!((t - 1.0).abs() < 1e-6);
    }

    #[test]
    fn a_render_shows_every_object_in_every_camera() {
        let spec = TabletopSpec { image: (160, 90), map: (16, 9), ..TabletopSpec::four_objects(8) };
        let table = Tabletop::new(spec);
        let frame = table.render(&TabletopSpec::four_poses());
        assert_eq!(frame.views().len(), 4);
        for v in frame.views() {
            assert_eq!(v.mask.as_ref().unwrap().instances.len(), 4, "all four objects seen");
            assert!(v.depth.data.iter().filter(|&&d| d > 0.0).count() > 160 * 90 / 2);
        }
    }
}
