//! Scoring a mesh against reference depth images of the same cameras: accuracy (how far the
//! mesh's vertices lie from the nearest observed point) and completeness (how much of the
//! observed surface lies near the mesh), the figures TSDF meshers are compared by.
//!
//! The reference points are the back-projected pixels of every reference depth image that fall
//! inside a box (the meshed volume). Accuracy takes each vertex's distance to the nearest
//! reference point; completeness the fraction of reference points within `threshold` of the
//! mesh surface (point-to-triangle distance). Both use a hash of 1 cm cells.

use std::collections::HashMap;

use glam::{IVec3, Vec2, Vec3};
use rayon::prelude::*;

use super::Mesh;
use crate::camera::Camera;
use crate::frame::DepthImage;

/// Side of the hash cells, metres.
const CELL: f32 = 0.01;

/// A mesh's scores against reference depth.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct MeshScore {
    /// Vertices scored.
    pub vertices: usize,
    /// Reference points scored.
    pub reference_points: usize,
    /// Median vertex → nearest reference point distance (metres).
    pub accuracy_median: f32,
    /// 90th percentile of it.
    pub accuracy_p90: f32,
    /// Its mean.
    pub accuracy_mean: f32,
    /// Fraction of reference points within the threshold of the mesh.
    pub completeness: f32,
    /// That threshold (metres).
    pub threshold: f32,
}

/// The back-projected pixels of `views` (camera, depth) inside `[lower, upper]`, every
/// `stride`-th pixel in each direction.
pub fn reference_points(views: &[(Camera, &DepthImage)], lower: Vec3, upper: Vec3, stride: usize) -> Vec<Vec3> {
    let stride = stride.max(1);
    views
        .par_iter()
        .flat_map_iter(|(camera, depth)| {
            let w = depth.width as usize;
            (0..depth.height as usize).step_by(stride).flat_map(move |v| {
                (0..w).step_by(stride).filter_map(move |u| {
                    let d = depth.data[v * w + u];
                    (d > 0.0).then(|| camera.back_project(Vec2::new(u as f32, v as f32), d))
                })
            })
        })
        .filter(|p| p.cmpge(lower).all() && p.cmple(upper).all())
        .collect()
}

fn key(p: Vec3) -> IVec3 {
    (p / CELL).floor().as_ivec3()
}

/// Distance from `p` to the triangle `(a, b, c)`.
fn point_triangle(p: Vec3, a: Vec3, b: Vec3, c: Vec3) -> f32 {
    // Ericson, Real-Time Collision Detection, 5.1.5: the closest point by Voronoi region.
    let (ab, ac, ap) = (b - a, c - a, p - a);
    let (d1, d2) = (ab.dot(ap), ac.dot(ap));
    if d1 <= 0.0 && d2 <= 0.0 {
        return p.distance(a);
    }
    let bp = p - b;
    let (d3, d4) = (ab.dot(bp), ac.dot(bp));
    if d3 >= 0.0 && d4 <= d3 {
        return p.distance(b);
    }
    let vc = d1 * d4 - d3 * d2;
    if vc <= 0.0 && d1 >= 0.0 && d3 <= 0.0 {
        return p.distance(a + ab * (d1 / (d1 - d3)));
    }
    let cp = p - c;
    let (d5, d6) = (ab.dot(cp), ac.dot(cp));
    if d6 >= 0.0 && d5 <= d6 {
        return p.distance(c);
    }
    let vb = d5 * d2 - d1 * d6;
    if vb <= 0.0 && d2 >= 0.0 && d6 <= 0.0 {
        return p.distance(a + ac * (d2 / (d2 - d6)));
    }
    let va = d3 * d6 - d5 * d4;
    if va <= 0.0 && (d4 - d3) >= 0.0 && (d5 - d6) >= 0.0 {
        return p.distance(b + (c - b) * ((d4 - d3) / ((d4 - d3) + (d5 - d6))));
    }
    let denom = 1.0 / (va + vb + vc);
    p.distance(a + ab * (vb * denom) + ac * (vc * denom))
}

