//! `shaders/fps.wgsl` against its CPU twin: every GPU pick is a farthest candidate, and the
//! selections' minimum pairwise distance is exhaustive FPS's.

mod common;

use common::{gpu_backend, seed, Rng};
use d3fields::gpu::{FpsLayout, GpuOptions};
use d3fields::internals::kernel::fps::min_pairwise_distance;
use d3fields::internals::kernel::FpsProblem;
use d3fields::internals::Backend;
use d3fields::FpsError;
use d3fields::{Engine, FieldError};
use glam::Vec3;

/// The CPU twin on an unchecked problem (it checks, and these are valid).
fn farthest_point_sampling(points: &[Vec3], k: usize, start: usize) -> Vec<usize> {
    d3fields::internals::cpu::fps::farthest_point_sampling(&FpsProblem { points, k, start }).expect("a valid problem")
}

/// Squared distances are summed in f32 on both sides; the device may contract them into FMAs,
/// so two candidates closer than this (relative) are a tie either may pick.
const TIE_TOLERANCE: f32 = 1e-5;

#[test]
fn gpu_picks_are_farthest_points_and_match_exhaustive_fps() {
    let mut rng = Rng::new(seed("fps parity"));
    let Some(mut gpu) = gpu_backend() else { return };
    for layout in [FpsLayout::Workgroup, FpsLayout::Workgroups] {
        gpu.set_options(GpuOptions { fps_layout: Some(layout), ..GpuOptions::default() });
        // One workgroup, a few, many (20 000: 79 update workgroups), and more candidates than the
        // update's 1024 workgroups × 256 threads (each thread then walks several); and one where
        // a thread of the one-workgroup kernel walks 78 000 candidates in all (lavapipe went
        // wrong past ~65 000 in one dispatch, so the host splits the picks over dispatches).
        for &(n, k) in
            &[(1usize, 1usize), (7, 7), (1000, 50), (20_000, 100), (5_000, 700), (300_000, 12), (50_000, 400)]
        {
            let pts: Vec<Vec3> = (0..n).map(|_| rng.vec3(Vec3::splat(-0.3), Vec3::splat(0.3))).collect();
            let start = rng.below(n);
            let cpu = farthest_point_sampling(&pts, k, start);
            let got = gpu.farthest_point_sampling(&FpsProblem { points: &pts, k, start }).unwrap();
            assert_eq!(got.len(), k.min(n));
            assert_eq!(got[0], start);
            // Replay the GPU's picks on the CPU: each must be (within a tie) the farthest candidate.
            let mut nearest = vec![f32::MAX; n];
            for j in 1..got.len() {
                let p = pts[got[j - 1]];
                for (q, m) in pts.iter().zip(nearest.iter_mut()) {
                    *m = m.min((*q - p).length_squared());
                }
                let best = nearest.iter().copied().fold(0.0f32, f32::max);
                let mine = nearest[got[j]];
                assert!(
                    mine >= best * (1.0 - TIE_TOLERANCE),
                    "{layout:?}, n {n}, pick {j}: {mine} but the farthest is {best}"
                );
            }
            let (a, b) = (min_pairwise_distance(&pts, &cpu), min_pairwise_distance(&pts, &got));
            assert!(
                a == b || (a - b).abs() <= a * 1e-4,
                "{layout:?}, n {n}: min pairwise distance {b} vs exhaustive {a}"
            );
        }
    }
}

#[test]
fn fps_spreads_points_and_clamps_k() {
    // A dense cluster and four far corners: the first five picks take the corners first.
    let mut pts: Vec<Vec3> = (0..100).map(|i| Vec3::splat(i as f32 * 1e-4)).collect();
    pts.extend([
        Vec3::new(1.0, 0.0, 0.0),
        Vec3::new(-1.0, 0.0, 0.0),
        Vec3::new(0.0, 1.0, 0.0),
        Vec3::new(0.0, -1.0, 0.0),
    ]);
    let picks = farthest_point_sampling(&pts, 5, 0);
    let mut corners: Vec<usize> = picks[1..].to_vec();
    corners.sort_unstable();
    assert_eq!(corners, vec![100, 101, 102, 103]);
    assert_eq!(farthest_point_sampling(&pts, 1000, 3).len(), pts.len(), "k is clamped to the candidates");
    assert!(farthest_point_sampling(&[], 5, 0).is_empty());
}

/// A start index past the candidates is a typed error on both backends and through the engine
/// (it was an index panic on the CPU and an out-of-range read on the GPU).
#[test]
fn a_start_past_the_candidates_is_an_error() {
    let pts = [Vec3::ZERO, Vec3::X, Vec3::Y];
    let bad = FpsProblem { points: &pts, k: 2, start: 3 };
    assert_eq!(
        d3fields::internals::cpu::fps::farthest_point_sampling(&bad),
        Err(FpsError::StartOutOfRange { start: 3, points: 3 })
    );
    let e = Engine::cpu().farthest_point_sampling(&pts, 2, 7).unwrap_err();
    assert!(matches!(e, FieldError::Fps(FpsError::StartOutOfRange { start: 7, points: 3 })), "{e}");
    let nan = [Vec3::ZERO, Vec3::NAN];
    assert!(matches!(
        d3fields::internals::cpu::fps::farthest_point_sampling(&FpsProblem { points: &nan, k: 2, start: 0 }),
        Err(FpsError::NonFinite { index: 1, .. })
    ));
    if let Some(mut gpu) = gpu_backend() {
        assert!(matches!(gpu.farthest_point_sampling(&bad), Err(FieldError::Fps(FpsError::StartOutOfRange { .. }))));
    }
}
