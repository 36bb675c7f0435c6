//! Correspondence queries and their evaluation (SPEC §6, supplement Eq. 3).
//!
//! A pixel in a source image gives a descriptor (bilinear in its descriptor map, the fusion
//! convention); the field gives descriptors at mesh vertices or points; cosine similarity gives
//! a heat map. Matches are multimodal: two mugs' handles both match a handle pixel, so the top
//! matches are kept apart by a minimum separation instead of all landing on one peak.

//!
//! **May import:** `kernel::common` (the sampling convention), `field` (a view's pixel from the
//! maps the field holds), `frame`, `scene` (the goal's descriptor map), `output` (pictures).

use glam::{Vec2, Vec3};

use crate::field::{Field, FieldError};
use crate::frame::{AttributeMap, Frame};
use crate::kernel::common::sample_map_into;
use crate::output::Image;
use crate::scene::{Scene, SceneError};

/// Why a correspondence query is rejected.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum CorrespondError {
    /// The pixel lies outside the image.
    #[error("pixel ({u}, {v}) is outside the {width}×{height} image")]
    PixelOutside {
        /// Column.
        u: f32,
        /// Row.
        v: f32,
        /// Image width.
        width: u32,
        /// Image height.
        height: u32,
    },
    /// The view index does not exist.
    #[error("view {view} does not exist (the frame has {views})")]
    NoView {
        /// The index asked for.
        view: usize,
        /// Views in the frame.
        views: usize,
    },
    /// The source image has no descriptor map.
    #[error("{0} has no descriptors")]
    NoDescriptors(String),
    /// The scene has no goal folder.
    #[error("the scene has no goal/")]
    NoGoal,
    /// Reading the goal failed.
    #[error(transparent)]
    Scene(#[from] SceneError),
    /// The field could not give a view's pixel.
    #[error(transparent)]
    Field(#[from] FieldError),
}

/// The descriptor at image pixel `uv` of a map belonging to an image of `image` size: bilinear,
/// corner-aligned, zero-padded (the fusion's own sampling).
pub fn pixel_descriptor(map: &AttributeMap, image: (u32, u32), uv: Vec2) -> Result<Vec<f32>, CorrespondError> {
    inside(uv, image)?;
    let mut out = vec![0.0f32; map.channels];
    sample_map_into(map, image, uv, &mut out);
    Ok(out)
}

/// `Ok` when pixel `uv` lies in an `image`-sized image.
fn inside(uv: Vec2, image: (u32, u32)) -> Result<(), CorrespondError> {
    if !(uv.x >= 0.0 && uv.y >= 0.0 && uv.x <= image.0 as f32 - 1.0 && uv.y <= image.1 as f32 - 1.0) {
        return Err(CorrespondError::PixelOutside { u: uv.x, v: uv.y, width: image.0, height: image.1 });
    }
    Ok(())
}

/// Where a source pixel is taken from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Source {
    /// A view of the frame.
    View(usize),
    /// The goal image (SPEC §7's `goal/`), seen by its reference camera.
    Goal,
}

impl std::str::FromStr for Source {
    type Err = crate::kernel::ParseError;
    fn from_str(s: &str) -> Result<Self, crate::kernel::ParseError> {
        if s == "goal" {
            return Ok(Self::Goal);
        }
        s.parse().map(Self::View).map_err(|_| crate::kernel::ParseError {
            what: "image source",
            value: s.to_string(),
            expected: "a view index or goal",
        })
    }
}

/// The descriptor at pixel `uv` of a source image: a view of `frame` (the frame `field` holds,
/// sampled from the maps the field holds, so maps a model computed on a GPU stay there), or the
/// goal image of `scene` (its recorded map).
pub fn source_descriptor(
    scene: &Scene,
    frame: &Frame,
    field: &Field,
    source: Source,
    uv: Vec2,
) -> Result<Vec<f32>, CorrespondError> {
    let mut one = source_descriptors(scene, frame, field, source, &[uv])?;
    Ok(one.pop().unwrap_or_default())
}