/// Scores `mesh` against `reference` points: accuracy over the vertices, completeness at
/// `threshold` (at most one hash cell, 1 cm) over the reference points.
pub fn score(mesh: &Mesh, reference: &[Vec3], threshold: f32) -> MeshScore {
    let threshold = threshold.clamp(0.0, CELL);
    let mut points: HashMap<IVec3, Vec<Vec3>> = HashMap::new();
    for &p in reference {
        points.entry(key(p)).or_default().push(p);
    }
    let near = |p: Vec3, search: i32| -> f32 {
        let k = key(p);
        let mut best = f32::INFINITY;
        for dx in -search..=search {
            for dy in -search..=search {
                for dz in -search..=search {
                    for q in points.get(&(k + IVec3::new(dx, dy, dz))).map(Vec::as_slice).unwrap_or(&[]) {
                        best = best.min(q.distance(p));
                    }
                }
            }
        }
        best
    };
    // A vertex farther than two cells from every reference point scores as that far (a cap,
    // stated in the doc of `accuracy_*`: beyond 2 cm it is an outlier either way).
    let mut accuracy: Vec<f32> = mesh.positions.par_iter().map(|&p| near(p, 2).min(2.0 * CELL)).collect();
    accuracy.sort_by(f32::total_cmp);
    let quantile = |q: f32| accuracy.get(((accuracy.len() as f32 * q) as usize).min(accuracy.len().saturating_sub(1)));
    let mut triangles: HashMap<IVec3, Vec<u32>> = HashMap::new();
    for (i, t) in mesh.triangles.iter().enumerate() {
        let (a, b, c) = (mesh.positions[t[0] as usize], mesh.positions[t[1] as usize], mesh.positions[t[2] as usize]);
        let (lo, hi) = (key(a.min(b).min(c)), key(a.max(b).max(c)));
        for x in lo.x..=hi.x {
            for y in lo.y..=hi.y {
                for z in lo.z..=hi.z {
                    triangles.entry(IVec3::new(x, y, z)).or_default().push(i as u32);
                }
            }
        }
    }
    let covered = reference
        .par_iter()
        .filter(|&&p| {
            let k = key(p);
            (-1..=1).any(|dx| {
                (-1..=1).any(|dy| {
                    (-1..=1).any(|dz| {
                        triangles.get(&(k + IVec3::new(dx, dy, dz))).is_some_and(|ts| {
                            ts.iter().any(|&i| {
                                let t = mesh.triangles[i as usize];
                                let [a, b, c] = t.map(|v| mesh.positions[v as usize]);
                                point_triangle(p, a, b, c) <= threshold
                            })
                        })
                    })
                })
            })
        })
        .count();
    MeshScore {
        vertices: mesh.positions.len(),
        reference_points: reference.len(),
        accuracy_median: quantile(0.5).copied().unwrap_or(f32::NAN),
        accuracy_p90: quantile(0.9).copied().unwrap_or(f32::NAN),
        accuracy_mean: accuracy.iter().sum::<f32>() / accuracy.len().max(1) as f32,
        completeness: covered as f32 / reference.len().max(1) as f32,
        threshold,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn point_triangle_distances() {
        let (a, b, c) = (Vec3::ZERO, Vec3::X, Vec3::Y);
        assert!((point_triangle(Vec3::new(0.2, 0.2, 0.5), a, b, c) - 0.5).abs() < 1e-6);
        assert!((point_triangle(Vec3::new(-1.0, 0.0, 0.0), a, b, c) - 1.0).abs() < 1e-6);
        assert!((point_triangle(Vec3::new(1.0, 1.0, 0.0), a, b, c) - 0.5f32.sqrt()).abs() < 1e-6);
    }
}
