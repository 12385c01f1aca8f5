"""Loads an exported flexrec dataset the way a lab's PyTorch code would (numpy and trimesh only)
and checks it against its manifest: every array named there exists with its dtype and shape,
the templates and ground-truth meshes are valid meshes, and every point cloud lies on its frame's
ground-truth surface. Prints a JSON summary (per cloud kind, the median and 95th-percentile
distance to the surface in mm) for the calling test; exits 1 with the reason on any mismatch.

Usage: check_dataset.py DIR [--frames N]
"""

import json
import sys
from pathlib import Path

import numpy as np
import trimesh


def fail(msg):
    print(f"check_dataset: {msg}", file=sys.stderr)
    sys.exit(1)


def main():
    args = sys.argv[1:]
    if not args:
        fail("usage: check_dataset.py DIR [--frames N]")
    root = Path(args[0])
    frames_per_source = 4
    if "--frames" in args:
        frames_per_source = int(args[args.index("--frames") + 1])
    manifest = json.loads((root / "manifest.json").read_text())
    if manifest.get("format") != "flexrec-dataset/1":
        fail(f"unknown format {manifest.get('format')!r}")
    arrays = manifest["arrays"]
    templates = {}
    for name, obj in manifest["objects"].items():
        mesh = trimesh.load(root / obj["template"], force="mesh", process=False)
        if len(mesh.vertices) != obj["vertices"] or len(mesh.faces) != obj["triangles"]:
            fail(f"template {name}: {len(mesh.vertices)} vertices / {len(mesh.faces)} faces, "
                 f"manifest says {obj['vertices']} / {obj['triangles']}")
        if not mesh.is_watertight:
            fail(f"template {name} is not watertight")
        templates[name] = mesh
    distances = {"kinect_points": [], "synthetic_dense": [], "synthetic_sparse": []}
    selected_total = 0
    for source in manifest["sources"]:
        d = root / source["dir"]
        loaded = {}
        sizes = {}
        for key, spec in arrays.items():
            path = d / spec["file"]
            if not path.exists():
                fail(f"{path} is missing (listed in the manifest)")
            a = np.load(path)
            if str(a.dtype) != spec["dtype"]:
                fail(f"{path}: dtype {a.dtype}, manifest says {spec['dtype']}")
            if a.ndim != len(spec["shape"]):
                fail(f"{path}: shape {a.shape}, manifest says {spec['shape']}")
            for dim, want in zip(a.shape, spec["shape"]):
                if want.isdigit():
                    if dim != int(want):
                        fail(f"{path}: shape {a.shape}, manifest says {spec['shape']}")
                else:
                    if sizes.setdefault(want, dim) != dim:
                        fail(f"{path}: {want} = {dim}, another array has {sizes[want]}")
            loaded[key] = a
        n = sizes["F"]
        if n != source["frames_stored"]:
            fail(f"{d}: {n} rows, manifest says {source['frames_stored']}")
        sel = loaded["selected"]
        selected_total += int(sel.sum())
        if int(sel.sum()) != source["frames_selected"]:
            fail(f"{d}: {int(sel.sum())} selected rows, manifest says {source['frames_selected']}")
        if not set(np.unique(loaded["split"])).issubset({0, 1, 2}):
            fail(f"{d}: split codes {np.unique(loaded['split'])}")
        hist = loaded["history_index"]
        if hist.min() < 0 or hist.max() >= n:
            fail(f"{d}: history_index outside 0..{n}")
        if not np.all(hist[:, -1] == np.arange(n)):
            fail(f"{d}: the last history step is not the frame itself")
        times = loaded["log_time_ns"]
        if not np.all(np.diff(times) > 0):
            fail(f"{d}: log times do not increase")
        faces = loaded["gt_faces"]
        template = templates[source["object"]]
        # Metres in the world frame: the object sits on the table near the origin.
        for key in ["gt_vertices", "kinect_points", "synthetic_dense", "synthetic_sparse"]:
            a = loaded[key]
            if not np.all(np.isfinite(a)):
                fail(f"{d}/{key}: non-finite values")
            if np.abs(a).max() > 2.0:
                fail(f"{d}/{key}: coordinates up to {np.abs(a).max():.2f}, not metres near the object")
        rows = np.flatnonzero(sel)
        pick = rows[np.linspace(0, len(rows) - 1, min(frames_per_source, len(rows))).astype(int)]
        for r in pick:
            gt = trimesh.Trimesh(loaded["gt_vertices"][r], faces, process=False)
            if not gt.is_watertight:
                fail(f"{d}: ground truth of row {r} is not watertight")
            # The ground truth stays near its template (a deformation, not another object).
            if abs(gt.volume - template.volume) > 0.5 * template.volume:
                fail(f"{d}: row {r} volume {gt.volume:.6f} m^3 vs template {template.volume:.6f}")
            for key in distances:
                pts = loaded[key][r]
                if key == "kinect_points":
                    if loaded["kinect_measured"][r] == 0:
                        continue
                    pts = np.unique(pts, axis=0)
                sample = pts[np.linspace(0, len(pts) - 1, min(400, len(pts))).astype(int)]
                _, dist, _ = trimesh.proximity.closest_point(gt, sample)
                distances[key].extend((dist * 1000.0).tolist())
    if selected_total == 0:
        fail("no selected frame")
    summary = {"selected": selected_total}
    for key, v in distances.items():
        if not v:
            fail(f"no {key} distances measured")
        v = np.array(v)
        summary[key] = {"median_mm": float(np.median(v)), "p95_mm": float(np.percentile(v, 95))}
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
