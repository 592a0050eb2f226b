"""`edge-runtime export act`: lerobot's ACT as one OpenVINO graph (normalization included), against
lerobot's own pre-processor, model and post-processor on the same raw observation.

The export and parity tests need torch, lerobot 0.6 and OpenVINO (CI's `.venv-lerobot`); the
refusals run where OpenVINO is.
"""

import json

import numpy as np
import pytest

from edge_runtime.app.cli import main

pytest.importorskip("openvino", reason="the ACT runtime is OpenVINO's (pip install -e '.[openvino]')")


def test_an_export_folder_without_a_manifest_is_refused_by_name(tmp_path):
    from edge_runtime.policy.act.runtime import ActRuntime, ActRuntimeError

    with pytest.raises(ActRuntimeError, match=r"manifest\.json: no such file"):
        ActRuntime(tmp_path)


def test_a_checkpoint_that_is_not_act_is_one_line(tmp_path, capsys):
    (tmp_path / "config.json").write_text(json.dumps({"type": "diffusion"}))
    assert main(["export", "act", "--checkpoint", str(tmp_path), "--out", str(tmp_path / "out")]) == 2
    assert "type 'diffusion', not 'act'" in capsys.readouterr().err


def _lerobot_chunk(checkpoint, state, image):
    import torch
    from lerobot.policies.act.modeling_act import ACTPolicy
    from lerobot.policies.factory import make_pre_post_processors

    policy = ACTPolicy.from_pretrained(str(checkpoint)).eval()
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(checkpoint))
    obs = {"observation.state": torch.from_numpy(state), "observation.images.front": torch.from_numpy(image)}
    with torch.no_grad():
        return post(policy.predict_action_chunk(pre(obs)))[0].numpy()


@pytest.mark.slow
def test_the_exported_act_gives_lerobot_s_chunk(tmp_path, tiny_act, capsys):
    """f32 weights at f32 inference: within 1e-4 of lerobot's chunk (random weights of the real
    architecture, a ResNet-18 backbone); f16 and int8 weights within what their rounding allows."""
    from edge_runtime.policy.act.runtime import ActRuntime

    rng = np.random.default_rng(7)
    cases = [
        (rng.normal(0, 30, 6).astype(np.float32), rng.random((3, 96, 128)).astype(np.float32))
        for _ in range(3)
    ]
    references = [_lerobot_chunk(tiny_act, s, i) for s, i in cases]
    worst = {}
    for weights in ("f32", "f16", "int8"):
        out = tmp_path / weights
        assert (
            main(["export", "act", "--checkpoint", str(tiny_act), "--out", str(out), "--weights", weights])
            == 0
        )
        assert (
            f"wrote {out}: act.xml, 20 actions a chunk, images 3x96x128, {weights} weights"
            in capsys.readouterr().out
        )
        rt = ActRuntime(out, "CPU", {"INFERENCE_PRECISION_HINT": "f32"})
        assert rt.chunk_size == 20 and rt.manifest["precision"] == weights
        worst[weights] = max(
            float(np.abs(rt.infer(s[None], i[None]) - ref).max())
            for (s, i), ref in zip(cases, references, strict=True)
        )
    scale = float(np.abs(np.stack(references)).max())
    assert worst["f32"] <= 1e-4, worst
    assert worst["f16"] <= 1e-2 * scale and worst["int8"] <= 0.1 * scale, (worst, scale)
    assert worst["f32"] < worst["f16"]  # the rounding is what the other exports pay
    # The runtime's own path from a uint8 camera frame: resized to the export's input, scaled to [0, 1].
    frame = (rng.random((480, 640, 3)) * 255).astype(np.uint8)
    chunk = ActRuntime(tmp_path / "f32", "CPU", {"INFERENCE_PRECISION_HINT": "f32"}).predict(
        cases[0][0], [frame]
    )
    assert chunk.shape == (20, 6) and np.all(np.isfinite(chunk))
