//! GPU (`shaders/fuse.wgsl`, `shaders/project_maps.wgsl`) against their CPU twins on fresh
//! random scenes, at sizes spanning many workgroups, several chunks and several view groups,
//! with every output pre-filled with a NaN sentinel on both sides.

mod common;

use common::{assert_close, gpu_backend, random_frame, random_points, seed, Rng, SceneSpec};
use d3fields::gpu::{GpuBackend, GpuOptions};
use d3fields::internals::cpu::fuse::near_discontinuity;
use d3fields::internals::cpu::CpuFrame;
use d3fields::internals::kernel::FrameKey;
use d3fields::internals::Backend;
use d3fields::Frame;
use d3fields::{FieldParams, FrameInfo, Normalization, Projection};
use d3fields::{Layers, OutputSlices, Upload};

/// The one frame key these tests upload under.
const KEY: FrameKey = FrameKey(1);

/// Turns the NaN sentinel prefill on (and sets the chunk and binding caps).
fn configure(gpu: &mut GpuBackend, max_chunk_points: Option<usize>, binding_limit: Option<u64>) {
    gpu.set_options(GpuOptions { sentinel_prefill: true, max_chunk_points, binding_limit, ..GpuOptions::default() });
}
use glam::Vec3;

/// Distance: both backends evaluate the same f32 expressions; they differ by FMA contraction
/// and by the order in which the camera transform's dot product adds its four terms (glam's
/// SIMD dot pairs them, the device adds left to right). Each order's result lies within
/// 3ε·Σ|terms| of the exact one, so two orders differ by up to `DOT_ROUNDING`·ε·Σ|terms| in
/// p.z, and the fused distance (a mean of the views' r = d − p.z) by as much. At metre scale
/// that is ~1e-6 m; a grazing view reads depths of 17 to 75 m, where it is up to 5e-5 m
/// (D3F_SEED=1797963334466006534 had six points 2⁻¹⁹ to 2⁻¹⁷ m apart, at p.z ≈ 17 to 75 m).
/// DIST_TOLERANCE covers the rest: the truncation of a difference of at most mu = 0.03 m by a
/// few ulp. A real error (a wrong pixel, view or weight) moves the distance by ~1e-3 m.
const DIST_TOLERANCE: f32 = 1e-6;
const DOT_ROUNDING: f32 = 6.0;
/// Attributes with float32 maps: same order of summation; the weight `exp` differs by a few
/// ulp, so a value built from ≤ 16 taps of |A| ≤ 1 differs by ~1e-6 relative. And the pixel
/// coordinates differ by a few ulp (FMA contraction in the projection: an ulp is 7.6e-6 px at
/// u ≈ 64), which moves a bilinear tap of random maps, whose neighbouring cells differ by up to
/// 2, by up to ~4e-5 (D3F_SEED=1797627663924745428 had one value 2.2e-5 off; bugs are 1e-2 and
/// more).
const F32_ABS: f32 = 6e-5;
const F32_REL: f32 = 1e-4;
/// Attributes with float16 maps: each tap value is rounded to 11 significant bits (|error| ≤
/// 2⁻¹² for |A| ≤ 1), and the coefficients of one point sum to at most 1.
const F16_ABS: f32 = 3e-4;
/// A point within this many pixels of a nearest-pixel rounding edge, or within this many
/// metres of the visibility edge r = −mu or the depth edge z = 1e-4, may be classified
/// differently by two correct implementations whose projections differ by one ulp.
const PIXEL_MARGIN: f32 = 1e-4;
const METRIC_MARGIN: f32 = 1e-6;
/// Ambiguous points must stay rare, or the comparison would be vacuous.
const MAX_AMBIGUOUS_FRACTION: f64 = 0.01;
/// A point some view sees from closer than NEAR_DEPTH metres projects with its rounding
/// amplified by f/z: a few 1e-7 m of camera-frame rounding move its pixel by ~1e-4 px at
/// z = 0.07 m, and a bilinear tap of random maps (neighbouring cells differ by up to 2) by a
/// few 1e-4. Its attributes are compared at NEAR_ABS (still far below any real error).
const NEAR_DEPTH: f32 = 0.1;
const NEAR_ABS: f32 = 1e-3;

