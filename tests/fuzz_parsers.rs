//! Mutation fuzzing of every scene parser: `.npy` (header, dtype, shape), depth, colour and mask
//! PNGs, mask and scene JSON, camera files, the goal folder and PCA files. Each case mutates one
//! file of a copy of the bundled frame 0 (bit flips, truncation, overwritten runs, inserted
//! bytes, rewritten `.npy` shapes and dtypes, rewritten JSON numbers, random bytes) and loads the
//! scene; it must give a typed error or a valid frame, never a panic, and never allocate more
//! than [`MAX_ALLOCATION`] at once (a parser that trusts a header's size would).
//!
//! `D3F_FUZZ_CASES` (default [`DEFAULT_CASES`], kept small for CI) sets the number of cases;
//! `D3F_SEED` replays a run.

mod common;

use std::alloc::{GlobalAlloc, Layout, System};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};

use common::{bundled_scene, seed, Rng, TempDir};
use d3fields::scene::Scene;
use d3fields::Projection;

/// Cases run in CI (about 10 ms each in the test profile).
const DEFAULT_CASES: usize = 400;

/// The largest single allocation a case may make: the whole bundled frame decodes to about
/// 10 MB (four 640×360 depth, colour and mask images, 580 kB descriptor maps), so anything near
/// this bound came from a size read out of a header rather than from the data.
const MAX_ALLOCATION: usize = 256 << 20;

/// Counts the largest allocation since the last reset.
struct Counting;

static LARGEST: AtomicUsize = AtomicUsize::new(0);

