"""The `trustloc` command line. Each subcommand calls a stage's `main()`, which is also its
Python API. Exit codes: 0 done, 1 bad data or a failed run, 2 bad usage."""

from __future__ import annotations

import argparse
import logging
import signal
import sys
from pathlib import Path

from core.errors import DataError
from verification.model import DenseModelError

from . import interrupts

logger = logging.getLogger("pipeline")


class UsageError(ValueError):
    """A bad argument (exit code 2)."""


DATA_ERRORS = (DataError, DenseModelError, FileExistsError, OSError)


FORMATS_HELP = ("dataset format: %(choices)s (default: detected — dataset.json, 7-Scenes split "
                "files, InLoc's database/cutouts, Cambridge's dataset_train.txt, Aachen's "
                "images_upright, a COLMAP model)")
JOBS_HELP = ("processes for per-query work (threads for the images' features: OpenCV's SIFT "
             "runs without the GIL); the results do not depend on it")


class _HelpWithDefaults(argparse.HelpFormatter):
    """Each option's help ends with its default, where it has one worth saying."""

    def _get_help_string(self, action) -> str:
        text = action.help or ""
        default = action.default
        if not (default is None or default is False or default is argparse.SUPPRESS
                or "%(default)" in text):
            text += " (default: %(default)s)"
        return text


def _parser(sub, name: str, summary: str, writes: str) -> argparse.ArgumentParser:
    """A subcommand whose --help says what it does and what it writes."""
    return sub.add_parser(name, help=summary, description=f"{summary}. Writes {writes}",
                          formatter_class=_HelpWithDefaults)


def _add_dataset(sub) -> None:
    from .synthetic.presets import GENERATOR_VERSION, GENERATOR_VERSIONS, SIZES

    p = sub.add_parser("dataset", help="make a dataset",
                       description="Make a dataset in trustloc's layout.")
    kinds = p.add_subparsers(dest="kind", required=True)
    syn = _parser(kinds, "synthetic", "render the synthetic InLoc-like building",
                  "OUT/dataset.json, database/ (images, 16-bit depth, cameras.txt, poses.txt), "
                  "queries/ (images, intrinsics, poses_gt.txt) and model/mesh.glb.")
    syn.add_argument("out", type=Path, help="folder to write the dataset into")
    syn.add_argument("--size", default="default", choices=list(SIZES),
                     help="tiny (unit tests), small, default (the demo), large (the benchmark)")
    syn.add_argument("--seed", type=int, default=0, help="the building's random seed")
    syn.add_argument("--generator-version", choices=GENERATOR_VERSIONS,
                     default=GENERATOR_VERSION,
                     help="1: floor 1 is a copy of floor 0 (exact twins; kept so that numbers "
                          "measured on it can be re-measured); 2: each floor has its own plan, "
                          "a share of rooms are one 'standard office' (same style and kit, "
                          "arranged anew), every room's walls differ (door, window over a "
                          "radiator, whiteboard, accent wall); both keep the repeated ceiling "
                          "grid and posters, textureless walls, query-time lighting, moved "
                          "furniture, people and the unmapped wing")
    syn.add_argument("--trajectory", action="store_true",
                     help="the queries are a continuous RGB-D walk (queries/depth/, "
                          "queries/sequence.txt: ~0.1 m and at most 4° a frame, both floors "
                          "and the unmapped wing, for `trustloc track`) instead of the "
                          "scattered queries; the database and model are the same bytes")
    syn.add_argument("--trajectory-stride", type=int, default=1, metavar="K",
                     help="keep every K-th frame of the walk (K × 0.1 m apart)")
    syn.add_argument("--overwrite", action="store_true", help="replace a non-empty OUT")
    syn.add_argument("--jobs", type=int, choices=(1, 2), default=None,
                     help="processes drawing the frames (default: 2 where two cores are "
                          "free to this process); the same bytes either way")
    syn.add_argument("--gl", choices=["osmesa", "egl"], default=None,
                     help="offscreen GL platform (default: osmesa, or $TRUSTLOC_GL)")


def _add_demo(sub) -> None:
    p = _parser(sub, "demo", "run the built-in synthetic default building end to end",
                "the building, its run (with PV), the model and the evaluation under OUT, "
                "and prints the inlier count against γ.")
    p.add_argument("--out", type=Path, default=Path("outputs/demo"), help="output folder")
    p.add_argument("--size", default="default", help=argparse.SUPPRESS)
    p.add_argument("--seed", type=int, default=0, help="the building's random seed")
    p.add_argument("--jobs", type=int, default=None,
                   help=JOBS_HELP + " (default: every core this process may use)")


