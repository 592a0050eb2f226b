"""Generated scenes kept on disk, so that a run's first episode does not redraw its scene.

Drawing a scene tries poses until one fits and checks it in physics from both initial states:
about 3 s of a run's first step on a 2-core machine. The result is a handful of numbers, the same
for the same (seed, scene id, hazard count) on any machine with the same code and libraries, so
it is written once as JSON and read back exactly (floats as Python writes them round-trip bit for
bit). `edge-runtime compile` warms the scenes a default run uses.

A cached scene is only used where it was drawn by the same generator: each file carries a
fingerprint of the sources and data the draw reads (the scene generator, the shield's geometry,
the simulated world, the robot description, the MJCF and its meshes) and of the numpy and MuJoCo
versions. Anything else (another fingerprint, an unreadable or malformed file) is a miss: the
scene is drawn again and the file rewritten. A cache that cannot be written (a read-only home)
only costs the draw.

Where: `$EDGE_RUNTIME_CACHE` or `$XDG_CACHE_HOME/edge-runtime` (`~/.cache/edge-runtime`), in
`scenes/`; `EDGE_RUNTIME_CACHE=off` turns it off.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import tempfile
from functools import cache
from pathlib import Path

import mujoco
import numpy as np

from hardware.descriptions import DESCRIPTIONS_DIR, so101_mjcf
from hardware.sim.scene import SceneSpec, StillHazard

CACHE_ENV = "EDGE_RUNTIME_CACHE"
FORMAT = 1
_PACKAGE = Path(__file__).resolve().parents[1]  # edge_runtime/
_HARDWARE = DESCRIPTIONS_DIR.parent
# What a scene's draw reads: its generator, the guards' geometry, the world it is checked in.
_SOURCES = (
    _PACKAGE / "bench" / "scenes.py",
    _PACKAGE / "bench" / "visibility.py",
    _PACKAGE / "robots.py",
    _PACKAGE / "shield",
    _HARDWARE / "sim",
    DESCRIPTIONS_DIR,
)
_ARRAYS = ("q_start", "q_goal", "sweep", "outward")


def cache_dir() -> Path | None:
    """The scene cache's folder, or None when it is turned off."""
    chosen = os.environ.get(CACHE_ENV)
    if chosen is not None and chosen.strip().lower() in ("off", "0", "none", ""):
        return None
    if chosen is not None:
        return Path(chosen).expanduser() / "scenes"
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "edge-runtime" / "scenes"


def _files(root: Path) -> list[Path]:
    if not root.exists():  # a moved source would silently drop out of the fingerprint
        raise FileNotFoundError(f"scene cache: {root} (a source the fingerprint reads) is gone")
    if root.is_file():
        return [root]
    return sorted(p for p in root.rglob("*") if p.is_file() and "__pycache__" not in p.parts)


@cache
def fingerprint() -> str:
    """What a scene's draw depends on, hashed: sources, data files, the MJCF's folder, versions."""
    h = hashlib.sha256(f"format {FORMAT} numpy {np.__version__} mujoco {mujoco.__version__}".encode())
    mjcf = so101_mjcf()
    for root in (*_SOURCES, mjcf.parent):
        for path in _files(root):
            h.update(str(path.relative_to(root.parent)).encode())
            h.update(path.read_bytes())
    return h.hexdigest()[:16]


def to_document(scene) -> dict:
    """A scene as JSON-ready data (lists for arrays, the spec's still hazards as mappings)."""
    doc = {f.name: getattr(scene, f.name) for f in dataclasses.fields(scene)}
    for name in _ARRAYS:
        doc[name] = np.asarray(doc[name], dtype=float).tolist()
    doc["spec"] = dataclasses.asdict(scene.spec)
    return doc


def from_document(doc: dict, scene_type: type):
    """The `scene_type` scene `to_document` wrote; KeyError, TypeError or ValueError where it is
    not one."""
    spec = dict(doc["spec"])
    spec["still"] = tuple(
        StillHazard(s["shape"], tuple(s["size"]), tuple(s["position"])) for s in spec.get("still", ())
    )
    for name in ("hazard_size", "hazard_position", "target"):
        spec[name] = tuple(spec[name])
    fields = {f.name for f in dataclasses.fields(scene_type)}
    if set(doc) != fields:
        raise ValueError(f"scene fields {sorted(set(doc) ^ fields)} do not match")
    values = dict(doc, spec=SceneSpec(**spec))
    for name in _ARRAYS:
        values[name] = np.array(doc[name], dtype=float)
    return scene_type(**values)


class SceneCache:
    """Scenes (of `scene_type`, `edge_runtime.bench.scenes.Scene`) by (seed, scene id, hazard count),
    under one fingerprint, in one folder (None: no cache)."""

    def __init__(self, scene_type: type, directory: Path | None, key: str | None = None) -> None:
        self.scene_type = scene_type
        self.directory = directory
        self._key = key

    @property
    def key(self) -> str:
        if self._key is None:
            self._key = fingerprint()
        return self._key

    def path(self, seed: int, scene_id: int, hazards: int) -> Path | None:
        if self.directory is None:
            return None
        return self.directory / f"{self.key}-{seed}-{scene_id}-{hazards}.json"

    def get(self, seed: int, scene_id: int, hazards: int):
        """The cached scene, or None (no cache, no file, another generator, a malformed file)."""
        path = self.path(seed, scene_id, hazards)
        if path is None:
            return None
        try:
            with open(path, encoding="utf-8") as f:
                doc = json.load(f)
            if doc.get("fingerprint") != self.key:
                return None
            scene = from_document(doc["scene"], self.scene_type)
        except (OSError, ValueError, KeyError, TypeError, AttributeError):
            return None
        if (scene.seed, scene.scene_id, scene.spec.n_hazards) != (seed, scene_id, hazards):
            return None
        return scene

    def put(self, scene, hazards: int) -> bool:
        """Write the scene (atomically: a killed writer leaves no half file); False if it cannot."""
        path = self.path(scene.seed, scene.scene_id, hazards)
        if path is None:
            return False
        doc = {"fingerprint": self.key, "scene": to_document(scene)}
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(prefix=".scene-", suffix=".tmp", dir=path.parent)
            try:
                with os.fdopen(fd, "w", encoding="utf-8") as f:
                    json.dump(doc, f)
                os.replace(tmp, path)
            except BaseException:
                Path(tmp).unlink(missing_ok=True)
                raise
        except OSError:
            return False
        return True