/// Outputs of one query, each pre-filled with the NaN sentinel (`valid` with `true`).
struct Filled {
    dist: Vec<f32>,
    valid: Vec<bool>,
    features: Vec<f32>,
    instance: Vec<f32>,
    color: Vec<f32>,
}

impl Filled {
    fn new(n: usize, info: &FrameInfo) -> Self {
        Self {
            dist: vec![f32::NAN; n],
            valid: vec![true; n],
            features: vec![f32::NAN; n * info.feature_channels.unwrap_or(0)],
            instance: vec![f32::NAN; n * info.instance_channels.unwrap_or(0)],
            color: vec![f32::NAN; n * if info.has_color { 3 } else { 0 }],
        }
    }
    fn slices(&mut self, info: &FrameInfo) -> OutputSlices<'_> {
        OutputSlices {
            dist: Some(&mut self.dist),
            valid: Some(&mut self.valid),
            features: info.feature_channels.map(|_| &mut self.features[..]),
            instance: info.instance_channels.map(|_| &mut self.instance[..]),
            color: info.has_color.then_some(&mut self.color[..]),
        }
    }
}

/// The distance tolerance at `x`: DIST_TOLERANCE plus the rounding of the camera transform's
/// p.z in the view where it is largest (see DOT_ROUNDING); `z_rows` are the views' third rows
/// of `[R | t]`.
fn distance_tolerance(x: Vec3, z_rows: &[glam::Vec4]) -> f32 {
    let terms = |r: &glam::Vec4| (r.truncate() * x).abs().element_sum() + r.w.abs();
    let scale = z_rows.iter().map(terms).fold(0.0f32, f32::max);
    DIST_TOLERANCE + DOT_ROUNDING * f32::EPSILON * scale
}

fn cpu_query(frame: &Frame, projection: Option<&Projection>, params: &FieldParams, points: &[Vec3]) -> Filled {
    let cpu = CpuFrame::new(frame, &Upload { projection, layers: Layers::ALL });
    let info = cpu.info;
    let mut out = Filled::new(points.len(), &info);
    cpu.query(points, params, out.slices(&info));
    out
}

fn gpu_query(
    gpu: &mut dyn Backend,
    frame: &Frame,
    projection: Option<&Projection>,
    params: &FieldParams,
    points: &[Vec3],
) -> Filled {
    gpu.upload(KEY, frame, &Upload { projection, layers: Layers::ALL }, params).unwrap();
    let info = FrameInfo::of(frame, &Upload { projection, layers: Layers::ALL });
    let mut out = Filled::new(points.len(), &info);
    gpu.query(KEY, points, params, out.slices(&info)).unwrap();
    out
}

