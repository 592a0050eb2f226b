"""pi0.5: lerobot's names and shapes, OpenVINO vs PyTorch, masked-slot invariance, the runtime."""

from __future__ import annotations

import io
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from edge_runtime.robots import so101

torch = pytest.importorskip("torch")
ov = pytest.importorskip("openvino")

from edge_runtime.policy.pi05 import checkpoint as ckpt  # noqa: E402
from edge_runtime.policy.pi05.config import NAMED_SPECS, ServingShape  # noqa: E402
from edge_runtime.policy.pi05.export import export, random_model  # noqa: E402
from edge_runtime.policy.pi05.model import Pi05Model  # noqa: E402
from edge_runtime.policy.pi05.prompt import PromptTooLong, discretize_state, format_prompt  # noqa: E402
from edge_runtime.policy.pi05.runtime import Pi05Observation, Pi05Runtime, Pi05RuntimeError  # noqa: E402

pytestmark = pytest.mark.slow  # minutes of export, install or real-time runs

ROOT = Path(__file__).resolve().parents[1]
FIXTURE = ROOT / "tests" / "fixtures" / "pi05_lerobot_params.json"
TINY = NAMED_SPECS["tiny"]


def _inputs(shape: ServingShape, real_cameras: int = 2, used_tokens: int = 11, seed: int = 0):
    rng = np.random.default_rng(seed)
    s = TINY.vision.image_size
    images = np.full((shape.cameras, 3, s, s), -1.0, np.float32)
    images[:real_cameras] = rng.uniform(-1, 1, (real_cameras, 3, s, s))
    tokens = np.zeros(shape.text_tokens, np.int64)
    tokens[:used_tokens] = rng.integers(1, TINY.vocab_size, used_tokens)
    noise = rng.standard_normal((TINY.chunk_size, TINY.max_action_dim)).astype(np.float32)
    return (
        images,
        np.arange(shape.cameras) < real_cameras,
        tokens,
        np.arange(shape.text_tokens) < used_tokens,
        noise,
    )


def _torch_actions(model, images, image_mask, tokens, token_mask, noise, steps=10):
    t = torch.from_numpy
    return model.sample_actions(
        t(images)[None], t(image_mask)[None], t(tokens)[None], t(token_mask)[None], t(noise)[None], steps
    )[0].numpy()


def _rel(a, b) -> float:
    return float(np.abs(a - b).max() / np.abs(b).max())


@pytest.fixture(scope="module")
def tiny_model():
    return random_model("tiny", seed=3)


def train_tokenizer(path: Path) -> Path:
    """A small SentencePiece model trained on the fly, with PaliGemma's special ids."""
    spm = pytest.importorskip("sentencepiece")
    words = (
        "pick place the red cube blue bowl left right move arm gripper open close slowly task state action"
    )
    lines = [" ".join(np.random.default_rng(i).permutation(words.split())) for i in range(200)]
    lines += [format_prompt("pick the cube", np.random.default_rng(i).uniform(-1, 1, 6)) for i in range(200)]
    buf = io.BytesIO()
    spm.SentencePieceTrainer.train(
        sentence_iterator=iter(lines), model_writer=buf, vocab_size=120, hard_vocab_limit=False,
        pad_id=0, eos_id=1, bos_id=2, unk_id=3, model_type="unigram", minloglevel=2,
    )  # fmt: skip
    path.write_bytes(buf.getvalue())
    return path


@pytest.fixture(scope="module")
def tokenizer_file(tmp_path_factory) -> Path:
    return train_tokenizer(tmp_path_factory.mktemp("tok") / "tokenizer.model")


@pytest.fixture(scope="module")
def exports(tmp_path_factory, tiny_model, tokenizer_file) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("pi05")
    out = {}
    for name, shape, weights in (
        ("released", ServingShape(3, 40, TINY.chunk_size), "f32"),
        ("deployed", ServingShape(2, 32, TINY.chunk_size), "f32"),
        ("deployed-f16", ServingShape(2, 32, TINY.chunk_size), "f16"),
        ("deployed-int8", ServingShape(2, 32, TINY.chunk_size), "int8"),
    ):
        export(tiny_model, root / name, shape, weights, {"random_config": "tiny", "seed": 3}, tokenizer_file)
        out[name] = root / name
    return out