// SAFETY: forwards to the system allocator unchanged; only records sizes.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        LARGEST.fetch_max(layout.size(), Ordering::Relaxed);
        // SAFETY: the caller's contract is the system allocator's.
        unsafe { System.alloc(layout) }
    }
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        LARGEST.fetch_max(layout.size(), Ordering::Relaxed);
        // SAFETY: as above.
        unsafe { System.alloc_zeroed(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: as above.
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        LARGEST.fetch_max(new_size, Ordering::Relaxed);
        // SAFETY: as above.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static ALLOCATOR: Counting = Counting;

/// Every file frame 0 of the bundled scene reads, relative to the scene.
fn files() -> Vec<String> {
    let mut f = vec!["scene.json".to_string()];
    for i in 0..4 {
        for name in [
            "camera_params.npy",
            "camera_extrinsics.npy",
            "color/0.png",
            "depth/0.png",
            "features/0.npy",
            "masks/0.png",
            "masks/0.json",
        ] {
            f.push(format!("camera_{i}/{name}"));
        }
    }
    for name in
        ["camera_params.npy", "camera_extrinsics.npy", "color/0.png", "features/0.npy", "masks/0.png", "masks/0.json"]
    {
        f.push(format!("goal/{name}"));
    }
    f
}

/// A copy of the bundled frame 0 (every layer and the goal), writable.
fn copy_scene(dst: &Path) {
    for f in files() {
        let target = dst.join(&f);
        std::fs::create_dir_all(target.parent().unwrap()).unwrap();
        std::fs::write(&target, std::fs::read(bundled_scene().join(&f)).unwrap()).unwrap();
    }
}

/// One mutation of `bytes` (a file named `name`), and what it was.
fn mutate(rng: &mut Rng, name: &str, bytes: &[u8]) -> (Vec<u8>, String) {
    let mut b = bytes.to_vec();
    let n = b.len().max(1);
    let kinds = if name.ends_with(".npy") {
        8
    } else if name.ends_with(".json") {
        7
    } else {
        6
    };
    match rng.below(kinds) {
        0 => {
            let flips = 1 + rng.below(8);
            for _ in 0..flips {
                let i = rng.below(n).min(b.len().saturating_sub(1));
                if !b.is_empty() {
                    b[i] ^= 1 << rng.below(8);
                }
            }
            (b, format!("{flips} bit flips"))
        }
        1 => {
            let len = rng.below(n);
            b.truncate(len);
            (b, format!("truncated to {len} bytes"))
        }
        2 => {
            let (at, len) = (rng.below(n), 1 + rng.below(64));
            for i in at..(at + len).min(b.len()) {
                b[i] = rng.next_u64() as u8;
            }
            (b, format!("{len} random bytes at {at}"))
        }
        3 => {
            let at = rng.below(n).min(b.len());
            let extra: Vec<u8> = (0..1 + rng.below(32)).map(|_| rng.next_u64() as u8).collect();
            let len = extra.len();
            b.splice(at..at, extra);
            (b, format!("{len} bytes inserted at {at}"))
        }
        4 => {
            let len = rng.below(4096);
            ((0..len).map(|_| rng.next_u64() as u8).collect(), format!("{len} random bytes"))
        }
        5 => (Vec::new(), "empty".into()),
        6 if name.ends_with(".json") => {
            let text = String::from_utf8_lossy(bytes).into_owned();
            let replacement =
                ["-1", "1e300", "4294967296", "18446744073709551616", "NaN", "null", "[]", "\"x\""][rng.below(8)];
            let digits: Vec<usize> = text.char_indices().filter(|(_, c)| c.is_ascii_digit()).map(|(i, _)| i).collect();
            if digits.is_empty() {
                return (b, "unchanged".into());
            }
            let at = digits[rng.below(digits.len())];
            let end = text[at..].find(|c: char| !c.is_ascii_digit() && c != '.').map_or(text.len(), |e| at + e);
            (
                format!("{}{replacement}{}", &text[..at], &text[end..]).into_bytes(),
                format!("number at {at} -> {replacement}"),
            )
        }
        6 | 7 => {
            // `.npy`: rewrite the header's shape or dtype.
            let text = String::from_utf8_lossy(bytes).into_owned();
            let header_end = text.find('\n').unwrap_or(text.len().min(128));
            let header = &text[..header_end];
            let new = if rng.below(2) == 0 {
                let shapes = [
                    "(4294967296, 4294967296, 1024)",
                    "(-1, 3)",
                    "(0,)",
                    "()",
                    "(3, 3, 3, 3, 3)",
                    "(9223372036854775807,)",
                    "(1, 1)",
                    "(65536, 65536)",
                ];
                let shape = shapes[rng.below(shapes.len())];
                match (header.find("'shape': ("), header.find("), }").or_else(|| header.find(")}"))) {
                    (Some(s), Some(e)) if e > s => format!("{}'shape': {shape}{}", &header[..s], &header[e + 1..]),
                    _ => return (b, "unchanged".into()),
                }
            } else {
                let dtypes = ["'<i8'", "'>f4'", "'|b1'", "'<c16'", "'O'", "'<U10'", "'<f2'", "'|u1'"];
                let dtype = dtypes[rng.below(dtypes.len())];
                match header.find("'descr': '") {
                    Some(s) => {
                        let rest = &header[s + 10..];
                        let e = rest.find('\'').map_or(header.len(), |e| s + 10 + e + 1);
                        format!("{}'descr': {dtype}{}", &header[..s], &header[e..])
                    }
                    None => return (b, "unchanged".into()),
                }
            };
            let mut out = new.into_bytes();
            out.extend_from_slice(&bytes[header_end.min(bytes.len())..]);
            (out, "rewritten header".into())
        }
        _ => unreachable!("kinds is at most 8"),
    }
}

/// Loads everything a command would load from the scene; errors are fine, panics are not.
fn load_all(dir: &Path) {
    let Ok(scene) = Scene::open(dir) else { return };
    let _ = scene.frame(0);
    let _ = scene.goal();
    let _ = scene.goal_camera();
    let _ = scene.goal_features();
}

#[test]
fn mutated_scene_files_give_errors_not_panics_or_huge_allocations() {
    let cases = std::env::var("D3F_FUZZ_CASES").ok().and_then(|s| s.parse().ok()).unwrap_or(DEFAULT_CASES);
    let mut rng = Rng::new(seed("fuzz_parsers"));
    let dir = TempDir::new("fuzz-parsers");
    copy_scene(dir.path());
    let files = files();
    let originals: Vec<Vec<u8>> = files.iter().map(|f| std::fs::read(dir.path().join(f)).unwrap()).collect();
    // The unmutated copy loads.
    let scene = Scene::open(dir.path()).unwrap();
    scene.frame(0).unwrap();
    let pca_path: PathBuf = dir.path().join("pca.npy");
    let pca = Projection::pca(&scene.frame(0).unwrap(), 3).unwrap();
    pca.save(&pca_path).unwrap();
    let pca_bytes = std::fs::read(&pca_path).unwrap();

    let started = std::time::Instant::now();
    let mut failures = Vec::new();
    let mut errors = 0usize;
    let mut per_file = std::collections::BTreeMap::<&str, usize>::new();
    for case in 0..cases {
        let k = rng.below(files.len() + 1);
        let (name, original, path) = match files.get(k) {
            Some(f) => (f.as_str(), &originals[k], dir.path().join(f)),
            None => ("pca.npy", &pca_bytes, pca_path.clone()),
        };
        let (bytes, what) = mutate(&mut rng, name, original);
        std::fs::write(&path, &bytes).unwrap();
        *per_file.entry(name.rsplit_once('/').map_or(name, |(_, f)| f)).or_default() += 1;
        LARGEST.store(0, Ordering::Relaxed);
        let result = std::panic::catch_unwind(|| {
            if name == "pca.npy" {
                Projection::load(&path, 128).is_err()
            } else {
                load_all(dir.path());
                Scene::open(dir.path()).and_then(|s| s.frame(0).map(|_| ())).is_err()
            }
        });
        let largest = LARGEST.load(Ordering::Relaxed);
        match result {
            Ok(failed) => errors += failed as usize,
            Err(_) => failures.push(format!("case {case}: {name}: {what}: panicked")),
        }
        if largest > MAX_ALLOCATION {
            failures.push(format!("case {case}: {name}: {what}: allocated {largest} bytes at once"));
        }
        std::fs::write(&path, original).unwrap();
    }
    eprintln!(
        "{cases} cases in {:.1} s, {errors} gave a typed error; per file kind: {per_file:?}",
        started.elapsed().as_secs_f64()
    );
    assert!(failures.is_empty(), "{} failures:\n{}", failures.len(), failures.join("\n"));
    // The mutations are not all harmless: most cases must have been rejected.
    assert!(errors * 2 > cases, "only {errors} of {cases} mutated scenes were rejected");
}

/// The learned push model (safetensors) and push episodes (JSON), mutated as the scene files
/// are, plus safetensors headers whose length field is rewritten: a typed error or a valid
/// result, never a panic or an allocation beyond the limit.
#[test]
fn mutated_models_and_episodes_give_errors_not_panics_or_huge_allocations() {
    use d3fields::plan::dynamics::LearnedPush;
    use d3fields::scene::episodes::PushEpisode;
    let cases = std::env::var("D3F_FUZZ_CASES").ok().and_then(|s| s.parse().ok()).unwrap_or(DEFAULT_CASES);
    let mut rng = Rng::new(seed("fuzz_models"));
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("data/dynamics");
    let model = std::fs::read(root.join("push.safetensors")).unwrap();
    let episode_path = root.join("episodes/eval/episode_000.json");
    let episode = std::fs::read(&episode_path).unwrap();
    let dir = TempDir::new("fuzz-models");
    let path = dir.path().join("episode_000.json");
    LearnedPush::from_safetensors(&model, "model").unwrap();
    PushEpisode::read(&episode_path).unwrap();
    let (mut failures, mut errors) = (Vec::new(), 0usize);
    for case in 0..cases {
        let is_model = case % 2 == 0;
        let (mut bytes, mut what) = if is_model {
            mutate(&mut rng, "push.safetensors", &model)
        } else {
            mutate(&mut rng, "episode.json", &episode)
        };
        if is_model && rng.below(4) == 0 && bytes.len() >= 8 {
            let n = [0u64, 1, 7, u32::MAX as u64, u64::MAX, rng.below(1 << 20) as u64][rng.below(6)];
            bytes[..8].copy_from_slice(&n.to_le_bytes());
            what = format!("header length {n}");
        }
        std::fs::write(&path, &bytes).unwrap();
        LARGEST.store(0, Ordering::Relaxed);
        let result = std::panic::catch_unwind(|| {
            if is_model {
                LearnedPush::from_safetensors(&bytes, "model").is_err()
            } else {
                PushEpisode::read(&path).is_err()
            }
        });
        let largest = LARGEST.load(Ordering::Relaxed);
        let name = if is_model { "push.safetensors" } else { "episode.json" };
        match result {
            Ok(failed) => errors += failed as usize,
            Err(_) => failures.push(format!("case {case}: {name}: {what}: panicked")),
        }
        if largest > MAX_ALLOCATION {
            failures.push(format!("case {case}: {name}: {what}: allocated {largest} bytes at once"));
        }
    }
    eprintln!("{cases} model and episode cases, {errors} gave a typed error");
    assert!(failures.is_empty(), "{} failures:\n{}", failures.len(), failures.join("\n"));
    assert!(errors * 3 > cases, "only {errors} of {cases} mutated files were rejected");
}
