"""Data specs (``synthetic``, ``eth_ucy:PATH``, ``jrdb:PATH``, ``jta:PATH``), built splits and their cache.

``load_splits(spec, cache_dir)`` returns the train / val / test samples of a spec. With a cache
folder, built samples are stored there as npz files named by a hash of the spec (its ``protocol``
included), the builder version and the content of every source file, so a changed file or option
rebuilds them. What a build left out (short scenes, frames after the last window, samples without
an origin) is one warning line per split, from the cache too.
"""

from __future__ import annotations

import hashlib
import json
import os
import warnings
import zipfile
from dataclasses import MISSING, asdict, dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np

from mergekit_dpt.errors import DataError, OutputError
from mergekit_dpt.motion.data import eth_ucy, ndjson, protocols
from mergekit_dpt.motion.data.samples import MotionLoader, MotionSamples
from mergekit_dpt.motion.data.simulator import PRESETS, CrowdSimConfig, sim_preset, simulate_samples

KINDS = ("synthetic", "eth_ucy", "jrdb", "jta")
SPLITS = ("train", "val", "test")
BUILDER_VERSION = 2  # bump when a builder's output changes: old cache entries are then ignored
SYNTHETIC_OPTIONS: dict[str, Any] = {"n": int, "peds": int, "walls": int, "seed": int, "sim": str}
MAX_NEIGHBOURS = 16  # the default neighbour slots per sample


@dataclass(frozen=True)
class DataSpec:
    kind: str  # one of KINDS
    path: str | None = None  # the data folder (real data only)
    fold: str | None = None  # eth_ucy: the held-out fold (eth, hotel, univ, zara1, zara2) or scene
    eth_source: str = "2p5fps"  # eth_ucy: "2p5fps" (true 0.4 s ETH file, default) or "sgan"
    stride: int = 1  # windows of the train and val splits start every stride steps (test: every step)
    max_neighbours: int = MAX_NEIGHBOURS  # neighbour slots per sample (1 + max_neighbours agents at most); dpt only
    radius: float = 6.0  # neighbours come this close to the ego while observed (m)
    n: int = 10_000  # synthetic: samples over all splits (80 / 10 / 10, from separate episodes)
    peds: int = 16  # synthetic: pedestrians in the area (besides the robot)
    walls: bool = True  # synthetic: the room's walls repel
    seed: int = 0  # synthetic: the simulator's seed
    sim: str = "social"  # synthetic: the simulator preset (simulator.PRESETS: social, robot, robot-ttc)
    protocol: str = protocols.DEFAULT_PROTOCOL  # jrdb/jta: "dpt" (ours) or "social-transmotion" (the paper's)

    def __post_init__(self) -> None:
        if self.stride < 1 or self.max_neighbours < 0 or self.n < 10 or self.peds < 1 or not self.radius >= 0:
            raise DataError(f"bad data options in {self}: stride >= 1, max_neighbours >= 0, radius >= 0, n >= 10, "
                            "peds >= 1")
        if self.sim not in PRESETS:
            raise DataError(f"synthetic sim={self.sim!r} is no simulator preset; choose one of {sorted(PRESETS)}")
        rule = protocols.protocol(self.protocol)
        if self.protocol != protocols.DEFAULT_PROTOCOL and self.kind not in ndjson.FORMATS:
            raise DataError(f"--protocol {self.protocol} reproduces Social-Transmotion's JRDB / JTA loader; "
                            f"{self.kind} data has only the default protocol ({protocols.DEFAULT_PROTOCOL})")
        if rule.per_scene and self.max_neighbours != MAX_NEIGHBOURS:
            raise DataError(f"--protocol {self.protocol} keeps every neighbour (no cap), as Social-Transmotion "
                            "does: drop --max-neighbours, or use --protocol dpt")

    @property
    def rotates(self) -> bool:
        """Whether training samples get the random-rotation augmentation: JRDB and the others always, JTA
        unless the protocol says no (Social-Transmotion's JTA pipeline does not rotate)."""
        return self.kind != "jta" or protocols.protocol(self.protocol).rotate_jta

    @property
    def agent_slots(self) -> int:
        """Agent slots a model needs for these data: 1 + max_neighbours, or the protocol's (uncapped)."""
        return protocols.protocol(self.protocol).agent_slots or 1 + self.max_neighbours

    @property
    def cues(self) -> tuple[str, ...]:
        """The optional modalities this data provides (the model config's ``cues``)."""
        return ndjson.format_cues(self.kind) if self.kind in ndjson.FORMATS else ()

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, raw: dict[str, Any]) -> DataSpec:
        """The spec of :meth:`to_dict` (unknown keys are ignored); DataError on a wrong kind or field type."""
        if not isinstance(raw, dict) or raw.get("kind") not in KINDS:
            kind = raw.get("kind") if isinstance(raw, dict) else raw
            raise DataError(f"data kind {kind!r} is none of {KINDS}")
        values = {f.name: raw[f.name] for f in fields(cls) if f.name in raw}
        for f in fields(cls):
            if f.name in values and f.default is not MISSING and not _fits(values[f.name], f.default):
                raise DataError(f"data field {f.name!r} is {values[f.name]!r}, expected a value like {f.default!r}")
        return cls(**values)

    def describe(self) -> str:
        if self.kind == "synthetic":
            sim = f",sim={self.sim}" if self.sim != "social" else ""
            return f"synthetic:n={self.n},peds={self.peds},walls={int(self.walls)},seed={self.seed}{sim}"
        fold = f" fold={self.fold}" if self.fold else ""
        protocol = f" protocol={self.protocol}" if self.protocol != protocols.DEFAULT_PROTOCOL else ""
        return f"{self.kind}:{self.path}{fold}{protocol}"


