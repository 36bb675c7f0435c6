"""The engine's mesh against Open3D's TSDF on the same scene frame, in one run.

For each mesher: the time from reading the frame's files to a coloured mesh in memory, and its
accuracy (mesh vertex → nearest observed point: median, p90) and completeness (observed points
within 5 mm of the mesh), both scored here with the same Open3D code against the frame's own
depth (the observed points: every view's back-projected depth pixels inside the workspace).

    pip install open3d           # needs Debian's libusb-1.0-0 and libgomp1
    cargo build --release
    python benches/open3d/mesh_compare.py [SCENE] [FRAME] [STEP]

Open3D: UniformTSDFVolume (its ScalableTSDFVolume returned empty meshes in 0.20 here) over the
workspace's x-y square, voxels of STEP, truncation 2 cm (the engine's mu), RGB colour. The
engine: `d3fields mesh --timings` on the CPU backend (observed surfaces, RGB vertex colours);
its time is load + upload + field evaluation near depth + marching cubes + colours (renderings and the PLY write
left out).
"""

import json
import pathlib
import subprocess
import sys
import tempfile
import time

import numpy as np
import open3d as o3d

ROOT = pathlib.Path(__file__).resolve().parents[2]


def cameras(scene, frame):
    views = []
    i = 0
    while (scene / f"camera_{i}").is_dir():
        d = scene / f"camera_{i}"
        views.append(
            {
                "K": np.load(d / "camera_params.npy"),
                "T": np.load(d / "camera_extrinsics.npy"),
                "color": d / f"color/{frame}.png",
                "depth": d / f"depth/{frame}.png",
            }
        )
        i += 1
    return views


def observed_points(views, lower, upper):
    pts = []
    for v in views:
        depth = np.asarray(o3d.io.read_image(str(v["depth"]))).astype(np.float64) / 1000.0
        h, w = depth.shape
        fx, fy, cx, cy = v["K"]
        uu, vv = np.meshgrid(np.arange(w), np.arange(h))
        z = depth
        ok = z > 0
        p = np.stack([(uu - cx) / fx * z, (vv - cy) / fy * z, z], axis=-1)[ok]
        r, t = v["T"][:3, :3], v["T"][:3, 3]
        world = (p - t) @ r  # Rᵀ (p − t)
        inside = np.all((world >= lower) & (world <= upper), axis=1)
        pts.append(world[inside])
    return np.concatenate(pts)


def score(mesh, points, threshold=0.005):
    verts = np.asarray(mesh.vertices)
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    tree = o3d.geometry.KDTreeFlann(cloud)
    acc = np.array([np.sqrt(tree.search_knn_vector_3d(v, 1)[2][0]) for v in verts])
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    dist = scene.compute_distance(o3d.core.Tensor(points.astype(np.float32))).numpy()
    return {
        "vertices": len(verts),
        "accuracy_median_mm": float(np.median(acc) * 1e3),
        "accuracy_p90_mm": float(np.percentile(acc, 90) * 1e3),
        "completeness_5mm": float(np.mean(dist <= threshold)),
    }


def open3d_mesh(views, lower, upper, step):
    start = time.perf_counter()
    length = float(max(upper[0] - lower[0], upper[1] - lower[1]))
    resolution = int(round(length / step))
    volume = o3d.pipelines.integration.UniformTSDFVolume(
        length=length,
        resolution=resolution,
        sdf_trunc=0.02,
        color_type=o3d.pipelines.integration.TSDFVolumeColorType.RGB8,
        origin=np.asarray(lower, dtype=np.float64).reshape(3, 1),
    )
    for v in views:
        color = o3d.io.read_image(str(v["color"]))
        depth = o3d.io.read_image(str(v["depth"]))
        h, w = np.asarray(depth).shape
        rgbd = o3d.geometry.RGBDImage.create_from_color_and_depth(
            color, depth, depth_scale=1000.0, depth_trunc=5.0, convert_rgb_to_intensity=False
        )
        fx, fy, cx, cy = v["K"]
        intrinsic = o3d.camera.PinholeCameraIntrinsic(w, h, fx, fy, cx, cy)
        volume.integrate(rgbd, intrinsic, v["T"])
    mesh = volume.extract_triangle_mesh()
    return mesh, (time.perf_counter() - start) * 1e3


def engine_mesh(scene, frame, step):
    exe = ROOT / "target" / "release" / "d3fields"
    with tempfile.TemporaryDirectory() as d:
        ply = pathlib.Path(d) / "m.ply"
        out = subprocess.run(
            [str(exe), "mesh", str(scene), "--frame", str(frame), "--step", str(step), "--backend", "cpu",
             "--out", str(ply), "--timings"],
            check=True, capture_output=True, text=True,
        ).stdout
        t = json.loads(out.strip().splitlines()[-1])
        ms = t["load_upload_ms"] + t["mesh_ms"] + t["colors_ms"]
        return o3d.io.read_triangle_mesh(str(ply)), ms


def main():
    scene = pathlib.Path(sys.argv[1]) if len(sys.argv) > 1 else ROOT / "data" / "tabletop"
    frame = int(sys.argv[2]) if len(sys.argv) > 2 else 0
    step = float(sys.argv[3]) if len(sys.argv) > 3 else 0.004
    config = json.loads((scene / "scene.json").read_text())
    lower, upper = np.array(config["workspace"]["min"]), np.array(config["workspace"]["max"])
    views = cameras(scene, frame)
    points = observed_points(views, lower, upper)
    rows = []
    for name, (mesh, ms) in [("d3fields", engine_mesh(scene, frame, step)), ("open3d", open3d_mesh(views, lower, upper, step))]:
        s = score(mesh, points)
        rows.append({"mesher": name, "ms": round(ms, 1), **{k: round(v, 4) if isinstance(v, float) else v for k, v in s.items()}})
    for r in rows:
        print(json.dumps(r))


if __name__ == "__main__":
    main()
