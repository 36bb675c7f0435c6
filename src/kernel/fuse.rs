//! Contract of `shaders/fuse.wgsl`: the fusion rule's parameters (SPEC §2), which outputs a
//! query computes, what an uploaded frame offers, and where a backend writes the results.

use std::time::Duration;

use super::error::FieldError;
use super::project_maps::Projection;
use crate::frame::Frame;

/// Distance reported for a point no view sees (SPEC §2, step 9).
pub const FAR: f32 = 1000.0;
/// Default truncation distance in metres.
pub const DEFAULT_MU: f32 = 0.02;
/// The `eps` of the fusion denominators.
pub const EPS: f32 = 1e-6;

/// The denominator of the attribute average (SPEC §2, step 8).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Normalization {
    /// `Σ v_i` (the default): attributes of points well in front of a surface shrink to zero.
    #[default]
    Visible,
    /// `Σ v_i w_i`: a weighted mean.
    Weighted,
}

/// Fusion parameters.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FieldParams {
    /// Truncation distance `mu` in metres.
    pub mu: f32,
    /// Distance of unseen points.
    pub far: f32,
    /// The attribute denominator.
    pub normalization: Normalization,
    /// Store descriptor maps as float16 on the GPU: halves memory and bandwidth, at float16's
    /// rounding of the map values (the parity tests allow 2e-3 relative). Ignored by the CPU
    /// backend.
    pub store_f16: bool,
    /// Largest total size of the outputs of one query; `None` takes half the memory the OS
    /// reports available (or 4 GiB where it reports nothing).
    pub max_output_bytes: Option<u64>,
}

impl Default for FieldParams {
    fn default() -> Self {
        Self {
            mu: DEFAULT_MU,
            far: FAR,
            normalization: Normalization::Visible,
            store_f16: false,
            max_output_bytes: None,
        }
    }
}

impl FieldParams {
    /// Checks the parameters: `mu` positive and finite, `far` finite.
    pub fn check(&self) -> Result<(), FieldError> {
        if !(self.mu.is_finite() && self.mu > 0.0) {
            return Err(FieldError::BadParameter { name: "mu", value: self.mu, requirement: "must be positive" });
        }
        if !self.far.is_finite() {
            return Err(FieldError::BadParameter { name: "far", value: self.far, requirement: "must be finite" });
        }
        Ok(())
    }
}

/// Which outputs a query computes and reads back.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Outputs {
    /// Truncated distance.
    pub dist: bool,
    /// Seen by at least one view.
    pub valid: bool,
    /// Fused descriptors.
    pub features: bool,
    /// Instance probabilities.
    pub instance: bool,
    /// RGB colour.
    pub color: bool,
}

impl Outputs {
    /// Every output.
    pub const ALL: Self = Self { dist: true, valid: true, features: true, instance: true, color: true };
    /// Distance and validity only.
    pub const GEOMETRY: Self = Self { dist: true, valid: true, features: false, instance: false, color: false };
    /// Fused descriptors only.
    pub const FEATURES: Self = Self { dist: false, valid: false, features: true, instance: false, color: false };
    /// Instance probabilities only.
    pub const INSTANCE: Self = Self { dist: false, valid: false, features: false, instance: true, color: false };
    /// Colour only.
    pub const COLOR: Self = Self { dist: false, valid: false, features: false, instance: false, color: true };

    /// These outputs, without those the frame cannot give.
    pub fn available_in(self, info: &FrameInfo) -> Self {
        Self {
            features: self.features && info.feature_channels.is_some(),
            instance: self.instance && info.instance_channels.is_some(),
            color: self.color && info.has_color,
            ..self
        }
    }

    /// Bytes per point these outputs take for a frame that offers `info`.
    pub fn bytes_per_point(self, info: &FrameInfo) -> u64 {
        4 * self.dist as u64
            + self.valid as u64
            + 4 * (self.features as u64 * info.feature_channels.unwrap_or(0) as u64
                + self.instance as u64 * info.instance_channels.unwrap_or(0) as u64
                + self.color as u64 * 3)
    }
}

