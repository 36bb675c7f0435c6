"""The supplement's scores (its Figure 6): goal achievement as the IoU of the objects' masks in
the reference camera, final state against the goal image, and correspondence as the fraction of
labelled keypoint pairs matched within 1-5 cm, for the engine's fused field and for the
RGBD+DINOv2 ablation (the views' back-projected pixels with their own pixel descriptors, merged
without fusion or visibility weighting; §2.5-2.6).

Correspondence, per episode, on its first observation: each goal object's ten labelled
keypoints that the goal image shows (the true depth there within `VISIBLE_M` of the keypoint)
give a descriptor each (the goal's map, bilinear at the keypoint's pixel); the match is the
candidate point of highest cosine similarity; its error is the distance to the same keypoint on
the nearest scene object of the same category (objects of a category are interchangeable, and a
mug's rim matches every mug's rim). The candidates are the same points for both: every
`STRIDE`-th pixel with depth of every view, back-projected, inside the workspace. The fused
field scores them by its fused descriptors (`Field.similarity`), the ablation by each point's
own view's descriptor.
"""

import numpy as np

import d3fields

# Distance thresholds of the correspondence accuracy (metres), Figure 6's.
THRESHOLDS_M = (0.01, 0.02, 0.03, 0.04, 0.05)
# A goal keypoint is labelled in the goal image when the depth there is within this of it (it
# is not hidden behind another surface).
VISIBLE_M = 0.01
# Every STRIDE-th pixel of each view becomes a candidate (a 320 × 240 view gives 19 200).
STRIDE = 2
# The engine's similarity query takes at most this many references at once.
MAX_REFERENCES = 32
# Precision-recall curves (`d3fields pr`'s, its default radius): a candidate is a positive when
# it lies within this of a true keypoint of the category.
PR_RADIUS_M = 0.01
# Their similarity thresholds: `d3fields pr`'s, -1 to 1 by 0.01, in its float32 arithmetic
# (`correspond::default_thresholds`: -1 + i · 0.01).
PR_THRESHOLDS = (np.float32(-1.0) + np.arange(201, dtype=np.float32) * np.float32(0.01)).tolist()


def mask_iou(final, goal):
    """IoU per label and of all objects together: {label: iou, ..., "all": iou}; `final` and
    `goal` map labels to (H, W) bool masks of the reference camera."""
    out = {}
    for label in sorted(set(final) | set(goal)):
        a = final.get(label)
        b = goal.get(label)
        a = np.zeros_like(b) if a is None else a
        b = np.zeros_like(a) if b is None else b
        union = (a | b).sum()
        out[label] = float((a & b).sum() / union) if union else 1.0
    shape = next(iter(final.values())).shape
    a = np.zeros(shape, bool)
    b = np.zeros(shape, bool)
    for m in final.values():
        a |= m
    for m in goal.values():
        b |= m
    union = (a | b).sum()
    out["all"] = float((a & b).sum() / union) if union else 1.0
    return out


def bilinear(fmap, image_size, uv):
    """Descriptors (N, C) of a (h, w, C) map at image pixels `uv` (N, 2) of an image of
    `image_size` (W, H): bilinear, corner-aligned (the engine's convention)."""
    h, w, _ = fmap.shape
    W, H = image_size
    x = np.clip(uv[:, 0] * (w - 1) / max(W - 1, 1), 0, w - 1)
    y = np.clip(uv[:, 1] * (h - 1) / max(H - 1, 1), 0, h - 1)
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    x1, y1 = np.minimum(x0 + 1, w - 1), np.minimum(y0 + 1, h - 1)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    return ((fmap[y0, x0] * (1 - fx) + fmap[y0, x1] * fx) * (1 - fy)
            + (fmap[y1, x0] * (1 - fx) + fmap[y1, x1] * fx) * fy)


def goal_references(view, camera):
    """The goal's labelled keypoints it shows: (labels, keypoint indices, descriptors (K, C)).
    `view` is `World.goal_view`'s dict, `camera` the reference camera."""
    depth, fmap = view["depth"], view["features"]
    H, W = depth.shape
    labels, index, refs = [], [], []
    for label, kps in zip(view["labels"], view["keypoints"]):
        if kps is None:
            continue
        uv, z = camera.project_depth(kps)
        for k in range(len(kps)):
            u, v = uv[k]
            if not (0 <= u <= W - 1 and 0 <= v <= H - 1 and z[k] > 0):
                continue
            seen = depth[int(round(v)), int(round(u))]
            if seen <= 0 or abs(seen - z[k]) > VISIBLE_M:
                continue
            labels.append(label)
            index.append(k)
            refs.append(bilinear(fmap, (W, H), uv[k : k + 1])[0])
    return labels, index, np.asarray(refs, np.float32).reshape(len(refs), fmap.shape[2])


