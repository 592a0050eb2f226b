"""The scene cache gives back exactly the scene the generator draws, and nothing else."""

import json
import math

import numpy as np
import pytest

import edge_runtime.shield as shield_pkg
from edge_runtime import robots
from edge_runtime.bench import scenes
from edge_runtime.bench.scene_cache import SceneCache, cache_dir, from_document, to_document
from edge_runtime.bench.scenes import Scene, make_scene


def _same(a: Scene, b: Scene) -> None:
    for name in ("q_start", "q_goal", "sweep", "outward"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name  # bit for bit
    for name in ("seed", "scene_id", "kind", "placement", "guard", "clear", "clearance", "still_clearance"):
        assert getattr(a, name) == getattr(b, name), name
    assert a.spec == b.spec


@pytest.fixture(scope="module")
def two_hazard_scene() -> Scene:
    return make_scene(3, 1, hazards=2)  # a still hazard too: the spec's nested part


def test_a_scene_round_trips_exactly_through_its_document(two_hazard_scene):
    doc = json.loads(json.dumps(to_document(two_hazard_scene)))
    _same(from_document(doc, Scene), two_hazard_scene)
    assert two_hazard_scene.spec.still and math.isfinite(two_hazard_scene.still_clearance)


def test_hits_misses_and_a_damaged_file(tmp_path, two_hazard_scene):
    cache = SceneCache(Scene, tmp_path, key="abc")
    assert cache.get(3, 1, 2) is None  # nothing written yet
    assert cache.put(two_hazard_scene, 2)
    _same(cache.get(3, 1, 2), two_hazard_scene)
    assert cache.get(3, 1, 1) is None and cache.get(4, 1, 2) is None  # another key is another file
    assert SceneCache(Scene, tmp_path, key="other").get(3, 1, 2) is None  # another generator
    path = cache.path(3, 1, 2)
    path.write_text(path.read_text()[:-20])  # a torn write
    assert cache.get(3, 1, 2) is None
    doc = json.loads(json.dumps({"fingerprint": "abc", "scene": to_document(two_hazard_scene)}))
    doc["scene"]["scene_id"] = 2  # a file under the wrong name
    path.write_text(json.dumps(doc))
    assert cache.get(3, 1, 2) is None
    assert not list(tmp_path.glob("*.tmp"))


def test_an_unwritable_folder_only_costs_the_draw(tmp_path, two_hazard_scene):
    blocker = tmp_path / "file"
    blocker.write_text("")
    cache = SceneCache(Scene, blocker / "scenes", key="abc")  # its parent is a file
    assert not cache.put(two_hazard_scene, 2) and cache.get(3, 1, 2) is None


def test_episodes_come_from_the_cache_once_it_holds_their_scene(tmp_path, monkeypatch):
    monkeypatch.setenv("EDGE_RUNTIME_CACHE", str(tmp_path))
    monkeypatch.setattr(scenes, "_SCENES", {})
    first = scenes.make_episode(5, 2)
    assert len(list((tmp_path / "scenes").glob("*-5-1-1.json"))) == 1
    monkeypatch.setattr(scenes, "_SCENES", {})
    monkeypatch.setattr(scenes, "make_scene", lambda *a: pytest.fail("drew a cached scene again"))
    again = scenes.make_episode(5, 2)
    _same(again.scene, first.scene)
    assert np.array_equal(again.q_start, first.q_start) and again.approach == first.approach


def test_the_cache_can_be_turned_off(monkeypatch):
    monkeypatch.setenv("EDGE_RUNTIME_CACHE", "off")
    assert cache_dir() is None
    monkeypatch.delenv("EDGE_RUNTIME_CACHE")
    monkeypatch.setenv("XDG_CACHE_HOME", "/x")
    assert str(cache_dir()) == "/x/edge-runtime/scenes"


def test_the_fingerprint_follows_the_generators_sources(tmp_path, monkeypatch):
    from edge_runtime.bench import scene_cache

    source = tmp_path / "gen" / "scenes.py"
    source.parent.mkdir()
    source.write_text("A = 1\n")
    monkeypatch.setattr(scene_cache, "_SOURCES", (source.parent,))
    before = scene_cache.fingerprint.__wrapped__()
    assert scene_cache.fingerprint.__wrapped__() == before  # the same files, the same key
    source.write_text("A = 2\n")
    assert scene_cache.fingerprint.__wrapped__() != before
    monkeypatch.undo()
    read = {str(p) for root in scene_cache._SOURCES for p in scene_cache._files(root)}
    assert scenes.__file__ in read
    # the guards' geometry too: the shield package and the robot builder, wherever they live
    assert shield_pkg.__file__ in read and robots.__file__ in read
    monkeypatch.setattr(scene_cache, "_SOURCES", (tmp_path / "moved.py",))
    with pytest.raises(FileNotFoundError, match=r"moved\.py"):
        scene_cache.fingerprint.__wrapped__()