def _add_localize(sub) -> None:
    from .datasets import FORMATS

    p = _parser(sub, "localize", "top-k candidate poses of every query",
                "RUN/candidates.h5, results_inliers.txt, run.json, inputs.json, "
                "localizer_conf.json and each stage's files (features-*, retrieval-*.h5, "
                "pairs-*.txt, matches-*, candidates-*.journal: several confs side by side, a "
                "conf change reruns only the stages it changes); with --pv pv.h5 and "
                "results_pv.txt; with --model results.txt (accepted poses), results_all.txt "
                "and queries.jsonl; metrics.json where ground truth exists.")
    p.add_argument("dataset", type=Path, help="the dataset folder (any supported format)")
    p.add_argument("--out", type=Path, required=True, metavar="RUN",
                   help="the run folder (a rerun resumes; bound to the inputs it was made from)")
    p.add_argument("--top-k", type=int, default=10, help="candidate poses per query")
    _add_conf(p, "localizer preset (README: Localizer confs)")
    p.add_argument("--format", default=None, choices=FORMATS, help=FORMATS_HELP)
    p.add_argument("--pv", nargs="?", const="full", default=None,
                   choices=["full", "cascade", "sequential"],
                   help="pose verification (DensePV, which needs a dense model, or "
                        "--pv-conf colour, which needs database depth): of every "
                        "candidate (--pv), or only where γ without PV is unsure (--pv "
                        "cascade, with --model and --pv-model; a --model trained with "
                        "--pv-conf colour makes the colour check of every candidate the "
                        "cascade's first stage), or one candidate at a time in order of "
                        "γ without PV until one convinces (--pv sequential, with both "
                        "models too)")
    _add_pv_conf(p)
    p.add_argument("--pv-images", action="store_true",
                   help="keep DensePV's render and error map of each candidate verified in "
                        "RUN/pv.h5 (~20 KB a candidate), so that `trustloc inspect --pv` "
                        "shows them without rendering again (queries verified before are "
                        "not verified again for it)")
    p.add_argument("--model", type=Path, default=None, metavar="MODEL.json",
                   help="confidence model: rerank by γ and gate the final pose")
    p.add_argument("--pv-model", type=Path, default=None, metavar="PV_MODEL",
                   help="--pv cascade: the model with PV that chooses among the verified "
                        "candidates and gates them (at its own γ0)")
    p.add_argument("--pv-margin", type=float, default=None, metavar="M",
                   help="--pv cascade: verify the candidates whose γ is within M of the "
                        "query's best (default 0.2, confidence.cascade.DEFAULT_MARGIN)")
    p.add_argument("--pv-rival-ratio", type=float, default=None, metavar="R",
                   help="--pv cascade: also verify the candidates whose pose is far from the "
                        "best one's with at least R of its inliers (default 0.7; 1.0 where "
                        "the first stage is the colour check, as measured)")
    p.add_argument("--pv-stop-gamma", type=float, default=None, metavar="G",
                   help="--pv sequential: stop at the first verified candidate whose γ with "
                        "PV reaches G (default 0.5, confidence.cascade.DEFAULT_STOP_GAMMA)")
    p.add_argument("--pv-max-verified", type=int, default=None, metavar="N",
                   help="--pv sequential: verify at most N candidates a query (default 7)")
    p.add_argument("--pv-max-drop", type=float, default=None, metavar="D",
                   help="--pv sequential: a candidate stops the query only if its γ with PV "
                        "is at least its γ without PV minus D (default 0.2; 1: no such "
                        "condition)")
    p.add_argument("--gate-model", type=Path, default=None, metavar="GATE",
                   help="a gate model from `trustloc train --gate-out` for MODEL: the final "
                        "pose is accepted on its γ (fitted for the chosen candidates) and its γ0")
    _add_gate_options(p)
    p.add_argument("--jobs", type=int, default=1, help=JOBS_HELP)
    p.add_argument("--dask-scheduler", default=None, metavar="ADDR",
                   help="run per-query work on this Dask cluster (shared paths)")
    p.add_argument("--queries", type=Path, default=None, metavar="DIR",
                   help="localize the images of DIR instead of the dataset's queries")
    p.add_argument("--exclude-database", action="append", default=None, metavar="NAME",
                   help="leave this database image out (e.g. a damaged one); repeatable")
    p.add_argument("--recompute", action="store_true",
                   help="recompute what changed since OUT was made (database images, "
                        "queries) instead of refusing the run folder")


