"""Train both fields, tet and Voronoi, on the validation suite's scenes with the same
preset and compare them (a benchmark, not a test).

    python benchmarks/fields.py [--scenes checker360,text] [--preset quick]
        [--eval-split test|val] [--set KEY=JSON ...] [--tag NAME] [--fields tet,voronoi]

Each scene is trained once per field through benchmarks/fidelity.py's run_scene (same
data, preset, seed and overrides; only TrainConfig.field differs) and evaluated on the
held-out views. Results are appended to ``benchmarks/out/fidelity/TAG.json``; a
Markdown table with one row per scene and the two fields side by side is printed.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from fidelity import ensure_scenes, run_scene  # noqa: E402
from options import set_overrides  # noqa: E402

from radfoam_cl import get_device  # noqa: E402
from radfoam_cl.fields import FIELD_NAMES as FIELDS  # noqa: E402


def table(rows) -> str:
    by_scene: dict[str, dict] = {}
    for row in rows:
        by_scene.setdefault(row["scene"], {})[row["overrides"].get("field", "tet")] = row
    lines = [
        "| scene | ceiling | tet PSNR | voronoi PSNR | tet SSIM | voronoi SSIM "
        "| tet time | voronoi time | tet FPS | voronoi FPS | points |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]

    def cell(pair, key, fmt):
        return " | ".join(fmt(pair[f][key]) if f in pair else "-" for f in FIELDS)

    for scene, pair in by_scene.items():
        any_row = next(iter(pair.values()))
        lines.append(
            f"| {scene} | {any_row['noise_ceiling']:.1f} | "
            + cell(pair, "psnr", lambda v: f"{v:.2f}")
            + " | "
            + cell(pair, "ssim", lambda v: f"{v:.3f}")
            + " | "
            + cell(pair, "train_seconds", lambda v: f"{v / 60:.1f} min")
            + " | "
            + cell(pair, "fps", lambda v: f"{v:.1f}")
            + f" | {any_row['points']} |"
        )
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scenes", default="", help="comma-separated (default: all)")
    parser.add_argument("--preset", default="quick")
    parser.add_argument("--eval-split", choices=["test", "val"], default="test")
    parser.add_argument("--set", nargs="+", action="extend", default=[], metavar="KEY=JSON")
    parser.add_argument("--tag", default="fields")
    parser.add_argument(
        "--fields", default=",".join(FIELDS), help="comma-separated (default: both)"
    )
    args = parser.parse_args()
    fields = [f for f in args.fields.split(",") if f]
    if unknown := set(fields) - set(FIELDS):
        parser.error(f"unknown field(s): {', '.join(sorted(unknown))}")
    overrides = set_overrides(args.set)
    folders = ensure_scenes([s for s in args.scenes.split(",") if s])
    device = get_device()
    out_dir = HERE / "out" / "fidelity"
    out_dir.mkdir(parents=True, exist_ok=True)
    results_file = out_dir / f"{args.tag}.json"
    rows = json.loads(results_file.read_text()) if results_file.exists() else []
    for name, folder in folders.items():
        for field in fields:
            row = run_scene(
                name,
                folder,
                "blender",
                args.preset,
                {**overrides, "field": field},
                device,
                out_dir,
                f"{args.tag}_{field}",
                args.eval_split,
            )
            rows.append(row)
            results_file.write_text(json.dumps(rows, indent=1))
            print(f"{name}/{field}: {row['psnr']:.2f} dB", file=sys.stderr)
    print(table(rows))


if __name__ == "__main__":
    main()