def test_parameter_names_and_shapes_match_lerobots_pi05():
    """Full size, on the meta device: every name lerobot's PI05Pytorch has, with its shape."""
    fixture = json.loads(FIXTURE.read_text())
    with torch.device("meta"):
        ours = {k: list(v.shape) for k, v in Pi05Model(NAMED_SPECS["pi05"]).state_dict().items()}
    theirs = {k: v for k, v in fixture["parameters"].items() if k not in ckpt.UNUSED_KEYS}
    assert sorted(set(theirs) - set(ours)) == [] and sorted(set(ours) - set(theirs)) == []
    assert {k: v for k, v in ours.items() if theirs[k] != v} == {}
    assert sum(np.prod(v) for v in ours.values()) > 3.2e9  # PaliGemma 3B + the 300M expert


def _lerobot_python() -> str | None:
    candidate = os.environ.get("EDGE_RUNTIME_LEROBOT_PYTHON") or str(
        ROOT / ".venv-lerobot" / "bin" / "python"
    )
    return candidate if Path(candidate).is_file() else None


@pytest.mark.skipif(
    _lerobot_python() is None, reason="no lerobot>=0.6 environment (.venv-lerobot; see README)"
)
def test_actions_match_lerobots_own_pi05_on_shared_random_weights():
    done = subprocess.run(
        [_lerobot_python(), str(ROOT / "scripts" / "lerobot_pi05_reference.py"), "--parity"],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    result = json.loads(done.stdout.strip().splitlines()[-1])
    assert result["reference_abs_max"] > 0.1  # a non-degenerate chunk
    assert result["max_rel_diff"] < 1e-5, result


def test_openvino_f32_matches_pytorch(tiny_model, exports):
    rt = Pi05Runtime(exports["released"], precision="f32")
    inputs = _inputs(rt.shape)
    got = rt.sample(*inputs, steps=10)
    expected = _torch_actions(tiny_model, *inputs, steps=10)
    assert _rel(got.actions, expected) < 1e-4
    t = got.timing
    assert t.steps == 10 and min(t.encode_ms, t.cache_ms, t.loop_ms) > 0
    assert t.call_ms >= t.encode_ms + t.cache_ms + t.loop_ms - 1e-6


def test_dropping_the_masked_camera_and_trimming_padding_leave_actions_unchanged(tiny_model, exports):
    released = Pi05Runtime(exports["released"], precision="f32")
    deployed = Pi05Runtime(exports["deployed"], precision="f32")
    a = released.sample(*_inputs(released.shape), steps=5).actions
    b = deployed.sample(*_inputs(deployed.shape), steps=5).actions
    assert _rel(b, a) < 1e-5
    # ... and the masked slot's content does not matter either (it is never attended).
    images, im, tok, tm, noise = _inputs(released.shape)
    images[2] = np.random.default_rng(9).uniform(-1, 1, images[2].shape)
    assert _rel(released.sample(images, im, tok, tm, noise, steps=5).actions, a) < 1e-5
    # A real camera and a real token do matter.
    images, im, tok, tm, noise = _inputs(released.shape)
    tok[0] = (tok[0] + 1) % TINY.vocab_size
    assert _rel(released.sample(images, im, tok, tm, noise, steps=5).actions, a) > 1e-4


def test_five_steps_differ_from_ten_and_the_difference_is_measured(exports):
    rt = Pi05Runtime(exports["deployed"], precision="f32")
    inputs = _inputs(rt.shape)
    a5, a10 = rt.sample(*inputs, steps=5), rt.sample(*inputs, steps=10)
    assert _rel(a5.actions, a10.actions) > 1e-4
    assert (a5.timing.steps, a10.timing.steps) == (5, 10)


def test_int8_weights_are_about_half_of_f16_and_actions_stay_close(exports):
    f32 = Pi05Runtime(exports["deployed"], precision="f32")
    f16 = Pi05Runtime(exports["deployed-f16"], precision="f32")
    int8 = Pi05Runtime(exports["deployed-int8"], precision="f32")
    assert f16.weight_bytes < 0.6 * f32.weight_bytes
    assert int8.weight_bytes < 0.75 * f16.weight_bytes  # the tiny model's norms and biases stay f32
    inputs = _inputs(f32.shape)
    ref = f32.sample(*inputs).actions
    assert _rel(f16.sample(*inputs).actions, ref) < 1e-2
    assert _rel(int8.sample(*inputs).actions, ref) < 0.1


def test_runtime_from_an_observation_with_prompt_and_images(exports):
    rt = Pi05Runtime(exports["released"], precision="f32")
    rgb = np.random.default_rng(0).integers(0, 255, (48, 64, 3), dtype=np.uint8)
    obs = Pi05Observation([rgb, rgb], np.zeros(6), "pick the red cube", noise=None)
    chunk = rt(obs)
    assert chunk.actions.shape == (TINY.chunk_size, TINY.max_action_dim) and np.all(
        np.isfinite(chunk.actions)
    )
    images, image_mask, tokens, token_mask = rt.prepare(obs)
    assert image_mask.tolist() == [True, True, False] and np.all(images[2] == -1.0)
    assert tokens[0] == 2 and token_mask.sum() > 5 and not token_mask[-1]
    with pytest.raises(PromptTooLong, match="text budget is 40"):
        rt(Pi05Observation([rgb], np.zeros(6), "pick " * 40))
    with pytest.raises(ValueError, match=r"1\.\.3"):
        rt(Pi05Observation([rgb] * 4, np.zeros(6), "pick"))


def test_state_is_discretized_into_256_bins():
    bins = discretize_state(np.array([-1.0, -0.999, 0.0, 0.999, 1.0, 5.0]))
    assert bins.tolist() == [0, 0, 128, 255, 255, 255]
    assert format_prompt("pick_cube\n", np.array([0.0])) == "Task: pick cube, State: 128;\nAction: "


def test_runtime_errors_name_what_is_missing(tmp_path, exports):
    with pytest.raises(Pi05RuntimeError, match="no such export directory"):
        Pi05Runtime(tmp_path / "nope")
    with pytest.raises(Pi05RuntimeError, match=r"manifest\.json: missing"):
        Pi05Runtime(tmp_path)
    with pytest.raises(Pi05RuntimeError, match=r"'NPU' is not available.*CPU"):
        Pi05Runtime(exports["deployed"], device="NPU")
    broken = tmp_path / "broken"
    broken.mkdir()
    for f in exports["deployed"].iterdir():
        (broken / f.name).write_bytes(f.read_bytes())
    (broken / "denoise.bin").write_bytes(b"\0" * 10)
    with pytest.raises(Pi05RuntimeError, match=r"denoise\.bin: size differs"):
        Pi05Runtime(broken)
    manifest = json.loads((broken / "manifest.json").read_text())
    manifest["version"] = 99
    (broken / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(Pi05RuntimeError, match="format/version"):
        Pi05Runtime(broken)


def _write_checkpoint(model, directory: Path, prefix: str = "model.") -> None:
    from safetensors.torch import save_file

    directory.mkdir(parents=True, exist_ok=True)
    state = {prefix + k: v.contiguous() for k, v in model.state_dict().items()}
    state[prefix + ckpt.UNUSED_KEYS[0]] = torch.zeros(4, 4)
    save_file(state, str(directory / "model.safetensors"))


def test_checkpoint_loads_strictly_and_mismatches_are_listed(tmp_path, tiny_model):
    _write_checkpoint(tiny_model, tmp_path / "ok")
    from safetensors.torch import load_file

    model = Pi05Model(TINY)
    ckpt.load_state(model, load_file(str(tmp_path / "ok" / "model.safetensors")), "ok")
    for (name, a), b in zip(model.state_dict().items(), tiny_model.state_dict().values(), strict=True):
        assert torch.equal(a, b), name
    state = dict(tiny_model.state_dict())
    del state["action_in_proj.weight"]
    state["paligemma_with_expert.extra.weight"] = torch.zeros(1)
    state["action_out_proj.bias"] = torch.zeros(3)
    with pytest.raises(ckpt.CheckpointError) as err:
        ckpt.load_state(Pi05Model(TINY), state, "bad.safetensors")
    text = str(err.value)
    assert (
        "1 missing: action_in_proj.weight" in text
        and "1 unexpected: paligemma_with_expert.extra.weight" in text
    )
    assert "shape of action_out_proj.bias: checkpoint (3,)" in text
    with pytest.raises(ckpt.CheckpointError, match=r"no config\.json"):
        ckpt.load_checkpoint(tmp_path / "ok")
    (tmp_path / "ok" / "config.json").write_text(json.dumps({"type": "pi0"}))
    with pytest.raises(ckpt.CheckpointError, match="'type' is 'pi0'"):
        ckpt.load_checkpoint(tmp_path / "ok")


def _cli(*args: str, env: dict | None = None) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", *args], capture_output=True, text=True, cwd=ROOT, env=env, timeout=600
    )


def test_export_cli_random_config_writes_a_manifest(tmp_path):
    out = tmp_path / "exp"
    args = "--random-config tiny --serving released --text-tokens 20 --weights f16 --out"
    done = _cli("edge_runtime.app.cli", "export", "pi05", *args.split(), str(out))
    assert done.returncode == 0, done.stderr
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["shape"] == {"cameras": 3, "text_tokens": 20, "chunk_size": TINY.chunk_size}
    assert manifest["prefix_len"] == 3 * TINY.vision.patches + 20 and manifest["weights"] == "f16"
    assert manifest["graphs"]["cache"]["inputs"]["prefix"] == [1, manifest["prefix_len"], TINY.vlm.width]
    # the progress bar, on stderr even when piped: every stage of the three graphs, the last one named
    assert "export pi05: 100%" in done.stderr and "6/6" in done.stderr and "denoise: saved" in done.stderr
    bad = _cli("edge_runtime.app.cli", "export", "pi05", "--random-config", "huge", "--out", str(out))
    assert bad.returncode == 2 and "unknown random config 'huge'" in bad.stderr


def test_profile_policy_configs_reports_breakdown_speedup_and_memory(tmp_path):
    env = {**os.environ, "EDGE_RUNTIME_CACHE": str(tmp_path)}
    args = "--workload policy --policy-config released,deployed --policy-arch tiny --policy-calls 4"
    args += " --json --no-files"
    done = _cli("profiling.profile", *args.split(), env=env)
    assert done.returncode == 0, done.stderr[-3000:]
    r = json.loads(done.stdout)
    assert set(r["configs"]) == {"released", "deployed"} and r["speedup"] > 0
    for c in r["configs"].values():
        assert all(c[k]["p99_ms"] >= c[k]["p50_ms"] > 0 for k in ("call", "encode", "cache", "loop"))
        assert c["weights_bytes"] > 0 and c["kv_cache_bytes"] > 0
    assert r["configs"]["released"]["prefix_len"] == 3 * TINY.vision.patches + 200
    assert r["configs"]["deployed"]["kv_cache_bytes"] < r["configs"]["released"]["kv_cache_bytes"]
    assert r["prefix_trimming"]["rel_diff_deployed_vs_released_same_steps"] < 1e-5
    assert r["flow_steps"]["rel_diff_5_vs_10"] > 1e-4
    assert r["weights"]["int8"]["bytes"] < r["weights"]["f16"]["bytes"] < r["weights"]["f32"]["bytes"]
    assert r["peak_rss_mib"] > 0


def test_run_drives_the_sim_arm_with_pi05(tmp_path, exports, capsys):
    from edge_runtime.app.cli import main

    dmap = tmp_path / "pi05.yaml"
    dmap.write_text(
        "workloads:\n"
        f"  policy: {{device: CPU, cadence: chunk, options: {{kind: pi05, export: {exports['released']}, "
        "task: pick the red cube, steps: 3}}\n"
        "  barrier: {device: CPU, cadence: step}\n  flow: {device: CPU, cadence: stride 5}\n"
    )
    code = main(
        [
            "run",
            "--device-map",
            str(dmap),
            "--episodes",
            "1",
            "--no-realtime",
            "--no-server",
            "--log-dir",
            str(tmp_path / "logs"),
        ]
    )
    out = capsys.readouterr().out
    assert code == 0, out
    assert "pi0.5 on OpenVINO" in out and "policy_encode" in out and "policy_loop" in out
    missing = tmp_path / "missing.yaml"
    missing.write_text(dmap.read_text().replace(str(exports["released"]), str(tmp_path / "nope")))
    assert main(["run", "--device-map", str(missing), "--episodes", "1", "--no-server"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no such export directory" in err[0]


def test_the_runtime_side_never_imports_torch(exports):
    """The loop process: pi0.5 runtime, joint policy, scheduler, runner. Torch stays out of it."""
    code = (
        "import sys, numpy as np\n"
        "import edge_runtime.app.runner, edge_runtime.loop.scheduler\n"
        "from edge_runtime.policy.observation import ImageFeed, Observation\n"
        "from edge_runtime.policy.pi05.joint_policy import Pi05JointPolicy\n"
        "from edge_runtime.policy.pi05.runtime import Pi05Runtime\n"
        f"rt = Pi05Runtime({str(exports['deployed'])!r})\n"
        "img = np.zeros((48, 64, 3), np.uint8)\n"
        "p = Pi05JointPolicy(rt, 'pick', (-np.ones(5), np.ones(5)))\n"
        "cams = ImageFeed(lambda: img, lambda: [img])\n"
        "assert p(Observation(np.zeros(5), cams)).actions.shape == (10, 5)\n"
        "print('torch' in sys.modules)\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.strip() == "False"


def test_device_map_threads_and_precision_reach_openvinos_compiled_model(exports):
    """The device map's inference options, through Pi05Runtime, as OpenVINO's CPU plugin reports them."""
    from edge_runtime.device_sections import PolicyOptions

    opts = PolicyOptions(kind="pi05", threads=1, streams=1, precision="f32")
    rt = Pi05Runtime(exports["deployed"], properties=opts.openvino_properties("CPU"))
    for compiled in rt.compiled.values():
        assert int(compiled.get_property("INFERENCE_NUM_THREADS")) == 1
        assert int(compiled.get_property("NUM_STREAMS")) == 1
        assert str(compiled.get_property("INFERENCE_PRECISION_HINT")) in ("f32", "<Type: 'float32'>")


def test_one_cpu_thread_at_bf16_is_compiled_at_f32_instead():
    """OpenVINO 2026.4 faults (SIGFPE, the process dies) compiling denoise on one thread at bf16."""
    from edge_runtime.policy.pi05.runtime import single_thread_precision

    one = {"PERFORMANCE_HINT": "LATENCY", "INFERENCE_NUM_THREADS": 1}
    assert single_thread_precision("CPU", one, ["FP32", "BF16", "INT8"]) == "f32"
    assert single_thread_precision("CPU", one, ["FP32", "INT8"]) is None  # no bf16: nothing to avoid
    assert single_thread_precision("CPU", {**one, "INFERENCE_NUM_THREADS": 2}, ["BF16"]) is None
    assert single_thread_precision("CPU", {**one, "INFERENCE_PRECISION_HINT": "bf16"}, ["BF16"]) is None
    assert single_thread_precision("GPU", one, ["BF16"]) is None


def test_the_default_one_policy_thread_compiles_and_runs(exports):
    """On this CI's 2 cores the policy gets one thread (policy_threads): it must compile and run."""
    from edge_runtime.device_sections import PolicyOptions

    props = PolicyOptions(kind="pi05").openvino_properties("CPU", default_threads=1)
    rt = Pi05Runtime(exports["released"], properties=props, steps=2)
    obs = Pi05Observation([np.zeros((224, 224, 3), np.uint8)], np.zeros(5), "pick the red cube")
    assert np.all(np.isfinite(rt(obs).actions))


@pytest.fixture(scope="module")
def guided_setting(exports):
    """pi0.5 (random weights) as the joint policy, and a hazard placed on its unguided chunk. With
    no checkpoint statistics the action range stands in for them: +-1 rad here, so that random
    actions stay inside the arm's limits with room for a detour."""
    from edge_runtime.device_map import DEVICE_MAPS_DIR, load_device_map
    from edge_runtime.loop.hazard_estimate import HazardEstimate
    from edge_runtime.policy.observation import ImageFeed, Observation
    from edge_runtime.policy.pi05.joint_policy import Pi05JointPolicy
    from edge_runtime.shield import Ellipsoid
    from edge_runtime.shield.chunk_pass import ChunkPass, ChunkPassConfig

    dmap = load_device_map(DEVICE_MAPS_DIR / "sim.yaml")
    cp = ChunkPass(dmap.shield, ChunkPassConfig(enabled=True, guidance=True), so101())
    rt = Pi05Runtime(exports["deployed"], precision="f32", steps=10)
    frame = np.random.default_rng(5).integers(0, 255, (96, 128, 3), dtype=np.uint8)
    action_range = (np.full(cp.n, -1.0), np.full(cp.n, 1.0))
    policy = Pi05JointPolicy(rt, "pick the red cube", action_range)
    q0 = np.zeros(cp.n)
    observation = Observation(q0, ImageFeed(lambda: frame, lambda: [frame]))

    def call(estimate=None):
        rt._rng = np.random.default_rng(0)  # the same noise for every call
        return policy(observation, estimate=estimate)

    plain = call().actions
    far = HazardEstimate(Ellipsoid(np.array([2.0, 2.0, 0.0]), np.eye(3), np.full(3, 0.02)), np.zeros(3))
    # a 4 cm ball 3 cm above the gripper guard's centre at the chunk's middle waypoint
    pos, _, _ = cp.shield.guard_kinematics(plain[len(plain) // 2])
    centre = pos[0] + np.array([0.0, 0.0, 0.03])
    ball = HazardEstimate(Ellipsoid(centre, np.eye(3), np.full(3, 0.04)), np.zeros(3), radius=0.005)
    policy.attach_guidance(cp)
    return policy, cp, call, plain, far, ball, q0, action_range


def test_guidance_against_a_clear_hazard_leaves_the_flow_loop_as_it_is(guided_setting):
    policy, _, call, plain, far, _, _, _ = guided_setting
    chunk = call(far)
    assert np.array_equal(chunk.actions, plain)
    assert set(policy.last_guidance.statuses) == {"clear"} and chunk.timing.guide_ms > 0
    assert policy.last_guidance.flow_times == [0.6, 0.5, 0.4, 0.3]  # t = 1 - k/10 inside [0.3, 0.6]
    assert np.array_equal(call().actions, plain)  # no estimate: no guidance


def test_guided_chunk_clears_the_hazard_the_unguided_one_runs_into(guided_setting):
    policy, cp, call, plain, _, ball, q0, action_range = guided_setting
    hazard = cp.predict(ball, len(plain))
    h_plain, _, _ = cp.evaluate(plain, hazard)
    assert (h_plain - hazard.margins[:, None]).min() < -0.05  # the unguided chunk runs into it
    guided = call(ball)
    assert policy.last_guidance.statuses[0] == "corrected"
    h_guided, _, _ = cp.evaluate(guided.actions, hazard)
    slack = (h_guided - hazard.margins[:, None]).min()
    # the network's last three steps (t = 0.2, 0.1) run unguided from the corrected sample; the
    # chunk they finish must still clear the margin to within 2 mm
    assert slack > -0.002, slack
    assert np.all(guided.actions >= action_range[0] - 1e-6) and np.all(
        guided.actions <= action_range[1] + 1e-6
    )
    # minimal: within half again the chunk pass's own projection of the finished unguided chunk
    posthoc = cp.project(q0, plain, hazard, bounds=action_range)
    assert posthoc.status == "corrected"
    change, least = np.linalg.norm(guided.actions - plain), np.linalg.norm(posthoc.targets - plain)
    assert change <= 1.5 * least, (change, least)
    unguided = (h_plain - hazard.margins[:, None]).min()
    print(
        f"guidance: {guided.timing.guide_ms:.2f} ms of a {guided.timing.call_ms:.1f} ms call; "
        f"min slack {slack * 1e3:.1f} mm (unguided {unguided * 1e3:.1f} mm); "
        f"change {change:.3f} rad vs the chunk pass's {least:.3f}"
    )


def test_guidance_bench_reports_cost_and_clearance(tmp_path):
    env = {**os.environ, "EDGE_RUNTIME_CACHE": str(tmp_path / "cache")}
    done = _cli("profiling.guidance_bench", "--arch", "tiny", "--calls", "2", "--out", str(tmp_path), env=env)
    assert done.returncode == 0, done.stderr[-3000:]
    r = json.loads((tmp_path / "guidance_cpu.json").read_text())
    assert r["guided_at"] and len(r["statuses"]) == len(r["guided_at"])
    assert r["guide"]["p50_ms"] > 0 and r["guided_call"]["p50_ms"] > r["guide"]["p50_ms"]
    assert r["clearance_unguided_mm"] < 0  # the ball sits on the unguided chunk
    assert "--arch tiny --calls 2" in (tmp_path / "guidance_cpu.md").read_text()
