//! The fusion formulas (SPEC §2) on tiny hand-computed cases: one camera facing a flat wall,
//! then two cameras, on the CPU reference and on the GPU.

mod common;

use d3fields::{AttributeMap, Camera, DepthImage, Frame, Intrinsics, View};
use d3fields::{Field, FieldParams, Normalization, Outputs};
use glam::Vec3;

const EPS: f32 = 1e-6;
/// Hand-computed values are exact up to f32 rounding of a handful of operations.
const TOL: f32 = 1e-5;

/// A 5×5 camera at the origin looking down +z (identity extrinsic) at a wall at z = 1, with a
/// 2×2 descriptor map [[1, 2], [3, 4]] of one channel and uniform colour.
fn wall_view(depth: f32) -> View {
    let intr = Intrinsics::new([5.0, 5.0, 2.0, 2.0]).unwrap();
    let id = [[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]];
    let camera = Camera::new(intr, id, 5, 5).unwrap();
    View {
        camera,
        depth: DepthImage::new(5, 5, vec![depth; 25]),
        color: Some(AttributeMap { width: 5, height: 5, channels: 3, data: [0.2, 0.4, 0.6].repeat(25).into() }),
        features: Some(AttributeMap { width: 2, height: 2, channels: 1, data: vec![1.0, 2.0, 3.0, 4.0].into() }),
        mask: None,
    }
}

fn fields() -> Vec<(String, Field)> {
    common::engines().into_iter().map(|(name, e)| (name, Field::new(&e, FieldParams::default()).unwrap())).collect()
}

#[test]
fn one_camera_flat_wall() {
    let frame = Frame::new(vec![wall_view(1.0)]).unwrap();
    let mu = 0.02f32;
    for (name, mut field) in fields() {
        field.upload(&frame).unwrap();
        // On the optical axis: pixel (2, 2), map coordinate (0.5, 0.5): the mean 2.5 of the four cells.
        let pts = [
            Vec3::new(0.0, 0.0, 1.0),   // on the wall: r = 0
            Vec3::new(0.0, 0.0, 0.99),  // 1 cm in front: r = 0.01
            Vec3::new(0.0, 0.0, 0.95),  // 5 cm in front: r = 0.05, truncated, weight e^-1.5
            Vec3::new(0.0, 0.0, 1.015), // 1.5 cm behind: r = -0.015 > -mu, still visible
            Vec3::new(0.0, 0.0, 1.03),  // 3 cm behind: occluded
            Vec3::new(0.0, 0.0, -1.0),  // behind the camera
            Vec3::new(10.0, 0.0, 1.0),  // outside the image
        ];
        let out = field.query(&pts, Outputs::ALL.available_in(field.info().unwrap())).unwrap();
        let d = out.dist.unwrap();
        let v = out.valid.unwrap();
        let f = out.features.unwrap();
        let c = out.color.unwrap();
        let expect_d = [0.0, 0.01 / (1.0 + EPS), mu / (1.0 + EPS), -0.015 / (1.0 + EPS), 1000.0, 1000.0, 1000.0];
        let expect_v = [true, true, true, true, false, false, false];
        let w_far = ((mu - 0.05f32) / mu).exp();
        let expect_f =
            [2.5 / (1.0 + EPS), 2.5 / (1.0 + EPS), w_far * 2.5 / (1.0 + EPS), 2.5 / (1.0 + EPS), 0.0, 0.0, 0.0];
        for i in 0..pts.len() {
            assert!((d[i] - expect_d[i]).abs() < TOL, "{name}: point {i} dist {} want {}", d[i], expect_d[i]);
            assert_eq!(v[i], expect_v[i], "{name}: point {i} valid");
            assert!((f[i] - expect_f[i]).abs() < TOL, "{name}: point {i} feature {} want {}", f[i], expect_f[i]);
        }
        assert!((c[0] - 0.2).abs() < TOL && (c[1] - 0.4).abs() < TOL && (c[2] - 0.6).abs() < TOL, "{name}: colour");
        assert!(c[4 * 3..].iter().all(|&x| x == 0.0), "{name}: unseen colour is 0");
    }
}

#[test]
fn bilinear_corner_aligned_with_zero_padding() {
    let frame = Frame::new(vec![wall_view(1.0)]).unwrap();
    for (name, mut field) in fields() {
        field.upload(&frame).unwrap();
        // Pixel u = fx·x/z + cx: x = (u − 2)/5 on the wall. Map coordinate = pixel / 4 (5 px ↔ 2 cells).
        let at = |u: f32, v: f32| Vec3::new((u - 2.0) / 5.0, (v - 2.0) / 5.0, 1.0);
        let pts = [at(0.0, 0.0), at(4.0, 0.0), at(0.0, 4.0), at(2.0, 2.0), at(2.0, 0.0), at(4.4, 4.0)];
        let out = field.query(&pts, Outputs { features: true, ..Default::default() }).unwrap();
        let f = out.features.unwrap();
        let s = 1.0 / (1.0 + EPS);
        // (0,0) → 1; (4,0) → cell (1,0) = 2; (0,4) → 3; (2,2) → centre = 2.5; (2,0) → 1.5;
        // (4.4, 4): map x = 1.1, the tap at x = 2 is outside (zero), 0.9·4 = 3.6.
        let expect = [1.0, 2.0, 3.0, 2.5, 1.5, 3.6];
        for i in 0..pts.len() {
            assert!((f[i] - expect[i] * s).abs() < 1e-4, "{name}: pixel case {i}: {} want {}", f[i], expect[i]);
        }
    }
}

#[test]
fn two_cameras_average_and_normalisation_variants() {
    // Both views see the point on the axis; the first on its surface (r = 0, weight 1), the
    // second 4 cm in front of its surface (r = 0.04: truncated to mu, weight e^-1).
    let mut far_view = wall_view(1.04); // r = 0.04 there: weight e^-1, truncated to mu
    far_view.features = Some(AttributeMap { width: 2, height: 2, channels: 1, data: vec![10.0; 4].into() });
    let frame = Frame::new(vec![wall_view(1.0), far_view]).unwrap();
    let x = [Vec3::new(0.0, 0.0, 1.0)];
    let w = ((0.02f32 - 0.04) / 0.02).exp();
    for (name, mut field) in fields() {
        for (norm, denom) in [(Normalization::Visible, 2.0 + EPS), (Normalization::Weighted, 1.0 + w + EPS)] {
            field.set_params(FieldParams { normalization: norm, ..Default::default() }).unwrap();
            field.upload(&frame).unwrap();
            let out = field.query(&x, Outputs { dist: true, features: true, ..Default::default() }).unwrap();
            let d = out.dist.unwrap()[0];
            let f = out.features.unwrap()[0];
            assert!((d - 0.02 / (2.0 + EPS)).abs() < TOL, "{name}: dist {d}");
            let want = (2.5 + w * 10.0) / denom;
            assert!((f - want).abs() < 1e-4, "{name} {norm:?}: feature {f} want {want}");
        }
    }
}
