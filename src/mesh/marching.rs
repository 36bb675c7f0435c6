//! Marching cubes at level 0 over a sampled distance grid, with tables generated from the cube's
//! faces at first use.
//!
//! Vertices sit at the interpolated zero crossing of each grid edge (not snapped to grid nodes
//! as in the public pipeline, which also smooths a binarised field first: that moves the surface
//! by up to half a cell). Each crossing edge yields one vertex shared by every triangle that
//! uses it, so the mesh is indexed. By default a cube with an unseen corner gives no face
//! ([`Unseen::Skip`], SPEC §6): only observed surfaces are meshed, open where observation ends;
//! [`Unseen::Outside`] instead closes every surface behind itself (watertight wherever the
//! surface does not leave the grid).
//! Ambiguous faces (two diagonal inside corners) separate the inside corners, the same choice
//! from both cubes that share the face. Triangles are oriented so that their normals point to
//! positive distance (free space).

use std::collections::HashMap;
use std::sync::OnceLock;

use glam::Vec3;
use rayon::prelude::*;

/// An indexed triangle mesh.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Mesh {
    /// Vertex positions.
    pub positions: Vec<Vec3>,
    /// Unit vertex normals (area-weighted face normals), pointing into free space.
    pub normals: Vec<Vec3>,
    /// Triangles as vertex indices, counter-clockwise seen from free space.
    pub triangles: Vec<[u32; 3]>,
}

impl Mesh {
    /// Total area.
    pub fn area(&self) -> f32 {
        self.triangles.iter().map(|t| self.face_normal(t).length() * 0.5).sum()
    }

    /// Enclosed volume (divergence theorem; meaningful for closed meshes).
    pub fn volume(&self) -> f32 {
        self.triangles
            .iter()
            .map(|&[a, b, c]| {
                let (a, b, c) = (self.positions[a as usize], self.positions[b as usize], self.positions[c as usize]);
                a.dot(b.cross(c)) / 6.0
            })
            .sum::<f32>()
            .abs()
    }

    /// Twice the area times the unit normal of a triangle.
    pub fn face_normal(&self, &[a, b, c]: &[u32; 3]) -> Vec3 {
        let (a, b, c) = (self.positions[a as usize], self.positions[b as usize], self.positions[c as usize]);
        (b - a).cross(c - a)
    }

    /// Edges used by only one triangle (a closed mesh has none).
    pub fn boundary_edges(&self) -> usize {
        let mut count: HashMap<(u32, u32), i32> = HashMap::new();
        for t in &self.triangles {
            for k in 0..3 {
                let (a, b) = (t[k], t[(k + 1) % 3]);
                *count.entry((a.min(b), a.max(b))).or_default() += 1;
            }
        }
        count.values().filter(|&&c| c == 1).count()
    }
}

/// Corner `i` of the unit cube is `(i & 1, i >> 1 & 1, i >> 2 & 1)`.
fn corner(i: usize) -> [usize; 3] {
    [i & 1, (i >> 1) & 1, (i >> 2) & 1]
}

/// The 12 cube edges as corner pairs, the lower corner first.
fn edges() -> [(usize, usize); 12] {
    let mut e = [(0, 0); 12];
    let mut n = 0;
    for a in 0..8 {
        for axis in 0..3 {
            if a & (1 << axis) == 0 {
                e[n] = (a, a | (1 << axis));
                n += 1;
            }
        }
    }
    e
}

/// Per case (bit i set: corner i inside), the polygons as cycles of edge indices.
type Table = Vec<Vec<Vec<usize>>>;

fn table() -> &'static Table {
    static TABLE: OnceLock<Table> = OnceLock::new();
    TABLE.get_or_init(build_table)
}

/// Builds the case table by walking the cube's faces: on each face (corners in counter-clockwise
/// order seen from outside the cube) every run of inside corners is cut off by one directed
/// segment from the crossing where the walk leaves the run to the crossing where it entered.
/// Each crossing edge starts one segment and ends one, so the segments close into cycles.
fn build_table() -> Table {
    let edges = edges();
    let edge_of =
        |a: usize, b: usize| edges.iter().position(|&(p, q)| (p, q) == (a.min(b), a.max(b))).expect("cube edge");
    let mut faces = Vec::new();
    for axis in 0..3 {
        for side in 0..2 {
            let (u, v) = ((axis + 1) % 3, (axis + 2) % 3);
            let at = |du: usize, dv: usize| (side << axis) | (du << u) | (dv << v);
            let mut cycle = [at(0, 0), at(1, 0), at(1, 1), at(0, 1)];
            // Counter-clockwise around the outward normal.
            let p = |i: usize| Vec3::from(corner(i).map(|c| c as f32));
            let n = (p(cycle[1]) - p(cycle[0])).cross(p(cycle[2]) - p(cycle[1]));
            let outward = if side == 1 { 1.0 } else { -1.0 };
            if n[axis] * outward < 0.0 {
                cycle.reverse();
            }
            faces.push(cycle);
        }
    }
    (0..256)
        .map(|case| {
            let inside = |c: usize| case & (1 << c) != 0;
            let mut next: HashMap<usize, usize> = HashMap::new();
            for f in &faces {
                for k in 0..4 {
                    let (a, b) = (f[k], f[(k + 1) % 4]);
                    if inside(a) && !inside(b) {
                        // Leaves a run at edge (a, b); walk back to where the run was entered.
                        let mut j = (k + 3) % 4;
                        while inside(f[j]) {
                            j = (j + 3) % 4;
                        }
                        next.insert(edge_of(a, b), edge_of(f[j], f[(j + 1) % 4]));
                    }
                }
            }
            let mut cycles = Vec::new();
            let mut starts: Vec<usize> = next.keys().copied().collect();
            starts.sort_unstable();
            let mut used = [false; 12];
            for s in starts {
                if used[s] {
                    continue;
                }
                let mut cycle = vec![s];
                used[s] = true;
                let mut e = next[&s];
                while e != s {
                    used[e] = true;
                    cycle.push(e);
                    e = next[&e];
                }
                cycles.push(cycle);
            }
            cycles
        })
        .collect()
}