def _add_track(sub) -> None:
    from .track import BRIDGE, FIXES

    p = _parser(sub, "track", "a sequence of RGB-D frames: localization + odometry, fused",
                "what localize --model writes into RUN, and odometry.jsonl, trajectory.txt "
                "(TUM, camera-to-world), results_track.txt, frames.jsonl; track_metrics.json "
                "where ground truth exists.")
    p.add_argument("dataset", type=Path, help="a dataset whose queries have depth (7-Scenes, "
                                              "`dataset synthetic --trajectory`)")
    p.add_argument("--out", type=Path, required=True, metavar="RUN", help="the run folder")
    p.add_argument("--model", type=Path, required=True, metavar="MODEL.json",
                   help="confidence model: the γ that chooses and weights the fixes")
    p.add_argument("--sequence", type=Path, default=None, metavar="LIST",
                   help="the frames in time order, a name per line (default: the dataset's "
                        "queries/sequence.txt, else its queries in their order)")
    _add_gate_options(p)
    p.add_argument("--fixes", default="mixture", choices=FIXES,
                   help="which fixes the pose graph uses: every one, those on at least "
                        "--min-inliers inliers, those the gate accepts weighted by γ, "
                        "(weighted) every one weighted by γ in the odometry segments that "
                        "hold an accepted one, or (mixture, the default) those, each right "
                        "with probability γ (the pose graph's EM)")
    p.add_argument("--min-inliers", type=int, default=None,
                   help="the inlier count a fix needs with --fixes inliers (default: chosen "
                        "on the model's training queries at --target-precision; 50 with "
                        "--gate)")
    _add_conf(p, "localizer preset of the frames (as `localize --conf`; MODEL trained on a run "
                 "of the same conf)")
    p.add_argument("--pv", action="store_true", help="pose verification of every candidate")
    _add_pv_conf(p)
    p.add_argument("--gate-model", type=Path, default=None, metavar="GATE",
                   help="a gate model from `trustloc train --gate-out` for MODEL: each frame's "
                        "fix is accepted and weighted on its γ and γ0, as `localize "
                        "--gate-model` does")
    p.add_argument("--bridge", action=argparse.BooleanOptionalAction, default=BRIDGE,
                   help="where the odometry from a frame to the next fails, join the frame "
                        "to the one after the next (one bad frame need not break the walk)")


def _add_gate_options(p) -> None:
    """γ0 as given, or chosen for a target precision: one or the other (localize, track,
    inspect)."""
    gate = p.add_mutually_exclusive_group()
    gate.add_argument("--gate", type=float, default=None, metavar="G",
                      help="accept a final pose when γ ≥ G, G in [0, 1] (without --gate and "
                           "--target-precision: 0.5)")
    gate.add_argument("--target-precision", type=float, default=None, metavar="P",
                      help="γ0 reaching precision P, in (0, 1], on the model's training "
                           "queries")


