//! Instance association across views (SPEC §3): one consistent id per physical object.
//!
//! Detectors segment each view on its own, so the same mug is id 2 in one view, id 1 in another
//! and missing from a third, and a spurious mask may appear once. Each mask is eroded by one
//! pixel, back-projected with its depth, cropped to the workspace and voxelised; masks are
//! merged view by view by voxel IoU among masks of the same label; overlapping instances then
//! give their shared voxels to the one seen in more views; unstable and background instances are
//! dropped; ids are assigned in a stable order and every view's label image is rewritten.
//!
//! Unlike the public implementation, a merge adds the new mask's voxels to the instance, and an
//! unmatched mask always starts its own instance.
//!
//! **May import:** `frame`, `scene` (the workspace and query labels of a scene). A capability on
//! host data: it needs no backend.

use std::collections::BTreeMap;

use glam::{IVec3, Vec2, Vec3};
use rayon::prelude::*;

use crate::frame::{Frame, InstanceMask, MaskError, MaskInstance, View};
use crate::workspace::Workspace;

/// Association parameters; every default is the SPEC's.
#[derive(Debug, Clone, PartialEq)]
pub struct AssociationParams {
    /// Voxel size in metres.
    pub voxel: f32,
    /// A mask merges into the best instance of its label when their IoU exceeds this.
    pub merge_iou: f32,
    /// Two instances overlap when their IoU exceeds this...
    pub overlap_iou: f32,
    /// ...or when one holds more than this fraction of the other's voxels.
    pub containment: f32,
    /// Instances with fewer voxels are dropped.
    pub min_voxels: usize,
    /// Instances seen in fewer views are dropped.
    pub min_views: usize,
    /// Labels that are scene background, dropped.
    pub background_labels: Vec<String>,
    /// The workspace; masks' points outside it are ignored.
    pub workspace: Workspace,
}

impl Default for AssociationParams {
    fn default() -> Self {
        Self {
            voxel: 0.03,
            merge_iou: 0.20,
            overlap_iou: 0.25,
            containment: 0.5,
            min_voxels: 10,
            min_views: 1,
            background_labels: vec!["table".into()],
            workspace: crate::workspace::DEFAULT_WORKSPACE,
        }
    }
}

/// Why association could not run.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum AssociationError {
    /// The frame has no instance masks.
    #[error("the frame has no instance masks")]
    NoMasks,
    /// The label list is empty.
    #[error("the query label list is empty: name at least one object label")]
    NoLabels,
    /// A label image uses an id its instance list lacks.
    #[error("view {view}: the mask image uses id {id}, which its instance list does not name")]
    UnlistedId {
        /// View index.
        view: usize,
        /// The id.
        id: u8,
    },
    /// An instance list names an id the image never uses.
    #[error("view {view}: instance {id} is listed but no pixel of the mask image has it")]
    UnusedId {
        /// View index.
        view: usize,
        /// The id.
        id: u8,
    },
    /// A confidence outside [0, 1].
    #[error("view {view}: instance {id} has confidence {confidence}, outside [0, 1]")]
    BadConfidence {
        /// View index.
        view: usize,
        /// The id.
        id: u8,
        /// The value.
        confidence: f32,
    },
    /// Bad parameters.
    #[error("bad association parameters: {0}")]
    BadParams(String),
    /// A frame that is not the one associated (another view count or image size).
    #[error("the association was made for {masks} views of other sizes; this frame has {views} views")]
    FrameMismatch {
        /// The frame's views.
        views: usize,
        /// The association's masks.
        masks: usize,
    },
    /// An instance asked for by label or id that the association does not have.
    #[error("no instance '{want}'; the instances are: {known}")]
    UnknownInstance {
        /// What was asked for.
        want: String,
        /// The instances, "id label" each.
        known: String,
    },
}

