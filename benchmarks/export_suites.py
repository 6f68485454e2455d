"""Commit a build of ``benchmarks/make_datasets.py`` as arrays: ``benchmarks/data/<suite>/`` (``sb3_latent.data.suites``).

    python benchmarks/make_datasets.py --suite halfcheetah --workdir /tmp/bench
    python benchmarks/export_suites.py --suite halfcheetah --workdir /tmp/bench
    python benchmarks/make_datasets.py --suite walker2d --workdir /tmp/walker2d_suite
    python benchmarks/export_suites.py --suite walker2d --workdir /tmp/walker2d_suite

Each part not derived from others becomes one ``.npz`` (Walker2d: random, medium, medium-replay, expert;
medium-expert is rebuilt from medium and expert at restore), the SAC checkpoints that made them are copied
as SB3 zips, and ``manifest.json`` records every hash, each dataset's metadata and how the build was made.
``sb3-latent datasets restore`` (``make datasets``) turns them back into Minari datasets.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path
from typing import Any

WALKER2D = "bench/walker2d"
#: part file -> dataset name in the Walker2d suite's namespace (the parts that are not derived)
WALKER2D_PARTS = {"random.npz": "random", "medium.npz": "medium", "medium-replay.npz": "medium-replay",
                  "expert.npz": "expert"}  # fmt: skip
HALFCHEETAH = "bench/halfcheetah/mixed-v0"
HALFCHEETAH_CHECKPOINTS = (10_000, 20_000, 30_000, 40_000)


def export_walker2d(workdir: Path, out: Path, max_transitions: int | None) -> dict[str, Any]:
    from sb3_latent.data.suites import export_suite

    build = json.loads((workdir / "walker2d_manifest.json").read_text())
    parts = {name: f"{WALKER2D}/{split}-v0" for name, split in WALKER2D_PARTS.items()}
    datasets = {dataset_id: [name] for name, dataset_id in parts.items()}
    datasets[f"{WALKER2D}/medium-expert-v0"] = ["medium.npz", "expert.npz"]
    policies = {"sac_medium.zip": Path(build["medium"]["path"]), "sac_expert.zip": Path(build["expert"]["path"])}
    info = {
        "suite": "walker2d",
        "how": "benchmarks/make_datasets.py --suite walker2d, then benchmarks/export_suites.py --suite walker2d",
        "build": {k: build[k] for k in ("command", "config", "seeds", "medium", "expert", "reference_scores",
                                        "versions", "wall_s")},  # fmt: skip
        "sac": {k: v for k, v in build["sac"].items() if k != "replay_buffer"},
        "policies": {"sac_medium.zip": f"the medium behaviour policy (SAC at {build['medium']['step']} env steps)",
                     "sac_expert.zip": f"the expert behaviour policy (SAC at {build['expert']['step']} env steps)"},
        "max_transitions": max_transitions,
    }
    return export_suite(out / "walker2d", parts, datasets, policies, info, max_transitions)


def export_halfcheetah(workdir: Path, out: Path, max_transitions: int | None) -> dict[str, Any]:
    from sb3_latent.data.suites import export_suite

    ckpt = workdir / "halfcheetah_sac"
    policies = {f"sac_{step}.zip": ckpt / f"sac_halfcheetah_{step}_steps.zip" for step in HALFCHEETAH_CHECKPOINTS}
    info = {
        "suite": "halfcheetah",
        "how": "benchmarks/make_datasets.py --suite halfcheetah, then benchmarks/export_suites.py --suite halfcheetah",
        "policies": {name: "a behaviour policy of the mixed dataset (SAC checkpoint)" for name in policies},
        "max_transitions": max_transitions,
    }
    return export_suite(out / "halfcheetah", {"mixed.npz": HALFCHEETAH}, {HALFCHEETAH: ["mixed.npz"]}, policies, info,
                        max_transitions)  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--suite", choices=("walker2d", "halfcheetah"), required=True)
    parser.add_argument("--workdir", type=Path, required=True, help="make_datasets.py's --workdir")
    parser.add_argument("--out", type=Path, default=Path("benchmarks/data"))
    parser.add_argument("--max-transitions", type=int, default=None,
                        help="cut each part to its first episodes up to this many transitions (to fit the repository)")  # fmt: skip
    args = parser.parse_args()
    os.environ["MINARI_DATASETS_PATH"] = str(args.workdir / "minari")
    export = export_walker2d if args.suite == "walker2d" else export_halfcheetah
    manifest = export(args.workdir, args.out, args.max_transitions)
    total = sum(f["bytes"] for f in manifest["files"].values())
    for dataset_id, entry in manifest["datasets"].items():
        print(f"{dataset_id}: {entry['transitions']} transitions, {entry['episodes']} episodes, "
              f"parts {', '.join(entry['parts'])}, dataset_sha256 {entry['dataset_sha256'][:12]}")  # fmt: skip
    print(f"{args.out / args.suite}: {len(manifest['files'])} files, {total / 1e6:.1f} MB")


if __name__ == "__main__":
    main()
