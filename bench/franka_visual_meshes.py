"""A Panda robot spec whose base (`panda_link0`) and wrist (`panda_link7`) are drawn with Franka's own
visual meshes instead of the coarse collision hulls that pybullet's Franka URDF uses for them.

    pip install example-robot-data pycollada      # Franka's meshes (a 131 MB wheel) and a COLLADA reader
    python bench/franka_visual_meshes.py OUT [--meshes DIR] [--links link0 link7]
    ctrnetx synth DATA --robot OUT/panda_visual.yaml ...

OUT gets a copy of pybullet's `franka_panda` folder (URDF and meshes), the chosen links' visuals
rewritten as OBJ files with one material group per COLLADA material (the light shells, the dark
joint rings and connectors), coloured through a small palette texture so that the renderer's
tints and colour changes keep the dark parts darker, and `panda_visual.yaml`, the built-in Panda
spec pointing at that URDF. The kinematics, keypoints and parts are the built-in spec's, so data
rendered with it trains the built-in model's keypoints. `--meshes` is the folder of Franka's
`*.dae` visual meshes (default: the installed `example-robot-data`'s `panda_description`).
"""

from __future__ import annotations

import argparse
import glob
import os
import re
import shutil
import sys
from importlib import resources

import numpy as np
import yaml

from ctrnetx.robot.spec import PYBULLET_DATA_PREFIX


def find_franka_meshes() -> str | None:
    """The installed example-robot-data's folder of Panda visual meshes, or None."""
    for entry in sys.path:
        hits = glob.glob(os.path.join(entry, "cmeel.prefix", "share", "example-robot-data", "robots", "panda_description", "meshes", "visual"))
        if hits:
            return hits[0]
    return None


def read_dae(path: str) -> list[tuple[tuple[float, float, float], np.ndarray]]:
    """COLLADA file -> [(diffuse rgb in [0, 1], triangles (F, 3, 3) m)], node transforms applied."""
    import collada

    doc = collada.Collada(path)
    unit = float(doc.assetInfo.unitmeter or 1.0)
    out = []
    for geom in doc.scene.objects("geometry"):
        for prim in geom.primitives():
            if not hasattr(prim, "vertex_index") or prim.vertex_index is None or len(prim.vertex_index) == 0:
                continue
            tris = np.asarray(prim.vertex, dtype=np.float64)[np.asarray(prim.vertex_index)].reshape(-1, 3, 3) * unit
            rgb = (1.0, 1.0, 1.0)
            effect = getattr(getattr(prim, "material", None), "effect", None)
            diffuse = getattr(effect, "diffuse", None)
            if isinstance(diffuse, (tuple, list, np.ndarray)) and len(diffuse) >= 3:
                rgb = tuple(float(c) for c in diffuse[:3])
            out.append((rgb, tris))
    return out


