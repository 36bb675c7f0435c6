//! The command line: each subcommand runs and writes what it promises; bad input exits
//! non-zero with a message naming the file.

mod common;

use std::process::Command;

use common::{bundled_scene, TempDir};
use d3fields::io::npy;
use d3fields::io::npy::NpyArray;

fn d3fields() -> Command {
    Command::new(env!("CARGO_BIN_EXE_d3fields"))
}

fn run_ok(cmd: &mut Command) -> String {
    let out = cmd.output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{cmd:?} failed: {stderr}");
    String::from_utf8(out.stdout).unwrap()
}

#[test]
fn query_writes_every_output_and_timings() {
    let dir = TempDir::new("cli-query");
    let points = dir.path().join("p.npy");
    let pts: Vec<f32> = (0..50).flat_map(|i| [i as f32 * 0.01 - 0.25, 0.0, 0.02]).collect();
    npy::write(&points, &[50, 3], &pts).unwrap();
    let out = dir.path().join("out");
    for backend in ["cpu", "auto"] {
        let stdout = run_ok(
            d3fields()
                .args(["query"])
                .arg(bundled_scene())
                .args(["--frame", "2", "--points"])
                .arg(&points)
                .arg("--out")
                .arg(&out)
                .args(["--backend", backend, "--timings"]),
        );
        let line = stdout.lines().last().unwrap();
        let t: serde_json::Value = serde_json::from_str(line).unwrap();
        for key in ["load_ms", "upload_ms", "fuse_ms", "readback_ms"] {
            assert!(t[key].as_f64().unwrap() >= 0.0, "{key} in {line}");
        }
        let shape = |f: &str| NpyArray::read(&out.join(f)).unwrap().shape;
        assert_eq!(shape("dist.npy"), vec![50]);
        assert_eq!(shape("valid.npy"), vec![50]);
        assert_eq!(shape("features.npy"), vec![50, 128]);
        assert_eq!(shape("color.npy"), vec![50, 3]);
        assert_eq!(shape("instance.npy")[0], 50);
        let colour = NpyArray::read(&out.join("color.npy")).unwrap().to_f32();
        assert!(colour.iter().all(|c| (0.0..=1.0).contains(c)));
    }
    // --similarity R.npy: similarity.npy (N, K) equal to the cosine of features.npy with R, and
    // by default only dist and valid beside it.
    let features = NpyArray::read(&out.join("features.npy")).unwrap().to_f32();
    let refs: Vec<f32> = features[5 * 128..6 * 128].iter().chain(&features[17 * 128..18 * 128]).copied().collect();
    let refs_path = dir.path().join("r.npy");
    npy::write(&refs_path, &[2, 128], &refs).unwrap();
    let sim_out = dir.path().join("sim");
    let stdout = run_ok(
        d3fields()
            .args(["query"])
            .arg(bundled_scene())
            .args(["--frame", "2", "--points"])
            .arg(&points)
            .arg("--out")
            .arg(&sim_out)
            .args(["--backend", "cpu", "--timings", "--similarity"])
            .arg(&refs_path),
    );
    let t: serde_json::Value = serde_json::from_str(stdout.lines().last().unwrap()).unwrap();
    assert!(t["similarity_ms"].as_f64().unwrap() >= 0.0);
    let sim = NpyArray::read(&sim_out.join("similarity.npy")).unwrap();
    assert_eq!(sim.shape, vec![50, 2]);
    let sim = sim.to_f32();
    for (i, row) in features.chunks_exact(128).enumerate() {
        for (j, r) in refs.chunks_exact(128).enumerate() {
            let want = d3fields::correspond::cosine_similarity(r, row, 128)[0];
            assert!((sim[i * 2 + j] - want).abs() < 1e-5, "point {i} ref {j}: {} vs {want}", sim[i * 2 + j]);
        }
    }
    assert!((sim[5 * 2] - 1.0).abs() < 1e-5, "a point's own descriptor has cosine 1");
    assert!(sim_out.join("dist.npy").exists() && sim_out.join("valid.npy").exists());
    assert!(!sim_out.join("features.npy").exists());
    // --features-f16: features.npy as float16, the float32 descriptors rounded; dist beside it.
    let half_out = dir.path().join("half");
    run_ok(
        d3fields()
            .args(["query"])
            .arg(bundled_scene())
            .args(["--frame", "2", "--points"])
            .arg(&points)
            .arg("--out")
            .arg(&half_out)
            .args(["--backend", "cpu", "--features-f16", "--outputs", "dist,features"]),
    );
    let half = NpyArray::read(&half_out.join("features.npy")).unwrap();
    assert_eq!((half.dtype, half.shape.clone()), (d3fields::io::npy::DType::F16, vec![50, 128]));
    let rounded: Vec<f32> = features.iter().map(|&v| half::f16::from_f32(v).to_f32()).collect();
    assert_eq!(half.to_f32(), rounded);
    assert!(half_out.join("dist.npy").exists() && !half_out.join("valid.npy").exists());
    npy::write(&refs_path, &[2, 127], &refs[..254]).unwrap();
    let e = run_fail(
        d3fields()
            .args(["query"])
            .arg(bundled_scene())
            .args(["--points"])
            .arg(&points)
            .arg("--out")
            .arg(dir.path().join("bad"))
            .args(["--backend", "cpu", "--similarity"])
            .arg(&refs_path),
    );
    assert!(e.contains("128 descriptor channels"), "{e}");
}

#[test]
fn grid_writes_shaped_outputs() {
    let dir = TempDir::new("cli-grid");
    let out = dir.path().join("g");
    run_ok(
        d3fields()
            .arg("grid")
            .arg(bundled_scene())
            .args([
                "--lower",
                "-0.1,-0.1,0",
                "--upper",
                "0.1,0.1,0.05",
                "--step",
                "0.01",
                "--outputs",
                "dist,valid,color",
                "--backend",
                "cpu",
                "--out",
            ])
            .arg(&out),
    );
    assert_eq!(NpyArray::read(&out.join("dist.npy")).unwrap().shape, vec![20, 20, 5]);
    assert_eq!(NpyArray::read(&out.join("color.npy")).unwrap().shape, vec![20, 20, 5, 3]);
    assert!(!out.join("features.npy").exists());
    let meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("grid.json")).unwrap()).unwrap();
    assert_eq!(meta["shape"], serde_json::json!([20, 20, 5]));
}

