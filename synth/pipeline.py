"""The render job: meshes in, a dataset in the on-disk pair format out.

Every pair is a pure function of ``(settings, seed, mesh, pair index)``: its random generator is
seeded from the pair id, so results do not depend on the number of workers, the shard, or which
pairs were already on disk. That is what makes reruns byte-identical, resume trivial (a pair whose
``pair.json`` exists is done) and shards joinable.
"""

from __future__ import annotations

import hashlib
import json
import multiprocessing as mp
import time
import zlib
from collections import OrderedDict, defaultdict
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from synth import dataset as ds
from synth.cameras import CameraPair, CameraSampler, parse_baseline
from synth.clutter import ClutterSampler, clutter_record
from synth.config import Check, check_values, merge, prefixed
from synth.effects import CameraEffects
from synth.ground import GroundSampler, ground_record
from synth.gt import correspondence_field
from synth.meshes import LoadedMesh, MeshError, MeshRecord, load_mesh, scan_meshes
from synth.outputs import check_output_dir, write_failure
from synth.render import BackgroundSampler, LightingSampler, Renderer, over_background


class RenderJobError(RuntimeError):
    """The job cannot start or must stop (bad input, strict mode failure)."""


DEFAULT_RENDER_CONF = {
    "pairs_per_mesh": 10,
    "seed": 0,
    "camera": CameraSampler.default_conf,
    "lighting": LightingSampler.default_conf,
    "background": BackgroundSampler.default_conf,
    "ground": GroundSampler.default_conf,
    "clutter": ClutterSampler.default_conf,
    "effects": CameraEffects.default_conf,
    # A pair is resampled while fewer view-0 pixels than this are visible in view 1.
    "min_correspondences": 2000,
    "max_attempts": 10,
    "platform": "osmesa",
    "categories_csv": None,
}


#: Value checks of the render section (keys relative to it).
RENDER_CHECKS = {
    "pairs_per_mesh": Check("int", low=1),
    "seed": Check("int", low=0),
    "min_correspondences": Check("int", low=0),
    "max_attempts": Check("int", low=1),
    "platform": Check("str", choices=("osmesa", "egl")),
    "categories_csv": Check("str", optional=True),
    **prefixed("camera.", CameraSampler.conf_checks),
    **prefixed("lighting.", LightingSampler.conf_checks),
    **prefixed("background.", BackgroundSampler.conf_checks),
    **prefixed("ground.", GroundSampler.conf_checks),
    **prefixed("clutter.", ClutterSampler.conf_checks),
    **prefixed("effects.", CameraEffects.conf_checks),
}


def normalise_render_conf(conf: dict | None) -> dict:
    """Merge with the defaults, check the values (:data:`RENDER_CHECKS`) and turn
    ``camera.baseline`` presets into an explicit range."""
    conf = check_values(merge(DEFAULT_RENDER_CONF, conf, "render."), RENDER_CHECKS, where="render.")
    conf["camera"]["baseline"] = list(parse_baseline(conf["camera"]["baseline"]))
    if conf["pairs_per_mesh"] < 1:
        raise RenderJobError(f"pairs_per_mesh must be >= 1, got {conf['pairs_per_mesh']}")
    return conf


#: Version of the rule that derives per-pair seeds (2: the subset enters the seed). It is part
#: of a dataset's identity (:func:`render_identity`), so no cache made under another rule is
#: reused as if it held the same pairs.
SEED_SCHEME = 2

#: The second word of the seed of a pair's camera-effect draws (the first is the pair's seed).
EFFECTS_STREAM = 1


#: Render keys added after datasets were rendered without them, with the value that renders
#: what those datasets hold. At that value a key is left out of a render's identity, so folders,
#: caches and protocols made before the key existed stay valid.
LEGACY_RENDER_VALUES: dict[tuple[str, str], Any] = {
    ("camera", "view1"): "rotated",
    ("lighting", "fill_lights"): [0, 0],
    ("lighting", "fill_intensity"): [0.2, 0.8],
    ("lighting", "roughness"): None,
}


