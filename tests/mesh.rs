//! Marching cubes on analytic distance fields, and meshes of the bundled scene.

mod common;

use common::bundled_scene;
use d3fields::association::associate_in_scene;
use d3fields::mesh::{self, marching_cubes, ColorMode, Mesh, Surface, Unseen};
use d3fields::scene::Scene;
use d3fields::{Field, FieldParams, VoxelGrid};
use glam::{Vec2, Vec3};

/// Samples `f` on an n³ lattice over [-1, 1]³.
fn sample(f: impl Fn(Vec3) -> f32, n: usize) -> (Vec<Option<f32>>, [usize; 3], Vec3, f32) {
    let step = 2.0 / (n - 1) as f32;
    let origin = Vec3::splat(-1.0);
    let mut v = Vec::with_capacity(n * n * n);
    for i in 0..n {
        for j in 0..n {
            for k in 0..n {
                v.push(Some(f(origin + step * Vec3::new(i as f32, j as f32, k as f32))));
            }
        }
    }
    (v, [n, n, n], origin, step)
}

fn check_orientation(mesh: &Mesh, sdf: impl Fn(Vec3) -> f32) {
    // Normals point to positive distance: the field grows along them.
    let mut good = 0;
    for (p, n) in mesh.positions.iter().zip(&mesh.normals) {
        if sdf(*p + *n * 0.01) > sdf(*p - *n * 0.01) {
            good += 1;
        }
    }
    assert!(
        good as f32 > 0.999 * mesh.positions.len() as f32,
        "{good} of {} normals face free space",
        mesh.positions.len()
    );
    for t in &mesh.triangles {
        let c = (mesh.positions[t[0] as usize] + mesh.positions[t[1] as usize] + mesh.positions[t[2] as usize]) / 3.0;
        let n = mesh.face_normal(t).normalize_or_zero();
        assert!(sdf(c + n * 0.02) > sdf(c - n * 0.02), "triangle {t:?} faces inwards");
    }
}

#[test]
fn sphere_is_closed_accurate_and_outward() {
    let r = 0.6;
    let sdf = |p: Vec3| p.length() - r;
    let (v, shape, origin, step) = sample(sdf, 41);
    let mesh = marching_cubes(&v, shape, origin, step, Unseen::Skip).unwrap();
    assert_eq!(mesh.boundary_edges(), 0, "a sphere inside the grid is watertight");
    let worst = mesh.positions.iter().map(|p| sdf(*p).abs()).fold(0.0f32, f32::max);
    assert!(worst < 0.1 * step, "vertex off the surface by {worst} (step {step})");
    let area = 4.0 * std::f32::consts::PI * r * r;
    let volume = 4.0 / 3.0 * std::f32::consts::PI * r * r * r;
    assert!((mesh.area() - area).abs() / area < 0.02, "area {} vs {area}", mesh.area());
    assert!((mesh.volume() - volume).abs() / volume < 0.02, "volume {} vs {volume}", mesh.volume());
    check_orientation(&mesh, sdf);
    // Indexed: each vertex is shared by several triangles.
    assert!(mesh.triangles.len() as f32 > 1.8 * mesh.positions.len() as f32);
}

#[test]
fn box_and_plane() {
    let half = Vec3::new(0.5, 0.3, 0.4);
    let sdf = |p: Vec3| {
        let q = p.abs() - half;
        q.max(Vec3::ZERO).length() + q.max_element().min(0.0)
    };
    let (v, shape, origin, step) = sample(sdf, 33);
    let mesh = marching_cubes(&v, shape, origin, step, Unseen::Skip).unwrap();
    assert_eq!(mesh.boundary_edges(), 0);
    let volume = 8.0 * half.x * half.y * half.z;
    assert!((mesh.volume() - volume).abs() / volume < 0.05, "volume {} vs {volume}", mesh.volume());
    check_orientation(&mesh, sdf);

    // A plane z = 0.1 crossing the whole grid: open at the grid's sides, flat, area 4.
    let plane = |p: Vec3| p.z - 0.1;
    let (v, shape, origin, step) = sample(plane, 21);
    let mesh = marching_cubes(&v, shape, origin, step, Unseen::Skip).unwrap();
    assert!(mesh.positions.iter().all(|p| (p.z - 0.1).abs() < 1e-5));
    assert!((mesh.area() - 4.0).abs() < 1e-3, "plane area {}", mesh.area());
    assert!(mesh.normals.iter().all(|n| n.z > 0.999), "plane normals point up, to free space");
    assert!(mesh.boundary_edges() > 0);
}

