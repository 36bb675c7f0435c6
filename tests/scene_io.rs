//! The bundled scene and the on-disk layout: loading, what the fused field looks like on real
//! data, and the errors bad input gets.

mod common;

use common::{bundled_scene, copy_frame0, TempDir};
use d3fields::io::npy;
use d3fields::scene::Scene;
use d3fields::{DepthImage, Frame, FrameError};
use d3fields::{Field, FieldError, FieldParams, Outputs, VoxelGrid};
use glam::{Vec2, Vec3};

fn cpu_field() -> Field {
    Field::new(&d3fields::Engine::cpu(), FieldParams::default()).unwrap()
}

fn median(mut v: Vec<f32>) -> f32 {
    v.sort_by(f32::total_cmp);
    v[v.len() / 2]
}

#[test]
fn bundled_scene_loads_every_frame() {
    let scene = Scene::open(bundled_scene()).unwrap();
    assert_eq!(scene.camera_count(), 4);
    assert_eq!(scene.frames(), &[0, 1, 2, 3]);
    assert_eq!(scene.config().queries, vec!["duck", "mug"]);
    assert!(scene.config().workspace.is_some());
    for &t in scene.frames() {
        let frame = scene.frame(t).unwrap();
        assert_eq!(frame.views().len(), 4);
        assert_eq!(frame.feature_channels(), Some(128));
        assert!(frame.has_color());
        assert!(frame.instance_channels().unwrap() >= 4);
        let v = &frame.views()[0];
        assert_eq!((v.camera.width(), v.camera.height()), (640, 360));
        let f = v.features.as_ref().unwrap();
        assert_eq!((f.width, f.height), (64, 36));
    }
}

/// Back-projected depth pixels of every view, optionally moved towards their camera.
fn surface_points(frame: &Frame, towards_camera: f32) -> Vec<Vec3> {
    let mut pts = Vec::new();
    for v in frame.views() {
        let w = v.camera.width() as usize;
        for (i, &d) in v.depth.data.iter().enumerate().step_by(97) {
            if d > 0.0 {
                let x = v.camera.back_project(Vec2::new((i % w) as f32, (i / w) as f32), d);
                let to_cam = (v.camera.center() - x).normalize();
                pts.push(x + to_cam * towards_camera);
            }
        }
    }
    pts
}

#[test]
fn fused_distance_is_zero_on_the_surface_and_mu_in_front() {
    let scene = Scene::open(bundled_scene()).unwrap();
    let frame = scene.frame(0).unwrap();
    let mut field = cpu_field();
    field.upload(&frame).unwrap();
    let on = field.query(&surface_points(&frame, 0.0), Outputs::GEOMETRY).unwrap();
    let valid_on = on.valid.as_ref().unwrap().iter().filter(|&&v| v).count();
    assert!(valid_on as f32 > 0.99 * on.len as f32, "surface points are seen");
    let d_on: Vec<f32> = on.dist.unwrap().iter().map(|d| d.abs()).collect();
    let m_on = median(d_on);
    assert!(m_on < 0.002, "median |d| at back-projected depth points is {m_on} m");

    let front = field.query(&surface_points(&frame, 0.05), Outputs::GEOMETRY).unwrap();
    let m_front = median(front.dist.unwrap());
    assert!((m_front - 0.02).abs() < 0.002, "median d 5 cm in front of the surface is {m_front} m, want mu = 0.02");
}

#[test]
fn public_layout_without_extensions_fuses_distance_and_colour() {
    let dir = copy_frame0("public", false);
    let frame = Scene::open(dir.path()).unwrap().frame(0).unwrap();
    assert_eq!(frame.feature_channels(), None);
    let mut field = cpu_field();
    field.upload(&frame).unwrap();
    let info = *field.info().unwrap();
    let out = field.query(&surface_points(&frame, 0.0), Outputs::ALL.available_in(&info)).unwrap();
    assert!(out.features.is_none() && out.instance.is_none());
    let color = out.color.unwrap();
    assert!(color.iter().any(|&c| c > 0.05), "colour is fused");
    let err = field.query(&[Vec3::ZERO], Outputs::ALL).unwrap_err();
    assert!(matches!(err, FieldError::Unavailable("features", _)), "{err}");
}

/// Loads frame 0 of a damaged copy and returns the error text.
fn load_error(name: &str, damage: impl FnOnce(&std::path::Path)) -> String {
    let dir = copy_frame0(name, true);
    damage(dir.path());
    let result = Scene::open(dir.path()).and_then(|s| s.frame(0));
    match result {
        Ok(_) => panic!("{name}: damaged scene loaded"),
        Err(e) => e.to_string(),
    }
}

fn write_f32(path: &std::path::Path, shape: &[usize], data: &[f32]) {
    npy::write(path, shape, data).unwrap();
}

/// Damage done to a copy of the scene.
type Damage = Box<dyn FnOnce(&std::path::Path)>;