/// What a cube with an unseen corner (a `None` sample) gives.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Unseen {
    /// No face: only observed surfaces, as TSDF meshers mesh them (SPEC §6). The default.
    Skip,
    /// Unseen samples count as outside at this distance: every observed surface with nothing
    /// seen behind it closes about that far behind itself (a watertight mesh, with back walls
    /// no camera saw).
    Outside(f32),
}

/// Marching cubes over samples `values` at the points `origin + step·(i, j, k)` of a
/// `shape = [nx, ny, nz]` lattice (x-major: `i·ny·nz + j·nz + k`). A sample is inside where its
/// value is below 0; `unseen` says what a `None` sample (unseen) means. An error when `values`
/// does not hold one sample per lattice point.
///
/// Cubes are visited in parallel in slabs along x; vertices are then numbered in the order a
/// sequential visit meets them (the mesh does not depend on the thread count), each crossing
/// edge once through a dense index over the lattice's edges.
pub fn marching_cubes(
    values: &[Option<f32>],
    shape: [usize; 3],
    origin: Vec3,
    step: f32,
    unseen: Unseen,
) -> Result<Mesh, LatticeError> {
    let [nx, ny, nz] = shape;
    let points = nx.checked_mul(ny).and_then(|n| n.checked_mul(nz));
    if points != Some(values.len()) || values.len() >= (u32::MAX / 3) as usize {
        return Err(LatticeError { shape, samples: values.len() });
    }
    let (outside, skip) = match unseen {
        Unseen::Skip => (0.0, true),
        Unseen::Outside(d) => (d, false),
    };
    let index = |i: usize, j: usize, k: usize| (i * ny + j) * nz + k;
    let value = |n: usize| values[n].unwrap_or(outside);
    let cube_edges = edges();
    let table = table();
    // Per slab of x: polygons as cycles of lattice edges (node · 3 + axis), flattened, and
    // their lengths.
    let slabs: Vec<(Vec<u32>, Vec<u8>)> = (0..nx.saturating_sub(1))
        .into_par_iter()
        .map(|i| {
            let (mut keys, mut lengths) = (Vec::new(), Vec::new());
            for j in 0..ny.saturating_sub(1) {
                for k in 0..nz.saturating_sub(1) {
                    let node = |c: usize| {
                        let [dx, dy, dz] = corner(c);
                        index(i + dx, j + dy, k + dz)
                    };
                    let mut case = 0usize;
                    let mut complete = true;
                    for c in 0..8 {
                        match values[node(c)] {
                            Some(v) if v < 0.0 => case |= 1 << c,
                            Some(_) => {}
                            None => {
                                complete = false;
                                if outside < 0.0 {
                                    case |= 1 << c;
                                }
                            }
                        }
                    }
                    if case == 0 || case == 255 || (skip && !complete) {
                        continue;
                    }
                    for cycle in &table[case] {
                        for &e in cycle {
                            let (p, q) = cube_edges[e];
                            let axis = (p ^ q).trailing_zeros();
                            keys.push(node(p) as u32 * 3 + axis);
                        }
                        lengths.push(cycle.len() as u8);
                    }
                }
            }
            (keys, lengths)
        })
        .collect();
    let mut mesh = Mesh::default();
    let mut vertex_of = vec![u32::MAX; values.len() * 3];
    let node_point = |n: usize| {
        let (i, rest) = (n / (ny * nz), n % (ny * nz));
        origin + step * Vec3::new(i as f32, (rest / nz) as f32, (rest % nz) as f32)
    };
    let stride = [ny * nz, nz, 1];
    let mut ids: Vec<u32> = Vec::with_capacity(12);
    for (keys, lengths) in &slabs {
        let mut at = 0;
        for &len in lengths {
            ids.clear();
            for &key in &keys[at..at + len as usize] {
                let slot = &mut vertex_of[key as usize];
                if *slot == u32::MAX {
                    let (a, axis) = (key as usize / 3, key as usize % 3);
                    let b = a + stride[axis];
                    let (va, vb) = (value(a), value(b));
                    let t = (va / (va - vb)).clamp(0.0, 1.0);
                    let (pa, pb) = (node_point(a), node_point(b));
                    mesh.positions.push(pa + (pb - pa) * t);
                    *slot = (mesh.positions.len() - 1) as u32;
                }
                ids.push(*slot);
            }
            for t in 1..ids.len() - 1 {
                mesh.triangles.push([ids[0], ids[t + 1], ids[t]]);
            }
            at += len as usize;
        }
    }
    // Drop slivers whose vertices coincide (a sample exactly at 0 shared by several edges).
    mesh.triangles.retain(|t| t[0] != t[1] && t[1] != t[2] && t[0] != t[2]);
    let mut normals = vec![Vec3::ZERO; mesh.positions.len()];
    for t in &mesh.triangles {
        let n = mesh.face_normal(t);
        for &v in t {
            normals[v as usize] += n;
        }
    }
    mesh.normals = normals.into_iter().map(|n| n.normalize_or_zero()).collect();
    Ok(mesh)
}

/// A lattice whose sample count is not its shape's.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("marching cubes over a {shape:?} lattice needs one sample per point, got {samples}")]
pub struct LatticeError {
    /// The lattice shape.
    pub shape: [usize; 3],
    /// Samples given.
    pub samples: usize,
}
