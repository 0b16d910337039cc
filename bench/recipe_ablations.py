"""Recipe ablations on tuning objects (not a test; ~25 min per setting on 2 CPU cores).

Each setting is the recipe plus a few overrides. For every setting this runs

1. ``adapt finetune`` on the first ``--instances`` objects of a sweep's training pool, validated
   on the sweep's validation objects (the split comes from the sweep's ``results.json``);
2. ``adapt eval`` of the best checkpoint on the *tuning objects*: the pool objects after the
   first ``--tuning-from`` (no sweep fine-tune trains on them, and they are not test objects),
   with the recipe's own render settings, so training-render ablations (backgrounds, lighting,
   scale) are scored on the same test pairs as every other setting;
3. ``adapt compare`` of all settings against the zero-shot base (``--out``/compare.md) and
   against the recipe as it is (``compare_default.md``).

Finished fine-tunes and evaluations are reused, so an interrupted run continues where it stopped.

    .venv/bin/python bench/recipe_ablations.py --meshes ../shared/meshes/ycb \\
        --split docs/results/ycb_sweep_v10/results.json.gz --out runs/ablations \\
        [--only mix_hard,...]
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from synth.dataset import read_json  # noqa: E402

#: name -> overrides of the recipe. ``default`` is the recipe as it is.
SETTINGS: dict[str, list[str]] = {
    "default": [],
    "mix_hard": ["data.pairs={easy: 0, hard: 24}"],
    "mix_easy": ["data.pairs={easy: 24, hard: 0}"],
    "pairs_half": ["data.pairs={easy: 6, hard: 6}"],
    "pairs_x2": ["data.pairs={easy: 24, hard: 24}"],
    "bg_noise": ["render.background.kind=noise"],
    "light_fixed": [
        "render.lighting={num_lights: [1, 1], ambient: [0.3, 0.3], intensity: [3.0, 3.0], "
        "point_light_prob: 0.0, cone_deg: 0.0, color_temp_jitter: 0.0}"
    ],
    "scale_fixed": ["render.camera.fill_fraction=[0.6, 0.6]", "render.camera.scale_jitter=0.0"],
    "l2sp_1": ["train.l2sp=1.0"],
    # for the stronger OmniGlue / SuperGlue bases (the quick recipe was chosen for LightGlue)
    "lr_1e-4": ["train.lr=1e-4"],
    "steps_1200": ["train.steps=1200"],
    # the OmniGlue / SuperGlue bases (9 layers): the first five layers, the input and position
    # encoders frozen, so that a few instances adapt the late layers and the head only
    # (10 instances: gains less than all layers; docs/results/finetune_ycb_quick.md)
    "freeze_early": ["train.train_params=[layers.5,layers.6,layers.7,layers.8,head]"],
}


def id_list(ids: list[str]) -> str:
    return "[" + ",".join(ids) + "]"


def run(cmd: list[str], log: Path) -> None:
    print("  $", " ".join(cmd), flush=True)
    with open(log, "a") as f:
        subprocess.run(cmd, check=True, stdout=f, stderr=subprocess.STDOUT)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--meshes", required=True)
    ap.add_argument("--split", required=True, help="a sweep's results.json (its 'split')")
    ap.add_argument("--out", default="runs/ablations")
    ap.add_argument("--recipe", default="quick")
    ap.add_argument("--instances", type=int, default=10)
    ap.add_argument(
        "--matcher",
        default=None,
        help="fine-tune this matcher's shipped base (default: the recipe's)",
    )
    ap.add_argument(
        "--zero-only",
        action="store_true",
        help="evaluate the zero-shot base and stop (before settings run side by side)",
    )
    ap.add_argument(
        "--settings-only",
        action="store_true",
        help="fine-tune and evaluate the settings, without the zero-shot row or the comparison "
        "(for settings side by side; a last run without it compares them all)",
    )
    ap.add_argument(
        "--tuning-from",
        type=int,
        default=30,
        help="for a split without recorded tuning objects (older sweeps): pool[N:]",
    )
    ap.add_argument("--pairs-per-object", type=int, default=10, help="tuning pairs per baseline")
    ap.add_argument("--only", default=None, help="comma-separated setting names")
    ap.add_argument("overrides", nargs="*", help="key=value for every run (e.g. cache dirs)")
    args = ap.parse_args()

    split = read_json(args.split)["split"]
    pool = split["train_pool"]
    # Newer sweeps record their tuning objects, disjoint from every other role by construction.
    tuning = split["tune"] if split.get("tune") else pool[args.tuning_from :]
    train, val = pool[: args.instances], split["val"]
    if set(tuning) & set(train + val + split["test"]):
        raise SystemExit("the tuning objects overlap training, validation or test objects")
    names = args.only.split(",") if args.only else list(SETTINGS)
    unknown = [n for n in names if n not in SETTINGS]
    if unknown:
        raise SystemExit(f"unknown settings {unknown}; known: {', '.join(SETTINGS)}")
    adapt = str(Path(sys.executable).with_name("adapt"))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    log = out / "log.txt"
    common = ["--meshes", args.meshes, "--recipe", args.recipe]
    evaluate = ["--quiet", "--pairs-per-object", str(args.pairs_per_object)]
    test = [f"eval.test_ids={id_list(tuning)}", *args.overrides]
    print(f"train {len(train)}, validation {len(val)}, tuning objects {len(tuning)}")

    matcher = args.matcher or "lightglue"
    zero = out / "zero" / "eval"
    if not (zero / "results.json").is_file() and not args.settings_only:
        # validated on the fine-tunes' validation objects by the same rule as their thresholds
        run([adapt, "eval", *common, "--ckpt", matcher, "--out", str(zero), *evaluate, *test,
             f"eval.val_ids={id_list(val)}"], log)  # fmt: skip
    if args.zero_only:
        return 0
    compared = [f"zero-shot={zero}"]
    pick = ["--matcher", args.matcher] if args.matcher else []
    for name in names:
        folder = out / name
        start = time.time()
        if not (folder / "eval" / "results.json").is_file():
            ft = [f"data.train_ids={id_list(train)}", f"data.val_ids={id_list(val)}"]
            if (folder / "ckpt" / "checkpoint.json").is_file():
                ft.insert(0, "--resume")  # an interrupted fine-tune continues (or is done)
            run([adapt, "finetune", *common, *pick, "--out", str(folder / "ckpt"), *ft,
                 "train.progress=false", *args.overrides, *SETTINGS[name]], log)  # fmt: skip
            # The setting's overrides are for training only: every setting is scored on the
            # recipe's test renders.
            run([adapt, "eval", *common, "--ckpt", str(folder / "ckpt"),
                 "--out", str(folder / "eval"), *evaluate, *test], log)  # fmt: skip
            print(f"  {name}: {time.time() - start:.0f} s")
        compared.append(f"{name}={folder / 'eval'}")
    if args.settings_only:
        return 0
    refs = {"zero-shot": "compare.md", "default": "compare_default.md"}
    for ref, file in refs.items():
        if any(c.startswith(f"{ref}=") for c in compared):
            cmd = [adapt, "compare", *compared, "--ref", ref, "--out", str(out / file)]
            print(subprocess.run(cmd, check=True, capture_output=True, text=True).stdout)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