#[test]
fn bad_inputs_give_errors_that_name_the_file() {
    let id: Vec<f32> = vec![1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.5, 0.0, 0.0, 0.0, 1.0];
    let cases: Vec<(&str, Damage, &[&str])> = vec![
        (
            "missing",
            Box::new(|p| std::fs::remove_file(p.join("camera_1/camera_params.npy")).unwrap()),
            &["camera_1/camera_params.npy"],
        ),
        (
            "params-shape",
            Box::new(|p| write_f32(&p.join("camera_2/camera_params.npy"), &[3], &[1.0, 2.0, 3.0])),
            &["camera_2/camera_params.npy", "shape [3]"],
        ),
        (
            "focal",
            Box::new(|p| write_f32(&p.join("camera_0/camera_params.npy"), &[4], &[-5.0, 5.0, 1.0, 1.0])),
            &["camera_0/camera_params.npy", "focal"],
        ),
        (
            "nan-extrinsic",
            {
                let mut e = id.clone();
                e[3] = f32::NAN;
                Box::new(move |p| write_f32(&p.join("camera_3/camera_extrinsics.npy"), &[4, 4], &e))
            },
            &["camera_3/camera_extrinsics.npy", "non-finite"],
        ),
        (
            "singular-extrinsic",
            {
                let mut e = id.clone();
                e[10] = 0.0;
                Box::new(move |p| write_f32(&p.join("camera_1/camera_extrinsics.npy"), &[4, 4], &e))
            },
            &["camera_1/camera_extrinsics.npy", "not a rotation"],
        ),
        (
            "color-size",
            Box::new(|p| image::RgbImage::new(32, 18).save(p.join("camera_2/color/0.png")).unwrap()),
            &["camera_2/color/0.png", "32×18"],
        ),
        (
            "depth-8bit",
            Box::new(|p| image::GrayImage::new(640, 360).save(p.join("camera_0/depth/0.png")).unwrap()),
            &["camera_0/depth/0.png", "16-bit"],
        ),
        (
            "feature-width",
            Box::new(|p| write_f32(&p.join("camera_3/features/0.npy"), &[36, 64, 64], &vec![0.0; 36 * 64 * 64])),
            &["camera_3/features/0.npy", "64 descriptor channels", "128"],
        ),
        (
            "feature-missing",
            Box::new(|p| std::fs::remove_file(p.join("camera_2/features/0.npy")).unwrap()),
            &["camera_2/features/0.npy", "every view"],
        ),
        (
            "feature-truncated",
            Box::new(|p| {
                let f = p.join("camera_1/features/0.npy");
                let bytes = std::fs::read(&f).unwrap();
                std::fs::write(&f, &bytes[..bytes.len() / 2]).unwrap();
            }),
            &["camera_1/features/0.npy", "needs"],
        ),
        (
            "feature-nan",
            Box::new(|p| write_f32(&p.join("camera_0/features/0.npy"), &[36, 64, 128], &vec![f32::NAN; 36 * 64 * 128])),
            &["camera_0/features/0.npy", "non-finite"],
        ),
        (
            "mask-size",
            Box::new(|p| image::GrayImage::new(64, 36).save(p.join("camera_1/masks/0.png")).unwrap()),
            &["camera_1/masks/0.png", "64×36"],
        ),
        (
            "mask-confidence",
            Box::new(|p| {
                std::fs::write(
                    p.join("camera_0/masks/0.json"),
                    r#"{"instances": [{"id": 1, "label": "mug", "confidence": 1.5}]}"#,
                )
                .unwrap()
            }),
            &["camera_0/masks/0.json", "outside [0, 1]"],
        ),
        (
            "mask-json",
            Box::new(|p| std::fs::write(p.join("camera_0/masks/0.json"), "{not json").unwrap()),
            &["camera_0/masks/0.json"],
        ),
        (
            "scene-json",
            Box::new(|p| std::fs::write(p.join("scene.json"), r#"{"mu": -1}"#).unwrap()),
            &["scene.json", "mu"],
        ),
    ];
    for (name, damage, needles) in cases {
        let msg = load_error(name, damage);
        for n in needles {
            assert!(msg.contains(n), "{name}: error '{msg}' does not mention '{n}'");
        }
    }
}

#[test]
fn empty_scene_missing_frame_and_empty_frame_are_errors() {
    let empty = TempDir::new("empty");
    let msg = Scene::open(empty.path()).unwrap_err().to_string();
    assert!(msg.contains("no camera_0"), "{msg}");
    let msg = Scene::open(empty.path().join("nope")).unwrap_err().to_string();
    assert!(msg.contains("not found"), "{msg}");
    let msg = Scene::open(bundled_scene()).unwrap().frame(7).unwrap_err().to_string();
    assert!(msg.contains("frame 7") && msg.contains("[0, 1, 2, 3]"), "{msg}");
    assert_eq!(Frame::new(vec![]).unwrap_err(), FrameError::NoViews);
}

#[test]
fn nan_and_negative_depth_are_no_reading() {
    let d = DepthImage::new(3, 1, vec![f32::NAN, -0.5, 0.7]);
    assert_eq!(d.data, vec![0.0, 0.0, 0.7]);
}

#[test]
fn grid_too_large_for_memory_and_bad_points_are_errors() {
    let frame = Scene::open(bundled_scene()).unwrap().frame(0).unwrap();
    let mut field = cpu_field();
    field.upload(&frame).unwrap();
    let grid = VoxelGrid::new(Vec3::splat(-0.4), Vec3::splat(0.4), 1e-4).unwrap();
    let err = field.query_grid(&grid, Outputs::ALL, |_, _| {}).unwrap_err();
    assert!(matches!(err, FieldError::OutputTooLarge { .. }), "{err}");
    let err = field.query(&[Vec3::ZERO, Vec3::new(f32::NAN, 0.0, 0.0)], Outputs::GEOMETRY).unwrap_err();
    assert!(err.to_string().contains("query point 1"), "{err}");
    assert!(VoxelGrid::new(Vec3::ZERO, Vec3::ONE, -1.0).is_err());
}

#[test]
fn grid_query_matches_point_query() {
    let frame = Scene::open(bundled_scene()).unwrap().frame(1).unwrap();
    let mut field = cpu_field();
    field.upload(&frame).unwrap();
    let grid = VoxelGrid::new(Vec3::new(-0.1, -0.1, 0.0), Vec3::new(0.1, 0.1, 0.06), 0.01).unwrap();
    let g = field.query_grid(&grid, Outputs::ALL, |_, _| {}).unwrap();
    let p = field.query(&grid.points(0..grid.len()), Outputs::ALL).unwrap();
    assert_eq!(g.dist, p.dist);
    assert_eq!(g.features, p.features);
    assert_eq!(g.instance, p.instance);
}

/// The CPU backend's copy of a frame shares the frame's depth and descriptor buffers (an upload
/// copies nothing) and takes only the layers asked for; an edit of the frame does not reach it.
#[test]
fn an_upload_shares_the_frames_buffers_and_takes_only_its_layers() {
    use d3fields::internals::cpu::CpuFrame;
    use d3fields::rng::Rng;
    use d3fields::synthetic::{random_frame, SceneSpec};
    use d3fields::Shared;
    use d3fields::{Layers, Upload};
    let spec = SceneSpec { views: 2, width: 32, height: 24, features: Some((8, 6, 5)), masks: true, color: true };
    let frame = random_frame(&mut Rng::new(3), spec);
    let cpu = CpuFrame::new(&frame, &Upload { projection: None, layers: Layers::FEATURES });
    for (v, view) in frame.views().iter().zip(&cpu.views) {
        assert!(Shared::ptr_eq(&v.depth.data, &view.depth), "depth is shared, not copied");
    }
    let maps = cpu.features.as_ref().unwrap();
    assert!(Shared::ptr_eq(&frame.views()[0].features.as_ref().unwrap().data, &maps[0].data));
    assert!(cpu.instance.is_none() && cpu.color.is_none() && !cpu.info.has_color);
    let mut edited = frame.views()[0].clone();
    edited.depth.data[0] = 42.0;
    assert_ne!(cpu.views[0].depth[0], 42.0);
}

/// `frame_with` reads only the layers asked for; depth and cameras are the same as a full load.
#[test]
fn frame_with_reads_only_the_layers_asked_for() {
    use d3fields::Layers;
    let scene = Scene::open(bundled_scene()).unwrap();
    let full = scene.frame(0).unwrap();
    assert!(full.feature_channels().is_some() && full.has_color() && full.instance_channels().is_some());
    let geometry = scene.frame_with(0, Layers::GEOMETRY).unwrap();
    assert_eq!((geometry.feature_channels(), geometry.has_color(), geometry.instance_channels()), (None, false, None));
    let features = scene.frame_with(0, Layers::FEATURES).unwrap();
    assert_eq!(features.feature_channels(), full.feature_channels());
    assert!(!features.has_color() && features.instance_channels().is_none());
    let color = scene.frame_with(0, Layers { color: true, ..Layers::GEOMETRY }).unwrap();
    assert!(color.has_color() && color.feature_channels().is_none());
    for (a, b) in geometry.views().iter().zip(full.views()) {
        assert_eq!(a.depth.data[..], b.depth.data[..]);
        assert_eq!(a.camera, b.camera);
    }
    // The fused distance does not depend on which layers were read.
    let points: Vec<Vec3> = (0..200).map(|i| Vec3::new(-0.2 + 0.002 * i as f32, 0.01, 0.02)).collect();
    let dist = |f: &Frame| {
        Field::fuse(&d3fields::Engine::cpu(), f, FieldParams::default())
            .unwrap()
            .query(&points, Outputs::GEOMETRY)
            .unwrap()
            .dist
    };
    assert_eq!(dist(&geometry), dist(&full));
}