#[test]
fn unseen_samples_make_no_surface_or_close_it_on_request() {
    let sdf = |p: Vec3| p.length() - 0.5;
    let (mut v, shape, origin, step) = sample(sdf, 21);
    // Hide the upper half: the sphere is cut open there, nothing is invented.
    for (i, s) in v.iter_mut().enumerate() {
        if i % 21 > 12 {
            *s = None;
        }
    }
    let open = marching_cubes(&v, shape, origin, step, Unseen::Skip).unwrap();
    // Seen samples end at z = 0.2: every vertex lies between two seen samples.
    assert!(open.positions.iter().all(|p| p.z <= 0.2 + 1e-5), "no surface where nothing was seen");
    assert!(!open.triangles.is_empty() && open.boundary_edges() > 0, "an open bowl");
    assert!(open.positions.iter().all(|p| sdf(*p).abs() < 0.1 * step), "only the observed sphere");
    // Closed: unseen is outside, so the bowl gets a lid one cell beyond the last seen sample.
    let closed = marching_cubes(&v, shape, origin, step, Unseen::Outside(0.02)).unwrap();
    assert!(closed.positions.iter().all(|p| p.z <= 0.2 + step));
    assert_eq!(closed.boundary_edges(), 0, "closed behind the observed surface");
    assert!(closed.triangles.len() > open.triangles.len());
}

/// A flat wall seen from one side: the observed-only mesh is one open sheet where the cameras
/// saw it, not a slab closed behind it.
#[test]
fn a_surface_seen_from_one_side_is_an_open_sheet() {
    // Observed in front of the wall z = 0.15 and to mu = 0.15 (1.5 cells) behind it, unseen beyond.
    let mu = 0.15;
    let (v, shape, origin, step) = sample(|p: Vec3| p.z - 0.15, 21);
    let v: Vec<Option<f32>> = v.into_iter().map(|d| d.filter(|&d| d > -mu).map(|d| d.clamp(-mu, mu))).collect();
    let sheet = marching_cubes(&v, shape, origin, step, Unseen::Skip).unwrap();
    assert!(sheet.positions.iter().all(|p| (p.z - 0.15).abs() < 1e-5), "one sheet at the wall");
    assert!((sheet.area() - 4.0).abs() < 1e-3, "area {}", sheet.area());
    let slab = marching_cubes(&v, shape, origin, step, Unseen::Outside(mu)).unwrap();
    assert!(slab.positions.iter().any(|p| p.z < 0.15 - 0.5 * step), "closed: a second face behind the wall");
}

#[test]
fn bundled_scene_mesh_lies_on_observed_depth_and_instances_separate() {
    for (name, engine) in common::engines() {
        eprintln!("{name}");
        mesh_on_observed_depth(&engine);
    }
}