def _fits(value: Any, default: Any) -> bool:
    """Whether ``value`` has the JSON type of a field whose default is ``default``."""
    if default is None:
        return value is None or isinstance(value, str)
    if isinstance(default, bool) or isinstance(value, bool):
        return isinstance(value, bool) and isinstance(default, bool)
    if isinstance(default, float):
        return isinstance(value, (int, float))
    return isinstance(value, type(default))


def parse_data_spec(text: str, **options: Any) -> DataSpec:
    """``synthetic``, ``synthetic:N``, ``synthetic:n=N,peds=P,walls=0|1,seed=S``, ``eth_ucy:PATH``,
    ``jrdb:PATH`` or ``jta:PATH``; ``options`` set the other :class:`DataSpec` fields."""
    kind, _, rest = text.partition(":")
    if kind not in KINDS:
        raise DataError(f"unknown data spec {text!r}; expected one of synthetic[:N], eth_ucy:PATH, jrdb:PATH, jta:PATH")
    values: dict[str, Any] = {k: v for k, v in options.items() if v is not None}
    if kind == "synthetic":
        values |= _synthetic_options(rest)
    else:
        if not rest:
            raise DataError(f"data spec {text!r} needs a path: {kind}:PATH")
        path = Path(rest).expanduser()
        if not path.is_dir():
            found = "is a file, not a folder" if path.exists() else "not found"
            raise DataError(f"{kind} data folder {path} {found} (from --data {text!r})")
        values["path"] = str(path.resolve())
    if kind == "eth_ucy" and not values.get("fold"):
        raise DataError(f"eth_ucy data needs a held-out fold: --fold one of {sorted(eth_ucy.FOLDS)}")
    return DataSpec(kind=kind, **values)


def _synthetic_options(rest: str) -> dict[str, Any]:
    if not rest:
        return {}
    if rest.isdigit():
        return {"n": int(rest)}
    out: dict[str, Any] = {}
    for item in rest.split(","):
        key, eq, value = item.partition("=")
        if not eq or key not in SYNTHETIC_OPTIONS:
            raise DataError(f"bad synthetic option {item!r}; known: {sorted(SYNTHETIC_OPTIONS)} as key=value")
        try:
            out[key] = SYNTHETIC_OPTIONS[key](value)
        except ValueError as exc:
            raise DataError(f"synthetic option {key}={value!r} is not an integer") from exc
    if out.get("sim", "social") not in PRESETS:
        raise DataError(f"synthetic option sim={out['sim']!r}: choose one of {sorted(PRESETS)}")
    if "walls" in out:
        out["walls"] = bool(out["walls"])
    return out


def default_cache_dir() -> Path:
    """``$MERGEKIT_DPT_CACHE`` or ``~/.cache/mergekit_dpt/motion`` (the CLI's default)."""
    env = os.environ.get("MERGEKIT_DPT_CACHE")
    return Path(env) if env else Path.home() / ".cache" / "mergekit_dpt" / "motion"


def load_splits(spec: DataSpec, cache_dir: Path | None = None) -> dict[str, MotionSamples]:
    """The train, val and test samples of ``spec``, read from or written to ``cache_dir`` if given."""
    if cache_dir is None:
        built = _build(spec)
        _warn_left_out(spec, built)
        return built
    key = _cache_key(spec)
    paths = {s: Path(cache_dir) / f"{spec.kind}-{key}-{s}.npz" for s in SPLITS}
    splits = _read_cache(paths)
    if splits is None:
        splits = _build(spec)
        _write_cache(splits, paths, Path(cache_dir))
    _warn_left_out(spec, splits)
    return splits


LEFT_OUT = {  # MotionSamples.notes key -> what it counts
    "short_scenes": "scene(s) with fewer than 21 frames of their primary",
    "tail_frames": "frame(s) after the last whole 21-frame window of longer scenes",
    "gap_windows": "window(s) with a gap in their primary's frames",
    "no_origin": "sample(s) whose primary has no position at the last observed step (the origin)",
}