#[expect(clippy::too_many_arguments, reason = "a comparison names every input it compares")]
fn compare(
    label: &str,
    frame: &Frame,
    params: &FieldParams,
    points: &[Vec3],
    got: &Filled,
    want: &Filled,
    abs: f32,
    rel: f32,
) {
    let cpu = CpuFrame::new(frame, &Upload::ALL);
    let skip: Vec<bool> =
        points.iter().map(|&x| near_discontinuity(x, &cpu.views, params, PIXEL_MARGIN, METRIC_MARGIN)).collect();
    let ambiguous = skip.iter().filter(|&&s| s).count();
    assert!(
        (ambiguous as f64) <= MAX_AMBIGUOUS_FRACTION * points.len() as f64,
        "{label}: {ambiguous} of {} points are ambiguous",
        points.len()
    );
    for (name, v) in
        [("dist", &got.dist), ("features", &got.features), ("instance", &got.instance), ("color", &got.color)]
    {
        assert!(v.iter().all(|x| !x.is_nan()), "{label}: GPU left {name} elements unwritten (NaN sentinel)");
    }
    for (name, v) in
        [("dist", &want.dist), ("features", &want.features), ("instance", &want.instance), ("color", &want.color)]
    {
        assert!(v.iter().all(|x| !x.is_nan()), "{label}: CPU left {name} elements unwritten (NaN sentinel)");
    }
    let mismatched_valid: Vec<usize> =
        (0..points.len()).filter(|&i| !skip[i] && got.valid[i] != want.valid[i]).take(5).collect();
    assert!(mismatched_valid.is_empty(), "{label}: valid differs at points {mismatched_valid:?}");
    let n = points.len();
    let z_rows: Vec<glam::Vec4> = cpu.views.iter().map(|v| v.rows[2]).collect();
    let dist_tolerance: Vec<f32> = points.iter().map(|&x| distance_tolerance(x, &z_rows)).collect();
    let bad: Vec<String> = (0..n)
        .filter(|&i| !skip[i] && (got.dist[i] - want.dist[i]).abs() > dist_tolerance[i]) // NaN is checked above
        .map(|i| format!("[point {i}] got {} want {} (tolerance {})", got.dist[i], want.dist[i], dist_tolerance[i]))
        .collect();
    assert!(bad.is_empty(), "{label} dist: {} of {n} differ: {}", bad.len(), bad[..bad.len().min(8)].join(", "));
    let near: Vec<bool> = points
        .iter()
        .map(|&x| {
            cpu.views.iter().any(|v| {
                let z = v.rows[2].truncate().dot(x) + v.rows[2].w;
                z > 0.0 && z < NEAR_DEPTH
            })
        })
        .collect();
    // Points far from every camera at the attribute tolerance, near ones at NEAR_ABS.
    let far_only: Vec<bool> = skip.iter().zip(&near).map(|(&s, &c)| s || c).collect();
    let near_only: Vec<bool> = skip.iter().zip(&near).map(|(&s, &c)| s || !c).collect();
    for (name, g, w) in [
        ("features", &got.features, &want.features),
        ("instance", &got.instance, &want.instance),
        ("color", &got.color, &want.color),
    ] {
        if w.is_empty() {
            continue;
        }
        assert_close(&format!("{label} {name}"), g, w, w.len() / n, &far_only, abs, rel);
        assert_close(&format!("{label} {name}, near a camera"), g, w, w.len() / n, &near_only, abs.max(NEAR_ABS), rel);
    }
    // The cases must exercise every branch: seen and unseen points both present.
    let seen = want.valid.iter().filter(|&&v| v).count();
    assert!(seen > n / 10 && seen < n, "{label}: {seen} of {n} points seen; the test data lost its edge cases");
}