/// Which attribute layers of a frame an upload takes (depth and cameras always): a caller that
/// only tracks descriptors, or only meshes distance and colour, uploads nothing else.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Layers {
    /// Descriptor maps.
    pub features: bool,
    /// Instance masks (as one-hot maps).
    pub instance: bool,
    /// Colour images.
    pub color: bool,
}

impl Layers {
    /// Every layer the frame has.
    pub const ALL: Self = Self { features: true, instance: true, color: true };
    /// Descriptor maps only (tracking).
    pub const FEATURES: Self = Self { features: true, instance: false, color: false };
    /// No attribute layer: distance and validity only.
    pub const GEOMETRY: Self = Self { features: false, instance: false, color: false };
}

impl Default for Layers {
    fn default() -> Self {
        Self::ALL
    }
}

/// How a frame is uploaded: which layers, and an optional projection of its descriptors
/// (C → k, applied on the backend).
#[derive(Debug, Clone, Copy, Default)]
pub struct Upload<'a> {
    /// The descriptor projection.
    pub projection: Option<&'a Projection>,
    /// The layers.
    pub layers: Layers,
}

impl<'a> Upload<'a> {
    /// Every layer, unprojected.
    pub const ALL: Upload<'static> = Upload { projection: None, layers: Layers::ALL };
}

/// What an uploaded frame offers.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FrameInfo {
    /// Number of views.
    pub views: usize,
    /// Descriptor channels as fused (after any projection).
    pub feature_channels: Option<usize>,
    /// Instance channels, background included.
    pub instance_channels: Option<usize>,
    /// Whether colour is available.
    pub has_color: bool,
}

impl FrameInfo {
    /// What a frame uploaded as `upload` offers.
    pub fn of(frame: &Frame, upload: &Upload<'_>) -> Self {
        let l = upload.layers;
        Self {
            views: frame.views().len(),
            feature_channels: frame
                .feature_channels()
                .filter(|_| l.features)
                .map(|c| upload.projection.map_or(c, |p| p.out_channels())),
            instance_channels: frame.instance_channels().filter(|_| l.instance),
            has_color: frame.has_color() && l.color,
        }
    }
}

/// Where a backend writes one query's outputs: one slice per requested output, `None` for the
/// others; row-major `points × channels`.
#[derive(Debug, Default)]
pub struct OutputSlices<'a> {
    /// `points` distances.
    pub dist: Option<&'a mut [f32]>,
    /// `points` flags.
    pub valid: Option<&'a mut [bool]>,
    /// `points × feature_channels`.
    pub features: Option<&'a mut [f32]>,
    /// `points × instance_channels`.
    pub instance: Option<&'a mut [f32]>,
    /// `points × 3`.
    pub color: Option<&'a mut [f32]>,
}

impl<'a> OutputSlices<'a> {
    /// Splits off the first `points` rows, leaving the rest in `self`.
    pub fn split_rows(&mut self, points: usize, info: &FrameInfo) -> OutputSlices<'a> {
        fn cut<'a, T>(s: &mut Option<&'a mut [T]>, n: usize) -> Option<&'a mut [T]> {
            let whole = s.take()?;
            let (head, tail) = whole.split_at_mut(n.min(whole.len()));
            *s = Some(tail);
            Some(head)
        }
        OutputSlices {
            dist: cut(&mut self.dist, points),
            valid: cut(&mut self.valid, points),
            features: cut(&mut self.features, points * info.feature_channels.unwrap_or(0)),
            instance: cut(&mut self.instance, points * info.instance_channels.unwrap_or(0)),
            color: cut(&mut self.color, points * 3),
        }
    }
}

