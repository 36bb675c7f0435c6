//! Instance association (SPEC §3): the bundled scene against its ground truth, synthetic cases
//! rendered from boxes, and bad input.

mod common;

use std::collections::BTreeMap;

use common::bundled_scene;
use d3fields::association::{associate, AssociationError, AssociationParams};
use d3fields::scene::Scene;
use d3fields::Workspace;
use d3fields::{Camera, DepthImage, Frame, InstanceMask, Intrinsics, MaskInstance, View};
use glam::{Vec2, Vec3};

fn params_for(scene: &Scene) -> AssociationParams {
    AssociationParams { workspace: scene.config().workspace.unwrap(), ..Default::default() }
}

#[test]
fn bundled_scene_matches_ground_truth_in_every_frame() {
    let scene = Scene::open(bundled_scene()).unwrap();
    let truth: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(bundled_scene().join("truth.json")).unwrap()).unwrap();
    let labels: Vec<String> =
        truth["objects"].as_array().unwrap().iter().map(|o| o["label"].as_str().unwrap().to_string()).collect();
    for &t in scene.frames() {
        let frame = scene.frame(t).unwrap();
        let assoc = associate(&frame, &scene.config().queries, &params_for(&scene)).unwrap();
        // truth["views"][camera]["<frame>"]: source id → object index (-1: a false detection).
        let mut seen_in: BTreeMap<i64, Vec<(usize, u8)>> = BTreeMap::new();
        for v in 0..frame.views().len() {
            for (source, object) in truth["views"][v][t.to_string()].as_object().unwrap() {
                seen_in.entry(object.as_i64().unwrap()).or_default().push((v, source.parse().unwrap()));
            }
        }
        let mut ids_used = Vec::new();
        for (&object, sources) in &seen_in {
            if object < 0 || sources.len() < 2 {
                continue;
            }
            let ids: Vec<Option<u8>> = sources.iter().map(|&(v, s)| assoc.consistent_id(v, s)).collect();
            let id = ids[0].unwrap_or_else(|| panic!("frame {t}: object {object} ({sources:?}) got no instance"));
            assert!(ids.iter().all(|&i| i == Some(id)), "frame {t}: object {object} split over {ids:?}");
            let inst = assoc.instances.iter().find(|i| i.id == id).unwrap();
            assert_eq!(inst.label, labels[object as usize], "frame {t}: object {object} label");
            assert_eq!(inst.views.len(), sources.len(), "frame {t}: object {object} holds exactly its own masks");
            ids_used.push(id);
        }
        ids_used.sort_unstable();
        ids_used.dedup();
        assert_eq!(ids_used.len(), 3, "frame {t}: three objects, three ids");
        // False detections join no real object.
        for &(v, s) in seen_in.get(&-1).map(Vec::as_slice).unwrap_or(&[]) {
            if let Some(id) = assoc.consistent_id(v, s) {
                assert!(!ids_used.contains(&id), "frame {t}: false detection {v}:{s} merged into a real object");
            }
        }
        // Stable order: labels in query order (duck before mug).
        let order: Vec<&str> = assoc.instances.iter().map(|i| i.label.as_str()).collect();
        let mut sorted = order.clone();
        sorted.sort_by_key(|l| scene.config().queries.iter().position(|q| q == l));
        assert_eq!(order, sorted, "frame {t}: ids follow the query order");
        // The relabelled masks use the consistent ids, and fusion gets one channel per instance.
        let fused = assoc.apply(&frame).unwrap();
        assert_eq!(fused.instance_channels(), Some(assoc.instances.len() + 1));
        for (v, m) in assoc.masks.iter().enumerate() {
            let orig = frame.views()[v].mask.as_ref().unwrap();
            for (px, (&new, &old)) in m.labels.iter().zip(&orig.labels).enumerate().step_by(7) {
                assert_eq!(
                    new,
                    if old == 0 { 0 } else { assoc.consistent_id(v, old).unwrap_or(0) },
                    "view {v} pixel {px}"
                );
            }
        }
    }
}

/// An axis-aligned box.
#[derive(Clone, Copy)]
struct Box3 {
    lo: Vec3,
    hi: Vec3,
}