#[test]
fn gpu_matches_cpu_on_random_scenes() {
    let Some(mut gpu) = gpu_backend() else { return };
    configure(&mut gpu, None, None);
    let mut rng = Rng::new(seed("gpu_matches_cpu_on_random_scenes"));
    let cases = [
        // views, image, descriptor map (w, h, C), masks+colour, points, chunk cap, binding cap
        (4, (96, 72), Some((64, 36, 1024)), true, 3000, None, Some(12u64 << 20)),
        (4, (96, 72), Some((64, 48, 384)), true, 5000, Some(1500), None),
        (3, (64, 48), Some((7, 5, 17)), true, 9000, Some(4096), None),
        (1, (40, 30), Some((40, 30, 3)), false, 2000, None, None),
        (2, (80, 60), None, true, 3000, None, None),
        (4, (64, 48), Some((36, 64 * 48 / 64 / 2, 128)), false, 3000, Some(999), None),
    ];
    for (case, &(views, (w, h), features, extras, n, chunk_cap, binding_cap)) in cases.iter().enumerate() {
        let features = features.map(|(fw, fh, c): (u32, u32, usize)| (fw.min(w), fh.min(h), c));
        let spec = SceneSpec { views, width: w, height: h, features, masks: extras, color: extras };
        let frame = random_frame(&mut rng, spec);
        let points = random_points(&mut rng, &frame, n);
        configure(&mut gpu, chunk_cap, binding_cap);
        for f16 in [false, true] {
            let params = FieldParams {
                mu: rng.range(0.01, 0.03),
                normalization: if rng.below(2) == 0 { Normalization::Visible } else { Normalization::Weighted },
                store_f16: f16,
                ..Default::default()
            };
            let want = cpu_query(&frame, None, &params, &points);
            let got = gpu_query(&mut gpu, &frame, None, &params, &points);
            if binding_cap.is_some() && !f16 {
                let groups = gpu.storage(KEY).and_then(|s| s.descriptor_bindings).unwrap_or(0);
                assert!(groups > 1, "case {case}: the binding cap left the maps in {groups} binding(s)");
            }
            let (abs, rel) = if f16 { (F16_ABS, F32_REL) } else { (F32_ABS, F32_REL) };
            compare(
                &format!("case {case} (f16 {f16}, {:?})", params.normalization),
                &frame,
                &params,
                &points,
                &got,
                &want,
                abs,
                rel,
            );
        }
    }
}

#[test]
fn projection_commutes_with_fusion_on_both_backends() {
    let mut rng = Rng::new(seed("projection_commutes_with_fusion_on_both_backends"));
    let spec = SceneSpec { views: 4, width: 96, height: 72, features: Some((64, 36, 256)), masks: false, color: false };
    let frame = random_frame(&mut rng, spec);
    let points = random_points(&mut rng, &frame, 3000);
    let params = FieldParams::default();
    let k = 64;
    let user = Projection::new(k, 256, (0..k * 256).map(|_| rng.range(-0.1, 0.1)).collect()).unwrap();
    let pca = Projection::pca(&frame, 3).unwrap();
    let full = cpu_query(&frame, None, &params, &points);
    for p in [&user, &pca] {
        let projected = cpu_query(&frame, Some(p), &params, &points);
        let after: Vec<f32> = full.features.chunks_exact(256).flat_map(|f| p.apply(f).unwrap()).collect();
        // Both orders sum the same products in a different order: f32 rounding over 256 terms.
        assert_close("fuse(P·A) vs P·fuse(A)", &projected.features, &after, p.out_channels(), &[], 1e-4, 1e-3);
        if let Some(mut gpu) = gpu_backend() {
            configure(&mut gpu, None, None);
            let got = gpu_query(&mut gpu, &frame, Some(p), &params, &points);
            compare("projected on the GPU", &frame, &params, &points, &got, &projected, 1e-4, 1e-3);
        }
    }
    // PCA directions are orthonormal and ordered by variance.
    let m = pca.matrix();
    for i in 0..3 {
        for j in 0..3 {
            let d: f32 = m[i * 256..(i + 1) * 256].iter().zip(&m[j * 256..(j + 1) * 256]).map(|(a, b)| a * b).sum();
            assert!((d - if i == j { 1.0 } else { 0.0 }).abs() < 1e-3, "PCA rows {i},{j}: dot {d}");
        }
    }
}