def _add_confidence(sub) -> None:
    from confidence.features import FEATURE_SETS
    from confidence.table import TEST_SHARE

    p = _parser(sub, "train", "fit the confidence model on a run's training split",
                "MODEL.json: features, scaler, weights, bias, training threshold, the split "
                "and the training queries' γ and correctness (for --target-precision).")
    p.add_argument("run", type=Path, help="a finished `trustloc localize` run with ground truth")
    p.add_argument("--out", type=Path, required=True, help="the model file (JSON)")
    p.add_argument("--features", default="full", choices=list(FEATURE_SETS),
                   help="the model's features (full+pv needs a run made with --pv)")
    p.add_argument("--threshold", type=float, nargs=2, default=(1.0, 10.0),
                   metavar=("T_M", "R_DEG"), help="correct at T_M metres and R_DEG degrees")
    p.add_argument("--split-seed", type=int, default=0,
                   help="seed of the train/test split of the run's queries")
    p.add_argument("--test-share", type=float, default=TEST_SHARE, metavar="S",
                   help="share of the run's queries held out for `evaluate` (0: fit on every "
                        "query, as the benchmarks do; such a model is evaluated on another "
                        "run or with --split all)")
    p.add_argument("--kind", default="logistic", choices=["logistic", "boosted",
                                                          "boosted-monotone"],
                   help="logistic: the paper's model (OUT .json); boosted: gradient-boosted "
                        "trees with isotonic calibration on grouped folds (OUT .skops, "
                        "skops' secure format); boosted-monotone: the same, γ kept monotone "
                        "in inliers, coverage, agreement, rival and the like")
    p.add_argument("--gate-out", type=Path, default=None, metavar="GATE",
                   help="also write a gate model fitted on each training query's candidate "
                        "chosen by the model, the population the gate sees; use it with "
                        "`localize --gate-model` / `evaluate --gate-model`")
    p.add_argument("--gate-method", default="recalibrate", choices=["recalibrate", "refit"],
                   help="the gate model: the model itself, its γ Platt-recalibrated on the "
                        "training finals' out-of-fold γ (recalibrate), or a model of the same "
                        "features and kind fitted on those finals (refit)")
    p = _parser(sub, "evaluate", "confidence against the inlier count on a run",
                "EVAL/metrics.json (PR-AUC, AP, ablation, accuracy, calibration, gate) and "
                "PNG figures.")
    p.add_argument("run", type=Path, help="a finished `trustloc localize` run with ground truth")
    p.add_argument("--model", type=Path, required=True, help="a model from `trustloc train`")
    p.add_argument("--out", type=Path, required=True,
                   help="the evaluation folder (not the run; empty or an earlier evaluation)")
    p.add_argument("--split", default="test", choices=["test", "all"],
                   help="the model's held-out queries, or every query of the run")
    p.add_argument("--threshold", type=float, nargs=2, default=None, metavar=("T_M", "R_DEG"),
                   help="correct at T_M metres and R_DEG degrees (default: the model's)")
    p.add_argument("--target-precision", type=float, default=0.95,
                   help="the gate's target precision, in (0, 1]")
    p.add_argument("--gate-model", type=Path, default=None, metavar="GATE",
                   help="the model's gate model (`train --gate-out`): the gate section holds "
                        "its γ of the chosen candidates to its γ0 (metrics.json: gate_model)")
    p.add_argument("--overwrite", action="store_true",
                   help="write into OUT even if it is the run or holds other files")
    p.add_argument("--cv", type=int, default=None, metavar="K",
                   help="also cross-validate the model's features and kind: grouped K-fold "
                        "over the run's queries, every query tested once by a model that "
                        "never saw it, with 95%% bootstrap intervals and the paired "
                        "difference to the inlier count (metrics.json: cross_validation)")


def _add_calibrate(sub) -> None:
    p = _parser(sub, "calibrate", "recalibrate a confidence model on labelled queries of the "
                "dataset it will be used on (its ranking unchanged)",
                "M2: the model with a map from γ to the observed rate of right poses, and "
                "the expected calibration error before and after on the other queries.")
    p.add_argument("run", type=Path, help="a finished `trustloc localize` run with ground "
                                          "truth, on the target dataset")
    p.add_argument("--model", type=Path, required=True, help="a model from `trustloc train`")
    p.add_argument("--out", type=Path, required=True, help="the recalibrated model file")
    p.add_argument("--method", default="sigmoid", choices=["sigmoid", "beta", "isotonic"],
                   help="sigmoid (Platt): two parameters, ~20 labelled queries suffice; "
                        "beta (Kull et al. 2017): three, bends apart near 0 and 1; "
                        "isotonic: a step function, ~100 or more")
    p.add_argument("--queries", type=int, default=None, metavar="N",
                   help="label N of the run's queries (drawn with --seed) and measure on the "
                        "rest (default: all, nothing left to measure on)")
    p.add_argument("--seed", type=int, default=0, help="which queries --queries draws")
    p.add_argument("--on", default="candidates", choices=["candidates", "finals"],
                   help="fit on every posed candidate of the labelled queries (default: ten "
                        "labels a query) or on their final poses only")


