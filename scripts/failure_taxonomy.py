"""Why a run's most-inliers poses are wrong: other-floor twins, rotational twins, unmapped
queries, too few inliers, other; with the inlier count's own figures (PR-AUC, accuracy,
oracle) and mosaics of examples.

    python scripts/failure_taxonomy.py RUN [DATASET] [--out RUN/taxonomy]

Writes OUT/taxonomy.json and OUT/taxonomy_<class>.png, and prints the table.
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run", type=Path, help="a finished `trustloc localize` run")
    parser.add_argument("dataset", type=Path, nargs="?", default=None,
                        help="the run's dataset, if it moved (checked to be the same inputs)")
    parser.add_argument("--out", type=Path, default=None, help="default: RUN/taxonomy")
    parser.add_argument("--threshold", type=float, nargs=2, default=(1.0, 10.0),
                        metavar=("METRES", "DEGREES"), help="what a right pose is")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    from core.errors import DataError
    from pipeline import taxonomy

    try:
        result = taxonomy.main(args.run, args.out, args.dataset, tuple(args.threshold))
    except (DataError, OSError) as error:
        print(f"failure_taxonomy: error: {error}", file=sys.stderr)
        return 1
    print(taxonomy.report(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