def drop_legacy_render_values(conf: Mapping[str, Any]) -> dict[str, Any]:
    """A copy of the render settings ``conf`` without the keys of :data:`LEGACY_RENDER_VALUES`
    that hold their legacy value."""
    out = {k: dict(v) if isinstance(v, Mapping) else v for k, v in conf.items()}
    for (section, key), value in LEGACY_RENDER_VALUES.items():
        if isinstance(out.get(section), dict) and out[section].get(key) == value:
            out[section].pop(key)
    # camera effects that are all off render what renders made before them hold
    effects = out.get("effects")
    if isinstance(effects, Mapping) and not any(
        float(e.get("prob", 0)) > 0 for e in effects.values() if isinstance(e, Mapping)
    ):
        out.pop("effects")
    # likewise a ground or clutter that is never drawn
    for section in ("ground", "clutter"):
        drawn = out.get(section)
        if isinstance(drawn, Mapping) and not float(drawn.get("prob", 0)) > 0:
            out.pop(section)
    return out


#: How glTF / GLB meshes are loaded (2: turned from glTF's +Y up to the cameras' +Z up). Part
#: of the identity of a render whose mesh folder holds glTF objects only, so that renders of
#: other layouts keep the identity they had before glTF meshes were turned.
GLTF_LOADER = 2


def render_identity(conf: dict, layouts: Iterable[str] = ()) -> dict:
    """What determines a render's pairs: its merged settings (in their JSON form, tuples as
    lists, as ``dataset.json`` holds them; legacy values left out), the seed rule and, where
    ``layouts`` (of every object in the mesh folder) include glTF, how glTF is loaded."""
    ident = {**json.loads(json.dumps(drop_legacy_render_values(conf))), "seed_scheme": SEED_SCHEME}
    if "gltf" in set(layouts):
        ident["gltf_loader"] = GLTF_LOADER
    return ident


def subset_key(baseline: Sequence[float]) -> str:
    """The key of a pair's subset: its baseline range, e.g. ``"15-45"`` for GSO Easy.

    It enters :func:`pair_seed`, so that pairs with the same index in different subsets (an
    Easy and a Hard render of one object) draw independent views instead of one shared view 0.
    """
    lo, hi = (float(x) for x in baseline)
    return f"{lo:g}-{hi:g}"


def pair_seed(seed: int, pid: str, subset: str) -> int:
    """A 63-bit seed for one pair of one subset, independent of worker and shard order."""
    digest = hashlib.sha256(f"{seed}:{subset}:{pid}".encode()).digest()
    return int.from_bytes(digest[:8], "little") >> 1


def shard_of(pid: str, num_shards: int) -> int:
    return zlib.crc32(pid.encode()) % num_shards


def parse_shard(spec: str | None) -> tuple[int, int]:
    """``"i/n"`` -> ``(i, n)`` with ``0 <= i < n``; None -> ``(0, 1)``."""
    if not spec:
        return 0, 1
    try:
        i, n = (int(x) for x in spec.split("/"))
    except ValueError as e:
        raise RenderJobError(f"--shard must look like i/n (e.g. 0/4), got {spec!r}") from e
    if not 0 <= i < n:
        raise RenderJobError(f"--shard {spec}: need 0 <= i < n")
    return i, n


@dataclass
class PairResult:
    pair_id: str
    mesh_id: str
    ok: bool
    reason: str = ""
    mesh_error: bool = False
    timings: dict = field(default_factory=dict)


@dataclass
class RenderSummary:
    planned: int = 0
    rendered: int = 0
    reused: int = 0
    failed_pairs: list = field(default_factory=list)  # (pair_id, reason)
    skipped_objects: dict = field(default_factory=dict)  # mesh_id -> reason
    seconds: float = 0.0
    timings: dict = field(default_factory=lambda: defaultdict(float))
    out: str = ""

    def format(self) -> str:
        lines = [
            f"pairs: {self.rendered} rendered, {self.reused} already on disk, "
            f"{len(self.failed_pairs)} failed (of {self.planned} planned) in {self.seconds:.1f} s",
        ]
        if self.rendered:
            lines.append(f"throughput: {self.rendered / max(self.seconds, 1e-9):.2f} pairs/s")
        if self.skipped_objects:
            lines.append(f"skipped objects ({len(self.skipped_objects)}):")
            lines += [f"  - {reason}" for reason in self.skipped_objects.values()]
        if self.failed_pairs:
            lines.append("failed pairs:")
            lines += [f"  - {pid}: {reason}" for pid, reason in self.failed_pairs[:20]]
            if len(self.failed_pairs) > 20:
                lines.append(f"  ... and {len(self.failed_pairs) - 20} more")
        lines.append(f"dataset: {self.out}")
        return "\n".join(lines)