#[test]
fn unseen_and_behind_points_are_far_and_empty_on_both_backends() {
    let mut rng = Rng::new(seed("unseen_and_behind_points"));
    let spec = SceneSpec { views: 3, width: 64, height: 48, features: Some((16, 12, 33)), masks: true, color: true };
    let frame = random_frame(&mut rng, spec);
    let mut points: Vec<Vec3> = frame.views().iter().map(|v| v.camera.center() * 1.5).collect(); // behind
    points.push(Vec3::splat(50.0)); // seen by none
    points.extend(frame.views().iter().map(|v| v.camera.center())); // at the camera: z = 0
    let params = FieldParams::default();
    let mut outputs = vec![cpu_query(&frame, None, &params, &points)];
    if let Some(mut gpu) = gpu_backend() {
        configure(&mut gpu, None, None);
        outputs.push(gpu_query(&mut gpu, &frame, None, &params, &points));
    }
    for out in &outputs {
        for i in 0..points.len() {
            if out.valid[i] {
                continue; // a point behind one camera may be seen by another
            }
            assert_eq!(out.dist[i], d3fields::FAR);
            assert!(out.features[i * 33..(i + 1) * 33].iter().all(|&f| f == 0.0));
            assert!(out.color[i * 3..(i + 1) * 3].iter().all(|&f| f == 0.0));
        }
        assert!(!out.valid[points.len() / 2], "a point far outside every frustum is unseen");
    }
}

/// Similarity cosines, GPU against CPU (float32 maps) or against the GPU's own feature query
/// and the cosine (float16 maps: both read the same rounded maps): the fused descriptor differs
/// by the attribute tolerances above and its norm and dot products are summed in another order
/// (a workgroup tree on the GPU), so a cosine in [−1, 1] agrees to a few 1e-4.
const SIM_F32_ABS: f32 = 5e-4;
const SIM_F16_ABS: f32 = 5e-4;
/// The CPU similarity against the CPU feature query and the cosine: the same row, dot products
/// summed in another order.
const SIM_CPU_ABS: f32 = 1e-5;