/// [`source_descriptor`] at each of `uvs`: a view's read back together (one round trip on a
/// GPU), the goal's map read once.
pub fn source_descriptors(
    scene: &Scene,
    frame: &Frame,
    field: &Field,
    source: Source,
    uvs: &[Vec2],
) -> Result<Vec<Vec<f32>>, CorrespondError> {
    match source {
        Source::View(i) => {
            let view = frame.views().get(i).ok_or(CorrespondError::NoView { view: i, views: frame.views().len() })?;
            for &uv in uvs {
                inside(uv, (view.camera.width(), view.camera.height()))?;
            }
            match field.pixel_descriptors(i, uvs) {
                Err(FieldError::NoFeatures) => Err(CorrespondError::NoDescriptors(format!("view {i}"))),
                d => Ok(d?),
            }
        }
        Source::Goal => {
            let camera = scene.goal_camera()?.ok_or(CorrespondError::NoGoal)?;
            let map = scene.goal_features()?.ok_or_else(|| CorrespondError::NoDescriptors("the goal".into()))?;
            uvs.iter().map(|&uv| pixel_descriptor(&map, (camera.width(), camera.height()), uv)).collect()
        }
    }
}

/// Per row of `descriptors`, its best cosine similarity over `queries` (the similarity of a
/// point to several source pixels).
pub fn best_similarity(queries: &[Vec<f32>], descriptors: &[f32], channels: usize) -> Vec<f32> {
    let mut best = vec![f32::NEG_INFINITY; descriptors.len().checked_div(channels).unwrap_or(0)];
    for q in queries {
        for (s, v) in best.iter_mut().zip(cosine_similarity(q, descriptors, channels)) {
            *s = s.max(v);
        }
    }
    best
}

/// The positives of a precision/recall evaluation: the points within `radius` of a labelled
/// target point (`G` of supplement Eq. 3).
pub fn positives(points: &[Vec3], targets: &[Vec3], radius: f32) -> Vec<bool> {
    points.iter().map(|p| targets.iter().any(|t| t.distance(*p) <= radius)).collect()
}

/// Cosine similarity of `query` with each row of `descriptors` (`channels` wide); 0 where either
/// has zero norm (unseen points have all-zero descriptors).
pub fn cosine_similarity(query: &[f32], descriptors: &[f32], channels: usize) -> Vec<f32> {
    if channels == 0 {
        return Vec::new();
    }
    let qn = query.iter().map(|v| v * v).sum::<f32>().sqrt();
    descriptors
        .chunks_exact(channels)
        .map(|row| {
            let (dot, n) = row.iter().zip(query).fold((0.0f32, 0.0f32), |(d, n), (&r, &q)| (d + r * q, n + r * r));
            let denom = qn * n.sqrt();
            if denom > 1e-12 {
                dot / denom
            } else {
                0.0
            }
        })
        .collect()
}

/// The `k` best points by similarity, each at least `separation` from every better one.
pub fn top_matches(points: &[Vec3], similarity: &[f32], k: usize, separation: f32) -> Vec<(usize, f32)> {
    let mut order: Vec<usize> = (0..points.len()).collect();
    order.sort_by(|&a, &b| similarity[b].total_cmp(&similarity[a]));
    let mut picked: Vec<(usize, f32)> = Vec::new();
    for i in order {
        if picked.len() == k {
            break;
        }
        if picked.iter().all(|&(j, _)| points[j].distance(points[i]) >= separation) {
            picked.push((i, similarity[i]));
        }
    }
    picked
}

/// A precision/recall curve over similarity thresholds.
#[derive(Debug, Clone, PartialEq)]
pub struct PrCurve {
    /// `(threshold, precision, recall)`, thresholds ascending.
    pub points: Vec<(f32, f32, f32)>,
    /// Area under precision as a function of recall (trapezoids, recall ascending).
    pub auc: f32,
}

impl PrCurve {
    /// The curve as CSV: a `threshold,precision,recall` header, then a row per threshold.
    pub fn csv(&self) -> String {
        let mut csv = String::from("threshold,precision,recall\n");
        for (t, p, r) in &self.points {
            csv.push_str(&format!("{t:.3},{p:.5},{r:.5}\n"));
        }
        csv
    }

    /// Writes `dir/pr.csv` ([`PrCurve::csv`]) and `dir/pr.png` ([`plot_pr`], 400 pixels),
    /// creating `dir`; each file atomically. Returns the two files.
    pub fn write(&self, dir: &std::path::Path) -> Result<[std::path::PathBuf; 2], crate::io::FileError> {
        crate::io::create_dir(dir)?;
        let (csv, png) = (dir.join("pr.csv"), dir.join("pr.png"));
        crate::io::write_atomic(&csv, self.csv().as_bytes())?;
        plot_pr(self, 400).write_png(&png)?;
        Ok([csv, png])
    }
}