/// Time spent answering a query.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct QueryTimings {
    /// Fusing: the kernels (or the CPU loops), including the wait for the device.
    pub fuse: Duration,
    /// Copying results into host memory.
    pub readback: Duration,
    /// The device's own time for the kernels (GPU timestamp queries, from the first kernel's
    /// start to the last one's end per chunk), where the device has them; `None` otherwise
    /// (the CPU backend, or a device without `TIMESTAMP_QUERY`).
    pub kernel: Option<Duration>,
}

impl std::ops::AddAssign for QueryTimings {
    fn add_assign(&mut self, o: Self) {
        self.fuse += o.fuse;
        self.readback += o.readback;
        self.kernel = match (self.kernel, o.kernel) {
            (Some(a), Some(b)) => Some(a + b),
            (a, b) => a.or(b),
        };
    }
}

/// Time spent taking a frame.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct UploadTimings {
    /// Upload (and projection) of the frame.
    pub upload: Duration,
}

/// The outputs of one query, row-major `len × channels`.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct FieldOutput {
    /// Number of query points.
    pub len: usize,
    /// Truncated distance, `FAR` where unseen.
    pub dist: Option<Vec<f32>>,
    /// Seen by at least one view.
    pub valid: Option<Vec<bool>>,
    /// Fused descriptors, `len × feature_channels`.
    pub features: Option<Vec<f32>>,
    /// Descriptor width.
    pub feature_channels: usize,
    /// Instance probabilities (channel 0 background), `len × instance_channels`; rows are not
    /// renormalised.
    pub instance: Option<Vec<f32>>,
    /// Instance channels.
    pub instance_channels: usize,
    /// RGB in [0, 1], `len × 3`.
    pub color: Option<Vec<f32>>,
    /// Time spent.
    pub timings: QueryTimings,
}

impl FieldOutput {
    /// Outputs sized for `len` points.
    pub fn allocate(len: usize, want: Outputs, info: &FrameInfo) -> Self {
        let mut out = Self::default();
        out.reshape(len, want, info);
        out
    }

    /// Sizes each output for `len` points (keeping existing capacity), dropping those not wanted.
    pub fn reshape(&mut self, len: usize, want: Outputs, info: &FrameInfo) {
        fn fit<T: Clone + Default>(v: &mut Option<Vec<T>>, wanted: bool, n: usize) {
            match (wanted, v.as_mut()) {
                (false, _) => *v = None,
                (true, Some(v)) => v.resize(n, T::default()),
                (true, None) => *v = Some(fresh_output(n)),
            }
        }
        self.len = len;
        self.feature_channels = info.feature_channels.unwrap_or(0);
        self.instance_channels = info.instance_channels.unwrap_or(0);
        fit(&mut self.dist, want.dist, len);
        fit(&mut self.valid, want.valid, len);
        fit(&mut self.features, want.features, len * self.feature_channels);
        fit(&mut self.instance, want.instance, len * self.instance_channels);
        fit(&mut self.color, want.color, len * 3);
        self.timings = QueryTimings::default();
    }

    /// Mutable slices over every output present.
    pub fn slices(&mut self) -> OutputSlices<'_> {
        OutputSlices {
            dist: self.dist.as_deref_mut(),
            valid: self.valid.as_deref_mut(),
            features: self.features.as_deref_mut(),
            instance: self.instance.as_deref_mut(),
            color: self.color.as_deref_mut(),
        }
    }

    /// Per point, the most probable instance and its probability normalised by the row sum
    /// (0 with probability 0 where the row is all zero); `None` without instance output.
    pub fn instance_argmax(&self) -> Option<Vec<(usize, f32)>> {
        let m = self.instance_channels;
        let probs = self.instance.as_ref()?;
        Some(
            probs
                .chunks_exact(m.max(1))
                .map(|row| {
                    let sum: f32 = row.iter().sum();
                    let (best, p) =
                        row.iter().enumerate().fold((0, f32::MIN), |a, (i, &p)| if p > a.1 { (i, p) } else { a });
                    if sum > 0.0 {
                        (best, p / sum)
                    } else {
                        (0, 0.0)
                    }
                })
                .collect(),
        )
    }
}

