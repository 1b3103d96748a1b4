"""`trustloc demo`: the built-in synthetic default building, end to end as far as the
pipeline exists. Today that is the building itself: the localizer, confidence and pose
verification stages are not built yet, and the demo says so rather than pretending."""

from __future__ import annotations

import json
import logging
from pathlib import Path

from .datasets import load_dataset
from .synthetic import generate

logger = logging.getLogger("pipeline")


def main(out: str | Path = "outputs/demo", size: str = "default", seed: int = 0) -> dict:
    out = Path(out)
    data_dir = out / f"synthetic_{size}_seed{seed}"
    if (data_dir / "dataset.json").is_file():
        logger.info("reusing the building already in %s", data_dir)
    else:
        generate.main(data_dir, size=size, seed=seed, overwrite=True)
    dataset = load_dataset(data_dir)
    info = json.loads((data_dir / "dataset.json").read_text())
    summary = {
        "dataset": str(data_dir),
        "database_images": len(dataset.database_names()),
        "queries": len(dataset.query_names()),
        "unmapped_queries": len(dataset.unmapped_queries),
        "dense_model": str(dataset.dense_model),
        "size": info["size"], "seed": info["seed"],
    }
    print("trustloc demo: the synthetic building")
    for key, value in summary.items():
        print(f"  {key:18s} {value}")
    print("  (localization, confidence and pose verification are not implemented yet)")
    return summary