/// The labels to order instances by: the scene's queries, else every label its masks use,
/// alphabetically.
pub fn query_labels(scene: &crate::scene::Scene, frame: &Frame) -> Vec<String> {
    if !scene.config().queries.is_empty() {
        return scene.config().queries.clone();
    }
    let mut labels: Vec<String> = frame
        .views()
        .iter()
        .filter_map(|v| v.mask.as_ref())
        .flat_map(|m| m.instances.iter().map(|i| i.label.clone()))
        .collect();
    labels.sort();
    labels.dedup();
    labels
}

/// Associates `frame`'s masks with the scene's settings: its query labels and its workspace.
pub fn associate_in_scene(scene: &crate::scene::Scene, frame: &Frame) -> Result<Association, AssociationError> {
    associate(
        frame,
        &query_labels(scene, frame),
        &AssociationParams { workspace: scene.workspace(), ..Default::default() },
    )
}

/// A scene's frame with consistent instance ids across views: associated with the scene's
/// settings when it has masks ([`associate_in_scene`], then [`Association::apply`]), as it is
/// otherwise. The fused instance field then has one channel per object plus background.
pub fn consistent_frame(
    scene: &crate::scene::Scene,
    frame: &Frame,
) -> Result<(Option<Association>, Frame), AssociationError> {
    if frame.instance_channels().is_none() {
        return Ok((None, frame.clone()));
    }
    let a = associate_in_scene(scene, frame)?;
    let consistent = a.apply(frame)?;
    Ok((Some(a), consistent))
}

/// Checks a view's mask against its instance list ([`InstanceMask::check`]), the error naming
/// the view.
pub fn check_mask(view: usize, mask: &InstanceMask) -> Result<(), AssociationError> {
    mask.check().map_err(|e| match e {
        MaskError::UnlistedId { id } => AssociationError::UnlistedId { view, id },
        MaskError::UnusedId { id } => AssociationError::UnusedId { view, id },
        MaskError::BadConfidence { id, confidence } => AssociationError::BadConfidence { view, id, confidence },
    })
}

/// One consistent instance.
#[derive(Debug, Clone, PartialEq)]
pub struct AssociatedInstance {
    /// Consistent id (1..), the channel of the fused instance field.
    pub id: u8,
    /// Its label.
    pub label: String,
    /// Per view that saw it, the view's source id.
    pub views: BTreeMap<usize, u8>,
    /// Voxels it occupies after the overlap filter.
    pub voxels: usize,
    /// Mean detector confidence over its masks.
    pub confidence: f32,
}

/// The result: the instances and each view's relabelled mask.
#[derive(Debug, Clone, PartialEq)]
pub struct Association {
    /// Consistent instances in id order.
    pub instances: Vec<AssociatedInstance>,
    /// Per view, the label image rewritten with consistent ids (0 for background and for
    /// dropped masks), with the consistent instances it shows.
    pub masks: Vec<InstanceMask>,
}

impl Association {
    /// The frame with its masks replaced by the consistent ones, so that the fused instance
    /// field has one channel per consistent instance plus background.
    /// An error when `frame` is not the one associated.
    pub fn apply(&self, frame: &Frame) -> Result<Frame, AssociationError> {
        let mismatch = AssociationError::FrameMismatch { views: frame.views().len(), masks: self.masks.len() };
        if frame.views().len() != self.masks.len() {
            return Err(mismatch);
        }
        let views: Vec<View> =
            frame.views().iter().zip(&self.masks).map(|(v, m)| View { mask: Some(m.clone()), ..v.clone() }).collect();
        Frame::new(views).map_err(|_| mismatch)
    }

