//! Correspondence on the bundled scene: a pixel on one mug's handle finds both handles.

mod common;

use common::bundled_scene;
use d3fields::association::associate_in_scene;
use d3fields::correspond::{self, CorrespondError, Source};
use d3fields::mesh;
use d3fields::scene::Scene;
use d3fields::{Field, FieldParams, Outputs, VoxelGrid};
use glam::{Quat, Vec2, Vec3};

fn pose(o: &serde_json::Value) -> (Vec3, Quat) {
    let p = &o["position"];
    let q = &o["quaternion_xyzw"];
    let f = |v: &serde_json::Value| v.as_f64().unwrap() as f32;
    (Vec3::new(f(&p[0]), f(&p[1]), f(&p[2])), Quat::from_xyzw(f(&q[0]), f(&q[1]), f(&q[2]), f(&q[3])))
}

#[test]
fn a_handle_pixel_matches_both_handles_and_not_the_duck() {
    let scene = Scene::open(bundled_scene()).unwrap();
    let frame = scene.frame(0).unwrap();
    let truth: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(bundled_scene().join("truth.json")).unwrap()).unwrap();
    let objects = truth["objects"].as_array().unwrap();
    let poses: Vec<(Vec3, Quat)> = truth["frames"][0].as_array().unwrap().iter().map(pose).collect();
    let scale = |k: usize| objects[k]["scale"].as_f64().unwrap() as f32;
    // Mug 0's handle in view 0: its masked pixel farthest from the mug's axis, at mid height,
    // away from the mask's edge (the descriptor map is ten times coarser than the image).
    let (mut best, mut pixel, mut handle, mut best_view) = (0.0f32, Vec2::ZERO, Vec3::ZERO, 0);
    for (vi, view) in frame.views().iter().enumerate() {
        let mask = view.mask.as_ref().unwrap();
        let Some(source) = truth["views"][vi]["0"].as_object().unwrap().iter().find(|(_, o)| o.as_i64() == Some(0))
        else {
            continue;
        };
        let source: u8 = source.0.parse().unwrap();
        let w = view.camera.width() as usize;
        for (i, &l) in mask.labels.iter().enumerate() {
            let d = view.depth.data[i];
            let (x, y) = (i % w, i / w);
            let inside = |dx: i64, dy: i64| {
                let (xx, yy) = (x as i64 + dx, y as i64 + dy);
                xx >= 0
                    && yy >= 0
                    && (xx as usize) < w
                    && mask.labels.get(yy as usize * w + xx as usize) == Some(&source)
            };
            let margin = 2;
            if l != source || d <= 0.0 || !(-margin..=margin).all(|dx| (-margin..=margin).all(|dy| inside(dx, dy))) {
                continue;
            }
            let uv = Vec2::new(x as f32, y as f32);
            let p = view.camera.back_project(uv, d);
            let r = (p - poses[0].0).truncate().length();
            if p.z > 0.03 && p.z < 0.07 && r > best {
                (best, pixel, handle, best_view) = (r, uv, p, vi);
            }
        }
    }
    assert!(best > 0.05, "found mug 0's handle ({best} m from its axis)");
    // The same part of mug 1, through the objects' poses and scales.
    let local = poses[0].1.inverse() * (handle - poses[0].0) / scale(0);
    let other = poses[1].0 + poses[1].1 * (local * scale(1));

    let a = associate_in_scene(&scene, &frame).unwrap();
    let frame = a.apply(&frame).unwrap();
    for (name, engine) in common::engines() {
        eprintln!("{name}");
        handle_matches_on(&engine, &scene, &frame, Match { pixel, best_view, handle, other, poses: &poses });
    }
}

/// What the handle test found in the views, for each engine's run of it.
struct Match<'a> {
    pixel: Vec2,
    best_view: usize,
    handle: Vec3,
    other: Vec3,
    poses: &'a [(Vec3, glam::Quat)],
}

fn handle_matches_on(engine: &d3fields::Engine, scene: &Scene, frame: &d3fields::Frame, found: Match<'_>) {
    let Match { pixel, best_view, handle, other, poses } = found;
    let mut field = Field::new(engine, FieldParams::default()).unwrap();
    field.upload(frame).unwrap();
    let ws = scene.config().workspace.unwrap();
    let grid = VoxelGrid::new(ws.min, ws.max, 0.005).unwrap();
    let m = mesh::extract(&field, &grid, mesh::Surface::Observed, |_, _| {}).unwrap();
    let f = field.query(&m.positions, Outputs { features: true, ..Default::default() }).unwrap();
    let q = correspond::source_descriptor(scene, frame, &field, Source::View(best_view), pixel).unwrap();
    let sim = correspond::cosine_similarity(&q, f.features.as_ref().unwrap(), f.feature_channels);
    // Multimodal: matches kept 5 cm apart, so one object's neighbourhood does not fill the list.
    let top = correspond::top_matches(&m.positions, &sim, 8, 0.05);
    let described: Vec<(Vec3, f32)> = top.iter().map(|&(i, s)| (m.positions[i], s)).collect();
    assert!(m.positions[top[0].0].distance(handle) < 0.03, "the best match is the source handle: {described:?}");
    let on_mug = |k: usize, p: Vec3| (p - poses[k].0).truncate().length() < 0.09 && p.z > 0.0;
    assert!(top.iter().any(|&(i, _)| on_mug(1, m.positions[i])), "the other mug is among the matches: {described:?}");
    assert!(top.iter().all(|&(i, _)| m.positions[i].distance(poses[2].0) > 0.06), "the duck is not: {described:?}");
    // The stand-in descriptors match the other mug's handle region less sharply than the source's
    // own: its best vertex lies within a few centimetres of the transformed handle position.
    let (best_other, _) =
        m.positions.iter().zip(&sim).filter(|(p, _)| on_mug(1, **p)).max_by(|a, b| a.1.total_cmp(b.1)).unwrap();
    assert!(best_other.distance(other) < 0.05, "the other mug's best match {best_other} is near its handle {other}");
}

#[test]
fn pixel_outside_the_image_is_an_error() {
    let scene = Scene::open(bundled_scene()).unwrap();
    let frame = scene.frame(0).unwrap();
    let field = Field::fuse(&d3fields::Engine::cpu(), &frame, scene.field_params()).unwrap();
    let err: Box<dyn std::error::Error> =
        correspond::source_descriptor(&scene, &frame, &field, Source::View(0), Vec2::new(700.0, 10.0))
            .unwrap_err()
            .into();
    assert!(
        err.downcast_ref::<CorrespondError>().is_some_and(|e| matches!(e, CorrespondError::PixelOutside { .. })),
        "{err}"
    );
    let err = correspond::source_descriptor(&scene, &frame, &field, Source::View(9), Vec2::ZERO).unwrap_err();
    assert!(err.to_string().contains("view 9"), "{err}");
    // The goal image is a source too.
    let g = correspond::source_descriptor(&scene, &frame, &field, Source::Goal, Vec2::new(320.0, 180.0)).unwrap();
    assert_eq!(g.len(), 128);
}