#[test]
fn demo_writes_point_clouds() {
    let dir = TempDir::new("cli-demo");
    let stdout = run_ok(
        d3fields()
            .args(["demo", "--backend", "cpu", "--step", "0.01", "--scene"])
            .arg(bundled_scene())
            .arg("--out")
            .arg(dir.path()),
    );
    assert!(stdout.contains("surface"), "{stdout}");
    for f in ["mesh_rgb_camera_0.png", "mesh_instance_goal.png", "mesh_pca_camera_0.png"] {
        assert!(dir.path().join(f).exists(), "{f}");
    }
    for f in ["surface_rgb.ply", "surface_instance.ply", "surface_pca.ply"] {
        let bytes = std::fs::read(dir.path().join(f)).unwrap();
        let text = String::from_utf8_lossy(&bytes[..200.min(bytes.len())]).to_string();
        assert!(text.starts_with("ply\nformat binary_little_endian 1.0"), "{f}");
        let n: usize = text.lines().find_map(|l| l.strip_prefix("element vertex ")).unwrap().trim().parse().unwrap();
        assert!(n > 500, "{f}: only {n} surface points");
        let header_end = bytes.windows(11).position(|w| w == b"end_header\n").unwrap() + 11;
        assert_eq!(bytes.len() - header_end, n * 15, "{f}: body size");
    }
}

#[test]
fn associate_writes_instances_and_label_images() {
    let dir = TempDir::new("cli-assoc");
    run_ok(d3fields().arg("associate").arg(bundled_scene()).args(["--frame", "1", "--out"]).arg(dir.path()));
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("instances.json")).unwrap()).unwrap();
    let instances = json["instances"].as_array().unwrap();
    assert_eq!(instances.len(), 3);
    for (k, inst) in instances.iter().enumerate() {
        assert_eq!(inst["id"], serde_json::json!(k + 1));
        assert!(inst["label"].is_string() && inst["voxels"].as_u64().unwrap() >= 10);
        assert!(inst["views"].as_object().unwrap().len() >= 2);
        assert!((0.0..=1.0).contains(&inst["confidence"].as_f64().unwrap()));
    }
    for i in 0..4 {
        let img = image::open(dir.path().join(format!("camera_{i}.png"))).unwrap().to_luma8();
        assert_eq!(img.dimensions(), (640, 360));
        assert!(img.pixels().all(|p| p.0[0] <= 3), "consistent ids only");
        assert!(img.pixels().any(|p| p.0[0] > 0));
    }
}

#[test]
fn query_writes_consistent_instance_channels() {
    let dir = TempDir::new("cli-inst");
    let points = dir.path().join("p.npy");
    npy::write(&points, &[2, 3], &[0.0f32, 0.0, 0.02, 0.1, -0.1, 0.05]).unwrap();
    run_ok(
        d3fields()
            .arg("query")
            .arg(bundled_scene())
            .arg("--points")
            .arg(&points)
            .arg("--out")
            .arg(dir.path())
            .args(["--backend", "cpu"]),
    );
    // Background plus three consistent instances, whatever the detectors' per-view ids were.
    assert_eq!(NpyArray::read(&dir.path().join("instance.npy")).unwrap().shape, vec![2, 4]);
}

#[test]
fn mesh_correspond_and_pr_write_their_files() {
    let dir = TempDir::new("cli-mesh");
    let ply = dir.path().join("m.ply");
    let pca = dir.path().join("pca.npy");
    for _ in 0..2 {
        // The first run fits and saves the PCA, the second loads it.
        run_ok(
            d3fields()
                .arg("mesh")
                .arg(bundled_scene())
                .args(["--step", "0.01", "--color", "pca", "--backend", "cpu", "--pca"])
                .arg(&pca)
                .arg("--out")
                .arg(&ply),
        );
    }
    assert_eq!(NpyArray::read(&pca).unwrap().shape, vec![3, 128]);
    let bytes = std::fs::read(&ply).unwrap();
    let head = String::from_utf8_lossy(&bytes[..400]).to_string();
    assert!(head.contains("element face") && head.contains("property float nx"), "{head}");
    for i in 0..4 {
        assert!(dir.path().join(format!("m_camera_{i}.png")).exists());
    }
    assert!(dir.path().join("m_goal.png").exists());

    let out = dir.path().join("c");
    let stdout = run_ok(
        d3fields()
            .arg("correspond")
            .arg(bundled_scene())
            .args(["--step", "0.01", "--view", "1", "--pixel", "320,200", "--backend", "cpu", "--out"])
            .arg(&out),
    );
    assert!(stdout.contains("similarity"));
    let m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("matches.json")).unwrap()).unwrap();
    assert_eq!(m["matches"].as_array().unwrap().len(), 10);
    assert!(out.join("heat.ply").exists() && out.join("heat_camera_1.png").exists());

    let targets = dir.path().join("t.npy");
    npy::write(&targets, &[1, 3], &[-0.12f32, -0.08, 0.05]).unwrap();
    let out = dir.path().join("pr");
    let stdout = run_ok(
        d3fields()
            .arg("pr")
            .arg(bundled_scene())
            .args([
                "--step",
                "0.01",
                "--view",
                "goal",
                "--pixels",
                "320,180;300,200",
                "--radius",
                "0.05",
                "--backend",
                "cpu",
                "--targets",
            ])
            .arg(&targets)
            .arg("--out")
            .arg(&out),
    );
    let r: serde_json::Value = serde_json::from_str(stdout.lines().last().unwrap()).unwrap();
    assert!((0.0..=1.0).contains(&r["auc"].as_f64().unwrap()));
    let csv = std::fs::read_to_string(out.join("pr.csv")).unwrap();
    assert!(csv.starts_with("threshold,precision,recall\n") && csv.lines().count() == 202);
    assert!(out.join("pr.png").exists());

    let bad = d3fields().arg("mesh").arg(bundled_scene()).args(["--step", "0", "--out"]).arg(&ply).output().unwrap();
    assert!(!bad.status.success() && String::from_utf8_lossy(&bad.stderr).contains("step"));
    let bad = d3fields()
        .arg("correspond")
        .arg(bundled_scene())
        .args(["--view", "0", "--pixel", "900,5", "--out"])
        .arg(&out)
        .output()
        .unwrap();
    assert!(!bad.status.success() && String::from_utf8_lossy(&bad.stderr).contains("outside"));
}