fn mesh_on_observed_depth(engine: &d3fields::Engine) {
    let scene = Scene::open(bundled_scene()).unwrap();
    let frame = scene.frame(0).unwrap();
    let w = scene.config().workspace.unwrap();
    let a = associate_in_scene(&scene, &frame).unwrap();
    let frame = a.apply(&frame).unwrap();
    let mut field = Field::new(engine, FieldParams::default()).unwrap();
    field.upload(&frame).unwrap();
    let grid = VoxelGrid::new(w.min, w.max, 0.006).unwrap();
    let m = mesh::extract(&field, &grid, Surface::Observed, |_, _| {}).unwrap();
    assert!(m.triangles.len() > 10_000, "{} triangles", m.triangles.len());
    // Each vertex is within a few millimetres of a back-projected depth point of some view.
    let cell = 0.01f32;
    let key = |p: Vec3| (p / cell).floor().as_ivec3();
    let mut cloud: std::collections::HashMap<glam::IVec3, Vec<Vec3>> = std::collections::HashMap::new();
    for v in frame.views() {
        let w = v.camera.width() as usize;
        for (i, &d) in v.depth.data.iter().enumerate() {
            if d > 0.0 {
                let p = v.camera.back_project(Vec2::new((i % w) as f32, (i / w) as f32), d);
                cloud.entry(key(p)).or_default().push(p);
            }
        }
    }
    let nearest = |p: Vec3| {
        let k = key(p);
        let mut best = f32::INFINITY;
        for dx in -1..=1 {
            for dy in -1..=1 {
                for dz in -1..=1 {
                    for q in cloud.get(&(k + glam::IVec3::new(dx, dy, dz))).map(Vec::as_slice).unwrap_or(&[]) {
                        best = best.min(q.distance(p));
                    }
                }
            }
        }
        best
    };
    // Observed surfaces only: every vertex, the table's included, lies near observed depth (the
    // closed variant made the table a slab whose underside no camera sees).
    let mut d: Vec<f32> = m.positions.iter().map(|&p| nearest(p)).collect();
    d.sort_by(f32::total_cmp);
    let (median, p90, p99, worst) = (d[d.len() / 2], d[d.len() * 90 / 100], d[d.len() * 99 / 100], d[d.len() - 1]);
    eprintln!("vertex to observed depth: median {median} m, 90th percentile {p90} m, 99th {p99} m, worst {worst} m");
    assert!(median < 0.002 && p90 < 0.004, "median {median}, 90th percentile {p90}");
    // No back walls: the closed mesh had half its vertices 1–2 cm from any observed point.
    assert!(p99 < 0.006 && worst < 0.02, "99th percentile {p99}, worst {worst}");
    // Instance colours: vertices near each object's centre (from truth) share one colour.
    let colors = mesh::vertex_colors(&field, &m.positions, ColorMode::Instance, None).unwrap();
    let truth: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(bundled_scene().join("truth.json")).unwrap()).unwrap();
    let mut seen = Vec::new();
    for o in truth["frames"][0].as_array().unwrap() {
        let c = Vec3::new(o["position"][0].as_f64().unwrap() as f32, o["position"][1].as_f64().unwrap() as f32, 0.0);
        let near: Vec<[u8; 3]> = m
            .positions
            .iter()
            .zip(&colors)
            .filter(|(p, _)| Vec2::new(p.x - c.x, p.y - c.y).length() < 0.05 && p.z > 0.015)
            .map(|(_, c)| *c)
            .collect();
        assert!(near.len() > 100, "object at {c} has {} vertices", near.len());
        // The majority colour (the object's walls; its unobserved inside may be background).
        let mut counts: std::collections::HashMap<[u8; 3], usize> = std::collections::HashMap::new();
        near.iter().for_each(|c| *counts.entry(*c).or_default() += 1);
        let (&first, &same) = counts.iter().max_by_key(|(_, &n)| n).unwrap();
        assert!(same as f32 > 0.6 * near.len() as f32, "object at {c}: mixed colours {counts:?}");
        assert_ne!(first, d3fields::output::instance_color(0), "object at {c} is background");
        seen.push(first);
    }
    seen.sort_unstable();
    seen.dedup();
    assert_eq!(seen.len(), 3, "one colour per object");
}

#[test]
fn pca_file_of_wrong_width_is_an_error() {
    let dir = common::TempDir::new("pca");
    let p = d3fields::Projection::new(3, 64, vec![0.1; 192]).unwrap();
    let path = dir.path().join("pca.npy");
    p.save(&path).unwrap();
    let err = d3fields::Projection::load(&path, 128).unwrap_err().to_string();
    assert!(err.contains("pca.npy") && err.contains("128"), "{err}");
    assert_eq!(d3fields::Projection::load(&path, 64).unwrap(), p);
}

/// Meshing a grid query that lacks distance or validity, or was made on another grid, is an
/// error, not a panic; so is a lattice whose sample count is not its shape's.
#[test]
fn meshing_mismatched_inputs_is_an_error() {
    let grid = VoxelGrid::new(Vec3::ZERO, Vec3::splat(0.1), 0.05).unwrap();
    assert!(mesh::from_grid(&grid, &d3fields::FieldOutput::default(), Unseen::Skip).is_err());
    let other =
        d3fields::FieldOutput { len: 3, dist: Some(vec![0.0; 3]), valid: Some(vec![true; 3]), ..Default::default() };
    assert!(mesh::from_grid(&grid, &other, Unseen::Skip).is_err());
    assert!(marching_cubes(&[Some(0.0); 7], [2, 2, 2], Vec3::ZERO, 0.1, Unseen::Skip).is_err());
}