fn ray_box(o: Vec3, d: Vec3, b: &Box3) -> Option<f32> {
    let inv = d.recip();
    let (t0, t1) = ((b.lo - o) * inv, (b.hi - o) * inv);
    let (near, far) = (t0.min(t1).max_element(), t0.max(t1).min_element());
    (near <= far && near > 0.0).then_some(near)
}

/// Renders boxes on a ground plane from `n` cameras around the workspace: depth, and a mask
/// whose view-`v` id for box `k` is `ids[v][k]` (0: the box is missed in that view).
fn render(boxes: &[Box3], labels: &[&str], ids: &[Vec<u8>]) -> Frame {
    let (w, h) = (160u32, 120u32);
    let intr = Intrinsics::new([150.0, 150.0, 79.5, 59.5]).unwrap();
    let views = ids
        .iter()
        .enumerate()
        .map(|(v, view_ids)| {
            let a = v as f32 * std::f32::consts::TAU / ids.len() as f32 + 0.3;
            let eye = Vec3::new(0.7 * a.cos(), 0.7 * a.sin(), 0.6);
            let cam = Camera::look_at(eye, Vec3::new(0.0, 0.0, 0.03), Vec3::Z, intr, w, h).unwrap();
            let mut depth = vec![0.0f32; (w * h) as usize];
            let mut labels_img = vec![0u8; (w * h) as usize];
            for y in 0..h {
                for x in 0..w {
                    let uv = Vec2::new(x as f32, y as f32);
                    let dir = cam.back_project(uv, 1.0) - eye; // camera z = 1 along this ray
                    let mut best = if dir.z < 0.0 { Some((-eye.z / dir.z, 0u8)) } else { None };
                    for (k, b) in boxes.iter().enumerate() {
                        if let Some(t) = ray_box(eye, dir, b) {
                            if best.is_none_or(|(bt, _)| t < bt) {
                                best = Some((t, view_ids[k]));
                            }
                        }
                    }
                    if let Some((t, id)) = best {
                        let i = (y * w + x) as usize;
                        depth[i] = t;
                        labels_img[i] = id;
                    }
                }
            }
            let instances = view_ids
                .iter()
                .enumerate()
                .filter(|(_, &id)| id != 0)
                .map(|(k, &id)| MaskInstance { id, label: labels[k].to_string(), confidence: 0.5 + 0.05 * k as f32 })
                .collect();
            let mask = InstanceMask { width: w, height: h, labels: labels_img, instances };
            View { camera: cam, depth: DepthImage::new(w, h, depth), color: None, features: None, mask: Some(mask) }
        })
        .collect();
    Frame::new(views).unwrap()
}

fn cube(c: Vec3, half: f32) -> Box3 {
    Box3 {
        lo: c - Vec3::new(half, half, 0.0) - Vec3::Z * c.z,
        hi: c + Vec3::splat(half) - Vec3::Z * c.z + Vec3::Z * half,
    }
}

fn synthetic_params() -> AssociationParams {
    AssociationParams {
        workspace: Workspace { min: Vec3::new(-0.35, -0.35, -0.02), max: Vec3::new(0.35, 0.35, 0.25) },
        ..Default::default()
    }
}

fn queries() -> Vec<String> {
    vec!["duck".into(), "mug".into()]
}

#[test]
fn missing_object_permuted_ids_and_touching_twins() {
    // Two mugs touching side by side, a duck apart; ids permuted per view; the duck missed in view 2.
    let boxes = [
        cube(Vec3::new(-0.06, 0.0, 0.0), 0.06),
        cube(Vec3::new(0.06, 0.0, 0.0), 0.06),
        cube(Vec3::new(0.0, 0.2, 0.0), 0.05),
    ];
    let labels = ["mug", "mug", "duck"];
    let ids = vec![vec![1, 2, 3], vec![3, 1, 2], vec![2, 1, 0], vec![2, 3, 1]];
    let frame = render(&boxes, &labels, &ids);
    let a = associate(&frame, &queries(), &synthetic_params()).unwrap();
    assert_eq!(a.instances.len(), 3, "{:?}", a.instances);
    assert_eq!(a.instances[0].label, "duck", "query order: duck first");
    for k in 0..3 {
        let got: Vec<Option<u8>> =
            ids.iter().enumerate().filter(|(_, row)| row[k] != 0).map(|(v, row)| a.consistent_id(v, row[k])).collect();
        assert!(got[0].is_some() && got.iter().all(|&g| g == got[0]), "box {k}: {got:?}");
    }
    assert_ne!(a.consistent_id(0, 1), a.consistent_id(0, 2), "touching mugs stay apart");
    assert_eq!(a.instances[0].views.len(), 3, "the duck was seen in three views");
}

