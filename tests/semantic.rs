//! Semantic point observations (GenDP's per-frame input): the exact count of farthest points
//! drawn from the observed cloud inside the workspace, the field's values at them as a direct
//! query gives them, and typed errors for requests a frame cannot serve.

mod common;

use common::bundled_scene;
use d3fields::scene::{Scene, SceneError};
use d3fields::semantic::{
    observed_cloud, semantic_points, SampleSettings, SemanticError, SemanticOutputs, SemanticSettings,
};
use d3fields::{Field, Outputs};
use glam::Vec3;

/// Similarities are reduced in another order than the host cosine below (per workgroup on a
/// GPU, per row on the CPU): float32 sums of 128 products agree to about this.
const COSINE_TOLERANCE: f32 = 1e-4;

fn all_outputs() -> SemanticOutputs {
    SemanticOutputs { dist: true, similarity: true, instance: true, color: true }
}

#[test]
fn points_are_farthest_observed_points_with_the_fields_values() {
    let scene = Scene::open(bundled_scene()).unwrap();
    let frame = scene.frame(0).unwrap();
    let ws = scene.workspace();
    let cloud = observed_cloud(&frame, &ws, 0.005);
    let again = observed_cloud(&frame, &ws, 0.005);
    assert_eq!(cloud, again, "the cloud is deterministic");
    let every = observed_cloud(&frame, &ws, 0.0);
    assert!(cloud.len() * 3 < every.len(), "5 mm voxels thin {} observed points to {}", every.len(), cloud.len());
    // Every averaged point lies in its own 5 mm cell.
    let mut cells: Vec<[i64; 3]> =
        cloud.iter().map(|p| ((*p - ws.min) / 0.005).floor().as_i64vec3().to_array()).collect();
    cells.sort_unstable();
    cells.dedup();
    assert_eq!(cells.len(), cloud.len(), "one point per voxel");

    for (name, engine) in common::engines() {
        eprintln!("{name}");
        let field = Field::fuse(&engine, &frame, scene.field_params()).unwrap();
        let c = frame.feature_channels().unwrap();
        // Two references: a descriptor from the field itself (similarity 1 there) and its negation.
        let probe = field.query(&[cloud[cloud.len() / 2]], Outputs::FEATURES).unwrap().features.unwrap();
        let mut references = probe.clone();
        references.extend(probe.iter().map(|x| -x));
        let settings = SemanticSettings {
            sample: SampleSettings { count: 700, workspace: ws, voxel: 0.005 },
            outputs: all_outputs(),
            references,
        };
        let out = semantic_points(&field, &frame, &settings).unwrap();
        assert_eq!(out.positions.len(), 700);
        assert_eq!(out.candidates, cloud.len());
        assert!(out.positions.iter().all(|p| cloud.contains(p)), "picks come from the cloud");
        assert!(out.positions.iter().all(|p| p.cmpge(ws.min).all() && p.cmple(ws.max).all()));
        // Farthest point sampling spreads them: no two picks closer than the voxel.
        let closest =
            d3fields::internals::kernel::fps::min_pairwise_distance(&out.positions, &(0..700).collect::<Vec<_>>());
        assert!(closest > 0.005, "closest picks {closest} m apart");

        let direct = field.query(&out.positions, Outputs::ALL).unwrap();
        assert_eq!(out.dist.as_deref(), direct.dist.as_deref());
        assert_eq!(out.instance.as_deref(), direct.instance.as_deref());
        assert_eq!(out.color.as_deref(), direct.color.as_deref());
        assert_eq!(out.references, 2);
        let sim = out.similarity.as_ref().unwrap();
        let feats = direct.features.as_ref().unwrap();
        for (i, row) in feats.chunks(c).enumerate() {
            let norm = |v: &[f32]| v.iter().map(|x| x * x).sum::<f32>().sqrt();
            let (nr, np) = (norm(row), norm(&probe));
            let cos = if nr > 0.0 { row.iter().zip(&probe).map(|(a, b)| a * b).sum::<f32>() / (nr * np) } else { 0.0 };
            assert!((sim[2 * i] - cos).abs() < COSINE_TOLERANCE, "point {i}: {} vs {cos}", sim[2 * i]);
            assert!((sim[2 * i + 1] + cos).abs() < COSINE_TOLERANCE, "point {i}: the negated reference");
        }
        // Observed surface points: most lie within a few millimetres of the fused surface (the
        // farthest ones are silhouette edges and far-away table, where views disagree most).
        let near = out.dist.as_ref().unwrap().iter().filter(|d| d.abs() < 0.005).count();
        assert!(near * 5 > 700 * 4, "{near} of 700 within 5 mm of the surface");
        // Only what was asked comes back.
        let mut only = settings.clone();
        only.outputs = SemanticOutputs { dist: true, ..Default::default() };
        only.references.clear();
        let o = semantic_points(&field, &frame, &only).unwrap();
        assert_eq!(o.positions, out.positions);
        assert!(o.similarity.is_none() && o.instance.is_none() && o.color.is_none() && o.dist.is_some());
    }
}

