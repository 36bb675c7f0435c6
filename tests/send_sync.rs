//! Which public types may cross threads (a compile-time check; README, Concurrency), and
//! concurrent callers.

mod common;

fn send_sync<T: Send + Sync>() {}

#[test]
fn the_engine_and_its_fields_are_send_and_sync() {
    send_sync::<d3fields::Engine>();
    send_sync::<d3fields::Field>();
    send_sync::<d3fields::Frame>();
    send_sync::<d3fields::scene::Scene>();
    send_sync::<d3fields::FieldOutput>();
    send_sync::<d3fields::mesh::Mesh>();
    send_sync::<d3fields::tracking::Tracker>();
}

/// Several threads querying one field and two fields of one engine at once get exactly the
/// serial results (the engine serialises backend calls behind its lock; each call is whole).
#[test]
fn concurrent_queries_equal_serial_ones() {
    use d3fields::{Field, Outputs};
    use glam::Vec3;
    let scene = d3fields::scene::Scene::open(concat!(env!("CARGO_MANIFEST_DIR"), "/data/tabletop")).unwrap();
    let frames = [scene.frame(0).unwrap(), scene.frame(1).unwrap()];
    let mut engines = vec![d3fields::Engine::cpu()];
    if let Some(gpu) = common::gpu_backend() {
        engines.push(d3fields::Engine::with_backend(Box::new(gpu)));
    }
    let points: Vec<Vec<Vec3>> = (0..4)
        .map(|t| {
            (0..5000)
                .map(|i| {
                    Vec3::new(
                        -0.3 + 0.6 * ((i * 7 + t) % 5000) as f32 / 5000.0,
                        0.001 * (i % 97) as f32 - 0.05,
                        0.002 * (i % 61) as f32,
                    )
                })
                .collect()
        })
        .collect();
    for engine in &engines {
        let fields: Vec<Field> = frames.iter().map(|f| Field::fuse(engine, f, scene.field_params()).unwrap()).collect();
        let serial: Vec<_> = (0..8).map(|k| fields[k % 2].query(&points[k % 4], Outputs::ALL).unwrap()).collect();
        let parallel: Vec<_> = std::thread::scope(|s| {
            let handles: Vec<_> = (0..8)
                .map(|k| {
                    let (field, pts) = (&fields[k % 2], &points[k % 4]);
                    s.spawn(move || (0..3).map(|_| field.query(pts, Outputs::ALL).unwrap()).collect::<Vec<_>>())
                })
                .collect();
            handles.into_iter().map(|h| h.join().unwrap()).collect()
        });
        for (k, runs) in parallel.iter().enumerate() {
            for run in runs {
                assert_eq!(run.dist, serial[k].dist, "{}: thread {k} dist", engine.describe());
                assert_eq!(run.features, serial[k].features, "{}: thread {k} features", engine.describe());
                assert_eq!(run.instance, serial[k].instance, "{}: thread {k} instance", engine.describe());
            }
        }
    }
}
