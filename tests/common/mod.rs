//! Shared test helpers: a seeded RNG, random scenes, the GPU backend (which must exist when
//! `D3F_REQUIRE_GPU=1`), and float comparisons that report what differed.
#![allow(dead_code, reason = "each test file uses its own subset of the helpers")]
#![allow(unreachable_pub, reason = "helpers shared by test crates, public within each")]

use d3fields::gpu::GpuBackend;
use d3fields::AdapterPreference;

#[allow(unused_imports, reason = "each test file uses its own subset")]
pub use d3fields::rng::Rng;
#[allow(unused_imports, reason = "each test file uses its own subset")]
pub use d3fields::synthetic::{random_frame, random_points, SceneSpec};

/// A fresh seed per run (printed, so a failure can be replayed with `D3F_SEED`).
pub fn seed(test: &str) -> u64 {
    let s = std::env::var("D3F_SEED").ok().and_then(|s| s.parse().ok()).unwrap_or_else(|| {
        std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_nanos() as u64).unwrap_or(1)
    });
    eprintln!("{test}: D3F_SEED={s}");
    s
}

/// The GPU backend on whatever adapter exists. Fails the test when `D3F_REQUIRE_GPU=1` and none
/// exists; otherwise returns None so the test skips its GPU half, saying why.
pub fn gpu_backend() -> Option<GpuBackend> {
    match GpuBackend::new(AdapterPreference::from_env().expect("D3F_ADAPTER")) {
        Ok(b) => Some(b),
        Err(e) if std::env::var("D3F_REQUIRE_GPU").as_deref() == Ok("1") => {
            panic!("D3F_REQUIRE_GPU=1 but the GPU backend could not start: {e}")
        }
        Err(e) => {
            eprintln!("skipping the GPU half: {e} (set D3F_REQUIRE_GPU=1 to make this a failure)");
            None
        }
    }
}

/// Every engine this machine can run, named: the CPU backend, then the GPU backend on each
/// adapter found (the software one included). Capability tests run on each of them. Fails the
/// test when `D3F_REQUIRE_GPU=1` and no adapter opens a GPU backend.
pub fn engines() -> Vec<(String, d3fields::Engine)> {
    let mut all = vec![("cpu".to_string(), d3fields::Engine::cpu())];
    let instance = d3fields::gpu::adapter::instance();
    let mut failures = Vec::new();
    for adapter in d3fields::gpu::adapter::enumerate(&instance) {
        let name = d3fields::gpu::adapter::describe(&adapter.get_info());
        match GpuBackend::on_adapter(&adapter) {
            Ok(gpu) => all.push((format!("gpu: {name}"), d3fields::Engine::with_backend(Box::new(gpu)))),
            Err(e) => failures.push(format!("{name}: {e}")),
        }
    }
    if all.len() == 1 {
        if std::env::var("D3F_REQUIRE_GPU").as_deref() == Ok("1") {
            panic!("D3F_REQUIRE_GPU=1 but no adapter opened a GPU backend: {failures:?}");
        }
        eprintln!("only the CPU backend: no GPU adapter ({failures:?}); set D3F_REQUIRE_GPU=1 to make this a failure");
    }
    all
}

/// Compares two float arrays elementwise with `|a − b| <= abs + rel·|b|`, skipping rows whose
/// flag in `skip` is set; panics with the worst offenders.
pub fn assert_close(what: &str, got: &[f32], want: &[f32], row: usize, skip: &[bool], abs: f32, rel: f32) {
    assert_eq!(got.len(), want.len(), "{what}: lengths differ");
    let mut bad = Vec::new();
    for (i, (&g, &w)) in got.iter().zip(want).enumerate() {
        if skip.get(i / row.max(1)).copied().unwrap_or(false) {
            continue;
        }
        let ok = (g - w).abs() <= abs + rel * w.abs();
        if !ok || g.is_nan() != w.is_nan() {
            bad.push((i, g, w));
        }
    }
    if !bad.is_empty() {
        let shown: Vec<String> = bad
            .iter()
            .take(8)
            .map(|(i, g, w)| format!("[point {} ch {}] got {g} want {w}", i / row, i % row))
            .collect();
        panic!(
            "{what}: {} of {} values differ beyond {abs} + {rel}·|want|: {}",
            bad.len(),
            got.len(),
            shown.join(", ")
        );
    }
}