/// Most reference descriptors one similarity query compares against (the GPU kernel keeps one
/// running dot product per reference per thread).
pub(crate) const MAX_REFERENCES: usize = 32;

/// The similarity query's references (`K × C`, row-major) and their inverse norms (0 for a zero
/// reference): per point, the cosine of the fused descriptor with each reference, 0 where no
/// view sees the point or the fused descriptor is zero. Checked: finite, `1 ≤ K ≤`
/// [`MAX_REFERENCES`], whole rows of `channels`.
#[derive(Debug, Clone, PartialEq)]
#[cfg_attr(
    not(feature = "internals"),
    allow(unreachable_pub, reason = "public to the parity tests and benches through `internals`")
)]
pub struct References {
    /// `K × C` values.
    pub values: Vec<f32>,
    /// `1 / ‖r_k‖` (0 for a zero reference).
    pub inverse_norms: Vec<f32>,
    /// `C`.
    pub channels: usize,
}

impl References {
    /// Checks `values` (K rows of `channels`) and computes the inverse norms.
    #[cfg_attr(
        not(feature = "internals"),
        allow(unreachable_pub, reason = "public to the parity tests and benches through `internals`")
    )]
    pub fn new(values: Vec<f32>, channels: usize) -> Result<Self, super::FieldError> {
        let bad = |m: String| super::FieldError::BadReferences(m);
        if channels == 0 || values.is_empty() || !values.len().is_multiple_of(channels) {
            return Err(bad(format!("{} values are not whole rows of {channels} channels", values.len())));
        }
        let k = values.len() / channels;
        if k > MAX_REFERENCES {
            return Err(bad(format!("{k} references, at most {MAX_REFERENCES} per query")));
        }
        if values.iter().any(|v| !v.is_finite()) {
            return Err(bad("references must be finite".into()));
        }
        let inverse_norms = super::goal_match::inverse_norms(&values, channels);
        Ok(Self { values, inverse_norms, channels })
    }

    /// K.
    pub(crate) fn count(&self) -> usize {
        self.inverse_norms.len()
    }

    /// The cosines of a fused descriptor `row` with every reference into `out` (K long): the
    /// CPU twin's per-point step and the contract for the shader's (0 for a zero row).
    #[inline(always)]
    #[cfg_attr(
        not(feature = "internals"),
        allow(unreachable_pub, reason = "public to the parity tests through `internals`")
    )]
    pub fn cosines(&self, row: &[f32], out: &mut [f32]) {
        let norm2 = lane_dot(row, row);
        let inv = if norm2 > 0.0 { 1.0 / norm2.sqrt() } else { 0.0 };
        for ((o, r), &ri) in out.iter_mut().zip(self.values.chunks_exact(self.channels)).zip(&self.inverse_norms) {
            *o = lane_dot(row, r) * inv * ri;
        }
    }
}

/// `a · b` summed in 16 interleaved lanes (so that it vectorises), then across the lanes.
#[inline(always)]
pub(crate) fn lane_dot(a: &[f32], b: &[f32]) -> f32 {
    const LANES: usize = 16;
    let mut acc = [0.0f32; LANES];
    let (ca, cb) = (a.chunks_exact(LANES), b.chunks_exact(LANES));
    let (ra, rb) = (ca.remainder(), cb.remainder());
    for (x, y) in ca.zip(cb) {
        for l in 0..LANES {
            acc[l] += x[l] * y[l];
        }
    }
    let tail: f32 = ra.iter().zip(rb).map(|(x, y)| x * y).sum();
    acc.iter().sum::<f32>() + tail
}

/// Points per slab when descriptors are fused as float32 rows and reduced per point on the host
/// (bounds the float32 scratch: 4 MiB of 1024-channel rows).
pub(crate) const HOST_REDUCE_SLAB: usize = 1024;