#[test]
fn similarity_matches_on_gpu_and_cpu_and_the_feature_query() {
    use d3fields::{Engine, Field, Outputs};
    let Some(gpu) = gpu_backend() else { return };
    let gpu = Engine::with_backend(Box::new(gpu));
    // Maps capped at 64 kB per binding: most cases' maps span several bindings,
    // which takes the feature-query fallback.
    let mut capped = gpu_backend().unwrap();
    capped.set_options(GpuOptions { binding_limit: Some(64 << 10), ..GpuOptions::default() });
    let capped = Engine::with_backend(Box::new(capped));
    let cpu = Engine::cpu();
    let mut rng = Rng::new(seed("similarity_parity"));
    // (views, map, channels, K, float16, normalisation)
    let cases = [
        (4, (16, 12), 33, 1, false, Normalization::Visible),
        (4, (16, 12), 33, 3, true, Normalization::Weighted),
        (3, (12, 9), 128, 16, false, Normalization::Weighted),
        (2, (8, 6), 257, 32, true, Normalization::Visible),
    ];
    for (views, (mw, mh), c, k, f16, normalization) in cases {
        let spec = SceneSpec { views, width: 64, height: 48, features: Some((mw, mh, c)), masks: false, color: false };
        let frame = random_frame(&mut rng, spec);
        let mut points = random_points(&mut rng, &frame, 2500);
        points.push(Vec3::new(50.0, 50.0, 50.0)); // seen by no view
        let mut refs: Vec<f32> = (0..k * c).map(|_| rng.range(-1.0, 1.0)).collect();
        if k > 1 {
            refs[c..2 * c].fill(0.0); // a zero reference
        }
        let params = FieldParams { normalization, store_f16: f16, ..Default::default() };
        let field = |e: &Engine| Field::fuse(e, &frame, params).unwrap();
        let (cf, gf, capf) = (field(&cpu), field(&gpu), field(&capped));
        let want = cf.similarity(&points, &refs).unwrap();
        assert_eq!(want.len(), points.len() * k);
        // The CPU similarity is the cosine of the CPU feature query.
        let features = cf.query(&points, Outputs::FEATURES).unwrap().features.unwrap();
        let refs_checked = d3fields::internals::kernel::References::new(refs.clone(), c).unwrap();
        let mut row_out = vec![0.0; k];
        for (i, row) in features.chunks_exact(c).enumerate() {
            refs_checked.cosines(row, &mut row_out);
            for j in 0..k {
                assert!((want[i * k + j] - row_out[j]).abs() <= SIM_CPU_ABS, "cpu point {i} ref {j}");
            }
        }
        // Unseen points and zero references give 0.
        assert!(want[(points.len() - 1) * k..].iter().all(|&v| v == 0.0));
        if k > 1 {
            assert!(want.chunks_exact(k).all(|r| r[1] == 0.0));
        }
        let tol = if f16 { SIM_F16_ABS } else { SIM_F32_ABS };
        let ambiguous: Vec<bool> = {
            let cpu_frame = CpuFrame::new(&frame, &Upload::default());
            points
                .iter()
                .map(|&p| near_discontinuity(p, &cpu_frame.views, &params, PIXEL_MARGIN, METRIC_MARGIN))
                .collect()
        };
        // With float16 maps the GPU's descriptors are the rounded maps' (the CPU keeps float32),
        // and a cosine's error from that rounding grows as taps cancel; the reference is then
        // the cosine of the GPU's own feature query, which reads the same rounded maps.
        let reference = |f: &Field| -> Vec<f32> {
            if !f16 {
                return want.clone();
            }
            let feats = f.query(&points, Outputs::FEATURES).unwrap().features.unwrap();
            let mut r = vec![0.0; points.len() * k];
            for (row, o) in feats.chunks_exact(c).zip(r.chunks_exact_mut(k)) {
                refs_checked.cosines(row, o);
            }
            r
        };
        for (name, f) in [("gpu", &gf), ("gpu, maps over several bindings", &capf)] {
            let got = f.similarity(&points, &refs).unwrap();
            let want = reference(f);
            for (i, (g, w)) in got.chunks_exact(k).zip(want.chunks_exact(k)).enumerate() {
                if ambiguous[i] {
                    continue;
                }
                for j in 0..k {
                    assert!(
                        (g[j] - w[j]).abs() <= tol,
                        "{name}, C={c} K={k} f16={f16}: point {i} ref {j}: {} vs {}",
                        g[j],
                        w[j]
                    );
                }
            }
        }
    }
    // Bad references are typed errors.
    let frame = random_frame(
        &mut rng,
        SceneSpec { views: 2, width: 32, height: 24, features: Some((8, 6, 8)), masks: false, color: false },
    );
    let f = Field::fuse(&cpu, &frame, FieldParams::default()).unwrap();
    for bad in [vec![1.0; 7], vec![], vec![f32::NAN; 8], vec![1.0; 8 * 33]] {
        assert!(
            matches!(f.similarity(&[Vec3::ZERO], &bad), Err(d3fields::FieldError::BadReferences(_))),
            "{}",
            bad.len()
        );
    }
}

/// A float16 output holds 11 significant bits: its rounding of a value in [2⁻¹, 1) is off by at
/// most 2⁻¹² (half an ulp of 2⁻¹¹); two values within the float32 tolerance may round to
/// neighbouring float16s, one ulp apart (2⁻¹¹ relative).
const F16_OUT_REL: f32 = 1.0 / 2048.0;

