"""The ``adapt`` command line.

Settings come from a YAML recipe (``--recipe``) plus dotted ``key=value`` overrides, e.g.
``adapt render --meshes scans/ --out pairs/ render.camera.fov_deg=60``. Explicit flags win over
both. Every subcommand has ``--help``.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

from synth.config import ConfigError, deep_update


def _version() -> str:
    try:
        return version("omniglue-adapt")
    except PackageNotFoundError:
        return "0+unknown"


def _add_config_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--threads", type=int, default=None,
        help="torch/OpenCV threads (e.g. 1 per process when several run side by side)",
    )  # fmt: skip
    p.add_argument(
        "--recipe", help="YAML recipe (a path, or a name in recipes/ such as 'quick')", default=None
    )
    p.add_argument(
        "overrides",
        nargs="*",
        metavar="key=value",
        help="dotted overrides of recipe values, e.g. render.camera.fov_deg=60",
    )


# ----------------------------------------------------------------------------- render
def _cmd_render(args: argparse.Namespace) -> int:
    import shutil

    from adapt.jobs.recipe import build_config
    from synth.pipeline import RenderJobError, parse_shard, run_render
    from synth.preview import contact_sheet

    flags: dict = {}
    if args.pairs_per_mesh is not None:
        flags["pairs_per_mesh"] = args.pairs_per_mesh
    if args.seed is not None:
        flags["seed"] = args.seed
    if args.baseline is not None:
        flags.setdefault("camera", {})["baseline"] = args.baseline
    if args.background is not None:
        flags.setdefault("background", {})["kind"] = args.background
    if args.platform is not None:
        flags["platform"] = args.platform
    conf = build_config(args.recipe, args.overrides)
    conf["render"] = deep_update(conf["render"], flags)
    shard = parse_shard(args.shard)

    fresh = not Path(args.out).exists()
    summary = run_render(
        args.meshes,
        args.out,
        conf["render"],
        workers=args.workers,
        shard=shard,
        strict=args.strict,
        progress=not args.quiet,
    )
    print(summary.format())
    if summary.rendered + summary.reused == 0:
        if fresh and Path(args.out).is_dir() and not any(Path(args.out).rglob("*.json*")):
            shutil.rmtree(args.out)  # a render that made nothing leaves no folder behind
        if summary.skipped_objects and not summary.failed_pairs:
            raise RenderJobError(
                f"none of the {len(summary.skipped_objects)} objects under --meshes "
                f"{args.meshes} could be loaded (listed above); fix or re-export them"
            )
    if args.preview:
        from synth import dataset as ds

        out = Path(args.out)
        manifest = ds.shard_manifest_path(out, *shard)
        records = ds.read_manifest(manifest) if manifest.is_file() else []
        if records:
            sheet = contact_sheet(out, records, out / "preview.png")
            print(f"preview: {sheet}")
        else:
            print("preview: no pairs to show")
    if args.colmap:
        from synth import dataset as ds
        from synth.colmap import write_render_models

        out = Path(args.out)
        records = ds.read_manifest(ds.shard_manifest_path(out, *shard))
        models = write_render_models(out, out / "colmap", records)
        print(f"colmap: {len(models)} text models in {out / 'colmap'}")
    return 0 if summary.rendered + summary.reused > 0 else 1


def _cmd_merge(args: argparse.Namespace) -> int:
    from synth import dataset as ds

    n = ds.merge_manifests(Path(args.dataset))
    print(f"merged {n} pairs into {Path(args.dataset) / ds.MANIFEST}")
    return 0


def _cmd_demo_meshes(args: argparse.Namespace) -> int:
    from synth.outputs import check_output_dir
    from synth.procedural import write_demo_meshes

    if args.n < 1 or args.seed < 0:
        raise ConfigError(f"--n {args.n} --seed {args.seed}: give --n >= 1 and --seed >= 0")
    check_output_dir(args.out, "--out")
    folders = write_demo_meshes(args.out, n=args.n, seed=args.seed)
    print(f"{len(folders)} procedural demo meshes in {args.out}")
    return 0


# ----------------------------------------------------------------------------- finetune
def _cmd_finetune(args: argparse.Namespace) -> int:
    from adapt.jobs.finetune import resume_config, run_finetune
    from adapt.jobs.recipe import build_config

    conf = build_config(args.recipe, args.overrides, matcher=args.matcher)
    if args.instances is not None:
        conf["data"]["instances"] = args.instances
    if args.val_photos is not None:
        conf["data"]["val_photos"] = args.val_photos
    out = args.out or f"checkpoints/{conf['matcher']['name']}-{Path(args.meshes).name}-" + (
        f"{conf['data']['instances']}"
    )
    stored = resume_config(out, args.overrides) if args.resume else None
    if stored is not None:
        # --resume continues the run as it was configured: its card's recipe, with only the
        # options and overrides given now on top (a change of its data or model is refused)
        was = stored["matcher"]["name"]
        if args.matcher is not None and args.matcher != was:
            raise ConfigError(
                f"--resume continues the {was} run in {out}; --matcher {args.matcher} would "
                "change its model. Drop --matcher or start a new --out"
            )
        conf = stored
        if args.instances is not None:
            conf["data"]["instances"] = args.instances
        if args.val_photos is not None:
            conf["data"]["val_photos"] = args.val_photos
    summary = run_finetune(
        args.meshes, conf, out, base=args.base, resume=args.resume, progress=not args.quiet
    )
    best = summary.get("best") or {}
    done, total = summary["steps_this_run"], summary["steps"]
    what = f"{done} steps" if done == total else f"{done} more steps (now {total})"
    if done == 0:
        what = f"nothing to train: the run already has its {total} steps"
    print(
        f"fine-tuned {what} in {summary['seconds'] / 60:.1f} min; best "
        f"{best.get('metric')} = {best.get('value')} at step {best.get('step')}"
    )
    if best.get("step") == 0 and total > 0:
        print(
            "no checkpoint beat the base on validation: best.safetensors holds the base weights "
            "(more or other training data, a lower train.lr or fewer steps may help)"
        )
    print(f"checkpoint: {out}/best.safetensors (card: {out}/card.json)")
    return 0


# ----------------------------------------------------------------------------- pretrain
def _cmd_pretrain(args: argparse.Namespace) -> int:
    import json

    from adapt.jobs.pretrain import (
        build_pretrain_config,
        evaluate_checkpoint,
        export_checkpoint,
        export_step,
        format_metrics,
        run_pretrain,
        select_matcher,
    )

    conf = build_pretrain_config(args.recipe, args.overrides)
    if args.export:
        export_step(args.which)
    if args.images is not None:
        conf["data"]["images"], conf["data"]["source"] = args.images, "homography"
    if args.megadepth is not None:
        conf["data"]["megadepth"]["root"], conf["data"]["source"] = args.megadepth, "megadepth"
    if args.scenes is not None:
        conf["data"]["scenes"]["root"], conf["data"]["source"] = args.scenes, "scenes"
    if args.val_photos is not None:
        conf["photos"]["val"] = args.val_photos
    if args.evaluate is not None:
        if args.eval_out:  # before the evaluation; never a file of the checkpoint evaluated
            from synth.outputs import check_output_file

            check_output_file(args.eval_out, "--eval-out", inputs=(args.evaluate,))
        res = evaluate_checkpoint(args.evaluate, conf, split=args.split, which=args.which,
                                  progress=not args.quiet)  # fmt: skip
        print(format_metrics(res))
        if args.eval_out:
            Path(args.eval_out).parent.mkdir(parents=True, exist_ok=True)
            Path(args.eval_out).write_text(json.dumps(res, indent=2, default=str) + "\n")
            print(f"results: {args.eval_out}")
        return 0
    conf = select_matcher(conf, args.matcher)
    name = conf["matcher"]["name"]
    stage = conf["data"]["source"]
    if stage == "homography":
        stage = conf["data"]["homography"]["preset"]
    out = args.out or f"runs/pretrain/{name}-{stage}"
    summary = run_pretrain(conf, out, base=args.base, resume=args.resume, progress=not args.quiet)
    best = summary.get("best") or {}
    t = summary.get("timings") or {}
    print(
        f"pretrained {summary['steps']} steps in {summary['seconds'] / 60:.1f} min "
        f"(training {t.get('total_elapsed_s', 0) / 60:.1f} min over all its runs, resumes "
        "included); best "
        f"{best.get('metric')} = {best.get('value')} at step {best.get('step')}"
    )
    print(f"checkpoint: {out}/best.safetensors (card: {out}/card.json)")
    if args.export:
        path = export_checkpoint(out, args.export, which=args.which)
        print(f"exported: {path} ({args.which}; card: {Path(args.export) / 'card.json'})")
    return 0


#: Images with a shorter side below this carry too few keypoints to match.
MIN_MATCH_SIDE = 32


def _cmd_scenes(args: argparse.Namespace) -> int:
    from adapt.jobs.pretrain import write_scene_corpus
    from synth.outputs import check_output_dir

    check_output_dir(args.out, "--out")
    info = write_scene_corpus(
        args.out, args.images, args.n, args.seed, args.val_images, args.test_images,
        args.split_seed,
    )  # fmt: skip
    print(f"{args.n} scenes from {len(info['photos'])} photos: {args.out}/meshes, backgrounds/")
    return 0


def _cmd_match(args: argparse.Namespace) -> int:
    from adapt.api import load
    from adapt.evaluation.pose import PoseEstimator
    from adapt.evaluation.viz import draw_pose_matches, epipolar_inliers
    from synth.dataset import read_image
    from synth.outputs import check_output_file

    if args.resize < 0:
        raise ConfigError(f"--resize {args.resize}: give a long side in pixels, or 0 for none")
    # before the match, not after it; never one of the photos
    check_output_file(args.out, "--out", inputs=(args.image0, args.image1))
    images = []
    for flag, path in (("image0", args.image0), ("image1", args.image1)):
        if not Path(path).is_file():
            raise FileNotFoundError(f"{flag} {path} does not exist. Pass an image file")
        img = read_image(Path(path))
        if min(img.shape[:2]) < MIN_MATCH_SIDE:
            print(f"adapt match: warning: {flag} {path} is only {img.shape[1]} x {img.shape[0]} "
                  f"px; below {MIN_MATCH_SIDE} px a side expect few or no matches",
                  file=sys.stderr)  # fmt: skip
        images.append(img)
    img0, img1 = images
    # as adapt.load: a checkpoint folder or a safetensors export, the same run settings
    pipe = load(args.ckpt, which=args.which, device=args.device).pipeline
    res = pipe.match(img0, img1, long_side=args.resize)
    n = len(res["points0"])
    # No cameras known: inliers of a fundamental matrix (the pose estimator's pixel threshold).
    inliers = epipolar_inliers(
        res["points0"], res["points1"], PoseEstimator.default_conf["ransac_th_px"]
    )
    draw_pose_matches(img0, img1, res["points0"], res["points1"], inliers, None, args.out,
                      Path(args.ckpt).name)  # fmt: skip
    kept = "no epipolar model" if inliers is None else f"{int(inliers.sum())} inliers"
    print(f"{n} matches, {kept}; picture: {args.out}")
    return 0


def _cmd_export(args: argparse.Namespace) -> int:
    from adapt.jobs.export import export_checkpoint

    print(export_checkpoint(args.ckpt, args.format, args.out, which=args.which).message())
    return 0


def _cmd_before_after(args: argparse.Namespace) -> int:
    from adapt.studies.before_after import run_before_after

    res = run_before_after(args.ckpt, args.meshes, args.out, list(args.overrides),
                           progress=not args.quiet, draw=args.draw)  # fmt: skip
    table = (Path(args.out) / "compare.md").read_text().rstrip("\n").removesuffix(res["verdict"])
    print(table.rstrip("\n") + "\n")
    print(f"held-out objects: {', '.join(res['test_objects'])}")
    if args.draw:
        out = Path(args.out)
        print(f"pictures, the same pairs before and after: {out / 'zero-shot' / 'matches'} and "
              f"{out / 'fine-tuned' / 'matches'}")  # fmt: skip
    print(res["verdict"])
    return 0


def _cmd_confidence(args: argparse.Namespace) -> int:
    from adapt.jobs.confidence import train_confidence

    if args.steps is not None and args.steps < 1:
        raise ConfigError(f"--steps {args.steps}: give at least 1 training step")
    if args.lr is not None and not (math.isfinite(args.lr) and args.lr > 0):
        raise ConfigError(f"--lr {args.lr}: give a learning rate > 0, e.g. --lr 1e-3")
    conf = {k: v for k, v in (("steps", args.steps), ("lr", args.lr)) if v is not None}
    entry = train_confidence(args.ckpt, args.meshes, args.out, conf, progress=not args.quiet)
    print(
        f"confidence heads: {entry['steps']} steps, loss {entry['loss_first']:.3f} -> "
        f"{entry['loss_last']:.3f}, right on {entry['accuracy_before']:.1f} -> "
        f"{entry['accuracy_after']:.1f} % of validation keypoints"
    )
    print(f"checkpoint: {args.out}/best.safetensors (card: {args.out}/card.json)")
    return 0


def _cmd_interpolate(args: argparse.Namespace) -> int:
    from adapt.jobs.interpolate import interpolate_checkpoint
    from adapt.training.checkpoint_folder import card_title, checkpoint_card

    entry = interpolate_checkpoint(args.ckpt, args.out, args.alpha, args.start, args.which)
    start = entry["start"].get("path") or entry["start"].get("from")
    print(f"{args.out}: {args.alpha:g} x {entry['end']['path']} + {1 - args.alpha:g} x {start} "
          f"(they lie {entry['distance_l2']:.2f} apart in weight space)")  # fmt: skip
    print(f"= {card_title(checkpoint_card(args.out))}")
    return 0


def _cmd_weights(args: argparse.Namespace) -> int:
    from adapt.core.weights import format_weights_table, weights_table
    from adapt.training.checkpoint_folder import card_title, label, model_title

    rows = weights_table()
    for r in rows:
        if r["status"] != "ok":
            continue
        if r["kind"] == "base":  # a checkpoint folder: its card says what it is
            card = Path(r["path"]).parent / "card.json"
            r["what"] = card_title(json.loads(card.read_text())) if card.is_file() else None
        elif r["name"].startswith("lightglue-"):
            local = r["name"].split("-", 1)[1].replace("aliked", "ALIKED").replace("disk", "DISK")
            origin = {"guidance": "no DINOv2", "features": local, "init": "bundled weights"}
            r["what"] = model_title(label("lightglue"), origin)
    print(format_weights_table(rows))
    return 0


# ----------------------------------------------------------------------------- eval / sweep
def _eval_flags(args: argparse.Namespace) -> list[str]:
    """Explicit flags of eval/sweep as dotted overrides (they win over the recipe)."""
    extra = []
    if getattr(args, "baseline", None) is not None:
        extra.append(f"eval.baselines={args.baseline}")
    if getattr(args, "pairs_per_object", None) is not None:
        # eval --photos draws photo pairs: its count is photos.pairs_per_object
        photos = args.command == "eval" and getattr(args, "photos", None) is not None
        section = "photos" if photos else "eval"
        extra.append(f"{section}.pairs_per_object={args.pairs_per_object}")
    if getattr(args, "background", None) is not None:
        extra.append(f"render.background.kind={args.background}")
    if getattr(args, "device", None) is not None:
        extra.append(f"eval.device={args.device}")
    return extra


def _cmd_eval(args: argparse.Namespace) -> int:
    from adapt.jobs.evaluate import build_eval_config, format_eval_table, run_eval

    overrides = list(args.overrides) + _eval_flags(args)
    if args.which is not None:
        overrides.append(f"eval.which={args.which}")
    conf = build_eval_config(args.recipe, overrides)
    name = Path(args.ckpt).name.replace("+", "-") or "model"
    out = Path(args.out or f"eval/{name}")
    if args.meshes is None and args.photos is None:
        raise ConfigError("pass --meshes (rendered test pairs) or --photos (COLMAP models)")
    if args.photos is not None:
        from adapt.jobs.evaluate_photos import run_photo_eval

        # --meshes beside --photos: the rendered validation objects of eval.val_ids
        results = run_photo_eval(
            args.photos, args.ckpt, conf, out, not args.quiet, args.draw, meshes=args.meshes
        )
    else:
        results = run_eval(args.meshes, args.ckpt, conf, out, not args.quiet, args.draw)
    print(format_eval_table(results))
    print(f"results: {out / 'results.json'}")
    if args.draw:
        print(f"pictures: {out / 'matches'}")
    return 0


def _cmd_sweep(args: argparse.Namespace) -> int:
    from adapt.jobs.evaluate import build_eval_config
    from adapt.studies.sweep import prepare_sweep, run_sweep

    conf = build_eval_config(args.recipe, list(args.overrides) + _eval_flags(args))
    if args.prepare:
        prepare_sweep(args.meshes, conf, args.out, progress=not args.quiet)
        print("prepared: test, validation and training pairs and their features are cached")
        return 0
    run_sweep(args.meshes, conf, args.out, progress=not args.quiet, photos=args.photos)
    print(f"report: {Path(args.out) / 'table.md'}")
    return 0


def _cmd_report(args: argparse.Namespace) -> int:
    from adapt.studies.report import merge_sweeps, write_report

    if args.merge:
        merged = merge_sweeps(args.merge, args.dir)
        n_models = len(merged["models"])
        print(f"merged {len(args.merge)} sweeps, {n_models} models: {args.dir}/results.json")
        if merged["viz"].get("missing"):
            print(
                "match pictures no sweep folder holds (left out of the report): "
                f"{', '.join(merged['viz']['missing'])}"
            )
    for path in write_report(args.dir):
        print(path)
    return 0


def _cmd_compare(args: argparse.Namespace) -> int:
    from adapt.studies.compare import compare_markdown, compare_runs, load_runs
    from synth.outputs import check_output_file

    runs = [run for spec in args.runs for run in load_runs(spec)]
    result = compare_runs(runs, ref=args.ref, common=args.common, allow=args.allow or [])
    text = compare_markdown(result)
    print(text, end="")
    if args.out:
        sources = [str(r.source) for r in runs]
        check_output_file(args.out, "--out", inputs=sources)
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(text)
        print(f"wrote {args.out}")
    return 0


# ----------------------------------------------------------------------------- parser
def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="adapt",
        description="Low-shot domain adaptation of learned image matchers from rendered meshes.",
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {_version()}")
    parser.add_argument(
        "--debug", action="store_true", help="show the traceback of an error (for bug reports)"
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True

    p = sub.add_parser(
        "render",
        help="render image pairs with depth, masks and GT correspondences from meshes",
        description="Render camera pairs of every mesh under --meshes into the on-disk pair "
        "format (docs/dataset-format.md). Reruns skip finished pairs.",
    )
    p.add_argument("--meshes", required=True, help="folder of meshes (scanned recursively)")
    p.add_argument("--out", required=True, help="output dataset folder")
    p.add_argument("--pairs-per-mesh", type=int, default=None, help="pairs per object")
    p.add_argument(
        "--baseline",
        default=None,
        help="relative rotation: easy (15-45 deg), hard (60-90 deg) or LO,HI in degrees",
    )
    p.add_argument("--seed", type=int, default=None, help="global seed (default 0)")
    p.add_argument("--workers", type=int, default=1, help="render processes on this machine")
    p.add_argument("--shard", default=None, help="i/n: render only shard i of n (cluster use)")
    p.add_argument("--background", default=None, help="black | white | noise | images")
    p.add_argument("--platform", default=None, help="OpenGL platform: osmesa (default) | egl")
    p.add_argument("--preview", action="store_true", help="write OUT/preview.png")
    p.add_argument(
        "--colmap", action="store_true", help="also write OUT/colmap/<mesh_id>/: COLMAP text "
        "models of the renders (what `adapt eval --photos` reads)",
    )  # fmt: skip
    p.add_argument("--strict", action="store_true", help="a mesh that fails to load is fatal")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    _add_config_args(p)
    p.set_defaults(func=_cmd_render)

    p = sub.add_parser(
        "finetune",
        help="fine-tune a matcher on rendered pairs of a folder of meshes",
        description="Choose training/validation instances from --meshes, render pairs (cached), "
        "compute frozen features (cached), fine-tune the matcher and write best/last weights "
        "and a JSON card to --out.",
    )
    p.add_argument("--meshes", required=True, help="folder of target-domain meshes")
    p.add_argument(
        "--matcher",
        default=None,
        help="omniglue | superglue | lightglue: the recipe retargeted to this matcher (its "
        "matcher section and train.train_params reset; key=value overrides still apply)",
    )
    p.add_argument("--base", default=None, help="checkpoint folder to start from")
    p.add_argument("--instances", type=int, default=None, help="number of training instances")
    p.add_argument("--out", default=None, help="output folder (default checkpoints/NAME)")
    p.add_argument("--resume", action="store_true", help="continue the run in --out")
    p.add_argument(
        "--val-photos",
        default=None,
        help="folder of posed photos of your domain (COLMAP text models, one per object): the "
        "kept checkpoint and the match threshold are chosen on them instead of on rendered "
        "validation objects (data.val_photos; pairs: data.val_photo_pairs)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    _add_config_args(p)
    p.set_defaults(func=_cmd_finetune, recipe="quick")

    p = sub.add_parser(
        "pretrain",
        help="pretrain omniglue/superglue on homography pairs of images (SH100/SH200), rendered "
        "procedural scenes or MegaDepth",
        description="Train a matcher on synthetic homography pairs of --images (a folder, or "
        "'debian' for Debian's photo corpus, 'skimage' for scikit-image's photos), on rendered "
        "pairs of procedural scenes (--scenes DIR, from `adapt scenes`) or on MegaDepth "
        "(--megadepth ROOT) with the training engine of finetune (resume, DDP via torchrun); "
        "validate by match precision and recall on held-out pairs. --evaluate CKPT only tests "
        "a checkpoint.",
    )
    src = p.add_mutually_exclusive_group()
    src.add_argument("--images", default=None, help="folder of images, 'debian' or 'skimage'")
    src.add_argument("--megadepth", default=None, help="MegaDepth root (LoFTR layout)")
    src.add_argument("--scenes", default=None, help="procedural scenes from `adapt scenes`")
    p.add_argument("--matcher", default=None, help="omniglue | superglue (default: recipe's)")
    p.add_argument("--base", default=None, help="checkpoint folder of a previous stage")
    p.add_argument("--out", default=None, help="output folder (default runs/pretrain/NAME-STAGE)")
    p.add_argument("--resume", action="store_true", help="continue the run in --out")
    p.add_argument(
        "--val-photos", default=None,
        help="posed photos (COLMAP text models, one per object) scored at every validation: "
        "photos_acc_mean beside the render metrics (photos.val; keep the best step on them "
        "with train.best_metric=photos_acc_mean)",
    )  # fmt: skip
    p.add_argument("--export", default=None, help="then write slim fp16 weights + card here")
    p.add_argument("--evaluate", default=None, metavar="CKPT", help="only test CKPT")
    p.add_argument(
        "--split", default="test", choices=("test", "val"), help="with --evaluate: test | val"
    )
    p.add_argument(
        "--which",
        default="best",
        help="with --evaluate / --export: best | last; with --export also step:N "
        "(a validated step kept by train.keep_validated)",
    )
    p.add_argument("--eval-out", default=None, help="with --evaluate: write the JSON here")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    _add_config_args(p)
    p.set_defaults(func=_cmd_pretrain, recipe="pretrain_sh100")

    p = sub.add_parser(
        "match",
        help="match two images with a checkpoint and draw the matches",
        description="Run a checkpoint (folder with card.json) on two images; write a picture.",
    )
    p.add_argument("image0")
    p.add_argument("image1")
    p.add_argument(
        "--ckpt",
        required=True,
        help="checkpoint folder, safetensors export, or a "
        "matcher name (its shipped weights, zero-shot: lightglue, omniglue, superglue)",
    )
    p.add_argument("--which", default="best", help="best | last")
    p.add_argument("--out", default="matches.png", help="output picture")
    p.add_argument("--device", default="auto")
    p.add_argument(
        "--resize",
        type=int,
        default=800,
        help="match at most this long side in px, default 800 (peak memory 1.7 GB on a "
        "4000x3000 photo, bench/match_memory.py; 1024: 2.3 GB); keypoints are mapped back to "
        "the original pixels; 0 = full size",
    )
    p.set_defaults(func=_cmd_match)

    p = sub.add_parser(
        "eval",
        help="evaluate a checkpoint or baseline on held-out objects (GSO-table metrics)",
        description="Render test pairs of held-out objects (cached), match them, estimate the "
        "relative pose and report pose accuracy/AUC @5/10/20, match precision/recall, failures "
        "and near-identity poses per subset and category; writes OUT/results.json. With "
        "--photos instead of --meshes: posed photos (COLMAP text models), pairs drawn by "
        "relative rotation into the same subsets, pose metrics only.",
    )
    p.add_argument(
        "--meshes",
        default=None,
        help="folder of target-domain meshes (with --photos: where eval.val_ids are rendered, "
        "to choose a zero-shot threshold as a fine-tune's was chosen)",
    )
    p.add_argument(
        "--photos",
        default=None,
        help="instead of --meshes: folder of posed photos, COLMAP text models (cameras.txt, "
        "images.txt, images/), one per object; pose metrics only",
    )
    p.add_argument(
        "--ckpt",
        required=True,
        help="checkpoint folder, a matcher name (its base weights, zero-shot) or a baseline: "
        "sift+mnn, aliked+mnn",
    )
    p.add_argument(
        "--draw", type=int, default=0, help="draw N pairs per subset to OUT/matches/ (RANSAC "
        "inliers green, outliers red, rotation error in the title)",
    )  # fmt: skip
    p.add_argument(
        "--baseline", default=None, help="subsets, e.g. easy,hard (default) or easy,30,50"
    )
    p.add_argument(
        "--pairs-per-object", type=int, default=None,
        help="test pairs per object and subset (with --photos: photo pairs, "
        "photos.pairs_per_object, default 30)",
    )  # fmt: skip
    p.add_argument(
        "--background", default=None, help="black (plain, as GSO) | noise | white | images"
    )
    p.add_argument("--which", default=None, help="checkpoint weights: best (default) | last")
    p.add_argument("--device", default=None, help="auto (default) | cpu | cuda")
    p.add_argument("--out", default=None, help="output folder (default eval/NAME)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    _add_config_args(p)
    p.set_defaults(func=_cmd_eval, recipe="quick")

    p = sub.add_parser(
        "sweep",
        help="fine-tune with 0/10/20/30 instances, evaluate all on the same pairs, write a report",
        description="For each matcher (sweep.matchers) and #instances (sweep.instances): "
        "fine-tune (cached, resumable), evaluate on one fixed set of held-out test pairs, and "
        "write OUT/table.md, categories.md, results.csv/json, gains.png and matches_*.png.",
    )
    p.add_argument("--meshes", required=True, help="folder of target-domain meshes")
    p.add_argument("--out", default="report", help="sweep folder (default report/)")
    p.add_argument(
        "--photos",
        default=None,
        help="also score every row on these posed photos (COLMAP text models, one per "
        "object; photos.pairs_per_object per subset): a second table beside the renders'",
    )
    p.add_argument("--baseline", default=None, help="subsets, e.g. easy,hard (default)")
    p.add_argument("--pairs-per-object", type=int, default=None, help="test pairs per object")
    p.add_argument("--background", default=None, help="black | noise | white | images")
    p.add_argument("--device", default=None, help="evaluation device: auto | cpu | cuda")
    p.add_argument(
        "--prepare", action="store_true",
        help="only render and extract what the sweep reads (then sweeps of disjoint "
        "sweep.matchers can run side by side on the same --out)",
    )  # fmt: skip
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    _add_config_args(p)
    p.set_defaults(func=_cmd_sweep, recipe="quick")

    p = sub.add_parser(
        "report",
        help="rebuild a sweep report from its results.json",
        description="Rebuild DIR/table.md, categories.md, results.csv and gains.png from "
        "DIR/results.json alone (no models, no renders); with --merge, DIR/results.json is "
        "first written as the union of several sweeps of one recipe and test set.",
    )
    p.add_argument("dir", help="sweep folder holding results.json")
    p.add_argument(
        "--merge", nargs="+", metavar="SWEEP", default=None,
        help="first write DIR/results.json as the union of these sweeps' models (folders or "
        "results.json of one recipe, split and test set, e.g. matchers or sweep.instances run "
        "as separate sweeps)",
    )  # fmt: skip
    p.set_defaults(func=_cmd_report)

    p = sub.add_parser(
        "compare",
        help="paired gains between evaluations of the same test pairs",
        description="Compare `adapt eval` outputs (folders or results.json) and `adapt sweep` "
        "folders (each model one run) on the test pairs they share: accuracy @5/10/20, paired "
        "gains over the reference with pair and object-clustered standard errors, failures, "
        "precision. Name a run with NAME=PATH.",
    )
    p.add_argument("runs", nargs="+", metavar="[NAME=]PATH", help="the first is the reference")
    p.add_argument("--ref", default=None, help="name of the reference run (default: the first)")
    p.add_argument(
        "--allow",
        action="append",
        metavar="FIELD",
        help="a protocol field that may differ (e.g. operating_point); repeatable",
    )
    p.add_argument(
        "--common", action="store_true", help="compare on the shared pairs if the sets differ"
    )
    p.add_argument("--out", default=None, help="also write the Markdown table here")
    p.set_defaults(func=_cmd_compare)

    p = sub.add_parser(
        "export",
        help="export a checkpoint for kornia / the reference LightGlue, or as one safetensors file",
        description="kornia | lightglue: a LightGlue checkpoint as the state_dict those "
        "LightGlue classes load with strict=True, plus FILE.json (expected features, settings to "
        "run with). safetensors: any matcher as one file with its card (adapt.load reads it).",
    )
    p.add_argument("ckpt", help="checkpoint folder (with card.json)")
    p.add_argument("--format", required=True, help="kornia | lightglue | safetensors")
    p.add_argument("--out", required=True, help="output file (.pth or .safetensors)")
    p.add_argument("--which", default="best", help="best | last")
    p.set_defaults(func=_cmd_export)

    p = sub.add_parser(
        "confidence",
        help="train a fine-tuned LightGlue's confidence heads (early exit, point pruning)",
        description="Train only token_confidence of a LightGlue checkpoint on its own training "
        "pairs (LightGlue's BCE on 'this layer predicts what the last one does', detached "
        "inputs); writes a new checkpoint folder whose exports keep early exit and pruning on.",
    )
    p.add_argument("ckpt", help="fine-tuned LightGlue checkpoint folder")
    p.add_argument("--meshes", required=True, help="the mesh folder it was fine-tuned on")
    p.add_argument("--out", required=True, help="new checkpoint folder")
    p.add_argument("--steps", type=int, default=None, help="training steps (default 300)")
    p.add_argument("--lr", type=float, default=None, help="Adam learning rate (default 1e-3)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=_cmd_confidence)

    p = sub.add_parser(
        "before-after",
        help="what a fine-tune gained: it and its base on the objects it never saw",
        description="Evaluate the fine-tune CKPT and its base (zero-shot, its threshold chosen "
        "on the fine-tune's validation objects) on the same rendered pairs of every object "
        "under --meshes that neither trained nor validated it; write OUT/zero-shot, "
        "OUT/fine-tuned (results, pictures of the same pairs) and OUT/compare.md, and say "
        "whether the gain is resolved at 2 object-clustered SE.",
    )
    p.add_argument("ckpt", help="an `adapt finetune` checkpoint folder")
    p.add_argument("--meshes", required=True, help="mesh folder holding objects it never saw")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--draw", type=int, default=1, help="pairs per subset drawn before/after")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    _add_config_args(p)
    p.set_defaults(func=_cmd_before_after)

    p = sub.add_parser(
        "interpolate",
        help="mix a trained checkpoint with the weights it started from (weight-space ensemble)",
        description="Write OUT: the checkpoint start + ALPHA x (CKPT - start), WiSE-FT's "
        "weight-space ensemble. The start is what CKPT's card says it was trained from "
        "(LightGlue's bundled weights, its base checkpoint, or the warm start from LightGlue of "
        "a pretrained base) unless --start names another checkpoint of the same matcher.",
    )
    p.add_argument("ckpt", help="the trained checkpoint folder")
    p.add_argument("--alpha", type=float, required=True,
                   help="share of the trained weights, 0..1 (1: CKPT, 0: its start)")  # fmt: skip
    p.add_argument("--out", required=True, help="new checkpoint folder")
    p.add_argument("--start", default=None, help="checkpoint to mix with (default: CKPT's start)")
    p.add_argument("--which", default="best", choices=("best", "last"),
                   help="which weights of CKPT")  # fmt: skip
    p.set_defaults(func=_cmd_interpolate)

    p = sub.add_parser("weights", help="list every weight file and where it resolves")
    p.set_defaults(func=_cmd_weights)

    p = sub.add_parser(
        "merge",
        help="join the shard manifests of a sharded render",
        description="Join DATASET/manifests/shard-*.jsonl into DATASET/manifest.jsonl.",
    )
    p.add_argument("dataset", help="dataset folder that the shards rendered into")
    p.set_defaults(func=_cmd_merge)

    p = sub.add_parser(
        "demo-meshes",
        help="write procedural textured demo meshes (OBJ + MTL + PNG)",
        description="Write procedural textured meshes, for demos and tests without real scans.",
    )
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--n", type=int, default=6, help="number of objects")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=_cmd_demo_meshes)

    p = sub.add_parser(
        "scenes",
        help="write procedural scenes of photo-textured shapes for the 3D pretraining stage",
        description="Write N scenes (2-4 procedural shapes each, textured with crops of the "
        "training photos of --images) to OUT/meshes, and those photos to OUT/backgrounds; "
        "`adapt pretrain --scenes OUT` renders and trains on them. The photos held out by the "
        "homography stages' split (--val-images, --test-images, --split-seed) are not used.",
    )
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--images", default="debian", help="folder of photos, 'debian' or 'skimage'")
    p.add_argument("--n", type=int, default=200, help="number of scenes")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--val-images", type=float, default=3, help="as the homography stages")
    p.add_argument("--test-images", type=float, default=3, help="as the homography stages")
    p.add_argument("--split-seed", type=int, default=0, help="as the homography stages")
    p.set_defaults(func=_cmd_scenes)
    for command in sub.choices.values():
        # also after the command (`adapt render ... --debug`); SUPPRESS keeps a --debug given
        # before the command
        command.add_argument("--debug", action="store_true", default=argparse.SUPPRESS,
                             help="show the traceback of an error (for bug reports)")  # fmt: skip
    return parser


def configure_cpu_runtime() -> None:
    """Process-wide CPU settings that matter for transformer matchers (set before torch runs).

    - OMP_WAIT_POLICY=PASSIVE: idle OpenMP threads sleep instead of spinning, which otherwise
      made training steps many times slower on a shared machine.
    - flush denormals: LightGlue's tiny attention/assignment probabilities become denormal
      floats, which halve CPU throughput (measured: 512-point step 3.8 s -> ~2 s).
    """
    import os

    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    import torch

    torch.set_flush_denormal(True)


def _set_threads(n: int) -> None:
    import cv2
    import torch

    if n < 1:
        raise ConfigError(f"--threads must be >= 1, got {n}")
    torch.set_num_threads(n)
    cv2.setNumThreads(n)


#: Arguments given by position, named as such in messages.
POSITIONALS = ("image0", "image1", "ckpt", "dir", "sources", "runs")


def main(argv: list[str] | None = None) -> int:
    """Run one command; every error becomes one line ``adapt CMD: error: ...`` (a traceback
    only with ``--debug``): exit 2 for bad input, 1 for a failure of the run, 130 on Ctrl-C."""
    configure_cpu_runtime()
    parser = build_parser()
    args, rest = parser.parse_known_args(argv)
    # key=value overrides go anywhere on the line (argparse takes them as positionals only
    # where no option is between them and the command)
    stray = [a for a in rest if a.startswith("-") or "=" not in a]
    if stray or (rest and not hasattr(args, "overrides")):
        parser.error(f"unrecognized arguments: {' '.join(stray or rest)}")
    if rest:
        args.overrides = [*args.overrides, *rest]
    empty = [k for k, v in vars(args).items() if v == "" and k not in ("command", "func")]
    if empty:  # "" would mean the current folder: never what was meant
        names = ", ".join(f"--{k.replace('_', '-')}" if k not in POSITIONALS else k for k in empty)
        print(f"adapt {args.command}: error: {names} is empty; give a path or value",
              file=sys.stderr)  # fmt: skip
        return 2
    try:
        if getattr(args, "threads", None) is not None:
            _set_threads(args.threads)
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print(f"adapt {args.command}: interrupted", file=sys.stderr)
        return 130
    except Exception as e:  # noqa: BLE001 - user-facing errors become one line, not a traceback
        if getattr(args, "debug", False):
            raise
        code, message = describe_error(e)
        print(f"adapt {args.command}: error: {message}", file=sys.stderr)
        return code


def describe_error(e: BaseException) -> tuple[int, str]:
    """``(exit code, message)`` of an error that ends a command: 2 for bad input (settings,
    paths, meshes, checkpoints that do not fit), 1 for a failure of the run itself."""
    if isinstance(e, _input_errors()):
        return 2, str(e)
    if isinstance(e, _run_errors()):
        return 1, str(e)
    if isinstance(e, OSError):
        where = f" ({e.filename})" if e.filename else ""
        return 1, (
            f"{e.strerror or e}{where}. Check that the path exists and can be written, and "
            "that the disk has space; rerun with --debug for the traceback"
        )
    return 1, (
        f"unexpected {type(e).__name__}: {e}. This is a bug: rerun with --debug and report the "
        "traceback"
    )


def _input_errors() -> tuple[type[BaseException], ...]:
    from adapt.core.weights import WeightsNotFound
    from adapt.jobs.evaluate import EvalError
    from adapt.jobs.export import ExportError
    from adapt.jobs.finetune import FinetuneError
    from adapt.jobs.interpolate import InterpolateError
    from adapt.jobs.pretrain import PretrainError
    from adapt.pairs.homography import ImageSourceError
    from adapt.pairs.megadepth import MegaDepthError
    from adapt.studies.compare import CompareError
    from adapt.studies.sweep import SweepError
    from adapt.training.checkpoint_folder import CheckpointMismatch
    from adapt.training.lock import RunLocked
    from synth.dataset import DatasetError
    from synth.meshes import MeshError
    from synth.outputs import OutputPathError
    from synth.pipeline import RenderJobError

    return (
        ConfigError,
        OutputPathError,
        RenderJobError,
        DatasetError,
        MeshError,
        WeightsNotFound,
        FinetuneError,
        PretrainError,
        ImageSourceError,
        MegaDepthError,
        EvalError,
        ExportError,
        InterpolateError,
        SweepError,
        RunLocked,
        CheckpointMismatch,
        CompareError,
        FileNotFoundError,
        NotADirectoryError,
        ValueError,
    )


def _run_errors() -> tuple[type[BaseException], ...]:
    from adapt.training import TrainingError
    from adapt.training.checkpoint import CheckpointError, WeightsError
    from synth.outputs import WriteFailed
    from synth.render import RendererUnavailable

    return (TrainingError, CheckpointError, WeightsError, WriteFailed, RendererUnavailable)


if __name__ == "__main__":
    sys.exit(main())