    /// The instances named by `wants` (labels or consistent ids; a label names every instance
    /// it has), in the order named, each once; every instance when `wants` is empty. An error
    /// names a want that matches nothing, with the instances there are.
    pub fn select(&self, wants: &[String]) -> Result<Vec<&AssociatedInstance>, AssociationError> {
        if wants.is_empty() {
            return Ok(self.instances.iter().collect());
        }
        let mut chosen: Vec<&AssociatedInstance> = Vec::new();
        for want in wants {
            let hits: Vec<_> =
                self.instances.iter().filter(|i| i.label == *want || want.parse::<u8>().ok() == Some(i.id)).collect();
            if hits.is_empty() {
                return Err(AssociationError::UnknownInstance { want: want.clone(), known: self.listing() });
            }
            for h in hits {
                if !chosen.iter().any(|c| c.id == h.id) {
                    chosen.push(h);
                }
            }
        }
        Ok(chosen)
    }

    /// The instances as "id label" joined by commas (for messages).
    pub fn listing(&self) -> String {
        self.instances.iter().map(|i| format!("{} {}", i.id, i.label)).collect::<Vec<_>>().join(", ")
    }

    /// The `instances.json` document: `{"instances": [{"id", "label", "views": {view: source
    /// id}, "voxels", "confidence"}]}`.
    pub fn to_json(&self) -> serde_json::Value {
        let instances: Vec<serde_json::Value> = self
            .instances
            .iter()
            .map(|i| {
                let views: serde_json::Map<String, serde_json::Value> =
                    i.views.iter().map(|(v, s)| (v.to_string(), serde_json::json!(s))).collect();
                serde_json::json!({ "id": i.id, "label": i.label, "views": views, "voxels": i.voxels, "confidence": i.confidence })
            })
            .collect();
        serde_json::json!({ "instances": instances })
    }

    /// The consistent id view `view`'s source id `source` maps to, if any.
    pub fn consistent_id(&self, view: usize, source: u8) -> Option<u8> {
        self.instances.iter().find(|i| i.views.get(&view) == Some(&source)).map(|i| i.id)
    }
}

/// A working instance during association.
#[derive(Debug, Clone)]
struct Candidate {
    label: String,
    voxels: Vec<u32>,
    views: BTreeMap<usize, u8>,
    confidences: Vec<f32>,
    first_view: usize,
    first_source: u8,
}

impl Candidate {
    fn mean_confidence(&self) -> f32 {
        self.confidences.iter().sum::<f32>() / self.confidences.len().max(1) as f32
    }
}

/// Number of common elements of two sorted sets.
fn intersection(a: &[u32], b: &[u32]) -> usize {
    let (mut i, mut j, mut n) = (0, 0, 0);
    while i < a.len() && j < b.len() {
        match a[i].cmp(&b[j]) {
            std::cmp::Ordering::Less => i += 1,
            std::cmp::Ordering::Greater => j += 1,
            std::cmp::Ordering::Equal => {
                n += 1;
                i += 1;
                j += 1;
            }
        }
    }
    n
}

fn iou(a: &[u32], b: &[u32]) -> f32 {
    let inter = intersection(a, b);
    let union = a.len() + b.len() - inter;
    if union == 0 {
        0.0
    } else {
        inter as f32 / union as f32
    }
}

fn union(a: &[u32], b: &[u32]) -> Vec<u32> {
    let mut out = Vec::with_capacity(a.len() + b.len());
    let (mut i, mut j) = (0, 0);
    while i < a.len() || j < b.len() {
        let next = match (a.get(i), b.get(j)) {
            (Some(&x), Some(&y)) if x == y => {
                i += 1;
                j += 1;
                x
            }
            (Some(&x), Some(&y)) if x < y => {
                i += 1;
                x
            }
            (Some(_), Some(&y)) => {
                j += 1;
                y
            }
            (Some(&x), None) => {
                i += 1;
                x
            }
            (None, Some(&y)) => {
                j += 1;
                y
            }
            (None, None) => unreachable!("loop condition"),
        };
        out.push(next);
    }
    out
}

/// The workspace voxel grid of the association.
struct VoxelSpace {
    min: Vec3,
    max: Vec3,
    voxel: f32,
    dims: IVec3,
}

impl VoxelSpace {
    fn new(workspace: Workspace, voxel: f32) -> Self {
        let dims = ((workspace.max - workspace.min) / voxel).ceil().as_ivec3().max(IVec3::ONE);
        Self { min: workspace.min, max: workspace.max, voxel, dims }
    }

