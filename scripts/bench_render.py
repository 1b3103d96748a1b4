"""Rendering speed: colour+depth frames per second at 640x480 through OSMesa and EGL (each in
its own process: the GL platform is fixed per process), drawn depth first (the default) and in
pyrender's single pass in the same run (and whether their pixels are identical), depth-only
frames, and the time to make each synthetic size. Prints a table and writes JSON.

    python scripts/bench_render.py [--sizes tiny small default] [--out bench_render.json]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def frame_rates(platform: str, frames: int) -> dict:
    """Run in a child process so each GL platform gets a fresh pyrender import."""
    code = f"""
import json, time, numpy as np
from pipeline.synthetic.plan import make_plan, PlanSettings
from pipeline.synthetic.building import structure_builder, furniture_meshes
from pipeline.synthetic.generate import camera_for_fov, pose_from_angles
from verification.render import Renderer
b, d = make_plan(0, PlanSettings(3))
meshes = structure_builder(b, d).meshes(b.textures) + furniture_meshes(b, b.map_furniture)
cam = camera_for_fov(640, 480, 60)
out = {{}}
poses = [pose_from_angles([3 + 0.01 * i, 0, 1.5], 7.0 * i, 0) for i in range({frames})]
frames = {{}}
with Renderer(meshes, platform={platform!r}) as r:
    r.render(cam, poses[0])
    for mode, prepass, kw in (("color+depth", True, {{}}), ("one pass", False, {{}}),
                              ("depth", True, {{"depth_only": True}})):
        r.prepass = prepass
        t = time.perf_counter()
        frames[mode] = [r.render(cam, pose, **kw) for pose in poses]
        out[mode] = {frames} / (time.perf_counter() - t)
out["identical"] = all((a[0] == b[0]).all() and (a[1] == b[1]).all()
                       for a, b in zip(frames["color+depth"], frames["one pass"]))
print(json.dumps(out))
"""
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                            cwd=ROOT)
    if result.returncode != 0:
        return {"error": result.stderr.strip().splitlines()[-1] if result.stderr else "failed"}
    return json.loads(result.stdout.strip().splitlines()[-1])


def generation_time(size: str) -> dict:
    from pipeline.synthetic import generate

    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        out = generate.main(Path(tmp) / size, size=size, seed=0)
        seconds = time.perf_counter() - start
        info = json.loads((out / "dataset.json").read_text())
    return {"seconds": seconds, "database": info["num_database"], "queries": info["num_queries"]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--sizes", nargs="*", default=["tiny", "small", "default"])
    parser.add_argument("--frames", type=int, default=100)
    parser.add_argument("--out", type=Path, default=Path("bench_render.json"))
    args = parser.parse_args()
    import logging

    logging.disable(logging.INFO)
    results = {"fps_640x480": {p: frame_rates(p, args.frames) for p in ("osmesa", "egl")},
               "generation": {s: generation_time(s) for s in args.sizes}}
    print(f"{'platform':10s} {'colour+depth fps':>18s} {'one pass fps':>13s} "
          f"{'same pixels':>12s} {'depth fps':>10s}")
    for platform, r in results["fps_640x480"].items():
        if "error" in r:
            print(f"{platform:10s} unavailable: {r['error']}")
        else:
            print(f"{platform:10s} {r['color+depth']:18.1f} {r['one pass']:13.1f} "
                  f"{str(r['identical']):>12s} {r['depth']:10.1f}")
    print(f"\n{'size':10s} {'seconds':>8s} {'database':>9s} {'queries':>8s}")
    for size, r in results["generation"].items():
        print(f"{size:10s} {r['seconds']:8.1f} {r['database']:9d} {r['queries']:8d}")
    args.out.write_text(json.dumps(results, indent=1))
    print(f"\nwrote {args.out}")


if __name__ == "__main__":
    main()