#[test]
fn float16_descriptors_match_the_float32_query_rounded() {
    use d3fields::{Engine, Field, Outputs};
    let Some(gpu) = gpu_backend() else { return };
    let gpu = Engine::with_backend(Box::new(gpu));
    // Several chunks (300 points each); maps over several bindings (the float32 fallback).
    let mut chunked = gpu_backend().unwrap();
    chunked.set_options(GpuOptions { max_chunk_points: Some(300), sentinel_prefill: true, ..GpuOptions::default() });
    let chunked = Engine::with_backend(Box::new(chunked));
    let mut capped = gpu_backend().unwrap();
    capped.set_options(GpuOptions { binding_limit: Some(64 << 10), ..GpuOptions::default() });
    let capped = Engine::with_backend(Box::new(capped));
    let cpu = Engine::cpu();
    let mut rng = Rng::new(seed("float16_descriptors"));
    // (views, map, channels, float16 maps)
    for (views, (mw, mh), c, f16) in [(4, (16, 12), 33, false), (3, (12, 9), 128, true), (2, (8, 6), 257, false)] {
        let spec = SceneSpec { views, width: 64, height: 48, features: Some((mw, mh, c)), masks: false, color: false };
        let frame = random_frame(&mut rng, spec);
        let mut points = random_points(&mut rng, &frame, 2000);
        points.push(Vec3::new(50.0, 50.0, 50.0)); // seen by no view: zeros
        let params = FieldParams { store_f16: f16, ..Default::default() };
        let want32 = Field::fuse(&cpu, &frame, params).unwrap().query(&points, Outputs::FEATURES).unwrap();
        let want32 = want32.features.unwrap();
        // The CPU backend's float16 descriptors are its float32 ones rounded.
        let (cpu16, _) = Field::fuse(&cpu, &frame, params).unwrap().query_features_f16(&points).unwrap();
        assert!(cpu16.iter().zip(&want32).all(|(h, &v)| *h == half::f16::from_f32(v)));
        let ambiguous: Vec<bool> = {
            let cpu_frame = CpuFrame::new(&frame, &Upload::default());
            points
                .iter()
                .map(|&p| near_discontinuity(p, &cpu_frame.views, &params, PIXEL_MARGIN, METRIC_MARGIN))
                .collect()
        };
        let abs = if f16 { F16_ABS } else { F32_ABS };
        for (name, engine) in [("gpu", &gpu), ("chunked", &chunked), ("capped", &capped)] {
            let field = Field::fuse(engine, &frame, params).unwrap();
            let (got, _) = field.query_features_f16(&points).unwrap();
            assert_eq!(got.len(), points.len() * c);
            let got: Vec<f32> = got.iter().map(|h| h.to_f32()).collect();
            assert_close(
                &format!("{name} float16 descriptors, C = {c}"),
                &got,
                &want32,
                c,
                &ambiguous,
                abs,
                F16_OUT_REL + F32_REL,
            );
            assert!(got[(points.len() - 1) * c..].iter().all(|&v| v == 0.0), "{name}: an unseen point");
        }
    }
}