#[test]
fn info_lists_adapters() {
    let stdout = run_ok(d3fields().arg("info"));
    assert!(stdout.contains("adapters found") && stdout.contains("auto backend"), "{stdout}");
}

/// A successful run prints no "error:" line, even where Mesa's device-select layer has no
/// display to ask (it printed "error: XDG_RUNTIME_DIR is invalid or not set" twice per engine).
#[test]
fn a_run_without_a_display_prints_no_error_lines() {
    let out = d3fields()
        .arg("info")
        .env_remove("XDG_RUNTIME_DIR")
        .env_remove("NODEVICE_SELECT")
        .env_remove("WAYLAND_DISPLAY")
        .env_remove("DISPLAY")
        .output()
        .unwrap();
    assert!(out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!stderr.contains("error"), "stderr of a successful run: {stderr}");
}

/// `D3F_ADAPTER` names one of hardware, software or any; anything else is an error (it was
/// silently "any").
#[test]
fn an_unknown_adapter_preference_is_an_error() {
    let stdout = run_ok(d3fields().arg("info").env("D3F_ADAPTER", "quantum"));
    assert!(stdout.contains("gpu backend:    unavailable: D3F_ADAPTER = 'quantum'"), "{stdout}");
    let dir = TempDir::new("cli-adapter");
    let points = dir.path().join("p.npy");
    npy::write(&points, &[1, 3], &[0.0f32; 3]).unwrap();
    let out = d3fields()
        .arg("query")
        .arg(bundled_scene())
        .arg("--points")
        .arg(&points)
        .arg("--out")
        .arg(dir.path().join("o"))
        .args(["--backend", "gpu"])
        .env("D3F_ADAPTER", "quantum")
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("expected hardware, software or any"));
}

#[test]
fn bad_input_exits_nonzero_naming_the_file() {
    let dir = TempDir::new("cli-bad");
    let points = dir.path().join("bad.npy");
    npy::write(&points, &[4, 2], &[0.0f32; 8]).unwrap();
    let out = d3fields()
        .arg("query")
        .arg(bundled_scene())
        .arg("--points")
        .arg(&points)
        .arg("--out")
        .arg(dir.path().join("o"))
        .args(["--backend", "cpu"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("bad.npy") && err.contains("(N, 3)"), "{err}");
    assert!(!dir.path().join("o").exists(), "nothing written on error");
    let good = dir.path().join("good.npy");
    npy::write(&good, &[1, 3], &[0.0f32; 3]).unwrap();
    let out = d3fields()
        .args(["query", "no/such/scene", "--points"])
        .arg(&good)
        .arg("--out")
        .arg(dir.path())
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("no/such/scene"));
}

/// Runs a command that must fail; returns its stderr.
fn run_fail(cmd: &mut Command) -> String {
    let out = cmd.output().unwrap();
    assert!(!out.status.success(), "{cmd:?} should have failed");
    String::from_utf8_lossy(&out.stderr).into_owned()
}

#[test]
fn track_writes_keypoints_and_images_and_rejects_bad_input() {
    let dir = TempDir::new("cli-track");
    let out = dir.path().join("track");
    let stdout = run_ok(
        d3fields()
            .arg("track")
            .arg(bundled_scene())
            .args(["--frames", "0..2", "--instances", "mug", "--keypoints", "40", "--backend", "cpu", "--out"])
            .arg(&out),
    );
    assert!(stdout.contains("frame 2"), "{stdout}");
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("keypoints.json")).unwrap()).unwrap();
    let instances = json["instances"].as_array().unwrap();
    assert_eq!(instances.len(), 2, "both mugs");
    for i in instances {
        assert_eq!(i["label"], "mug");
        let frames = i["frames"].as_array().unwrap();
        assert_eq!(frames.len(), 3);
        assert!(frames.iter().all(|f| f.as_array().unwrap().len() == 40));
        assert_eq!(i["confidence"].as_array().unwrap().len(), 3);
    }
    for t in 0..3 {
        for c in 0..4 {
            assert!(out.join(format!("frame_{t}_camera_{c}.png")).exists());
        }
    }
    for (args, says) in [
        (vec!["--frames", "0..9"], "not in the scene"),
        (vec!["--instances", "teapot"], "no instance 'teapot'"),
        (vec!["--keypoints", "0"], "at least 1"),
        (vec!["--pivot", "elbow"], "unknown --pivot"),
    ] {
        let stderr =
            run_fail(d3fields().arg("track").arg(bundled_scene()).args(&args).arg("--out").arg(dir.path().join("bad")));
        assert!(stderr.contains(says), "{args:?}: {stderr}");
    }
    // More keypoints than candidates: a stated clamp.
    let out2 = dir.path().join("many");
    let o = d3fields()
        .arg("track")
        .arg(bundled_scene())
        .args(["--frames", "0..1", "--instances", "duck", "--keypoints", "100000", "--backend", "cpu", "--out"])
        .arg(&out2)
        .output()
        .unwrap();
    assert!(o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("candidates: tracking that many keypoints"));
}