class PairRenderer:
    """Renders and writes pairs; one per worker process, reused across pairs and meshes."""

    def __init__(
        self, conf: dict, out: Path, mesh_cache_size: int = 3, identity: dict | None = None
    ):
        self.conf = conf
        self.out = Path(out)
        # what dataset.json records (render_identity of the whole mesh folder's layouts)
        self.identity = identity if identity is not None else render_identity(conf)
        self.cameras = CameraSampler(conf["camera"])
        self.lighting = LightingSampler(conf["lighting"])
        self.backgrounds = BackgroundSampler(conf["background"])
        self.ground = GroundSampler(conf.get("ground"))
        self.clutter = ClutterSampler(conf.get("clutter"))
        self.effects = CameraEffects(conf.get("effects"))
        cam = conf["camera"]
        self.renderer = Renderer(cam["width"], cam["height"], platform=conf["platform"])
        self._meshes: OrderedDict[str, LoadedMesh] = OrderedDict()
        self._mesh_errors: dict[str, str] = {}
        self._cache_size = mesh_cache_size
        self._info_written = False

    def close(self) -> None:
        self.renderer.close()

    def mesh(self, record: MeshRecord) -> LoadedMesh:
        if record.mesh_id not in self._meshes:
            self._meshes[record.mesh_id] = load_mesh(record)
            while len(self._meshes) > self._cache_size:
                self._meshes.popitem(last=False)
        self._meshes.move_to_end(record.mesh_id)
        return self._meshes[record.mesh_id]

    def render_pair(self, record: MeshRecord, index: int) -> PairResult:
        pid = ds.pair_id(record.mesh_id, index)
        timings: dict[str, float] = defaultdict(float)
        if record.mesh_id in self._mesh_errors:
            return PairResult(pid, record.mesh_id, False, self._mesh_errors[record.mesh_id], True)
        t = time.perf_counter()
        try:
            loaded = self.mesh(record)
        except MeshError as e:
            self._mesh_errors[record.mesh_id] = str(e)
            return PairResult(pid, record.mesh_id, False, str(e), mesh_error=True)
        timings["load"] += time.perf_counter() - t

        seed = pair_seed(self.conf["seed"], pid, subset_key(self.conf["camera"]["baseline"]))
        rng = np.random.default_rng(seed)
        best, attempts = -1, 0
        while attempts < self.conf["max_attempts"]:
            attempts += 1
            pair, views, n, extra = self._sample_views(rng, loaded, record.mesh_id, timings)
            best = max(best, n)
            if n >= self.conf["min_correspondences"]:
                break
        else:
            reason = (
                f"fewer than {self.conf['min_correspondences']} shared correspondences after "
                f"{attempts} attempts (best {best}); lower render.min_correspondences or "
                "narrow render.camera.baseline"
            )
            if self.clutter.enabled:  # pieces in front hide object pixels from the count
                reason += " (or lower render.clutter.front or render.clutter.size)"
            return PairResult(pid, record.mesh_id, False, reason, timings=dict(timings))

        t = time.perf_counter()
        if self.effects.enabled:
            # their own draws, after the pair is accepted: effects change no camera or light
            fx_rng = np.random.default_rng([seed, EFFECTS_STREAM])
            views = [(self.effects.apply(fx_rng, img), out) for img, out in views]
        timings["effects"] += time.perf_counter() - t
        t = time.perf_counter()
        rec = ds.PairRecord(
            pair_id=pid,
            mesh_id=record.mesh_id,
            category=record.category,
            index=index,
            seed=seed,
            width=pair.cam0.width,
            height=pair.cam0.height,
            K0=pair.cam0.K.tolist(),
            K1=pair.cam1.K.tolist(),
            T_world_cam0=pair.cam0.T_world_cam.tolist(),
            T_world_cam1=pair.cam1.T_world_cam.tolist(),
            T_1_0=pair.T_1_0.tolist(),
            angle_deg=float(pair.angle_deg),
            baseline=list(self.conf["camera"]["baseline"]),
            mesh_scale=float(loaded.scale),
            mesh_units=loaded.units,
            mesh_path=str(record.path),
            n_correspondences=n,
            attempts=attempts,
            background=self.conf["background"]["kind"],
            extra=extra,
        )
        if not self._info_written:  # before the first pair.json: a finished pair is described
            ds.write_dataset_info(self.out, self.identity)
            self._info_written = True
        ds.write_pair(
            self.out,
            rec,
            images=(views[0][0], views[1][0]),
            depths=(views[0][1].depth, views[1][1].depth),
            masks=(views[0][1].mask, views[1][1].mask),
        )
        timings["write"] += time.perf_counter() - t
        return PairResult(pid, record.mesh_id, True, timings=dict(timings))

    def _sample_views(
        self, rng: np.random.Generator, loaded: LoadedMesh, key: str, timings: dict
    ) -> tuple[CameraPair, list, int, dict]:
        """Draw a camera pair (and its ground, clutter and material), render both views;
        return them with their overlap in object pixels and what the record's ``extra`` says
        of them."""
        pair = self.cameras.sample(rng)
        ground = clutter = None
        if self.ground.enabled:
            t = time.perf_counter()
            ground = self.ground.sample(rng, loaded.mesh, key, (pair.cam0, pair.cam1))
            timings["ground"] += time.perf_counter() - t
        if self.clutter.enabled:
            t = time.perf_counter()
            clutter = self.clutter.sample(rng, loaded.mesh, key, (pair.cam0, pair.cam1), ground)
            timings["clutter"] += time.perf_counter() - t
        roughness = self.lighting.sample_roughness(rng)
        views = []
        for cam in (pair.cam0, pair.cam1):
            lighting = self.lighting.sample(rng, cam)
            t = time.perf_counter()
            out = self.renderer.render(loaded.mesh, key, cam, lighting, ground, roughness, clutter)
            timings["render"] += time.perf_counter() - t
            background = self.backgrounds.sample(rng, cam.height, cam.width)
            views.append((over_background(out, background), out))
        t = time.perf_counter()
        # the object's overlap (a ground or clutter would meet the minimum with no object in
        # common)
        first = views[0][1]
        alone = ground is None and clutter is None
        depth0 = first.depth if alone else np.where(first.mask, first.depth, 0.0)
        _, valid = correspondence_field(
            depth0, pair.cam0.K, views[1][1].depth, pair.cam1.K, pair.T_1_0
        )
        timings["gt"] += time.perf_counter() - t
        extra = {**ground_record(ground), **clutter_record(clutter)}
        if roughness is not None:
            extra["roughness"] = roughness
        return pair, views, int(valid.sum()), extra


