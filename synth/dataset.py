"""The on-disk pair format (see docs/dataset-format.md): writer and reader.

``adapt/`` reads rendered data only through :class:`PairDataset`, so the format can evolve in one
place. Everything is written atomically (temporary file, then ``os.replace``) and deterministically
(same arrays give the same bytes), so a killed render leaves no half-written pair and reruns are
byte-identical.
"""

from __future__ import annotations

import gzip
import io
import json
import os
import tempfile
import zipfile
from collections.abc import Iterable, Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

FORMAT_NAME = "omniglue-adapt-pairs"
FORMAT_VERSION = 1
MANIFEST = "manifest.jsonl"
SHARD_DIR = "manifests"
PAIRS_DIR = "pairs"
PAIR_RECORD = "pair.json"
DATASET_INFO = "dataset.json"


class DatasetError(RuntimeError):
    """A dataset folder is missing, incomplete or of another format."""


# ----------------------------------------------------------------------------- atomic writes
def atomic_write_bytes(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.chmod(tmp, 0o644)  # mkstemp makes files private; datasets are meant to be shared
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def write_json(path: Path, obj: Any) -> None:
    atomic_write_bytes(Path(path), (json.dumps(obj, indent=1, sort_keys=True) + "\n").encode())


def json_file(path: str | Path) -> Path | None:
    """The file that holds the JSON named ``path``: ``path`` itself, else ``path.gz`` beside it
    (results kept in docs/ are gzip-compressed, and every command that takes a ``results.json``
    takes them by either name); None when neither exists."""
    p = Path(path)
    if p.is_file():
        return p
    gz = p.with_name(p.name + ".gz")
    return gz if p.suffix != ".gz" and gz.is_file() else None


def read_json(path: str | Path) -> Any:
    """The JSON named ``path`` (see :func:`json_file`), gzip-compressed or not.

    Raises:
        FileNotFoundError: neither ``path`` nor ``path.gz`` exists.
    """
    p = json_file(path)
    if p is None:
        raise FileNotFoundError(f"no {path} (nor {path}.gz)")
    if p.suffix == ".gz":
        with gzip.open(p, "rt", encoding="utf-8") as f:
            return json.load(f)
    return json.loads(p.read_text())


def encode_png(image: np.ndarray) -> bytes:
    """PNG bytes of an ``H x W x 3`` RGB uint8 image or an ``H x W`` uint8/bool mask."""
    if image.dtype == bool:
        image = image.astype(np.uint8) * 255
    if image.ndim == 3:
        image = cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
    ok, buf = cv2.imencode(".png", image, [cv2.IMWRITE_PNG_COMPRESSION, 3])
    if not ok:
        raise DatasetError("PNG encoding failed")
    return buf.tobytes()


def encode_depth(depth: np.ndarray) -> bytes:
    """Lossless float32 depth as a deflated ``.npz`` (key ``depth``) with a fixed timestamp.

    ``numpy.savez_compressed`` stamps the current time into the zip, which would break
    byte-identical reruns; this writes the same container with a constant date.
    """
    arr = io.BytesIO()
    np.save(arr, np.ascontiguousarray(depth, dtype="<f4"), allow_pickle=False)
    out = io.BytesIO()
    info = zipfile.ZipInfo("depth.npy", date_time=(1980, 1, 1, 0, 0, 0))
    info.compress_type = zipfile.ZIP_DEFLATED
    with zipfile.ZipFile(out, "w") as z:
        z.writestr(info, arr.getvalue(), compresslevel=6)
    return out.getvalue()


def read_image(path: Path) -> np.ndarray:
    """The ``H x W x 3`` uint8 RGB image at ``path`` (any format and bit depth OpenCV decodes).

    Raises:
        DatasetError: not a decodable image, or larger than OpenCV's pixel limit.
    """
    try:
        img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    except cv2.error as e:
        raise DatasetError(
            f"cannot read image {path}: OpenCV refused it ({str(e).strip().splitlines()[-1]}); "
            "an image beyond OpenCV's limit of 2^30 pixels needs OPENCV_IO_MAX_IMAGE_PIXELS "
            "raised, or shrink it first"
        ) from e
    if img is None:
        raise DatasetError(f"cannot read image {path}: not an image OpenCV can decode")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def read_mask(path: Path) -> np.ndarray:
    m = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if m is None:
        raise DatasetError(f"cannot read mask {path}")
    return m > 127


def read_depth(path: Path) -> np.ndarray:
    with np.load(path, allow_pickle=False) as z:
        return z["depth"].astype(np.float32, copy=False)


# ----------------------------------------------------------------------------- records
def _array(x: Any) -> np.ndarray:
    return np.asarray(x, dtype=np.float64)


@dataclass
class PairRecord:
    """One line of the manifest: everything about a pair except its pixels.

    Poses are camera-to-world 4x4 (OpenCV axes); ``T_1_0`` maps camera-0 points into camera 1.
    Distances are in scene units (object bounding radius = 1); ``mesh_scale`` converts them to
    the mesh's original units (``mesh_units``, e.g. metres, when known).
    """

    pair_id: str
    mesh_id: str
    category: str
    index: int
    seed: int
    width: int
    height: int
    K0: list
    K1: list
    T_world_cam0: list
    T_world_cam1: list
    T_1_0: list
    angle_deg: float
    baseline: list
    mesh_scale: float
    mesh_units: str | None
    mesh_path: str
    n_correspondences: int
    attempts: int
    background: str
    files: dict = field(default_factory=dict)
    extra: dict = field(default_factory=dict)

    def to_json(self) -> dict:
        return asdict(self)

    @classmethod
    def from_json(cls, d: dict) -> PairRecord:
        known = {f for f in cls.__dataclass_fields__}
        return cls(**{k: v for k, v in d.items() if k in known})

    def K(self, view: int) -> np.ndarray:
        return _array(self.K0 if view == 0 else self.K1)

    def T_world_cam(self, view: int) -> np.ndarray:
        return _array(self.T_world_cam0 if view == 0 else self.T_world_cam1)

    @property
    def T_1_0_matrix(self) -> np.ndarray:
        return _array(self.T_1_0)


def pair_id(mesh_id: str, index: int) -> str:
    return f"{mesh_id}/{index:04d}"


def pair_dir(root: Path, pid: str) -> Path:
    return Path(root) / PAIRS_DIR / pid


#: The files of a finished pair besides its ``pair.json``.
PAIR_FILES = tuple(f"{kind}{v}.{ext}" for v in (0, 1) for kind, ext in
                   (("image", "png"), ("depth", "npz"), ("mask", "png")))  # fmt: skip
_PNG_END = b"IEND\xaeB`\x82"


def pair_is_done(root: Path, pid: str) -> bool:
    """Whether the pair is finished and intact: its ``pair.json`` and all its files, each
    complete (a PNG ends with its IEND chunk, a depth ``.npz`` has its zip directory), so that
    a rerun renders a damaged pair again instead of counting it as done."""
    d = pair_dir(root, pid)
    if not (d / PAIR_RECORD).is_file():
        return False
    for name in PAIR_FILES:
        path = d / name
        try:
            if name.endswith(".png"):
                with open(path, "rb") as f:
                    f.seek(-len(_PNG_END), os.SEEK_END)
                    if f.read() != _PNG_END:
                        return False
            elif not zipfile.is_zipfile(path):
                return False
        except OSError:
            return False
    return True


def write_pair(
    root: Path,
    record: PairRecord,
    images: tuple[np.ndarray, np.ndarray],
    depths: tuple[np.ndarray, np.ndarray],
    masks: tuple[np.ndarray, np.ndarray],
) -> PairRecord:
    """Write one pair's files, then its ``pair.json`` last (its presence marks the pair done)."""
    d = pair_dir(root, record.pair_id)
    files = {}
    for v in (0, 1):
        for name, data in (
            (f"image{v}.png", encode_png(images[v])),
            (f"depth{v}.npz", encode_depth(depths[v])),
            (f"mask{v}.png", encode_png(masks[v])),
        ):
            atomic_write_bytes(d / name, data)
            files[name.split(".")[0]] = f"{PAIRS_DIR}/{record.pair_id}/{name}"
    record.files = files
    write_json(d / PAIR_RECORD, record.to_json())
    return record


def read_pair_record(root: Path, pid: str) -> PairRecord:
    return PairRecord.from_json(json.loads((pair_dir(root, pid) / PAIR_RECORD).read_text()))


# ----------------------------------------------------------------------------- manifests
def shard_manifest_path(root: Path, shard: int, num_shards: int) -> Path:
    return Path(root) / SHARD_DIR / f"shard-{shard:05d}-of-{num_shards:05d}.jsonl"


def write_manifest(path: Path, records: Iterable[PairRecord]) -> int:
    ordered = sorted(records, key=lambda r: r.pair_id)
    lines = [json.dumps(r.to_json(), sort_keys=True) for r in ordered]
    data = ("\n".join(lines) + ("\n" if lines else "")).encode()
    path = Path(path)
    # An unchanged manifest is left alone: a fully cached folder is then only read, so
    # processes that share it (parallel sweeps after `adapt sweep --prepare`) never write it.
    if not (path.is_file() and path.read_bytes() == data):
        atomic_write_bytes(path, data)
    return len(lines)


def read_manifest(path: Path) -> list[PairRecord]:
    out = []
    with open(path) as f:
        for n, line in enumerate(f, 1):
            if line.strip():
                try:
                    out.append(PairRecord.from_json(json.loads(line)))
                except (json.JSONDecodeError, TypeError) as e:
                    raise DatasetError(f"{path}:{n}: not a pair record ({e})") from e
    return out


def merge_manifests(root: Path) -> int:
    """Join the shard manifests under ``root/manifests/`` into ``root/manifest.jsonl``.

    A pair listed by two shards must be the same record (shards are disjoint by construction;
    a clash means two runs with different settings wrote into one folder).
    """
    root = Path(root)
    shards = sorted((root / SHARD_DIR).glob("shard-*.jsonl"))
    if not shards:
        raise DatasetError(f"no shard manifests in {root / SHARD_DIR}: run `adapt render` first")
    merged: dict[str, PairRecord] = {}
    for s in shards:
        for r in read_manifest(s):
            old = merged.get(r.pair_id)
            if old is not None and old.to_json() != r.to_json():
                raise DatasetError(
                    f"pair {r.pair_id} differs between shard manifests ({s.name}); "
                    "were two renders with different settings written into one folder?"
                )
            merged[r.pair_id] = r
    return write_manifest(root / MANIFEST, merged.values())


def check_dataset_info(root: Path, render_conf: dict) -> bool:
    """Whether ``root`` already has a ``dataset.json``; refuses one of other render settings.

    Raises:
        DatasetError: ``root`` holds pairs rendered with other settings, or an unreadable
            ``dataset.json``.
    """
    path = Path(root) / DATASET_INFO
    if not path.is_file():
        return False
    try:
        old = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise DatasetError(
            f"{path} is unreadable ({e}). Remove it (and the folder, if it holds no pairs you "
            "need) or use another --out folder"
        ) from e
    if old.get("render") != render_conf:
        raise DatasetError(
            f"{root} already holds pairs rendered with other settings; "
            "use another --out folder or remove it"
        )
    return True


def write_dataset_info(root: Path, render_conf: dict) -> None:
    """``dataset.json``: format version and the render settings; refuses to mix settings."""
    if check_dataset_info(root, render_conf):
        return
    info = {"format": FORMAT_NAME, "version": FORMAT_VERSION, "render": render_conf}
    write_json(Path(root) / DATASET_INFO, info)


# ----------------------------------------------------------------------------- reader
def load_view(root: str | Path, record: PairRecord, view: int) -> dict[str, np.ndarray]:
    """One view of a pair: ``image`` (H x W x 3 uint8), ``depth``, ``mask`` and ``K``."""
    root = Path(root)
    return {
        "image": read_image(root / record.files[f"image{view}"]),
        "depth": read_depth(root / record.files[f"depth{view}"]),
        "mask": read_mask(root / record.files[f"mask{view}"]),
        "K": record.K(view),
    }


class PairDataset:
    """Read a rendered dataset through its merged manifest.

    ``ds[i]`` returns a dict of numpy arrays: ``image0/1`` (H x W x 3 uint8 RGB), ``depth0/1``
    (H x W float32, scene units, 0 = no surface), ``mask0/1`` (H x W bool), ``K0/1`` (3 x 3),
    ``T_1_0`` (4 x 4), and ``record`` (the :class:`PairRecord`).
    """

    def __init__(self, root: str | Path, mesh_ids: Iterable[str] | None = None):
        self.root = Path(root)
        info = self.root / DATASET_INFO
        manifest = self.root / MANIFEST
        if not info.is_file():
            raise DatasetError(f"{self.root} is not a rendered dataset (no {DATASET_INFO})")
        meta = json.loads(info.read_text())
        if meta.get("format") != FORMAT_NAME or meta.get("version") != FORMAT_VERSION:
            raise DatasetError(
                f"{self.root} has format {meta.get('format')} v{meta.get('version')}, "
                f"expected {FORMAT_NAME} v{FORMAT_VERSION}"
            )
        if not manifest.is_file():
            raise DatasetError(
                f"{self.root} has no {MANIFEST}; if it was rendered in shards run `adapt merge "
                f"{self.root}`"
            )
        self.info = meta
        self.records = read_manifest(manifest)
        if mesh_ids is not None:
            keep = set(mesh_ids)
            self.records = [r for r in self.records if r.mesh_id in keep]

    def __len__(self) -> int:
        return len(self.records)

    def __iter__(self) -> Iterator[dict]:
        for i in range(len(self)):
            yield self[i]

    def load_view(self, record: PairRecord, view: int) -> dict[str, np.ndarray]:
        return load_view(self.root, record, view)

    def __getitem__(self, i: int) -> dict:
        r = self.records[i]
        out: dict[str, Any] = {"record": r, "T_1_0": r.T_1_0_matrix}
        for v in (0, 1):
            for k, x in self.load_view(r, v).items():
                out[f"{k}{v}"] = x
        return out

    def mesh_ids(self) -> list[str]:
        return sorted({r.mesh_id for r in self.records})