#[test]
fn plan_writes_the_plan_and_rejects_bad_input() {
    let dir = TempDir::new("cli-plan");
    let out = dir.path().join("plan");
    // Instance 3 is the moved mug of the bundled goal (ids are deterministic).
    let stdout = run_ok(
        d3fields()
            .arg("plan")
            .arg(bundled_scene())
            .args(["--object", "3", "--samples", "256", "--iters", "10", "--backend", "cpu", "--out"])
            .arg(&out),
    );
    assert!(stdout.contains("pick-place: task loss"), "{stdout}");
    let plan: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("plan.json")).unwrap()).unwrap();
    assert_eq!(plan["task"], "pick-place");
    assert_eq!(plan["object"]["label"], "mug");
    assert_eq!(plan["actions"].as_array().unwrap().len(), 1);
    assert_eq!(plan["cost"].as_array().unwrap().len(), 10);
    let m = plan["object_transform"].as_array().unwrap();
    assert_eq!(m.len(), 4);
    assert_eq!(m[3], serde_json::json!([0.0, 0.0, 0.0, 1.0]));
    let kp = plan["predicted_keypoints"].as_array().unwrap();
    assert_eq!(kp.len(), plan["keypoints"].as_array().unwrap().len());
    assert!(out.join("plan.png").exists());
    // A push plan runs too.
    run_ok(
        d3fields()
            .arg("plan")
            .arg(bundled_scene())
            .args(["--object", "3", "--task", "push", "--samples", "64", "--iters", "3", "--backend", "cpu", "--out"])
            .arg(dir.path().join("push")),
    );
    let bad = |args: &[&str]| {
        run_fail(d3fields().arg("plan").arg(bundled_scene()).args(args).arg("--out").arg(dir.path().join("bad")))
    };
    assert!(bad(&["--object", "mug"]).contains("name one by id"));
    assert!(bad(&["--object", "9"]).contains("no instance 9"));
    assert!(bad(&["--object", "3", "--samples", "0"]).contains("zero samples"));
    assert!(bad(&["--object", "3", "--horizon", "0"]).contains("horizon 0"));
    assert!(bad(&["--object", "3", "--task", "throw"]).contains("unknown task"));
    assert!(bad(&["--object", "3", "--goal", "/nonexistent-goal"]).contains("nonexistent-goal"));
    assert!(bad(&["--object", "3", "--dynamics", "learned"]).contains("use it with the push task"));
    assert!(bad(&["--object", "3", "--task", "push", "--dynamics", "magic"]).contains("unknown dynamics"));
    assert!(bad(&["--object", "3", "--task", "push", "--dynamics", "learned"]).contains("at most 64"));
    assert!(bad(&["--object", "3", "--task", "push", "--dynamics", "learned:/nonexistent.safetensors"])
        .contains("nonexistent.safetensors"));
    assert!(!dir.path().join("bad").exists(), "nothing written for a failed plan");
    // The learned push model (the shipped one) plans a push on 40 keypoints.
    let learned = dir.path().join("learned");
    run_ok(
        d3fields()
            .arg("plan")
            .arg(bundled_scene())
            .args(["--object", "3", "--task", "push", "--dynamics", "learned", "--keypoints", "40"])
            .args(["--samples", "64", "--iters", "3", "--backend", "cpu", "--out"])
            .arg(&learned),
    );
    let plan: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(learned.join("plan.json")).unwrap()).unwrap();
    assert_eq!(plan["task"], "push-learned");
    assert_eq!(plan["actions"].as_array().unwrap().len(), 3);
}

/// `rearrange` observes the recording and picks and places the mug the goal moved (instance 3);
/// a push session answers a push no longer than the push model's; bad input writes nothing.
#[test]
fn rearrange_writes_one_decision_and_rejects_bad_input() {
    let dir = TempDir::new("cli-rearrange");
    let out = dir.path().join("pick");
    let stdout = run_ok(d3fields().arg("rearrange").arg(bundled_scene()).args(["--backend", "cpu", "--out"]).arg(&out));
    assert!(stdout.contains("action 1: pick-place object 3"), "{stdout}");
    let action: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("action.json")).unwrap()).unwrap();
    assert_eq!(action["action"]["kind"], "pick-place");
    assert_eq!(action["action"]["object"], 3);
    assert_eq!(action["frames"], serde_json::json!([0, 1, 2, 3]));
    let statuses: Vec<&str> =
        action["candidates"].as_array().unwrap().iter().map(|c| c["status"].as_str().unwrap()).collect();
    assert_eq!(statuses, ["chosen", "placed", "placed"], "{action}");
    assert!(out.join("action.png").exists());

    let push = dir.path().join("push");
    run_ok(
        d3fields()
            .arg("rearrange")
            .arg(bundled_scene())
            .args(["--task", "push", "--frames", "3..3", "--samples", "256", "--iters", "5", "--backend", "cpu"])
            .arg("--out")
            .arg(&push),
    );
    let action: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(push.join("action.json")).unwrap()).unwrap();
    assert_eq!(action["action"]["kind"], "push", "{action}");
    let (a, b) = (&action["action"]["start"], &action["action"]["end"]);
    let length = ((a[0].as_f64().unwrap() - b[0].as_f64().unwrap()).powi(2)
        + (a[1].as_f64().unwrap() - b[1].as_f64().unwrap()).powi(2))
    .sqrt();
    let longest = f64::from(d3fields::plan::dynamics::Push::default().max_length);
    assert!(length <= longest + 1e-5, "a {length} m push, longer than the model's {longest} m");
    let planned_with: Vec<&str> =
        action["candidates"].as_array().unwrap().iter().filter_map(|c| c["planned_with"].as_str()).collect();
    assert_eq!(planned_with, ["push"; 3], "{action}");
    // The shipped learned model with --confirm-placed: every plan is the learned model's or,
    // for an object it would leave, the rule's.
    let confirm = dir.path().join("confirm");
    run_ok(
        d3fields()
            .arg("rearrange")
            .arg(bundled_scene())
            .args(["--task", "push", "--dynamics", "learned", "--confirm-placed", "--frames", "3..3"])
            .args(["--samples", "256", "--iters", "5", "--backend", "cpu", "--out"])
            .arg(&confirm),
    );
    let action: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(confirm.join("action.json")).unwrap()).unwrap();
    for c in action["candidates"].as_array().unwrap() {
        let (with, status) = (c["planned_with"].as_str().unwrap(), c["status"].as_str().unwrap());
        assert!(with == "push-learned" || (with == "push" && status != "placed"), "{action}");
    }

    let bad = |args: &[&str]| {
        run_fail(d3fields().arg("rearrange").arg(bundled_scene()).args(args).arg("--out").arg(dir.path().join("bad")))
    };
    assert!(bad(&["--frames", "2..9"]).contains("frames 2..9"));
    assert!(bad(&["--goal", "/nonexistent-goal"]).contains("nonexistent-goal"));
    assert!(bad(&["--dynamics", "learned"]).contains("use it with the push task"));
    assert!(!dir.path().join("bad").exists(), "nothing written for a failed run");
}