# Worker-process state: one PairRenderer per process, built by the pool initializer, or the
# error that building it raised (a pool replaces a worker whose initializer raises, forever).
_worker: PairRenderer | BaseException | None = None


def _init_worker(conf: dict, out: str, identity: dict | None = None) -> None:
    global _worker
    try:
        _worker = PairRenderer(conf, Path(out), identity=identity)
    except Exception as e:  # noqa: BLE001 - raised again by the first task, in the parent
        _worker = e


def _run_task(task: tuple[MeshRecord, int]) -> PairResult:
    if isinstance(_worker, BaseException):
        raise _worker
    assert _worker is not None
    return _worker.render_pair(*task)


def plan_pairs(
    records: Sequence[MeshRecord], pairs_per_mesh: int, shard: tuple[int, int] = (0, 1)
) -> list[tuple[MeshRecord, int]]:
    """All ``(mesh, pair index)`` of this shard, in mesh order."""
    i, n = shard
    return [
        (r, k)
        for r in records
        for k in range(pairs_per_mesh)
        if shard_of(ds.pair_id(r.mesh_id, k), n) == i
    ]


def run_render(
    meshes: str | Path,
    out: str | Path,
    conf: dict | None = None,
    *,
    workers: int = 1,
    shard: tuple[int, int] = (0, 1),
    strict: bool = False,
    progress: bool = True,
    mesh_ids: Sequence[str] | None = None,
    on_result: Callable[[PairResult], None] | None = None,
) -> RenderSummary:
    """Render ``pairs_per_mesh`` pairs of every mesh under ``meshes`` into ``out``.

    Finished pairs are skipped, so an interrupted run resumes where it stopped. With
    ``shard=(i, n)`` only the pairs of shard ``i`` are rendered and ``manifests/`` gets this
    shard's manifest; ``merge_manifests`` (``adapt merge``) joins them. An unsharded run merges
    at the end. ``mesh_ids`` restricts the job to those objects (e.g. the chosen training
    instances); the manifest then lists all finished pairs of the folder's objects.
    """
    start = time.perf_counter()
    conf = normalise_render_conf(conf)
    meshes, out = Path(meshes), Path(out)
    if meshes.is_file():
        raise RenderJobError(
            f"--meshes {meshes} is a file, not a folder. Pass the folder that holds it "
            f"({meshes.parent})"
        )
    if not meshes.is_dir():
        raise RenderJobError(
            f"--meshes {meshes} does not exist. Pass the folder that holds your meshes"
        )
    if workers < 1:
        raise RenderJobError(f"--workers {workers}: need at least 1 render process")
    records = scan_meshes(meshes, conf["categories_csv"])
    # of the whole folder, not of the objects asked for: one folder, one identity
    identity = render_identity(conf, (r.layout for r in records))
    if mesh_ids is not None:
        known = {r.mesh_id for r in records}
        unknown = sorted(set(mesh_ids) - known)
        if unknown:
            raise RenderJobError(f"no such objects under {meshes}: {', '.join(unknown[:5])}")
        wanted = set(mesh_ids)
        records = [r for r in records if r.mesh_id in wanted]
    if not records:
        raise RenderJobError(
            f"no meshes (OBJ, GLB/GLTF, PLY) found under {meshes}; see docs/dataset-format.md "
            "for the layouts that are recognised"
        )
    check_output_dir(out, create=True)
    # Refuse a folder of other settings now; dataset.json itself is written with the first
    # finished pair, so a run that renders nothing leaves nothing that claims otherwise.
    ds.check_dataset_info(out, identity)

    planned = plan_pairs(records, conf["pairs_per_mesh"], shard)
    todo = [(r, k) for r, k in planned if not ds.pair_is_done(out, ds.pair_id(r.mesh_id, k))]
    summary = RenderSummary(planned=len(planned), reused=len(planned) - len(todo), out=str(out))

    def handle(res: PairResult) -> None:
        if res.ok:
            summary.rendered += 1
        elif res.mesh_error:
            if strict:
                raise RenderJobError(f"{res.reason} (--strict makes this fatal)")
            summary.skipped_objects.setdefault(res.mesh_id, res.reason)
        else:
            summary.failed_pairs.append((res.pair_id, res.reason))
        for k, v in res.timings.items():
            summary.timings[k] += v
        if on_result is not None:
            on_result(res)

    # Built before the write-error handling below: a bad setting (a missing background folder)
    # is the user's input, not a write failure; with workers it fails here, not in a worker.
    worker = PairRenderer(conf, out, identity=identity)
    if workers > 1:
        worker.close()
    bar = _progress(len(todo), progress, desc=f"render {out.name}")
    resume = "rerun the same command: finished pairs are kept and skipped"
    try:
        if workers <= 1:
            try:
                for task in todo:
                    handle(worker.render_pair(*task))
                    bar.update(1)
            finally:
                worker.close()
        else:
            # spawn: OpenGL contexts and forked processes do not mix.
            ctx = mp.get_context("spawn")
            init = (conf, str(out), identity)
            with ctx.Pool(workers, initializer=_init_worker, initargs=init) as pool:
                for res in pool.imap(_run_task, todo, chunksize=1):
                    handle(res)
                    bar.update(1)
    except OSError as e:
        raise write_failure(e, out, resume) from e
    finally:
        bar.close()

    done = {
        pid: ds.read_pair_record(out, pid)
        for pid in (ds.pair_id(r.mesh_id, k) for r, k in planned)
        if ds.pair_is_done(out, pid)
    }
    shard_manifest = ds.shard_manifest_path(out, *shard)
    if mesh_ids is not None and shard_manifest.is_file():
        # Keep the pairs of objects rendered into this folder by earlier, filtered runs.
        for rec in ds.read_manifest(shard_manifest):
            done.setdefault(rec.pair_id, rec)
    if done or shard_manifest.is_file():
        try:
            ds.write_dataset_info(out, identity)
            ds.write_manifest(shard_manifest, done.values())
            if shard[1] == 1:
                ds.merge_manifests(out)
        except OSError as e:
            raise write_failure(e, out, resume) from e
    summary.seconds = time.perf_counter() - start
    return summary


def _progress(total: int, enabled: bool, desc: str):
    from tqdm.auto import tqdm

    return tqdm(total=total, desc=desc, unit="pair", disable=not enabled or total == 0)