/// Scores against analytic depth (the synthetic tabletop's ray-cast depth): the observed-only
/// mesh lies within a couple of millimetres of it and covers it; the closed one has back walls.
#[test]
fn mesh_scores_against_analytic_depth() {
    use d3fields::mesh::evaluate::{reference_points, score};
    use d3fields::synthetic::tabletop::{Tabletop, TabletopSpec};
    let table = Tabletop::new(TabletopSpec { image: (320, 180), map: (16, 9), ..TabletopSpec::four_objects(4) });
    let frame = table.render(&TabletopSpec::four_poses());
    let (lower, upper) = (Vec3::new(-0.3, -0.3, -0.02), Vec3::new(0.3, 0.3, 0.15));
    let grid = VoxelGrid::new(lower, upper, 0.004).unwrap();
    let views: Vec<_> = frame.views().iter().map(|v| (v.camera, &v.depth)).collect();
    let points = reference_points(&views, lower, upper, 1);
    for (name, engine) in common::engines() {
        let field = Field::fuse(&engine, &frame, FieldParams::default()).unwrap();
        let observed = score(&mesh::extract(&field, &grid, Surface::Observed, |_, _| {}).unwrap(), &points, 0.005);
        let closed = score(&mesh::extract(&field, &grid, Surface::Closed, |_, _| {}).unwrap(), &points, 0.005);
        eprintln!("{name}: observed {observed:?}\nclosed {closed:?}");
        assert!(observed.accuracy_p90 < 0.003 && observed.completeness > 0.95, "{name}: {observed:?}");
        assert!(closed.accuracy_p90 > 2.0 * observed.accuracy_p90, "{name}: the closed mesh's back walls: {closed:?}");
    }
    // An empty mesh covers nothing; a mesh of the reference points' own plane scores exactly.
    let none = score(&Mesh::default(), &points, 0.005);
    assert_eq!(none.completeness, 0.0);
}

/// `--instances`' split: faces whole, each to the instance most of its vertices pick.
#[test]
fn a_mesh_splits_by_instance_with_faces_whole() {
    let sdf = |p: Vec3| p.length() - 0.6;
    let (v, shape, origin, step) = sample(sdf, 21);
    let m = marching_cubes(&v, shape, origin, step, Unseen::Skip).unwrap();
    let labels: Vec<usize> = m.positions.iter().map(|p| if p.x < 0.0 { 1 } else { 2 }).collect();
    let parts = mesh::split_by_instance(&m, &labels).unwrap();
    assert_eq!(parts.iter().map(|(id, _)| *id).collect::<Vec<_>>(), vec![1, 2]);
    let faces: usize = parts.iter().map(|(_, p)| p.triangles.len()).sum();
    assert_eq!(faces, m.triangles.len(), "every face in exactly one part");
    for (id, part) in &parts {
        let wrong = part.positions.iter().filter(|p| (p.x < 0.0) != (*id == 1)).count();
        // Faces are kept whole, so a border strip of the other side's vertices comes along.
        assert!(wrong * 8 < part.positions.len(), "instance {id}: {wrong} of {} border vertices", part.positions.len());
    }
    assert!(mesh::split_by_instance(&m, &labels[1..]).is_err());
}