/// `dynamics eval` scores the shipped learned push model against the analytic rule on the
/// shipped held-out episodes (seeds no training episode used): the learned model's one-push
/// error is the lower (the target of the learned-dynamics work).
#[test]
fn dynamics_eval_scores_the_shipped_model_on_held_out_episodes() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("data/dynamics");
    let stdout = run_ok(
        d3fields().args(["dynamics", "eval"]).arg(root.join("push.safetensors")).arg(root.join("episodes/eval")),
    );
    let v: serde_json::Value = serde_json::from_str(stdout.trim()).unwrap();
    let (l, a) = (v["learned_mm"].as_f64().unwrap(), v["analytic_mm"].as_f64().unwrap());
    assert!(v["steps"].as_u64().unwrap() > 50, "{v}");
    assert!(l > 0.0 && l < a, "learned {l} mm vs analytic {a} mm");
    // The recorded keypoints' own rigid motion, the floor of every planar-pose prediction.
    let fit = v["rigid_fit_mm"].as_f64().unwrap();
    assert!(fit > 0.0 && fit < l, "rigid fit {fit} mm vs learned {l} mm");
    // The held-out episodes recorded the true poses: every push is scored against them too.
    assert_eq!(v["truth_steps"], v["steps"], "{v}");
    for key in ["learned_truth_mm", "analytic_truth_mm", "tracking_mm"] {
        assert!(v[key].as_f64().unwrap() > 0.0, "{key}: {v}");
    }
    assert!(
        v["by_object"]["duck"]["steps"].as_u64().unwrap() > 0 && v["by_object"]["shoe"]["steps"].as_u64().unwrap() > 0
    );
    let dir = TempDir::new("cli-dynamics");
    std::fs::write(dir.path().join("bad.safetensors"), b"\x10\0\0\0\0\0\0\0{not json}").unwrap();
    let e = run_fail(
        d3fields().args(["dynamics", "eval"]).arg(dir.path().join("bad.safetensors")).arg(root.join("episodes/eval")),
    );
    assert!(e.contains("bad.safetensors"), "{e}");
    let e = run_fail(d3fields().args(["dynamics", "eval"]).arg(root.join("push.safetensors")).arg(dir.path()));
    assert!(e.contains("no episode_"), "{e}");
}

/// `mesh` meshes observed surfaces by default, `--closed` the watertight variant; `--instances`
/// writes one PLY per consistent instance and the background; `--evaluate` prints the scores.
#[test]
fn mesh_writes_instances_and_scores() {
    let dir = TempDir::new("cli-mesh-instances");
    let ply = dir.path().join("m.ply");
    let score = |closed: bool| -> serde_json::Value {
        let mut cmd = d3fields();
        cmd.arg("mesh").arg(bundled_scene()).args(["--step", "0.008", "--backend", "cpu", "--instances", "--evaluate"]);
        cmd.arg(bundled_scene()).arg("--out").arg(&ply);
        if closed {
            cmd.arg("--closed");
        }
        let stdout = run_ok(&mut cmd);
        let line = stdout.lines().find(|l| l.contains("accuracy_p90_m")).expect("a score line");
        serde_json::from_str(line).unwrap()
    };
    let (observed, closed) = (score(false), score(true));
    for f in ["m_background.ply", "m_instance_1_duck.ply", "m_instance_2_mug.ply", "m_instance_3_mug.ply"] {
        assert!(dir.path().join(f).exists(), "{f}");
    }
    let p90 = |v: &serde_json::Value| v["accuracy_p90_m"].as_f64().unwrap();
    assert!(p90(&observed) < 0.005 && p90(&closed) > 2.0 * p90(&observed), "{observed} vs {closed}");
    assert!(observed["completeness"].as_f64().unwrap() > 0.9, "{observed}");
}

#[test]
fn mesh_frames_writes_one_mesh_per_frame_and_rejects_missing_frames() {
    let dir = TempDir::new("cli-mesh-frames");
    let out = dir.path().join("seq");
    let stdout = run_ok(
        d3fields()
            .arg("mesh")
            .arg(bundled_scene())
            .args(["--step", "0.01", "--backend", "cpu", "--frames", "1..2", "--timings", "--out"])
            .arg(&out),
    );
    for t in [1, 2] {
        let ply = out.join(format!("frame_{t}.ply"));
        assert!(std::fs::metadata(&ply).unwrap().len() > 1000, "{}", ply.display());
    }
    assert!(!out.join("frame_0.ply").exists() && !out.join("frame_3.ply").exists());
    let frames: Vec<u64> = stdout
        .lines()
        .filter(|l| l.contains("mesh_ms"))
        .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap()["frame"].as_u64().unwrap())
        .collect();
    assert_eq!(frames, vec![1, 2]);
    let bad = d3fields()
        .arg("mesh")
        .arg(bundled_scene())
        .args(["--step", "0.01", "--backend", "cpu", "--frames", "7..9", "--out"])
        .arg(dir.path().join("none"))
        .output()
        .unwrap();
    assert!(!bad.status.success());
    let stderr = String::from_utf8_lossy(&bad.stderr);
    assert!(stderr.contains("frames 7..9"), "{stderr}");
}