def _add_inspect(sub) -> None:
    p = _parser(sub, "inspect", "an HTML site of a run: why each pose was chosen and accepted "
                "or rejected",
                "DIR/index.html (every query, sortable and filterable) and a page per query "
                "(its candidates, inlier matches, coverage maps, γ, with --pv the render and "
                "DensePV's error map, or for a run verified by --pv-conf colour the colour "
                "check's samples); static files, nothing loaded from the internet.")
    p.add_argument("run", type=Path, help="a finished `trustloc localize` run")
    p.add_argument("--out", type=Path, required=True, metavar="DIR",
                   help="the site's folder (not the run; a rerun keeps the images it has)")
    p.add_argument("--model", type=Path, default=None, metavar="MODEL",
                   help="a model from `trustloc train`: γ, its choice and the gate (without "
                        "it: the most inliers' choice, nothing gated)")
    _add_gate_options(p)
    p.add_argument("--queries", nargs="+", default=None, metavar="NAME",
                   help="only these queries (names as in the run)")
    p.add_argument("--limit", type=int, default=None, metavar="N",
                   help="only the first N queries (by name)")
    p.add_argument("--pv", action="store_true",
                   help="also render each candidate pose and DensePV's error map (needs the "
                        "dataset's dense model; about 50 ms a candidate)")


def _cascade_rule(args) -> dict:
    """The rule options given, refusing those of the other PV mode (they would do nothing)."""
    from .localize import CASCADE_OPTIONS

    given = {}
    for mode, options in CASCADE_OPTIONS.items():
        for option in options:
            if getattr(args, option) is None:
                continue
            if args.pv != mode:
                raise UsageError(f"--{option.replace('_', '-')} is for --pv {mode}")
            given[option] = getattr(args, option)
    return given


def _add_conf(p, text: str) -> None:
    from localizer.localize import confs

    p.add_argument("--conf", default="default", choices=list(confs), help=text)


def _add_pv_conf(p) -> None:
    p.add_argument("--pv-conf", default="default",
                   choices=["default", "fast", "inloc", "colour"],
                   help="PV preset: DensePV's render resolution and descriptor grid, or "
                        "`colour` (the database RGB-D's colour agreement; no rendering)")


def _add_benchmark(sub) -> None:
    from .datasets import FORMATS

    p = _parser(sub, "benchmark", "the paper's experiments on one dataset",
                "OUT/run (localize), OUT/model.json (train), OUT/eval (evaluate), "
                "OUT/metrics.json, OUT/report.md and report.html, OUT/site (`inspect` of the "
                "held-out queries).")
    p.add_argument("dataset", type=Path, help="the dataset folder (any supported format)")
    p.add_argument("--out", type=Path, required=True, help="the benchmark folder")
    p.add_argument("--pv", action="store_true", help="with pose verification")
    _add_pv_conf(p)
    _add_conf(p, "localizer preset of the run the model is trained on")
    p.add_argument("--jobs", type=int, default=1, help=JOBS_HELP)
    p.add_argument("--format", default=None, choices=FORMATS, help=FORMATS_HELP)
    p.add_argument("--generalize", nargs=3, action="append", default=None,
                   metavar=("NAME", "DATASET", "CONF"),
                   help="also evaluate the trained model on DATASET localized with CONF")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="trustloc", description=__doc__)
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging, tracebacks")
    parser.add_argument("-q", "--quiet", action="store_true", help="warnings and errors only")
    sub = parser.add_subparsers(dest="command", required=True)
    _add_dataset(sub)
    _add_localize(sub)
    _add_track(sub)
    _add_confidence(sub)
    _add_calibrate(sub)
    _add_inspect(sub)
    _add_benchmark(sub)
    _add_demo(sub)
    return parser