def _warn_left_out(spec: DataSpec, splits: dict[str, MotionSamples]) -> None:
    """One warning per split that left something out of its samples."""
    for name, samples in splits.items():
        notes = samples.notes
        parts = [f"{notes[k]} {what}" for k, what in LEFT_OUT.items() if notes.get(k)]
        if notes.get("short_scenes"):
            parts[0] += f" ({notes.get('short_scene_frames', 0)} frames)"
        if parts:
            warnings.warn(f"{spec.describe()} {name} split: {len(samples)} sample(s); left out " + "; ".join(parts),
                          stacklevel=3)


def _read_cache(paths: dict[str, Path]) -> dict[str, MotionSamples] | None:
    """The cached splits, or None if an entry is missing or unreadable (it is then rebuilt)."""
    try:
        return {s: MotionSamples.load(p) for s, p in paths.items()}
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile):
        return None


def _write_cache(splits: dict[str, MotionSamples], paths: dict[str, Path], cache_dir: Path) -> None:
    """Each split to its cache file through a temp file beside it; OutputError if the folder is unwritable."""
    tmp = None
    try:
        cache_dir.mkdir(parents=True, exist_ok=True)
        for s, p in paths.items():
            tmp = p.with_name(p.name + f".{os.getpid()}.tmp.npz")
            splits[s].save(tmp)
            tmp.replace(p)
    except OSError as exc:
        if tmp is not None:
            tmp.unlink(missing_ok=True)
        raise OutputError(f"cannot write the sample cache in {cache_dir} ({exc.strerror or exc}); pass "
                          "--cache-dir with a writable folder, or --no-cache") from None


def sim_config(spec: DataSpec) -> CrowdSimConfig:
    """The simulator settings of a synthetic spec: its preset with its pedestrian count and walls."""
    return sim_preset(spec.sim, n_pedestrians=spec.peds, walls=spec.walls)


def _build(spec: DataSpec) -> dict[str, MotionSamples]:
    if spec.kind == "synthetic":
        cfg = sim_config(spec)
        sizes = {"train": spec.n - 2 * (spec.n // 10), "val": spec.n // 10, "test": spec.n // 10}
        return {
            s: simulate_samples(sizes[s], _split_seed(spec.seed, i), cfg, spec.radius, spec.max_neighbours)
            for i, s in enumerate(SPLITS)
        }
    root = Path(spec.path or "")
    if spec.kind == "eth_ucy":
        sources = eth_ucy.fold_sources(root, spec.fold or "", spec.eth_source)
        out = {
            s: eth_ucy.load_split(sources[s], stride=1 if s == "test" else spec.stride, radius=spec.radius,
                                  max_neighbours=spec.max_neighbours)
            for s in SPLITS
        }
    else:
        out = {s: ndjson.load_split(root, s, spec.kind, spec.radius, spec.max_neighbours, spec.protocol)
               for s in SPLITS}
        out["train"] = out["train"].subset(np.arange(0, len(out["train"]), spec.stride))
    for s, samples in out.items():
        if len(samples) == 0:  # every file gives samples at stride 1: only a larger stride leaves none
            raise DataError(f"{spec.describe()}: the {s} split has no samples at stride {spec.stride}; "
                            "use a smaller --stride")
    return out


def _split_seed(seed: int, split: int) -> int:
    return int(np.random.SeedSequence([seed, split]).generate_state(1)[0])


def _cache_key(spec: DataSpec) -> str:
    record: dict[str, Any] = {"spec": spec.to_dict(), "version": BUILDER_VERSION, "files": []}
    if spec.path:
        for f in sorted(Path(spec.path).rglob("*")):
            if f.is_file() and f.suffix in (".txt", ".ndjson"):
                record["files"].append([str(f.relative_to(spec.path)), _file_digest(f)])
    return hashlib.sha256(json.dumps(record, sort_keys=True).encode()).hexdigest()[:16]


def _file_digest(path: Path, chunk: int = 1 << 16) -> str:
    """Size, modification time and the first and last 64 KiB: cheap even for large ndjson files."""
    st = path.stat()
    h = hashlib.sha256(f"{st.st_size}:{st.st_mtime_ns}".encode())
    with open(path, "rb") as fh:
        h.update(fh.read(chunk))
        if st.st_size > chunk:
            fh.seek(max(st.st_size - chunk, chunk))
            h.update(fh.read(chunk))
    return h.hexdigest()


@dataclass(frozen=True)
class Loaders:
    train: MotionLoader
    val: MotionLoader
    test: MotionLoader


def build_loaders(
    spec: DataSpec,
    batch_size: int = 64,
    *,
    seed: int = 0,
    cache_dir: Path | None = None,
    rotate: bool = True,
    device: str = "cpu",
) -> Loaders:
    """Loaders of a spec's splits: train shuffled (and rotated, if ``rotate`` and ``spec.rotates``) from
    ``seed``; val and test in order."""
    splits = load_splits(spec, cache_dir)
    return Loaders(
        MotionLoader(splits["train"], batch_size, shuffle=True, rotate=rotate and spec.rotates, seed=seed,
                     device=device),
        MotionLoader(splits["val"], batch_size, device=device),
        MotionLoader(splits["test"], batch_size, device=device),
    )