/// A command killed by SIGTERM or SIGINT at any moment leaves only complete files (every `.npy`
/// as long as its header says, every JSON parseable) and no temporary file, and exits with
/// 128 + the signal.
#[cfg(unix)]
#[test]
fn an_interrupted_grid_leaves_no_half_written_file() {
    let dir = TempDir::new("cli-interrupt");
    let grid = |out: &std::path::Path| {
        let mut cmd = d3fields();
        cmd.arg("grid")
            .arg(bundled_scene())
            .args(["--lower", "-0.35,-0.35,-0.02", "--upper", "0.35,0.35,0.25", "--step", "0.006", "--backend", "cpu"])
            .arg("--out")
            .arg(out)
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null());
        cmd
    };
    // The kills land at fractions of a whole run's time on this machine, the later ones while
    // the outputs (a 315 MB descriptor grid first) are being written.
    let started = std::time::Instant::now();
    assert!(grid(&dir.path().join("whole")).status().unwrap().success());
    let whole = started.elapsed();
    let mut seen_files = 0;
    for (i, fraction) in [0.1, 0.3, 0.5, 0.7, 0.8, 0.9, 0.95].into_iter().enumerate() {
        let delay_ms = (whole.as_secs_f64() * fraction * 1e3) as u64;
        let out = dir.path().join(format!("run{i}"));
        let mut child = grid(&out).spawn().unwrap();
        std::thread::sleep(std::time::Duration::from_millis(delay_ms));
        let signal = if i % 2 == 0 { libc::SIGTERM } else { libc::SIGINT };
        // SAFETY: sends a signal to the child we spawned (still ours: not yet waited for).
        unsafe { libc::kill(child.id() as libc::pid_t, signal) };
        let status = child.wait().unwrap();
        assert!(status.success() || status.code() == Some(128 + signal), "run {i}: {status:?}");
        for entry in std::fs::read_dir(&out).into_iter().flatten() {
            let path = entry.unwrap().path();
            let name = path.file_name().unwrap().to_string_lossy().into_owned();
            assert!(!name.starts_with('.'), "run {i} (killed after {delay_ms} ms) left {name}");
            let bytes = std::fs::read(&path).unwrap();
            if name.ends_with(".npy") {
                // The project's reader refuses a file shorter than its header says.
                let complete = d3fields::io::npy::NpyArray::read(&path).is_ok();
                assert!(complete, "run {i}: {name} is incomplete ({} bytes)", bytes.len());
            } else if name.ends_with(".json") {
                serde_json::from_slice::<serde_json::Value>(&bytes).unwrap_or_else(|e| panic!("run {i}: {name}: {e}"));
            }
            seen_files += 1;
        }
    }
    eprintln!("a whole run took {whole:?}; the interrupted runs left {seen_files} complete files");
}

/// `d3fields ARGS...` (strings and paths alike).
fn cli(args: &[&dyn AsRef<std::ffi::OsStr>]) -> Command {
    let mut c = d3fields();
    c.args(args.iter().map(|a| a.as_ref()));
    c
}

