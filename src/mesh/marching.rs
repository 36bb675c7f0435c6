//! Marching cubes at level 0 over a sampled distance grid, with tables generated from the cube's
//! faces at first use.
//!
//! Vertices sit at the interpolated zero crossing of each grid edge (not snapped to grid nodes
//! as in the public pipeline, which also smooths a binarised field first: that moves the surface
//! by up to half a cell). Each crossing edge yields one vertex shared by every triangle that
//! uses it, so the mesh is indexed and watertight wherever the surface does not leave the grid.
//! Ambiguous faces (two diagonal inside corners) separate the inside corners, the same choice
//! from both cubes that share the face. Triangles are oriented so that their normals point to
//! positive distance (free space).

use std::collections::HashMap;
use std::sync::OnceLock;

use glam::Vec3;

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

/// Marching cubes over samples `values` at the points `origin + step·(i, j, k)` of a
/// `shape = [nx, ny, nz]` lattice (x-major: `i·ny·nz + j·nz + k`). A sample is inside where its
/// value is below 0. `None` samples (unseen) count as outside at distance `outside`. An error
/// when `values` does not hold one sample per lattice point.
pub fn marching_cubes(
    values: &[Option<f32>],
    shape: [usize; 3],
    origin: Vec3,
    step: f32,
    outside: f32,
) -> Result<Mesh, LatticeError> {
    let [nx, ny, nz] = shape;
    let points = nx.checked_mul(ny).and_then(|n| n.checked_mul(nz));
    if points != Some(values.len()) {
        return Err(LatticeError { shape, samples: values.len() });
    }
    let value = |i: usize, j: usize, k: usize| values[(i * ny + j) * nz + k].unwrap_or(outside);
    let cube_edges = edges();
    let table = table();
    let mut mesh = Mesh::default();
    let mut vertex_of: HashMap<(usize, usize), u32> = HashMap::new();
    let mut vertex = |mesh: &mut Mesh, a: [usize; 3], b: [usize; 3]| -> u32 {
        let ia = (a[0] * ny + a[1]) * nz + a[2];
        let axis = (0..3).find(|&d| a[d] != b[d]).expect("an edge");
        *vertex_of.entry((ia, axis)).or_insert_with(|| {
            let (va, vb) = (value(a[0], a[1], a[2]), value(b[0], b[1], b[2]));
            let t = (va / (va - vb)).clamp(0.0, 1.0);
            let pa = origin + step * Vec3::new(a[0] as f32, a[1] as f32, a[2] as f32);
            let pb = origin + step * Vec3::new(b[0] as f32, b[1] as f32, b[2] as f32);
            mesh.positions.push(pa + (pb - pa) * t);
            (mesh.positions.len() - 1) as u32
        })
    };
    for i in 0..nx.saturating_sub(1) {
        for j in 0..ny.saturating_sub(1) {
            for k in 0..nz.saturating_sub(1) {
                let node = |c: usize| {
                    let [dx, dy, dz] = corner(c);
                    [i + dx, j + dy, k + dz]
                };
                let mut case = 0usize;
                for c in 0..8 {
                    let [a, b, d] = node(c);
                    if value(a, b, d) < 0.0 {
                        case |= 1 << c;
                    }
                }
                if case == 0 || case == 255 {
                    continue;
                }
                for cycle in &table[case] {
                    let ids: Vec<u32> = cycle
                        .iter()
                        .map(|&e| {
                            let (p, q) = cube_edges[e];
                            vertex(&mut mesh, node(p), node(q))
                        })
                        .collect();
                    for t in 1..ids.len() - 1 {
                        mesh.triangles.push([ids[0], ids[t + 1], ids[t]]);
                    }
                }
            }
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