#[test]
fn spurious_background_and_disagreeing_labels() {
    // View 0 also reports a tiny spurious "mug" on a 2 cm box; the table is segmented as
    // "table" in view 1 (a box flush with the ground); view 3 calls the mug a "cup".
    let boxes = [
        cube(Vec3::new(0.0, 0.0, 0.0), 0.06),
        cube(Vec3::new(-0.2, -0.2, 0.0), 0.01),
        cube(Vec3::new(0.2, -0.2, -0.0), 0.08),
    ];
    let labels = ["mug", "mug", "table"];
    let ids = vec![vec![1, 2, 0], vec![2, 0, 1], vec![1, 0, 0], vec![1, 0, 0]];
    let mut frame = render(&boxes, &labels, &ids);
    // Relabel view 3's mug as a cup.
    let mut views = frame.views().to_vec();
    views[3].mask.as_mut().unwrap().instances[0].label = "cup".into();
    frame = Frame::new(views).unwrap();
    let a = associate(&frame, &queries(), &synthetic_params()).unwrap();
    let mug = a.consistent_id(0, 1).unwrap();
    assert_eq!(a.consistent_id(1, 2), Some(mug));
    assert_eq!(a.consistent_id(2, 1), Some(mug));
    assert_eq!(a.consistent_id(0, 2), None, "the spurious mask has too few voxels");
    assert_eq!(a.consistent_id(1, 1), None, "background labels are dropped");
    // The "cup" does not merge into the mug; it overlaps it, so it gives its shared voxels to
    // the mug (seen in more views) and is left too small.
    let mug_instance = a.instances.iter().find(|i| i.id == mug).unwrap();
    assert!(!mug_instance.views.contains_key(&3), "a cup and a mug do not merge");
    assert_eq!(a.consistent_id(3, 1), None);
    // Without the overlap filter's containment rule the cup survives as its own instance...
    let lenient = AssociationParams { overlap_iou: 1.0, containment: 1.0, ..synthetic_params() };
    let b = associate(&frame, &queries(), &lenient).unwrap();
    let cup = b.consistent_id(3, 1);
    assert!(cup.is_some() && cup != b.consistent_id(0, 1), "cup kept apart");
    assert_eq!(b.instances.iter().find(|i| Some(i.id) == cup).unwrap().label, "cup");
    // ...and min_views removes what is seen once.
    let strict = AssociationParams { min_views: 2, ..lenient };
    let c = associate(&frame, &queries(), &strict).unwrap();
    assert_eq!(c.consistent_id(3, 1), None);
}

#[test]
fn bad_masks_and_labels_are_errors() {
    let boxes = [cube(Vec3::ZERO, 0.05)];
    let frame = render(&boxes, &["mug"], &[vec![1], vec![1]]);
    assert_eq!(associate(&frame, &[], &synthetic_params()).unwrap_err(), AssociationError::NoLabels);
    let edit = |f: &dyn Fn(&mut InstanceMask)| {
        let mut views = frame.views().to_vec();
        f(views[1].mask.as_mut().unwrap());
        associate(&Frame::new(views).unwrap(), &queries(), &synthetic_params()).unwrap_err()
    };
    assert_eq!(edit(&|m| m.instances.clear()), AssociationError::UnlistedId { view: 1, id: 1 });
    assert_eq!(
        edit(&|m| m.instances.push(MaskInstance { id: 9, label: "mug".into(), confidence: 0.5 })),
        AssociationError::UnusedId { view: 1, id: 9 }
    );
    assert!(matches!(edit(&|m| m.instances[0].confidence = 1.5), AssociationError::BadConfidence { view: 1, .. }));
    let mut views = frame.views().to_vec();
    views[0].mask.as_mut().unwrap().width = 10;
    assert!(Frame::new(views).is_err(), "a mask whose size differs from its depth image");
}