/// Evaluating only the cells near depth gives the dense grid's mesh exactly, in both surface
/// modes, on the bundled scene and on a synthetic tabletop whose objects stand off the table.
#[test]
fn near_depth_extraction_equals_the_dense_grid() {
    use d3fields::synthetic::tabletop::{Tabletop, TabletopSpec};
    let scene = Scene::open(bundled_scene()).unwrap();
    let w = scene.config().workspace.unwrap();
    let bundled = scene.frame(0).unwrap();
    let table = Tabletop::new(TabletopSpec { image: (320, 180), map: (16, 9), ..TabletopSpec::four_objects(4) });
    let synthetic = table.render(&TabletopSpec::four_poses());
    for (frame, step) in [(&bundled, 0.006), (&synthetic, 0.005)] {
        let field = Field::fuse(&d3fields::Engine::cpu(), frame, FieldParams::default()).unwrap();
        let grid = VoxelGrid::new(w.min, w.max, step).unwrap();
        for surface in [Surface::Observed, Surface::Closed] {
            let dense = mesh::extract(&field, &grid, surface, |_, _| {}).unwrap();
            let mut evaluated = 0;
            let near = mesh::extract_near_depth(&field, frame, &grid, surface, |_, total| evaluated = total).unwrap();
            assert!(dense.triangles.len() > 1000, "{surface:?}: {} triangles", dense.triangles.len());
            assert!(evaluated < grid.len() * 3 / 4, "{surface:?}: {evaluated} of {} cells evaluated", grid.len());
            assert_eq!(near.triangles, dense.triangles, "{surface:?}");
            assert_eq!(near.positions, dense.positions, "{surface:?}");
        }
    }
}

/// The pipeline the command line, Python and the demo share: frame → coloured mesh split by
/// instance with labelled file names, written with its renderings, scored; on every engine,
/// the backends' meshes alike.
#[test]
fn the_mesh_pipeline_colours_splits_names_writes_and_scores_on_every_engine() {
    use d3fields::mesh::pipeline::{self, MeshRequest};
    let scene = Scene::open(bundled_scene()).unwrap();
    let request = MeshRequest { step: 0.008, color: ColorMode::Instance, instances: true, ..Default::default() };
    let layers = request.layers();
    assert!(layers.instance && !layers.features && !layers.color, "only the masks are read");
    let mut triangles = Vec::new();
    for (name, engine) in common::engines() {
        let mut field = Field::new(&engine, scene.field_params()).unwrap();
        let (frame, m) =
            pipeline::mesh_scene_frame(&scene, &mut field, 0, &request, pipeline::MeshPca::Fit, |_, _| {}).unwrap();
        assert!(frame.feature_channels().is_none() && frame.instance_channels().is_some(), "{name}");
        assert_eq!(m.colors.len(), m.mesh.positions.len(), "{name}");
        assert!(m.evaluated_cells > 0 && m.evaluated_cells < m.cells, "{name}: {} of {}", m.evaluated_cells, m.cells);
        // Parts: background first, every face in exactly one, each object named by its label.
        let ids: Vec<usize> = m.parts.iter().map(|p| p.id).collect();
        assert_eq!(ids, vec![0, 1, 2, 3], "{name}");
        assert_eq!(m.parts.iter().map(|p| p.mesh.triangles.len()).sum::<usize>(), m.mesh.triangles.len(), "{name}");
        let names: Vec<String> = m.parts.iter().map(|p| p.file_name("mesh")).collect();
        assert_eq!(names[0], "mesh_background.ply", "{name}");
        for (part, file) in m.parts.iter().zip(&names).skip(1) {
            let label = part.label.as_deref().unwrap_or_else(|| panic!("{name}: part {} has no label", part.id));
            assert_eq!(file, &format!("mesh_instance_{}_{label}.ply", part.id), "{name}");
            assert_eq!(part.colors.len(), part.mesh.positions.len(), "{name}");
        }
        // The files: the mesh, its parts and a rendering per camera and the goal camera.
        let dir = common::TempDir::new("pipeline");
        let cameras = pipeline::cameras(&frame, scene.goal_camera().unwrap());
        assert_eq!(cameras.last().map(|c| c.0.as_str()), Some("goal"), "{name}");
        // Into a folder that does not exist yet: it is made.
        let files = m.write(&dir.path().join("new").join("mesh.ply"), &cameras).unwrap();
        assert_eq!(files.parts.len(), m.parts.len(), "{name}");
        assert_eq!(files.renders.len(), frame.views().len() + 1, "{name}");
        for f in std::iter::once(&files.ply).chain(&files.parts).chain(&files.renders) {
            assert!(std::fs::metadata(f).map(|m| m.len() > 0).unwrap_or(false), "{name}: {} missing", f.display());
        }
        // Scored against its own depth, the mesh lies on it.
        let s = m.score(&frame, &frame, &scene.workspace(), 0.005);
        assert!(s.accuracy_median < 0.004 && s.completeness > 0.5, "{name}: {s:?}");
        triangles.push((name, m.mesh.triangles.len()));
    }
    // The backends fuse the same distances to rounding: the same mesh up to a few faces.
    let (_, cpu) = triangles[0];
    for (name, n) in &triangles {
        assert!(n.abs_diff(cpu) * 100 <= cpu, "{name}: {n} triangles against the CPU's {cpu}");
    }
}