#[test]
fn features_writes_a_scene_with_dinov2_maps_and_rejects_a_missing_model() {
    let dir = TempDir::new("cli-features");
    let model = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/dinov2/reg_d2_w96.safetensors");
    let (scene0, out) = (bundled_scene(), dir.path().join("scene"));
    let text = run_ok(&mut cli(&[&"features", &scene0, &"--model", &model, &"--bgr", &"--out", &out]));
    assert!(text.contains("4 frames × 4 views: 96-channel float32 maps"), "{text}");
    let scene = d3fields::scene::Scene::open(&out).unwrap();
    assert_eq!(scene.frames(), &[0, 1, 2, 3]);
    let frame = scene.frame(2).unwrap();
    assert_eq!(frame.feature_channels(), Some(96));
    // The map written is the model's map of that view's colour image.
    let m = d3fields::dinov2::Dinov2::load(&model).unwrap();
    let again = m
        .frame_features(
            &d3fields::scene::Scene::open(&scene0).unwrap().frame(2).unwrap(),
            d3fields::dinov2::ChannelOrder::Bgr,
        )
        .unwrap();
    assert_eq!(frame.views()[3].features.as_ref().unwrap().data, again.views()[3].features.as_ref().unwrap().data);
    assert_eq!(scene.goal_features().unwrap().unwrap().channels, 96);
    // `--f16` writes the same maps rounded to float16 (`<f2`); on a GPU engine with the model in
    // float16 (`--f16-model`) they are the GPU's, within parity_vit's float16 bound (1e-2).
    let map = |dir: &std::path::Path| NpyArray::read(&dir.join("camera_3/features/2.npy")).unwrap();
    let want = map(&out).to_f32();
    let half = dir.path().join("half");
    let args = ["--backend", "cpu", "--bgr", "--f16"];
    let text = run_ok(cli(&[&"features", &scene0, &"--model", &model, &"--out", &half]).args(args));
    assert!(text.contains("96-channel float16 maps"), "{text}");
    let rounded: Vec<f32> = want.iter().map(|&v| half::f16::from_f32(v).to_f32()).collect();
    assert_eq!(map(&half).to_f32(), rounded, "float16 maps are the float32 ones rounded");
    if common::gpu_backend().is_some() {
        // Frame 0 alone keeps the software adapter's run short.
        let one = common::copy_frame0("cli-features-gpu", false);
        let on_gpu = dir.path().join("gpu");
        let args = ["--backend", "gpu", "--bgr", "--f16-model"];
        run_ok(cli(&[&"features", &one.path(), &"--model", &model, &"--out", &on_gpu]).args(args));
        let frame0 = |dir: &std::path::Path| NpyArray::read(&dir.join("camera_3/features/0.npy")).unwrap().to_f32();
        let (got, want) = (frame0(&on_gpu), frame0(&out));
        let d = got.iter().zip(&want).map(|(a, b)| (a - b).abs()).fold(0.0, f32::max);
        assert!(d > 0.0 && d < 1e-2, "GPU float16 model against the CPU's float32 maps: max |Δ| {d}");
    }
    // Every other command runs on it: a query fuses the new maps.
    let pts = dir.path().join("p.npy");
    d3fields::io::npy::write(&pts, &[1, 3], &[0.0f32, 0.0, 0.02]).unwrap();
    run_ok(&mut cli(&[&"query", &out, &"--points", &pts, &"--out", &dir.path().join("q")]));
    // --features dinov2:PATH on a command computes the maps on the fly (RGB): the values of the
    // scene `features` writes without --bgr.
    let (q2, q3, rgb) = (dir.path().join("q2"), dir.path().join("q3"), dir.path().join("rgb"));
    let model_arg = format!("dinov2:{}", model.display());
    let features = ["--outputs", "features"];
    run_ok(cli(&[&"query", &scene0, &"--points", &pts, &"--features", &model_arg, &"--out", &q2]).args(features));
    run_ok(&mut cli(&[&"features", &scene0, &"--model", &model, &"--out", &rgb]));
    run_ok(cli(&[&"query", &rgb, &"--points", &pts, &"--out", &q3]).args(features));
    let a = d3fields::io::npy::NpyArray::read(&q2.join("features.npy")).unwrap();
    let b = d3fields::io::npy::NpyArray::read(&q3.join("features.npy")).unwrap();
    assert_eq!(a.shape, vec![1, 96]);
    assert_eq!(a.to_f32(), b.to_f32(), "on the fly equals the written scene");
    let q4 = dir.path().join("q4");
    let err = run_fail(&mut cli(&[&"query", &scene0, &"--points", &pts, &"--features", &"dinov3", &"--out", &q4]));
    assert!(err.contains("expected `recording`, `dinov2:"), "{err}");
    // Tracking with maps computed on the fly follows the same keypoints as on the written scene.
    let (t1, t2) = (dir.path().join("t1"), dir.path().join("t2"));
    let short = ["--frames", "0..1", "--keypoints", "10"];
    run_ok(cli(&[&"track", &scene0, &"--features", &model_arg, &"--out", &t1]).args(short));
    run_ok(cli(&[&"track", &rgb, &"--out", &t2]).args(short));
    assert_eq!(std::fs::read(t1.join("keypoints.json")).unwrap(), std::fs::read(t2.join("keypoints.json")).unwrap());
    // Planning and a rearrangement decision with the frame's and the goal image's maps computed
    // on the fly: the same results as on the written scene (timings aside).
    let strip = |path: std::path::PathBuf| {
        let mut v: serde_json::Value = serde_json::from_slice(&std::fs::read(path).unwrap()).unwrap();
        for k in ["timings_ms", "decision_ms", "observe_ms"] {
            v.as_object_mut().unwrap().remove(k);
        }
        v
    };
    for (cmd, file, extra) in [("plan", "plan.json", &["--object", "3"][..]), ("rearrange", "action.json", &[][..])] {
        let (a, b) = (dir.path().join(format!("{cmd}1")), dir.path().join(format!("{cmd}2")));
        let quick = ["--samples", "64", "--iters", "3"];
        run_ok(cli(&[&cmd, &scene0, &"--features", &model_arg, &"--out", &a]).args(extra).args(quick));
        run_ok(cli(&[&cmd, &rgb, &"--out", &b]).args(extra).args(quick));
        assert_eq!(strip(a.join(file)), strip(b.join(file)), "{cmd}");
    }
    // A mesh coloured by the descriptors' PCA with maps computed on the fly is the written
    // scene's, byte for byte; other colourings do not compute maps but still check the flag.
    let (m1, m2) = (dir.path().join("m1/m.ply"), dir.path().join("m2/m.ply"));
    run_ok(&mut cli(&[&"mesh", &scene0, &"--color", &"pca", &"--features", &model_arg, &"--out", &m1]));
    run_ok(&mut cli(&[&"mesh", &rgb, &"--color", &"pca", &"--out", &m2]));
    assert_eq!(std::fs::read(&m1).unwrap(), std::fs::read(&m2).unwrap(), "mesh colours from maps on the fly");
    let err = run_fail(&mut cli(&[&"mesh", &scene0, &"--features", &"dinov3", &"--out", &dir.path().join("m3.ply")]));
    assert!(err.contains("expected `recording`, `dinov2:"), "{err}");
    // The demo with maps computed on the fly: every file it writes from descriptors is the
    // written scene's.
    let (d1, d2) = (dir.path().join("d1"), dir.path().join("d2"));
    let demo = ["--backend", "cpu", "--step", "0.01"];
    let text = run_ok(cli(&[&"demo", &"--scene", &scene0, &"--features", &model_arg, &"--out", &d1]).args(demo));
    assert!(text.contains("96 descriptor channels"), "{text}");
    run_ok(cli(&[&"demo", &"--scene", &rgb, &"--out", &d2]).args(demo));
    for f in ["surface_pca.ply", "mesh_pca_camera_0.png", "tracking/keypoints.json"] {
        assert_eq!(std::fs::read(d1.join(f)).unwrap(), std::fs::read(d2.join(f)).unwrap(), "demo {f}");
    }
    // Commands that would mix recorded and computed maps refuse it.
    let c = dir.path().join("c");
    let err = run_fail(&mut cli(&[
        &"correspond",
        &scene0,
        &"--view",
        &"goal",
        &"--pixel",
        &"10,10",
        &"--features",
        &model_arg,
        &"--out",
        &c,
    ]));
    assert!(err.contains("--view goal with --features dinov2"), "{err}");
    let x = dir.path().join("x");
    let err = run_fail(&mut cli(&[&"features", &scene0, &"--model", &"no/such.safetensors", &"--out", &x]));
    assert!(err.contains("no/such.safetensors") && err.contains("convert-dinov2"), "{err}");
    assert!(!x.exists(), "nothing is written for a missing model");
}