#[test]
fn requests_the_frame_cannot_serve_are_typed_errors() {
    let scene = Scene::open(bundled_scene()).unwrap();
    let frame = scene.frame(0).unwrap();
    let engine = d3fields::Engine::cpu();
    let field = Field::fuse(&engine, &frame, scene.field_params()).unwrap();
    let ws = scene.workspace();
    let base = SemanticSettings {
        sample: SampleSettings { count: 100, workspace: ws, voxel: 0.005 },
        outputs: SemanticOutputs { dist: true, ..Default::default() },
        references: Vec::new(),
    };
    let run = |f: &dyn Fn(&mut SemanticSettings)| {
        let mut s = base.clone();
        f(&mut s);
        semantic_points(&field, &frame, &s)
    };
    let too_many = run(&|s| s.sample.count = 10_000_000);
    assert!(matches!(too_many, Err(SemanticError::TooFewPoints { count: 10_000_000, .. })), "{too_many:?}");
    for (what, f) in [
        ("count 0", Box::new(|s: &mut SemanticSettings| s.sample.count = 0) as Box<dyn Fn(&mut SemanticSettings)>),
        ("negative voxel", Box::new(|s| s.sample.voxel = -1.0)),
        ("NaN voxel", Box::new(|s| s.sample.voxel = f32::NAN)),
        ("inverted box", Box::new(|s| s.sample.workspace.min = Vec3::splat(1.0))),
        ("too many cells", Box::new(|s| s.sample.voxel = 1e-6)),
        ("similarity without references", Box::new(|s| s.outputs.similarity = true)),
        (
            "references of the wrong width",
            Box::new(|s| {
                s.outputs.similarity = true;
                s.references = vec![1.0; 7];
            }),
        ),
        ("references without similarity", Box::new(|s| s.references = vec![1.0; 128])),
    ] {
        let e = run(&*f).expect_err(what);
        assert!(matches!(e, SemanticError::Settings(_)), "{what}: {e}");
        assert_eq!(e.kind(), d3fields::ErrorKind::Input);
    }
    // A frame without masks or colour cannot give them.
    let depth_only = scene.frame_with(0, d3fields::Layers { features: true, instance: false, color: false }).unwrap();
    let plain = Field::fuse(&engine, &depth_only, scene.field_params()).unwrap();
    for outputs in [
        SemanticOutputs { instance: true, ..Default::default() },
        SemanticOutputs { color: true, ..Default::default() },
    ] {
        let s = SemanticSettings { outputs, ..base.clone() };
        let e = semantic_points(&plain, &depth_only, &s).unwrap_err();
        assert!(matches!(e, SemanticError::Settings(_)), "{e}");
    }
}

#[test]
fn a_camera_missing_a_frame_is_named() {
    let dir = common::copy_frame0("semantic-missing", false);
    // Frame 1 in cameras 0, 2 and 3 but not camera 1.
    for i in [0, 2, 3] {
        let d = dir.path().join(format!("camera_{i}/depth"));
        std::fs::copy(d.join("0.png"), d.join("1.png")).unwrap();
    }
    let scene = Scene::open(dir.path()).unwrap();
    assert_eq!(scene.frames(), &[0]);
    assert_eq!(scene.missing_views(), &[(1, 1)]);
    let e = scene.require_complete().unwrap_err();
    assert!(matches!(e, SceneError::MissingViews { .. }));
    assert!(e.to_string().contains("camera_1/depth/1.png"), "{e}");
    assert!(Scene::open(bundled_scene()).unwrap().require_complete().is_ok());
    // scene.json declares four cameras: a missing camera folder is an error, not three views.
    std::fs::remove_dir_all(dir.path().join("camera_3")).unwrap();
    let e = Scene::open(dir.path()).unwrap_err();
    assert!(e.to_string().contains("declares 4 cameras but camera_3 is missing"), "{e}");
}
