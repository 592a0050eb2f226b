"""Device maps: the shipped ones load; every malformed one names file, key and value."""

import pytest

from edge_runtime.device_map import DEVICE_MAPS_DIR, DeviceMapError, load_device_map
from edge_runtime.device_resolution import resolve

SIM = (DEVICE_MAPS_DIR / "sim.yaml").read_text()


@pytest.mark.parametrize(
    "name", ["sim.yaml", "sim-remote.yaml", "sim-lerobot.yaml", "laptop-igpu.yaml", "laptop-npu.yaml"]
)
def test_shipped_maps_load(name):
    dmap = load_device_map(DEVICE_MAPS_DIR / name)
    assert dmap.workloads["barrier"].device == "CPU" and dmap.period == pytest.approx(0.05)
    assert dmap.shield.dt == pytest.approx(0.05)


def test_flow_cadence_and_fallbacks_parse():
    dmap = load_device_map(DEVICE_MAPS_DIR / "laptop-npu.yaml")
    assert str(dmap.workloads["flow"].cadence) == "stride 5" and dmap.workloads["flow"].cadence.stride == 5
    assert dmap.workloads["policy"].fallback == ("GPU", "CPU")


def test_resolution_applies_fallbacks():
    dmap = load_device_map(DEVICE_MAPS_DIR / "laptop-npu.yaml")
    r = resolve(dmap, {"CPU": "Some CPU"})
    assert r["policy"].device == "CPU" and "fell back" in r["policy"].note
    assert r["barrier"].device == "CPU" and r["barrier"].full_name == "Some CPU"
    r = resolve(dmap, {"CPU": "c", "GPU": "Intel Arc", "NPU": "Intel NPU"})
    assert r["policy"].device == "NPU" and r["detector"].full_name == "Intel Arc"


@pytest.mark.parametrize(
    "old, new, key",
    [
        ("rate_hz: 20", "rate_hz: 0", "control.rate_hz"),
        ("backend: sim\ncamera", "backend: ur5\ncamera", "arm.backend"),
        ("device: CPU, cadence: step", "device: TPU, cadence: step", "workloads.barrier.device"),
        ("cadence: stride 5", "cadence: stride 0", "workloads.flow.cadence"),
        ("cadence: stride 5", "cadence: sometimes", "workloads.flow.cadence"),
        ("device: CPU, cadence: step", "device: CPU, cadence: chunk", "workloads.barrier.cadence"),
        ("  namer:", "  teleporter:", "workloads.teleporter"),
        ("energy: rapl-psys", "energy: smart-plug", "energy"),
        ("command_limit: 3.0", "command_limt: 3.0", "unknown key"),
        ("server:", "sever:", "sever"),
        ("port: 8000", "port: eighty", "server.port"),
    ],
)
def test_bad_maps_name_file_key_and_value(tmp_path, old, new, key):
    assert old in SIM
    bad = tmp_path / "bad.yaml"
    bad.write_text(SIM.replace(old, new, 1))
    with pytest.raises(DeviceMapError) as exc:
        load_device_map(bad)
    msg = str(exc.value)
    assert str(bad) in msg and key in msg


