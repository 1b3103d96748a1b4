"""Make a 7-Scenes localization problem out of one folder of frames: a folder of symbolic
links to the frames with `database.txt` and `queries.txt` beside them.

    python scripts/make_7scenes_split.py SRC OUT [--split dev-hard] [--db-step 1] [--query-step 2]

dev-hard: database = frames 0-249, queries = frames 250-499 (see the shared data's README).
dev-hard-odd: the same database, queries = frames 251-499: with --query-step 2 the frames
that dev-hard's every 2nd leaves out (somewhere to develop on before measuring on dev-hard).
easy: every other frame as database, the rest as queries (a smoke test only).
"""

from __future__ import annotations

import argparse
import re
from pathlib import Path

SPLITS = {"dev-hard": (range(0, 250), range(250, 500)),
          "dev-hard-odd": (range(0, 250), range(251, 500)),
          "easy": (range(0, 500, 2), range(1, 500, 2))}


def main(src: Path, out: Path, split: str = "dev-hard", db_step: int = 1,
         query_step: int = 2) -> Path:
    frames = sorted(int(m.group(1)) for p in src.glob("frame-*.color.*")
                    if (m := re.match(r"frame-(\d+)\.color", p.name)))
    if not frames:
        raise SystemExit(f"{src}: no frame-XXXXXX.color.* files")
    db_range, query_range = SPLITS[split]
    present = set(frames)
    db = [f for f in db_range if f in present][::db_step]
    queries = [f for f in query_range if f in present][::query_step]
    out.mkdir(parents=True, exist_ok=True)
    for frame in db + queries:
        for path in src.glob(f"frame-{frame:06d}.*"):
            link = out / path.name
            if not link.exists():
                link.symlink_to(path.resolve())
    (out / "database.txt").write_text("".join(f"frame-{f:06d}\n" for f in db))
    (out / "queries.txt").write_text("".join(f"frame-{f:06d}\n" for f in queries))
    return out


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("src", type=Path)
    parser.add_argument("out", type=Path)
    parser.add_argument("--split", default="dev-hard", choices=list(SPLITS))
    parser.add_argument("--db-step", type=int, default=1)
    parser.add_argument("--query-step", type=int, default=2)
    a = parser.parse_args()
    print(main(a.src, a.out, a.split, a.db_step, a.query_step))