#[test]
fn dinov2_maps_on_a_gpu_engine_fuse_and_plan_as_the_host_computes_them() {
    // On a GPU engine `--features dinov2:PATH` computes the maps on the device and hands them
    // to the fusion there (`app::device_field`); the fused descriptors equal the CPU backend's
    // host-computed ones within the GPU kernel's rounding (tests/parity_vit.rs). One camera of
    // the bundled scene keeps the software adapter's run short.
    if common::gpu_backend().is_none() {
        return;
    }
    let dir = common::copy_frame0("cli-dinov2-gpu", true);
    for i in 1..4 {
        std::fs::remove_dir_all(dir.path().join(format!("camera_{i}"))).unwrap();
    }
    let json = dir.path().join("scene.json");
    let mut config: serde_json::Value = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
    config["cameras"] = 1.into();
    config["frames"] = 1.into();
    std::fs::write(&json, serde_json::to_vec(&config).unwrap()).unwrap();
    let model = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/dinov2/reg_d2_w96.safetensors");
    let model_arg = format!("dinov2:{}", model.display());
    let pts = dir.path().join("p.npy");
    let points: Vec<f32> =
        (0..50).flat_map(|i| [0.01 * (i % 10) as f32 - 0.05, 0.01 * (i / 10) as f32 - 0.02, 0.0]).collect();
    npy::write(&pts, &[50, 3], &points).unwrap();
    let mut got = Vec::new();
    // `dinov2-f16:` holds the model in float16 weights and activations on the GPU.
    let f16_arg = format!("dinov2-f16:{}", model.display());
    for (backend, features) in [("cpu", &model_arg), ("gpu", &model_arg), ("gpu", &f16_arg)] {
        let out = dir.path().join(format!("q_{backend}_{}", got.len()));
        run_ok(&mut cli(&[
            &"query",
            &dir.path(),
            &"--points",
            &pts,
            &"--features",
            features,
            &"--backend",
            &backend,
            &"--outputs",
            &"features,valid",
            &"--out",
            &out,
        ]));
        got.push(NpyArray::read(&out.join("features.npy")).unwrap());
        assert_eq!(got[got.len() - 1].shape, vec![50, 96], "{backend}");
    }
    let worst =
        |a: &NpyArray, b: &NpyArray| a.to_f32().iter().zip(b.to_f32()).map(|(a, b)| (a - b).abs()).fold(0.0, f32::max);
    // The maps' bound in tests/parity_vit.rs (1e-4), through a convex combination of taps.
    let d = worst(&got[0], &got[1]);
    assert!(d < 2e-4, "GPU against CPU fused descriptors: max |Δ| {d}");
    // Float16's bound there against float32 (1e-2), the same way; not the float32 maps.
    let d = worst(&got[0], &got[2]);
    assert!(d < 2e-2 && d > 0.0, "float16 GPU against float32 CPU fused descriptors: max |Δ| {d}");
    // Planning on the device's maps (keypoints, their descriptors and the goal match from the
    // field the device fused; the goal image's map computed on the device too): the CPU's plan, to rounding.
    copy_dir(&bundled_scene().join("goal"), &dir.path().join("goal"));
    let mut actions = Vec::new();
    for backend in ["cpu", "gpu"] {
        let out = dir.path().join(format!("plan_{backend}"));
        let quick = ["--object", "3", "--samples", "64", "--iters", "3", "--backend", backend];
        run_ok(cli(&[&"plan", &dir.path(), &"--features", &model_arg, &"--out", &out]).args(quick));
        let plan: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("plan.json")).unwrap()).unwrap();
        let flat: Vec<f64> = plan["actions"]
            .as_array()
            .unwrap()
            .iter()
            .flat_map(|a| a.as_array().unwrap().iter().map(|v| v.as_f64().unwrap()))
            .collect();
        actions.push(flat);
    }
    assert_eq!(actions[0].len(), actions[1].len());
    let worst = actions[0].iter().zip(&actions[1]).map(|(a, b)| (a - b).abs()).fold(0.0, f64::max);
    assert!(worst < 1e-4, "GPU against CPU planned actions: max |Δ| {worst} ({actions:?})");
    // A rearrangement decision the same way (the model prepared once on the GPU for the goal
    // image and the session's frames): on one camera both backends stop with the same typed
    // error.
    let mut errors = Vec::new();
    for backend in ["cpu", "gpu"] {
        let out = dir.path().join(format!("rearrange_{backend}"));
        let quick = ["--samples", "64", "--iters", "3", "--backend", backend];
        let err = run_fail(cli(&[&"rearrange", &dir.path(), &"--features", &model_arg, &"--out", &out]).args(quick));
        errors.push(err.lines().filter(|l| l.starts_with("error")).collect::<Vec<_>>().join("\n"));
    }
    assert!(!errors[0].is_empty() && errors[0] == errors[1], "{errors:?}");
    // A mesh coloured by the PCA of the device's maps (fitted on the fused descriptors at its
    // vertices, the maps never on the host): the CPU's directions, to rounding.
    let mut fits = Vec::new();
    for backend in ["cpu", "gpu"] {
        let (ply, pca) =
            (dir.path().join(format!("mesh_{backend}.ply")), dir.path().join(format!("pca_{backend}.npy")));
        let args = ["--color", "pca", "--step", "0.01", "--backend", backend];
        run_ok(cli(&[&"mesh", &dir.path(), &"--features", &model_arg, &"--pca", &pca, &"--out", &ply]).args(args));
        assert!(std::fs::metadata(&ply).unwrap().len() > 1000, "{backend}");
        fits.push(NpyArray::read(&pca).unwrap().to_f32());
    }
    // Unit directions from descriptors within 2e-4 of each other; 1e-3 leaves the power
    // iteration's own convergence room.
    for k in 0..3 {
        let dot: f32 =
            fits[0][k * 96..(k + 1) * 96].iter().zip(&fits[1][k * 96..(k + 1) * 96]).map(|(a, b)| a * b).sum();
        assert!(dot > 1.0 - 1e-3, "PCA component {k}: GPU · CPU = {dot}");
    }
    // A correspondence query whose source pixel is sampled from the device's maps (only its
    // four cells come back): the CPU's heat map, to the fused descriptors' rounding.
    let mut best = Vec::new();
    for backend in ["cpu", "gpu"] {
        let out = dir.path().join(format!("corr_{backend}"));
        let args = ["--view", "0", "--pixel", "320,200", "--step", "0.01", "--backend", backend];
        run_ok(cli(&[&"correspond", &dir.path(), &"--features", &model_arg, &"--out", &out]).args(args));
        let m: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("matches.json")).unwrap()).unwrap();
        best.push(m["matches"][0]["similarity"].as_f64().unwrap());
    }
    assert!((best[0] - best[1]).abs() < 1e-3, "best similarity: CPU {} GPU {}", best[0], best[1]);
}

/// Copies a folder of files (one level of subfolders deep is enough for a scene's goal).
fn copy_dir(from: &std::path::Path, to: &std::path::Path) {
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        let target = to.join(e.file_name());
        if e.file_type().unwrap().is_dir() {
            copy_dir(&e.path(), &target);
        } else {
            std::fs::create_dir_all(to).unwrap();
            std::fs::copy(e.path(), &target).unwrap();
        }
    }
}
