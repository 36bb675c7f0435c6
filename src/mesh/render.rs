//! A small software rasteriser: a coloured mesh seen from a camera, with a z-buffer and
//! head-light shading, so a person can look at a result without a 3D viewer.

use glam::{Vec2, Vec3};

use super::Mesh;
use crate::camera::Camera;

/// An RGB8 image.
#[derive(Debug, Clone, PartialEq)]
pub struct Image {
    /// Width.
    pub width: u32,
    /// Height.
    pub height: u32,
    /// Row-major RGB.
    pub rgb: Vec<u8>,
}

impl Image {
    /// A uniform image.
    pub fn filled(width: u32, height: u32, color: [u8; 3]) -> Self {
        Self { width, height, rgb: color.repeat((width * height) as usize) }
    }

    /// Sets a pixel if it is inside.
    pub fn put(&mut self, x: i64, y: i64, c: [u8; 3]) {
        if x >= 0 && y >= 0 && (x as u32) < self.width && (y as u32) < self.height {
            let i = (y as usize * self.width as usize + x as usize) * 3;
            self.rgb[i..i + 3].copy_from_slice(&c);
        }
    }

    /// A straight line.
    pub fn line(&mut self, a: Vec2, b: Vec2, c: [u8; 3]) {
        let n = (b - a).abs().max_element().ceil().max(1.0) as usize;
        for s in 0..=n {
            let p = a + (b - a) * (s as f32 / n as f32);
            self.put(p.x.round() as i64, p.y.round() as i64, c);
        }
    }

    /// A filled disc.
    pub fn disc(&mut self, centre: Vec2, radius: f32, c: [u8; 3]) {
        let r = radius.ceil() as i64;
        for dy in -r..=r {
            for dx in -r..=r {
                if ((dx * dx + dy * dy) as f32) <= radius * radius {
                    self.put(centre.x.round() as i64 + dx, centre.y.round() as i64 + dy, c);
                }
            }
        }
    }
}

/// Renders `mesh` with per-vertex `colors` as seen by `camera`, over a dark background.
pub fn render_mesh(mesh: &Mesh, colors: &[[u8; 3]], camera: &Camera) -> Image {
    let (w, h) = (camera.width(), camera.height());
    let mut image = Image::filled(w, h, [24, 24, 28]);
    let mut depth = vec![f32::INFINITY; (w * h) as usize];
    let eye = camera.center();
    let projected: Vec<Option<(Vec2, f32)>> = mesh.positions.iter().map(|&p| camera.project(p)).collect();
    for t in &mesh.triangles {
        let [Some((a, za)), Some((b, zb)), Some((c, zc))] = t.map(|v| projected[v as usize]) else { continue };
        let area = (b - a).perp_dot(c - a);
        if area.abs() < 1e-12 {
            continue;
        }
        let lo = a.min(b).min(c).floor().max(Vec2::ZERO);
        let hi = a.max(b).max(c).ceil().min(Vec2::new(w as f32 - 1.0, h as f32 - 1.0));
        if lo.x > hi.x || lo.y > hi.y {
            continue;
        }
        let centroid =
            (mesh.positions[t[0] as usize] + mesh.positions[t[1] as usize] + mesh.positions[t[2] as usize]) / 3.0;
        let n = mesh.face_normal(t).normalize_or_zero();
        let shade = 0.35 + 0.65 * n.dot((eye - centroid).normalize_or_zero()).abs();
        let cols = t.map(|v| Vec3::from(colors[v as usize].map(|x| x as f32)));
        for y in lo.y as u32..=hi.y as u32 {
            for x in lo.x as u32..=hi.x as u32 {
                let p = Vec2::new(x as f32, y as f32);
                let wa = (b - p).perp_dot(c - p) / area;
                let wb = (c - p).perp_dot(a - p) / area;
                let wc = 1.0 - wa - wb;
                if wa < 0.0 || wb < 0.0 || wc < 0.0 {
                    continue;
                }
                let z = wa * za + wb * zb + wc * zc;
                let i = (y * w + x) as usize;
                if z < depth[i] {
                    depth[i] = z;
                    let col = (cols[0] * wa + cols[1] * wb + cols[2] * wc) * shade;
                    image.rgb[i * 3..i * 3 + 3].copy_from_slice(&col.to_array().map(|v| v.clamp(0.0, 255.0) as u8));
                }
            }
        }
    }
    image
}