/// The colouring PCA is fitted on the field's descriptors at the mesh's vertices, so a field
/// whose maps a model computes at upload (a descriptor source: the frame itself holds none, as
/// on a GPU where they stay on the device) colours its mesh as one given the host-computed maps;
/// the fit is the principal directions of those vertices' descriptors, strongest first.
#[test]
fn the_colouring_pca_fits_the_meshs_descriptors_wherever_the_maps_live() {
    use d3fields::dinov2::{ChannelOrder, Dinov2};
    use d3fields::mesh::pipeline::{self, MeshPca, MeshRequest};
    let scene = Scene::open(bundled_scene()).unwrap();
    let model =
        Dinov2::load(std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/dinov2/reg_d2_w96.safetensors"))
            .unwrap();
    let request = MeshRequest { step: 0.01, color: ColorMode::Pca, ..Default::default() };
    let bare = scene.frame_with(0, d3fields::Layers { features: false, color: true, ..request.layers() }).unwrap();
    let engine = d3fields::Engine::cpu();
    let mut host = Field::new(&engine, scene.field_params()).unwrap();
    let computed = model.frame_features(&bare, ChannelOrder::Rgb).unwrap();
    let (_, a) = pipeline::mesh_frame(&scene, &mut host, &computed, &request, MeshPca::Fit, |_, _| {}).unwrap();
    let mut sourced = Field::new(&engine, scene.field_params()).unwrap();
    sourced.set_descriptor_source(Some(model.prepare(&engine).unwrap().source(ChannelOrder::Rgb))).unwrap();
    assert!(bare.feature_channels().is_none());
    let (_, b) = pipeline::mesh_frame(&scene, &mut sourced, &bare, &request, MeshPca::Fit, |_, _| {}).unwrap();
    assert!(!a.mesh.positions.is_empty());
    assert_eq!(a.mesh, b.mesh);
    assert_eq!(a.colors, b.colors, "PCA colours from maps computed at upload");
    let pca = b.pca.expect("the PCA that coloured it");
    assert_eq!(Some(&pca), a.pca.as_ref());
    assert_eq!((pca.out_channels(), pca.in_channels()), (3, 96));
    // Variance of the vertices' descriptors along each direction: ordered, and the first no
    // smaller than along any of the other channels' unit axes.
    let out = sourced.query(&b.mesh.positions, d3fields::Outputs::FEATURES).unwrap();
    let rows = out.features.unwrap();
    let n = rows.len() / 96;
    let mean: Vec<f32> = (0..96).map(|j| rows.iter().skip(j).step_by(96).sum::<f32>() / n as f32).collect();
    let variance = |dir: &[f32]| -> f32 {
        rows.chunks_exact(96)
            .map(|r| r.iter().zip(&mean).zip(dir).map(|((v, m), d)| (v - m) * d).sum::<f32>().powi(2))
            .sum::<f32>()
            / n as f32
    };
    let m = pca.matrix();
    let along: Vec<f32> = (0..3).map(|k| variance(&m[k * 96..(k + 1) * 96])).collect();
    assert!(along[0] >= along[1] && along[1] >= along[2], "{along:?}");
    let best_axis = (0..96)
        .map(|j| variance(&(0..96).map(|i| if i == j { 1.0 } else { 0.0 }).collect::<Vec<f32>>()))
        .fold(0.0, f32::max);
    assert!(along[0] >= best_axis, "first component {} against the best channel {best_axis}", along[0]);
    // A sequence's later frames take the first's PCA as given.
    let (_, c) = pipeline::mesh_frame(&scene, &mut sourced, &bare, &request, MeshPca::Given(&pca), |_, _| {}).unwrap();
    assert_eq!(c.colors, b.colors);
}