/// Precision and recall (supplement Eq. 3) at each threshold τ: `F_τ` = points with similarity
/// above τ, `G` = the positive points; `P = |F_τ ∩ G| / |F_τ|` (1 when `F_τ` is empty),
/// `R = |F_τ ∩ G| / |G|`.
pub fn precision_recall(similarity: &[f32], positive: &[bool], thresholds: &[f32]) -> PrCurve {
    let g = positive.iter().filter(|&&p| p).count().max(1) as f32;
    let mut points: Vec<(f32, f32, f32)> = thresholds
        .iter()
        .map(|&tau| {
            let (mut f, mut tp) = (0usize, 0usize);
            for (&s, &p) in similarity.iter().zip(positive) {
                if s > tau {
                    f += 1;
                    tp += p as usize;
                }
            }
            let precision = if f == 0 { 1.0 } else { tp as f32 / f as f32 };
            (tau, precision, tp as f32 / g)
        })
        .collect();
    points.sort_by(|a, b| a.0.total_cmp(&b.0));
    let mut by_recall: Vec<(f32, f32)> = points.iter().map(|&(_, p, r)| (r, p)).collect();
    by_recall.sort_by(|a, b| a.0.total_cmp(&b.0).then(b.1.total_cmp(&a.1)));
    let auc = by_recall.windows(2).map(|w| (w[1].0 - w[0].0) * (w[1].1 + w[0].1) * 0.5).sum();
    PrCurve { points, auc }
}

/// A plot of the curve (precision against recall) as an RGB image.
pub fn plot_pr(curve: &PrCurve, size: u32) -> Image {
    let mut img = Image::filled(size, size, [255, 255, 255]);
    let m = size as f32 * 0.1;
    let span = size as f32 - 2.0 * m;
    let at = |r: f32, p: f32| Vec2::new(m + r * span, size as f32 - m - p * span);
    let axis = [90, 90, 90];
    img.line(at(0.0, 0.0), at(1.0, 0.0), axis);
    img.line(at(0.0, 0.0), at(0.0, 1.0), axis);
    for k in 1..=4 {
        let t = k as f32 / 4.0;
        img.line(at(t, 0.0), at(t, -0.02), axis);
        img.line(at(0.0, t), at(-0.02, t), axis);
    }
    let mut pts: Vec<(f32, f32)> = curve.points.iter().map(|&(_, p, r)| (r, p)).collect();
    pts.sort_by(|a, b| a.0.total_cmp(&b.0).then(b.1.total_cmp(&a.1)));
    for w in pts.windows(2) {
        img.line(at(w[0].0, w[0].1), at(w[1].0, w[1].1), [200, 30, 30]);
    }
    img
}

/// Evenly spaced thresholds over [-1, 1].
pub fn default_thresholds() -> Vec<f32> {
    (0..=200).map(|i| -1.0 + i as f32 * 0.01).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn perfect_and_random_descriptors() {
        let positive: Vec<bool> = (0..1000).map(|i| i % 10 == 0).collect();
        let perfect: Vec<f32> = positive.iter().map(|&p| if p { 0.9 } else { -0.5 }).collect();
        let c = precision_recall(&perfect, &positive, &default_thresholds());
        assert!((c.auc - 1.0).abs() < 1e-3, "perfect AUC {}", c.auc);
        // Pseudo-random similarities: precision stays near the base rate 0.1.
        let random: Vec<f32> =
            (0..1000u64).map(|i| ((i.wrapping_mul(2654435761) % 1000) as f32 / 500.0) - 1.0).collect();
        let c = precision_recall(&random, &positive, &default_thresholds());
        assert!(c.auc < 0.25, "random AUC {}", c.auc);
        let mid = c.points.iter().find(|p| (p.0 - 0.0).abs() < 1e-6).unwrap();
        assert!((mid.1 - 0.1).abs() < 0.05, "precision at τ = 0: {}", mid.1);
    }

    #[test]
    fn cosine_and_top_matches() {
        let s = cosine_similarity(&[1.0, 0.0], &[2.0, 0.0, 0.0, 3.0, 0.0, 0.0, -1.0, 0.0], 2);
        assert_eq!(s, vec![1.0, 0.0, 0.0, -1.0]);
        let pts = [Vec3::ZERO, Vec3::new(0.001, 0.0, 0.0), Vec3::X];
        let top = top_matches(&pts, &[1.0, 0.99, 0.5], 2, 0.01);
        assert_eq!(top.iter().map(|t| t.0).collect::<Vec<_>>(), vec![0, 2]);
    }
}