def _run(args) -> None:
    if args.command == "dataset":
        from .synthetic import generate

        generate.main(args.out, size=args.size, seed=args.seed, overwrite=args.overwrite,
                      platform=args.gl, version=args.generator_version,
                      trajectory=args.trajectory, trajectory_stride=args.trajectory_stride,
                      jobs=args.jobs)
    elif args.command == "localize":
        from . import localize

        if args.top_k < 1:
            raise UsageError(f"--top-k must be at least 1, got {args.top_k}")
        if args.jobs < 1:
            raise UsageError(f"--jobs must be at least 1, got {args.jobs}")
        rule = _cascade_rule(args)
        localize.main(args.dataset, args.out, top_k=args.top_k, conf=args.conf,
                      format=args.format, pv=args.pv, pv_conf=args.pv_conf,
                      model=args.model, gate=args.gate,
                      target_precision=args.target_precision, jobs=args.jobs,
                      dask_scheduler=args.dask_scheduler, queries=args.queries,
                      recompute=args.recompute, exclude_database=args.exclude_database,
                      gate_model=args.gate_model, pv_model=args.pv_model,
                      pv_images=args.pv_images, **rule)
    elif args.command == "track":
        from . import track

        track.main(args.dataset, args.out, args.model, sequence=args.sequence, gate=args.gate,
                   target_precision=args.target_precision, fixes=args.fixes,
                   min_inliers=args.min_inliers, pv=args.pv, bridge=args.bridge,
                   gate_model=args.gate_model, pv_conf=args.pv_conf, conf=args.conf)
    elif args.command == "train":
        from . import train

        train.main(args.run, args.out, features=args.features,
                   threshold=tuple(args.threshold), split_seed=args.split_seed, kind=args.kind,
                   gate_out=args.gate_out, gate_method=args.gate_method,
                   test_share=args.test_share)
    elif args.command == "evaluate":
        from . import evaluate

        evaluate.main(args.run, args.model, args.out, split=args.split,
                    threshold=args.threshold, target_precision=args.target_precision,
                    overwrite=args.overwrite, cv=args.cv, gate_model=args.gate_model)
    elif args.command == "inspect":
        from . import inspection

        index = inspection.main(args.run, args.out, model=args.model, queries=args.queries,
                                limit=args.limit, pv=args.pv, gate=args.gate,
                                target_precision=args.target_precision)
        print(index)
    elif args.command == "calibrate":
        from . import calibrate

        calibrate.main(args.run, args.model, args.out, method=args.method,
                       queries=args.queries, seed=args.seed, on=args.on)
    elif args.command == "benchmark":
        from . import benchmark

        generalize = [(n, Path(d), c) for n, d, c in (args.generalize or [])]
        metrics = benchmark.main(args.dataset, args.out, pv=args.pv, jobs=args.jobs,
                                 conf=args.conf, generalize=generalize, format=args.format,
                                 pv_conf=args.pv_conf)
        print(f"report: {args.out / 'report.html'}\nheld-out queries: {metrics['site']}")
    elif args.command == "demo":
        from . import demo

        if args.jobs is not None and args.jobs < 1:
            raise UsageError(f"--jobs must be at least 1, got {args.jobs}")
        demo.main(args.out, size=args.size, seed=args.seed, jobs=args.jobs)


def _silence_progress_bars() -> None:
    """`-q`: tqdm reads TQDM_DISABLE only when imported, so every bar is made disabled here,
    also one whose caller passes `disable=False` (a default would not override that)."""
    import tqdm

    if getattr(tqdm.tqdm.__init__, "silenced", False):
        return
    shown = tqdm.tqdm.__init__

    def silenced(self, *args, **kwargs) -> None:
        kwargs["disable"] = True
        shown(self, *args, **kwargs)

    silenced.silenced = True
    tqdm.tqdm.__init__ = silenced


INTERRUPTED = "interrupted; rerun the same command to resume"


def main(argv: list[str] | None = None) -> int:
    with interrupts.answered() as received:
        try:
            code = _answer(argv)
        except (KeyboardInterrupt, interrupts.Terminated) as err:
            return _said_interrupted(interrupts.signum_of(err))
        if code == 0 and received:  # one still being sent again as the command ended
            return _said_interrupted(received[-1])
        return code


def _answer(argv: list[str] | None) -> int:
    """The exit code of the command, with one line on stderr where it is not 0 (a signal's
    is `main`'s)."""
    args = build_parser().parse_args(argv)
    level = logging.DEBUG if args.verbose else logging.WARNING if args.quiet else logging.INFO
    if args.quiet:
        _silence_progress_bars()
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")
    logging.getLogger("OpenGL").setLevel(logging.WARNING)
    try:
        _run(args)
    except ValueError as err:
        if args.verbose:
            raise
        bad_data = isinstance(err, DATA_ERRORS)
        print(f"trustloc: error: {err}", file=sys.stderr)
        return 1 if bad_data else 2
    except DATA_ERRORS as err:
        if args.verbose:
            raise
        print(f"trustloc: error: {err}", file=sys.stderr)
        return 1
    except RuntimeError as err:  # RenderError and failed runs
        if args.verbose:
            raise
        print(f"trustloc: error: {err}", file=sys.stderr)
        return 1
    return 0


def _said_interrupted(signum: int) -> int:
    if signum == signal.SIGINT:
        print(f"trustloc: {INTERRUPTED}", file=sys.stderr)
        return 130
    print(f"trustloc: terminated; {INTERRUPTED.split('; ')[1]}", file=sys.stderr)
    return 143


if __name__ == "__main__":
    sys.exit(main())