/// Fuses descriptors (`channels` wide) at `points` by float32 queries of `query`, slab by slab,
/// and reduces each point's row into its `per` values of `out` with `reduce(row, out_row)`, rows
/// in parallel; the reduction's time counts as readback. What a backend does for an output its
/// kernels cannot make directly (float16 descriptors, similarity on maps over several bindings).
pub(crate) fn reduce_feature_slabs<E, O: Send>(
    points: &[glam::Vec3],
    channels: usize,
    out: &mut [O],
    per: usize,
    mut query: impl FnMut(&[glam::Vec3], OutputSlices<'_>) -> Result<QueryTimings, E>,
    reduce: impl Fn(&[f32], &mut [O]) + Sync,
) -> Result<QueryTimings, E> {
    use rayon::prelude::*;
    let mut rows = vec![0.0f32; HOST_REDUCE_SLAB.min(points.len()) * channels];
    let mut timings = QueryTimings::default();
    for (pts, out) in points.chunks(HOST_REDUCE_SLAB).zip(out.chunks_mut(HOST_REDUCE_SLAB * per)) {
        let rows = &mut rows[..pts.len() * channels];
        timings += query(pts, OutputSlices { features: Some(&mut *rows), ..Default::default() })?;
        let t = std::time::Instant::now();
        rows.par_chunks(channels).zip(out.par_chunks_mut(per)).for_each(|(row, o)| reduce(row, o));
        timings.readback += t.elapsed();
    }
    Ok(timings)
}

/// Float16 descriptors (`points × channels`, IEEE binary16 bits, rounded to nearest even) by
/// float32 queries of `query`: what a backend without a float16-output kernel does.
pub(crate) fn features_f16_by_slabs<E>(
    points: &[glam::Vec3],
    channels: usize,
    out: &mut [u16],
    query: impl FnMut(&[glam::Vec3], OutputSlices<'_>) -> Result<QueryTimings, E>,
) -> Result<QueryTimings, E> {
    reduce_feature_slabs(points, channels, out, channels, query, |row, o| {
        o.iter_mut().zip(row).for_each(|(o, &v)| *o = half::f16::from_f32(v).to_bits());
    })
}

/// Outputs at least this large ask the OS for huge pages.
pub(crate) const HUGE_OUTPUT_BYTES: usize = 8 << 20;

/// A fresh zeroed output of `n` values. Large ones come untouched from the allocator (zero
/// pages mapped on first write) and, on Linux, are advised to use transparent huge pages
/// (`MADV_HUGEPAGE`), so the first write into them takes one fault per 2 MiB instead of one per
/// 4 KiB: what a one-shot query of 10⁵ × 1024 descriptors (400 MB) otherwise spends most of its
/// cold-call overhead on.
pub(crate) fn fresh_output<T: Clone + Default>(n: usize) -> Vec<T> {
    let v = vec![T::default(); n];
    #[cfg(target_os = "linux")]
    {
        let bytes = n * std::mem::size_of::<T>();
        if bytes >= HUGE_OUTPUT_BYTES {
            const PAGE: usize = 4096;
            let start = v.as_ptr() as usize;
            let begin = start.next_multiple_of(PAGE);
            let end = (start + bytes) / PAGE * PAGE;
            if end > begin {
                // SAFETY: the range lies inside the vector's own allocation and is page
                // aligned; MADV_HUGEPAGE is advice only (it changes neither contents nor
                // validity), and its failure (no THP support) is harmless.
                unsafe {
                    libc::madvise(begin as *mut libc::c_void, end - begin, libc::MADV_HUGEPAGE);
                }
            }
        }
    }
    v
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fresh_outputs_are_zero_whatever_their_size() {
        for n in [0, 1, 1000, HUGE_OUTPUT_BYTES / 4 + 12345] {
            let v: Vec<f32> = fresh_output(n);
            assert_eq!(v.len(), n);
            assert!(v.iter().all(|&x| x == 0.0));
            let b: Vec<bool> = fresh_output(n);
            assert!(b.iter().all(|&x| !x));
        }
    }
}
