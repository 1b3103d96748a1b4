"""Reproduce the paper's experiments on the synthetic `large` building, as one command:

    python scripts/reproduce_paper.py [--out outputs/paper] [--jobs 2] [--no-pv]
        [--test-seeds 1 2 3]

It makes the building (seed 0), runs `trustloc benchmark` on it with pose verification for
each localizer conf (`--confs`, default `default` and `inloc`, the paper's own dense
matching), and evaluates each trained model unchanged (Section 6.6) on the buildings of other
seeds (`--test-seeds`, default 1), on the same building localized with the other confs (and
`fast`, 1k keypoints), and on the real 7-Scenes frames (the dev-hard split) when
../shared/data holds them; on each, every candidate model beside the inlier count, trained on
all of seed 0's queries, with 95% intervals. The report is OUT/report.md, with
OUT/metrics.json and the figures in OUT/eval/. A conf's run of a dataset that an earlier
conf's benchmark already localized as a generalization row (e.g. `inloc` on seed 0) starts
from a copy of that run: its stages are read back, bound to their inputs, not recomputed.
"""

from __future__ import annotations

import argparse
import logging
import shutil
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

SEVEN_SCENES = ROOT.parent / "shared" / "data" / "7scenes_redkitchen_0-499"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--out", type=Path, default=Path("outputs/paper"))
    parser.add_argument("--size", default="large")
    parser.add_argument("--jobs", type=int, default=1)
    parser.add_argument("--no-pv", action="store_true")
    parser.add_argument("--test-seeds", type=int, nargs="+", default=[1],
                        help="building seeds the model is tested on, unchanged")
    parser.add_argument("--confs", nargs="+", default=["default", "inloc"],
                        help="localizer confs: a benchmark of each (the first in OUT, the "
                        "others in OUT/conf_NAME), each model also tested on the others")
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    from pipeline import benchmark
    from pipeline.synthetic import generate

    def building(seed: int) -> Path:
        path = args.out / f"synthetic_{args.size}_seed{seed}"
        if not (path / "dataset.json").is_file():
            generate.main(path, size=args.size, seed=seed, overwrite=True)
        return path

    main_building = building(0)
    made: dict[tuple[str, str], Path] = {}  # (dataset, conf) → a generalization run made
    for conf in args.confs:
        out = args.out if conf == args.confs[0] else args.out / f"conf_{conf}"
        generalize = [(f"seed{seed}", building(seed), conf) for seed in args.test_seeds]
        generalize += [(f"{other}-localizer", main_building, other)
                       for other in ("fast", *args.confs) if other != conf]
        generalize += _seven_scenes(args.out, conf)
        for earlier, run in reused_runs(made, out, main_building, conf, generalize):
            shutil.copytree(earlier, run)
        benchmark.main(main_building, out, pv=not args.no_pv, jobs=args.jobs, conf=conf,
                       generalize=generalize)
        made.update({(str(dataset), other): out / "generalization" / name / "run"
                     for name, dataset, other in generalize})
        print(f"report ({conf}): {out / 'report.md'}")


def reused_runs(made: dict[tuple[str, str], Path], out: Path, main_building: Path, conf: str,
                generalize: list[tuple[str, Path, str]]) -> list[tuple[Path, Path]]:
    """(earlier run, run to start from a copy of it) for a conf's benchmark in `out`: its
    main run and its generalization runs whose dataset and conf an earlier benchmark's
    generalization localized (`made`), where the earlier run exists and the new one not."""
    wanted = [((str(main_building), conf), out / "run")]
    wanted += [((str(dataset), other), out / "generalization" / name / "run")
               for name, dataset, other in generalize]
    return [(made[key], run) for key, run in wanted
            if key in made and made[key].is_dir() and not run.exists()]


def _seven_scenes(out: Path, conf: str) -> list[tuple[str, Path, str]]:
    """The real frames' generalization row, where ../shared/data holds them."""
    if not SEVEN_SCENES.is_dir():
        return []
    from core.scripts import load_script

    split = load_script("make_7scenes_split").main(SEVEN_SCENES, out / "7scenes_dev-hard",
                                                   "dev-hard", 1, 2)
    return [("7scenes-redkitchen", split, conf)]


if __name__ == "__main__":
    main()