def test_missing_and_unparsable_files(tmp_path):
    with pytest.raises(DeviceMapError, match="not found"):
        load_device_map(tmp_path / "none.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("workloads: [")
    with pytest.raises(DeviceMapError, match="not valid YAML"):
        load_device_map(bad)
    bad.write_text(SIM.replace("backend: sim\nenergy", "backend: sim\n  resolution: 4k\nenergy"))
    with pytest.raises(DeviceMapError, match=r"camera.resolution.*unknown key"):
        load_device_map(bad)


def _rig_map(tmp_path):
    """The shipped rig map with its model directories present (they come from `export`)."""
    text = (DEVICE_MAPS_DIR / "so101-d455.yaml").read_text()
    for rel in ("exports/pi05-deployed", "exports/grounding-dino"):
        (tmp_path / rel).mkdir(parents=True)
        text = text.replace(rel, str(tmp_path / rel))
    return text


def test_real_rig_keys_are_validated(tmp_path):
    text = _rig_map(tmp_path)
    path = tmp_path / "rig.yaml"
    path.write_text(text)
    rig = load_device_map(path, check_models=False)  # the exports are listed by `run`
    assert rig.arm.max_step_deg == 4.0 and rig.camera.wrist == "/dev/video4"
    path.write_text(text.replace("max_step_deg: 4.0", "max_step_deg: -1"))
    with pytest.raises(DeviceMapError, match=r"arm.max_step_deg: -1: Input should be greater than 0"):
        load_device_map(path, check_models=False)


def test_inference_options_become_openvino_properties(tmp_path):
    from edge_runtime.device_sections import policy_threads

    path = _write(
        tmp_path,
        "workloads:\n"
        "  policy: {device: GPU, cadence: chunk, options: {threads: 3, streams: 2, precision: f16}}\n"
        "  barrier: {device: CPU, cadence: step}\n"
        "  detector: {device: CPU, cadence: reset, options: {precision: bf16}}\n"
        "  flow: {device: CPU, cadence: stride 5, options: {threads: 2}}\n",
    )
    dmap = load_device_map(path)
    gpu = dmap.policy_options.openvino_properties("GPU")
    assert gpu == {"PERFORMANCE_HINT": "LATENCY", "NUM_STREAMS": 2, "INFERENCE_PRECISION_HINT": "f16"}
    cpu = dmap.policy_options.openvino_properties("CPU")
    assert cpu["INFERENCE_NUM_THREADS"] == 3  # threads are the CPU plugin's key only
    assert dmap.detector_options.openvino_properties("CPU", default_threads=5) == {
        "PERFORMANCE_HINT": "LATENCY",
        "INFERENCE_NUM_THREADS": 5,
        "INFERENCE_PRECISION_HINT": "bf16",
    }
    assert dmap.flow_options.threads == 2
    assert policy_threads(8) == 7 and policy_threads(1) == 1


def test_the_default_map_runs_flow_on_one_opencv_thread():
    import cv2

    dmap = load_device_map(DEVICE_MAPS_DIR / "sim.yaml")
    before = cv2.getNumThreads()
    try:
        assert dmap.flow_options.apply() == 1
    finally:
        cv2.setNumThreads(before)


@pytest.mark.parametrize(
    "options, key",
    [
        ("{precision: fp8}", "workloads.policy.options.precision"),
        ("{threads: 0}", "workloads.policy.options.threads"),
        ("{streams: 100}", "workloads.policy.options.streams"),
        ("{threads: two}", "workloads.policy.options.threads"),
    ],
)
def test_bad_inference_options_name_their_key(tmp_path, options, key):
    path = _write(
        tmp_path,
        f"workloads:\n  policy: {{device: CPU, cadence: chunk, options: {options}}}\n"
        "  barrier: {device: CPU, cadence: step}\n",
    )
    with pytest.raises(DeviceMapError, match=key.replace(".", r"\.")):
        load_device_map(path)


def _write(tmp_path, text: str):
    path = tmp_path / "map.yaml"
    path.write_text(text)
    return path


def test_a_merge_key_with_an_override_keeps_yamls_meaning(tmp_path):
    """`{<<: *base, key: value}`: the key given here wins over the merged one (it is not "given twice")."""
    text = SIM.replace(
        "  barrier:  {device: CPU, cadence: step}", "  barrier:  &base {device: CPU, cadence: step}"
    )
    text = text.replace(
        "  flow:     {device: CPU, cadence: stride 5, options: {threads: 1}}",
        "  flow:     {<<: *base, cadence: stride 3, options: {threads: 1}}",
    )
    path = tmp_path / "merged.yaml"
    path.write_text(text)
    flow = load_device_map(path).workloads["flow"]
    assert flow.device == "CPU" and flow.cadence.kind == "stride" and flow.cadence.stride == 3


def test_a_tracked_hazards_remeasure_time_follows_the_flow_cadence(tmp_path):
    """The chunk pass and the planner let a tracked hazard's radius grow until its next measurement:
    the flow's longest stride, unless the map names a time of its own."""
    dmap = load_device_map(DEVICE_MAPS_DIR / "sim.yaml")
    assert dmap.chunk_pass.remeasure_s == pytest.approx(5 * 0.05)
    assert dmap.planner.remeasure_s == pytest.approx(5 * 0.05)
    faster = tmp_path / "faster.yaml"
    faster.write_text(
        SIM.replace("cadence: stride 5", "cadence: stride 2").replace("rate_hz: 20", "rate_hz: 25")
    )
    dmap = load_device_map(faster)
    assert dmap.chunk_pass.remeasure_s == pytest.approx(2 / 25) and dmap.planner.remeasure_s == pytest.approx(
        2 / 25
    )
    named = tmp_path / "named.yaml"
    named.write_text(SIM.replace("planner: {}", "planner: {remeasure_s: 0.4}"))
    dmap = load_device_map(named)
    assert dmap.planner.remeasure_s == pytest.approx(0.4) and dmap.chunk_pass.remeasure_s == pytest.approx(
        0.25
    )


def _upper_bounds(cls):
    """(field, its declared upper bound) for every bounded number field of a config dataclass."""
    import typing
    from dataclasses import fields

    import annotated_types

    hints = typing.get_type_hints(cls, include_extras=True)
    for f in fields(cls):
        hint = hints[f.name]
        for meta in getattr(hint, "__metadata__", ()):
            for c in getattr(meta, "metadata", ()):
                if isinstance(c, annotated_types.Le) and typing.get_args(hint)[0] in (int, float):
                    yield f.name, typing.get_args(hint)[0], c.le


@pytest.mark.parametrize("section", ["shield", "uncertainty", "recovery", "planner", "chunk_pass"])
def test_a_config_built_in_code_meets_the_same_bounds_as_a_device_map(section):
    """One set of bounds per field: past its declared bound a value is refused whether it comes
    from a YAML section or from code (they once disagreed: shield.margin <= 0.5 from a file,
    < 1.0 from code)."""
    from edge_runtime.loop.hazard_estimate import UncertaintyConfig
    from edge_runtime.loop.planner import PlannerConfig
    from edge_runtime.loop.recovery_config import RecoveryConfig
    from edge_runtime.shield import ShieldConfig
    from edge_runtime.shield.chunk_pass import ChunkPassConfig

    cls = {
        "shield": ShieldConfig,
        "uncertainty": UncertaintyConfig,
        "recovery": RecoveryConfig,
        "planner": PlannerConfig,
        "chunk_pass": ChunkPassConfig,
    }[section]
    bounded = list(_upper_bounds(cls))
    assert len(bounded) >= 3
    for name, kind, hi in bounded:
        over = kind(hi + 1) if kind is int else hi * 1.5 + 0.1
        with pytest.raises(ValueError, match=rf"{section}\.{name}"):
            cls(**{name: over})
        with pytest.raises(ValueError, match=rf"{section}\.{name}"):
            cls.from_dict({name: over}, where=section)
        if section == "shield" and name in ("alpha", "dt"):
            continue  # alpha * dt <= 1 spans the two fields: each bound alone breaks it
        cls(**{name: kind(hi)})  # the bound itself is allowed