def write_textured_obj(groups: list[tuple[tuple[float, float, float], np.ndarray]], obj_path: str) -> int:
    """Write triangles grouped by colour as an OBJ with one material per colour, coloured through a
    palette texture (`<name>_palette.png`, one texel column per colour); returns the faces written."""
    import cv2

    colours: list[tuple[float, float, float]] = []
    by_colour: dict[tuple[float, float, float], list[np.ndarray]] = {}
    for rgb, tris in groups:
        key = tuple(round(c, 3) for c in rgb)
        if key not in by_colour:
            colours.append(key)
            by_colour[key] = []
        by_colour[key].append(tris)
    stem = os.path.splitext(os.path.basename(obj_path))[0]
    folder = os.path.dirname(obj_path)
    palette = np.zeros((4, 4 * len(colours), 3), dtype=np.uint8)
    for k, rgb in enumerate(colours):
        palette[:, 4 * k : 4 * k + 4] = np.clip(np.asarray(rgb) * 255 + 0.5, 0, 255).astype(np.uint8)
    cv2.imwrite(os.path.join(folder, f"{stem}_palette.png"), palette[..., ::-1])
    mtl = [f"newmtl {stem}_{k}\nKa 1 1 1\nKd 1 1 1\nKs 0.1 0.1 0.1\nd 1\nillum 2\nmap_Kd {stem}_palette.png\n\n" for k in range(len(colours))]
    with open(os.path.join(folder, f"{stem}.mtl"), "w") as f:
        f.write("".join(mtl))
    lines = [f"mtllib {stem}.mtl\n"]
    offset, faces = 0, 0
    for k, rgb in enumerate(colours):
        tris = np.concatenate(by_colour[rgb]).reshape(-1, 3)
        lines.append("".join(f"v {x:.6f} {y:.6f} {z:.6f}\n" for x, y, z in tris))
        lines.append(f"vt {(4 * k + 2) / (4 * len(colours)):.6f} 0.5\n")
        lines.append(f"usemtl {stem}_{k}\n")
        n = len(tris) // 3
        t = k + 1
        lines.append("".join(f"f {offset + 3 * i + 1}/{t} {offset + 3 * i + 2}/{t} {offset + 3 * i + 3}/{t}\n" for i in range(n)))
        offset += len(tris)
        faces += n
    with open(obj_path, "w") as f:
        f.write("".join(lines))
    return faces


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("out")
    ap.add_argument("--meshes", default=None, help="folder of Franka's visual *.dae meshes")
    ap.add_argument("--links", nargs="+", default=["link0", "link7"], help="mesh names to replace (pybullet draws these with collision hulls)")
    args = ap.parse_args()
    meshes = args.meshes or find_franka_meshes()
    if meshes is None or not os.path.isdir(meshes):
        sys.exit("error: Franka's visual meshes were not found; run `pip install example-robot-data pycollada` or pass --meshes DIR")
    try:
        import collada  # noqa: F401
    except ImportError:
        sys.exit("error: reading COLLADA meshes needs pycollada; run `pip install pycollada`")
    spec_path = str(resources.files("ctrnetx.robot") / "robots" / "panda.yaml")
    with open(spec_path) as f:
        spec = yaml.safe_load(f)
    urdf_ref = spec["urdf"]
    import pybullet_data

    src_urdf = os.path.join(pybullet_data.getDataPath(), urdf_ref[len(PYBULLET_DATA_PREFIX) :])
    src_dir = os.path.dirname(src_urdf)
    os.makedirs(args.out, exist_ok=True)
    shutil.copytree(os.path.join(src_dir, "meshes"), os.path.join(args.out, "meshes"), dirs_exist_ok=True)
    with open(src_urdf) as f:
        urdf = f.read()
    for name in args.links:
        dae = os.path.join(meshes, f"{name}.dae")
        if not os.path.exists(dae):
            sys.exit(f"error: {dae} not found; pass --meshes with the folder of Franka's visual meshes")
        faces = write_textured_obj(read_dae(dae), os.path.join(args.out, "meshes", "visual", f"{name}.obj"))
        # the visual element of this mesh: collision/NAME.obj inside <visual> ... </visual>
        pattern = re.compile(r"(<visual>(?:(?!</visual>).)*?)meshes/collision/" + re.escape(name) + r"\.obj", re.S)
        urdf, n = pattern.subn(r"\1meshes/visual/" + name + ".obj", urdf)
        print(f"{name}: {faces} faces from {dae}; {n} visual(s) replaced")
    with open(os.path.join(args.out, "panda.urdf"), "w") as f:
        f.write(urdf)
    spec["urdf"] = "panda.urdf"
    with open(os.path.join(args.out, "panda_visual.yaml"), "w") as f:
        f.write("# The built-in Panda with Franka's visual meshes for " + ", ".join(args.links) + " (bench/franka_visual_meshes.py).\n")
        yaml.safe_dump(spec, f, sort_keys=False)
    print(f"wrote {os.path.join(args.out, 'panda_visual.yaml')}")


if __name__ == "__main__":
    main()