    fn index(&self, p: Vec3) -> Option<u32> {
        if !(p.cmpge(self.min).all() && p.cmplt(self.max).all()) {
            return None;
        }
        let c = ((p - self.min) / self.voxel).floor().as_ivec3().min(self.dims - 1);
        Some(((c.x * self.dims.y + c.y) * self.dims.z + c.z) as u32)
    }
}

/// The sorted voxel set of each instance mask of a view: eroded by one pixel (a 2×2 kernel: a
/// pixel stays when it and its left, upper and upper-left neighbours carry the id; outside the
/// image counts as carrying it), back-projected with depth, cropped to the workspace.
fn mask_voxels(view: &View, mask: &InstanceMask, space: &VoxelSpace) -> BTreeMap<u8, Vec<u32>> {
    let (w, h) = (mask.width as usize, mask.height as usize);
    let mut sets: BTreeMap<u8, Vec<u32>> = mask.instances.iter().map(|i| (i.id, Vec::new())).collect();
    for y in 0..h {
        for x in 0..w {
            let id = mask.labels[y * w + x];
            if id == 0 {
                continue;
            }
            let same = |dx: usize, dy: usize| x < dx || y < dy || mask.labels[(y - dy) * w + (x - dx)] == id;
            if !(same(1, 0) && same(0, 1) && same(1, 1)) {
                continue;
            }
            let d = view.depth.data[y * w + x];
            if d <= 0.0 {
                continue;
            }
            let p = view.camera.back_project(Vec2::new(x as f32, y as f32), d);
            if let (Some(v), Some(set)) = (space.index(p), sets.get_mut(&id)) {
                set.push(v);
            }
        }
    }
    for set in sets.values_mut() {
        set.sort_unstable();
        set.dedup();
    }
    sets
}