def candidates(views, cameras, workspace):
    """Every STRIDE-th pixel with depth of every view (its `cameras`' `back_project`), inside
    `workspace`: (points (N, 3) float32, each point's own view's descriptor (N, C) float32)."""
    lo, hi = np.asarray(workspace[0]), np.asarray(workspace[1])
    points, descs = [], []
    for view, cam in zip(views, cameras):
        depth, fmap = view["depth"], view["features"]
        H, W = depth.shape
        v, u = np.mgrid[0:H:STRIDE, 0:W:STRIDE]
        sel = depth[v, u] > 0
        p = cam.back_project(depth.astype(np.float64))[v, u][sel]
        uv = np.stack([u[sel], v[sel]], -1).astype(np.float64)
        inside = np.all((p >= lo) & (p <= hi), axis=1)
        points.append(p[inside])
        descs.append(bilinear(fmap, (W, H), uv[inside]))
    return np.concatenate(points).astype(np.float32), np.concatenate(descs).astype(np.float32)


def _cosine(a, b):
    a = a / np.maximum(np.linalg.norm(a, axis=1, keepdims=True), 1e-12)
    b = b / np.maximum(np.linalg.norm(b, axis=1, keepdims=True), 1e-12)
    return a @ b.T


def correspondence(field, views, cameras, workspace, goal, camera, scene_labels, scene_keypoints):
    """Correspondence accuracy of the fused field and of the ablation: {"pairs", "fused": [acc at
    each of THRESHOLDS_M], "raw": [...], "fused_error_m": median, "raw_error_m": median}.
    `field` is the first observation fused, `views` its arrays and `cameras` theirs;
    `scene_keypoints` per scene object (10, 3) or None."""
    labels, index, refs = goal_references(goal, camera)
    if not labels:
        return {"pairs": 0, "fused": None, "raw": None, "fused_error_m": None, "raw_error_m": None}
    points, own = candidates(views, cameras, workspace)
    sim = np.concatenate([field.similarity(refs[i : i + MAX_REFERENCES], points)
                          for i in range(0, len(refs), MAX_REFERENCES)], axis=1)
    raw = _cosine(own, refs)
    errors = {"fused": [], "raw": []}
    for j, (label, k) in enumerate(zip(labels, index)):
        truth = np.asarray([kps[k] for lab, kps in zip(scene_labels, scene_keypoints) if lab == label and kps is not None])
        if len(truth) == 0:
            continue
        for name, s in (("fused", sim[:, j]), ("raw", raw[:, j])):
            match = points[int(np.argmax(s))]
            errors[name].append(float(np.min(np.linalg.norm(truth - match, axis=1))))
    out = {"pairs": len(errors["fused"])}
    for name, e in errors.items():
        e = np.asarray(e)
        out[name] = [float((e <= t).mean()) for t in THRESHOLDS_M] if len(e) else None
        out[f"{name}_error_m"] = float(np.median(e)) if len(e) else None
    out["pr"] = precision_recall_by_category(points, sim, raw, labels, index, scene_labels, scene_keypoints)
    return out


def precision_recall_by_category(points, fused, raw, labels, index, scene_labels, scene_keypoints):
    """`d3fields pr`'s curves per category, for the fused field and the ablation: a candidate's
    similarity is its best over the category's goal keypoints, the positives the candidates
    within PR_RADIUS_M of those keypoints on the scene's objects of the category. {category:
    {"fused": {"precision", "recall", "auc"}, "raw": {...}}}."""
    out = {}
    for label in sorted(set(labels)):
        cols = [j for j, lab in enumerate(labels) if lab == label]
        ks = sorted({index[j] for j in cols})
        truth = np.asarray([kps[k] for lab, kps in zip(scene_labels, scene_keypoints) if lab == label
                            and kps is not None for k in ks])
        if len(truth) == 0:
            continue
        near = np.min(np.linalg.norm(points[:, None, :] - truth[None, :, :], axis=2), axis=1)
        positive = near <= PR_RADIUS_M
        if not positive.any():
            continue
        out[label] = {}
        for name, s in (("fused", fused), ("raw", raw)):
            c = d3fields.precision_recall(np.ascontiguousarray(s[:, cols].max(axis=1), np.float32), positive,
                                          thresholds=PR_THRESHOLDS)
            out[label][name] = {"precision": [round(float(x), 4) for x in c["precision"]],
                                "recall": [round(float(x), 4) for x in c["recall"]], "auc": round(float(c["auc"]), 4)}
    return out