/// A random MPC schedule of `iterations`: fresh stream bases and noise scales shrinking by
/// 0.85 an iteration (the planner's default decay).
pub fn random_schedule(rng: &mut Rng, iterations: usize) -> (Vec<u64>, Vec<f32>) {
    let bases = (0..iterations).map(|_| rng.next_u64()).collect();
    let scales = (0..iterations).map(|i| 0.85f32.powi(i as i32)).collect();
    (bases, scales)
}

/// The tolerances a device MPC solve is held to against the host loop's (relative, with
/// `abs` of slack for costs near zero).
pub struct SolveTolerance {
    pub abs: f32,
    /// The first batch's best cost.
    pub first_batch: f32,
    /// The final best cost.
    pub solve: f32,
}

/// A device MPC solve (`got`) against the host loop's (`want`) over `iterations`: one round
/// trip against one per iteration, a history of that length that never rises, and the first
/// batch's and the final best costs within `tolerance`.
pub fn assert_device_solve_matches(
    what: &str,
    want: &d3fields::plan::mpc::MpcSolution,
    got: &d3fields::plan::mpc::MpcSolution,
    iterations: usize,
    tolerance: &SolveTolerance,
) {
    assert_eq!((want.timings.round_trips, got.timings.round_trips), (iterations, 1), "{what}: round trips");
    assert_eq!(got.history.len(), iterations, "{what}");
    assert!(got.history.windows(2).all(|w| w[1] <= w[0]), "{what}: history {:?}", got.history);
    let close = |a: f32, b: f32, rel: f32| (a - b).abs() <= tolerance.abs + rel * b.abs();
    assert!(
        close(got.history[0], want.history[0], tolerance.first_batch),
        "{what}: first batch's best {} vs {}",
        got.history[0],
        want.history[0]
    );
    assert!(
        close(got.best_cost, want.best_cost, tolerance.solve),
        "{what}: best {} vs {}",
        got.best_cost,
        want.best_cost
    );
}

/// The bundled scene.
pub fn bundled_scene() -> std::path::PathBuf {
    std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("data/tabletop")
}

/// A temporary folder removed on drop.
pub struct TempDir(pub std::path::PathBuf);

impl TempDir {
    pub fn new(name: &str) -> Self {
        let n = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap().as_nanos();
        let p = std::env::temp_dir().join(format!("d3fields-{name}-{}-{n}", std::process::id()));
        std::fs::create_dir_all(&p).unwrap();
        Self(p)
    }
    pub fn path(&self) -> &std::path::Path {
        &self.0
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// Copies frame 0 of the bundled scene (all layers, or only the public pipeline's four) to a
/// fresh folder.
pub fn copy_frame0(name: &str, extensions: bool) -> TempDir {
    let dst = TempDir::new(name);
    let src = bundled_scene();
    std::fs::copy(src.join("scene.json"), dst.path().join("scene.json")).unwrap();
    for i in 0..4 {
        let (s, d) = (src.join(format!("camera_{i}")), dst.path().join(format!("camera_{i}")));
        let mut files = vec!["camera_params.npy", "camera_extrinsics.npy", "color/0.png", "depth/0.png"];
        if extensions {
            files.extend(["features/0.npy", "masks/0.png", "masks/0.json"]);
        }
        for f in files {
            let target = d.join(f);
            std::fs::create_dir_all(target.parent().unwrap()).unwrap();
            std::fs::copy(s.join(f), &target).unwrap();
            let mut perm = std::fs::metadata(&target).unwrap().permissions();
            #[expect(
                clippy::permissions_set_readonly_false,
                reason = "test copies of read-only data must be editable"
            )]
            perm.set_readonly(false);
            std::fs::set_permissions(&target, perm).unwrap();
        }
    }
    dst
}
