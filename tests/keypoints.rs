//! Keypoint initialisation: coarse to fine equals dense on the bundled scene, and the keypoints
//! are spread over the wanted instance's surface.

mod common;

use common::bundled_scene;
use d3fields::association::associate_in_scene;
use d3fields::keypoints::{candidates, candidates_dense, initialize, KeypointParams};
use d3fields::scene::Scene;
use d3fields::{Field, FieldParams, Outputs};
use glam::Vec3;

#[test]
fn coarse_to_fine_candidates_equal_the_dense_evaluation() {
    for (name, engine) in common::engines() {
        eprintln!("{name}");
        candidates_on(&engine);
    }
}

fn candidates_on(engine: &d3fields::Engine) {
    let scene = Scene::open(bundled_scene()).unwrap();
    let frame = scene.frame(0).unwrap();
    let a = associate_in_scene(&scene, &frame).unwrap();
    let frame = a.apply(&frame).unwrap();
    let mut field = Field::new(engine, FieldParams::default()).unwrap();
    field.upload(&frame).unwrap();
    // A sub-box around mug 0 (truth: at (-0.12, -0.08)) reaching into the table and free space.
    let (lo, hi) = (Vec3::new(-0.19, -0.15, -0.01), Vec3::new(-0.05, -0.01, 0.25));
    let params = KeypointParams::default();
    let dense = candidates_dense(&field, lo, hi, &params).unwrap();
    let (fast, fraction) = candidates(&field, &frame, lo, hi, &params).unwrap();
    eprintln!(
        "{:.1} % of the fine cells evaluated; candidates per instance {:?}",
        fraction * 100.0,
        dense.iter().map(Vec::len).collect::<Vec<_>>()
    );
    assert_eq!(fast.len(), dense.len());
    for (inst, (f, d)) in fast.iter().zip(&dense).enumerate() {
        assert!(f == d, "instance {inst}: {} coarse-to-fine vs {} dense candidates", f.len(), d.len());
    }
    assert!(fraction < 0.8, "the coarse pass skips part of the box ({fraction})");
    let total: usize = dense.iter().map(Vec::len).sum();
    assert!(total > 1000, "the box holds a surface ({total} candidates)");

    // Keypoints of the instance with the most candidates there: spread, on its surface.
    let inst = (1..dense.len()).max_by_key(|&i| dense[i].len()).unwrap();
    let k = initialize(&field, &frame, lo, hi, inst, &params).unwrap();
    assert_eq!(k.points.len(), 100);
    assert_eq!(k.descriptors.len(), 100 * k.channels);
    let out =
        field.query(&k.points, Outputs { dist: true, valid: true, instance: true, ..Default::default() }).unwrap();
    assert!(out.dist.as_ref().unwrap().iter().all(|d| d.abs() < 0.005));
    let arg = out.instance_argmax().unwrap();
    assert!(arg.iter().all(|&(id, p)| id == inst && p > 0.6));
    let picks: Vec<usize> = (0..k.points.len()).collect();
    let spread = d3fields::internals::kernel::fps::min_pairwise_distance(&k.points, &picks);
    assert!(spread > 0.004, "keypoints are spread out (closest pair {spread} m)");
}
