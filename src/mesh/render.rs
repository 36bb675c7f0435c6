//! A small software rasteriser: a coloured mesh seen from a camera, with a z-buffer and
//! head-light shading, so a person can look at a result without a 3D viewer.

use glam::{Vec2, Vec3};

use super::Mesh;
use crate::camera::Camera;
use crate::output::Image;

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