/// Associates the instance masks of `frame` across views. `queries` orders the labels for id
/// assignment (labels not listed follow, alphabetically).
pub fn associate(
    frame: &Frame,
    queries: &[String],
    params: &AssociationParams,
) -> Result<Association, AssociationError> {
    if queries.is_empty() {
        return Err(AssociationError::NoLabels);
    }
    if !(params.voxel.is_finite() && params.voxel > 0.0) {
        return Err(AssociationError::BadParams(format!("voxel = {} must be positive", params.voxel)));
    }
    let extent = (params.workspace.max - params.workspace.min) / params.voxel;
    if !(extent.cmpgt(Vec3::ZERO).all() && extent.x * extent.y * extent.z < 4.0e9) {
        return Err(AssociationError::BadParams(format!(
            "workspace {:?} at voxel {} m",
            params.workspace, params.voxel
        )));
    }
    let masks: Vec<&InstanceMask> =
        frame.views().iter().map(|v| v.mask.as_ref()).collect::<Option<_>>().ok_or(AssociationError::NoMasks)?;
    for (i, m) in masks.iter().enumerate() {
        check_mask(i, m)?;
    }
    let space = VoxelSpace::new(params.workspace, params.voxel);
    let per_view: Vec<BTreeMap<u8, Vec<u32>>> =
        frame.views().par_iter().zip(&masks).map(|(v, m)| mask_voxels(v, m, &space)).collect();

    // View by view, merge each mask into the best instance of its label, or start one.
    let mut candidates: Vec<Candidate> = Vec::new();
    for (view, (mask, sets)) in masks.iter().zip(&per_view).enumerate() {
        // Matches are against the instances as they were before this view: two masks of one view
        // are different objects and never merge with each other.
        let existing = candidates.len();
        for inst in &mask.instances {
            let voxels = &sets[&inst.id];
            let best = candidates[..existing]
                .iter()
                .enumerate()
                .filter(|(_, c)| c.label == inst.label && !c.views.contains_key(&view))
                .map(|(k, c)| (k, iou(&c.voxels, voxels)))
                .max_by(|a, b| a.1.total_cmp(&b.1));
            match best {
                Some((k, score)) if score > params.merge_iou => {
                    let c = &mut candidates[k];
                    c.voxels = union(&c.voxels, voxels);
                    c.views.insert(view, inst.id);
                    c.confidences.push(inst.confidence);
                }
                _ => candidates.push(Candidate {
                    label: inst.label.clone(),
                    voxels: voxels.clone(),
                    views: BTreeMap::from([(view, inst.id)]),
                    confidences: vec![inst.confidence],
                    first_view: view,
                    first_source: inst.id,
                }),
            }
        }
    }

    // Overlapping pairs: shared voxels stay with the instance seen in more views (then the more
    // confident). Decisions use the sets as merged, so the order of pairs does not matter.
    let merged: Vec<Vec<u32>> = candidates.iter().map(|c| c.voxels.clone()).collect();
    for a in 0..candidates.len() {
        for b in a + 1..candidates.len() {
            let inter = intersection(&merged[a], &merged[b]);
            if inter == 0 {
                continue;
            }
            let (na, nb) = (merged[a].len(), merged[b].len());
            let overlap = iou(&merged[a], &merged[b]) > params.overlap_iou
                || inter as f32 > params.containment * na as f32
                || inter as f32 > params.containment * nb as f32;
            if !overlap {
                continue;
            }
            let (ca, cb) = (&candidates[a], &candidates[b]);
            let a_keeps = (ca.views.len(), ca.mean_confidence()) >= (cb.views.len(), cb.mean_confidence());
            let loser = if a_keeps { b } else { a };
            let winner = &merged[if a_keeps { a } else { b }];
            candidates[loser].voxels.retain(|v| winner.binary_search(v).is_err());
        }
    }

    candidates.retain(|c| {
        c.voxels.len() >= params.min_voxels
            && c.views.len() >= params.min_views
            && !params.background_labels.iter().any(|b| b == &c.label)
    });
    let rank = |label: &str| queries.iter().position(|q| q == label).unwrap_or(queries.len());
    candidates.sort_by(|a, b| {
        (rank(&a.label), &a.label, a.first_view, a.first_source).cmp(&(
            rank(&b.label),
            &b.label,
            b.first_view,
            b.first_source,
        ))
    });
    if candidates.len() > 255 {
        candidates.truncate(255);
    }
    let instances: Vec<AssociatedInstance> = candidates
        .iter()
        .enumerate()
        .map(|(k, c)| AssociatedInstance {
            id: k as u8 + 1,
            label: c.label.clone(),
            views: c.views.clone(),
            voxels: c.voxels.len(),
            confidence: c.mean_confidence(),
        })
        .collect();

    let relabelled = masks
        .iter()
        .enumerate()
        .map(|(view, m)| {
            let mut table = [0u8; 256];
            let mut shown = Vec::new();
            for inst in &instances {
                if let Some(&source) = inst.views.get(&view) {
                    table[source as usize] = inst.id;
                    let confidence = m.instances.iter().find(|i| i.id == source).map_or(0.0, |i| i.confidence);
                    shown.push(MaskInstance { id: inst.id, label: inst.label.clone(), confidence });
                }
            }
            InstanceMask {
                width: m.width,
                height: m.height,
                labels: m.labels.iter().map(|&l| table[l as usize]).collect(),
                instances: shown,
            }
        })
        .collect();
    Ok(Association { instances, masks: relabelled })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn set_operations() {
        assert_eq!(intersection(&[1, 3, 5, 7], &[3, 4, 5]), 2);
        assert_eq!(union(&[1, 3, 5], &[2, 3, 9]), vec![1, 2, 3, 5, 9]);
        assert!((iou(&[1, 2, 3, 4], &[3, 4, 5, 6]) - 2.0 / 6.0).abs() < 1e-6);
        assert_eq!(iou(&[], &[]), 0.0);
    }
}