/// `Field::pixel_descriptor` (the few cells a pixel's taps read, read back) against the host
/// sampling of the same map (`correspond::pixel_descriptor`) on every engine: bit for bit from
/// float32 maps, at corners, edges and interior pixels, odd channel counts (a padded last pair),
/// maps split over several bindings; projected maps give the projected sample; float16 maps
/// the sample of the map rounded to float16 (bit for bit where the device stores float16); pixels outside the image sample the zero padding; a
/// view that does not exist and a frame without maps are typed errors.
#[test]
fn pixel_descriptors_match_the_host_sampling_on_every_engine() {
    use d3fields::{correspond, Engine, Field, FieldError};
    let mut rng = Rng::new(seed("pixel_descriptors"));
    let mut engines = common::engines();
    if let Some(mut capped) = gpu_backend() {
        // 256 kB per binding: the float32 maps of the first two cases span several (163 and
        // 147 kB a view), their depth images one.
        capped.set_options(GpuOptions { binding_limit: Some(256 << 10), ..GpuOptions::default() });
        engines.push(("gpu, 256 kB bindings".into(), Engine::with_backend(Box::new(capped))));
    }
    for (views, map, channels) in [(3, (40, 30), 33), (5, (32, 18), 64), (1, (7, 5), 1)] {
        let spec = SceneSpec {
            views,
            width: 96,
            height: 72,
            features: Some((map.0, map.1, channels)),
            masks: false,
            color: false,
        };
        let frame = random_frame(&mut rng, spec);
        let mut pixels =
            vec![glam::Vec2::ZERO, glam::Vec2::new(95.0, 71.0), glam::Vec2::new(95.0, 0.0), glam::Vec2::new(0.0, 71.0)];
        pixels.extend((0..20).map(|_| glam::Vec2::new(rng.range(0.0, 95.0), rng.range(0.0, 71.0))));
        let k = 5.min(channels);
        let p = Projection::new(k, channels, (0..k * channels).map(|_| rng.range(-0.3, 0.3)).collect()).unwrap();
        for (name, engine) in &engines {
            let mut field = Field::new(engine, FieldParams::default()).unwrap();
            field.upload(&frame).unwrap();
            let mut projected = Field::new(engine, FieldParams::default()).unwrap();
            projected.upload_projected(&frame, Some(&p)).unwrap();
            let mut half = Field::new(engine, FieldParams { store_f16: true, ..FieldParams::default() }).unwrap();
            half.upload(&frame).unwrap();
            if name.contains("256 kB") && views > 1 {
                let bindings = field.storage().unwrap().and_then(|s| s.descriptor_bindings);
                assert!(bindings > Some(1), "{name}: the maps in {bindings:?} bindings");
            }
            let stores_f16 = half.storage().unwrap().is_some_and(|s| s.bytes < field.storage().unwrap().unwrap().bytes);
            for (v, view) in frame.views().iter().enumerate() {
                let host_map = view.features.as_ref().unwrap();
                let mut rounded = host_map.clone();
                if stores_f16 {
                    rounded.data.iter_mut().for_each(|x| *x = half::f16::from_f32(*x).to_f32());
                }
                for &uv in &pixels {
                    let want = correspond::pixel_descriptor(host_map, (96, 72), uv).unwrap();
                    let got = field.pixel_descriptor(v, uv).unwrap();
                    assert_eq!(got, want, "{name}: view {v} pixel {uv}");
                    let got = projected.pixel_descriptor(v, uv).unwrap();
                    assert_close(
                        &format!("{name}: projected, view {v}"),
                        &got,
                        &p.apply(&want).unwrap(),
                        k,
                        &[],
                        1e-5,
                        1e-4,
                    );
                    let got = half.pixel_descriptor(v, uv).unwrap();
                    let want_f16 = correspond::pixel_descriptor(&rounded, (96, 72), uv).unwrap();
                    assert_eq!(got, want_f16, "{name}: float16 maps, view {v} pixel {uv}");
                }
                let outside = field.pixel_descriptor(v, glam::Vec2::new(-5.0, 200.0)).unwrap();
                assert!(outside.len() == channels && outside.iter().all(|&x| x == 0.0), "{name}: {outside:?}");
                // All the pixels at once (one read-back on a GPU) give each pixel's own.
                let mut batch = pixels.clone();
                batch.push(glam::Vec2::new(-5.0, 200.0));
                let one_by_one: Vec<Vec<f32>> =
                    batch.iter().map(|&uv| field.pixel_descriptor(v, uv).unwrap()).collect();
                assert_eq!(field.pixel_descriptors(v, &batch).unwrap(), one_by_one, "{name}: view {v}");
                assert_eq!(half.pixel_descriptors(v, &[]).unwrap(), Vec::<Vec<f32>>::new(), "{name}");
            }
            let err = field.pixel_descriptor(views, glam::Vec2::ZERO).unwrap_err();
            assert!(matches!(err, FieldError::BadParameter { name: "view", .. }), "{name}: {err}");
        }
    }
    let bare = random_frame(
        &mut rng,
        SceneSpec { views: 2, width: 32, height: 24, features: None, masks: false, color: false },
    );
    for (name, engine) in &engines {
        let field = Field::fuse(engine, &bare, FieldParams::default()).unwrap();
        assert!(matches!(field.pixel_descriptor(0, glam::Vec2::ZERO), Err(FieldError::NoFeatures)), "{name}");
    }
}
