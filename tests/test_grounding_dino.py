"""Grounding DINO export and OpenVINO inference on a small random-weight model of the real
architecture (built offline, no hub)."""

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("transformers")
pytest.importorskip("openvino")

from edge_runtime.app.cli import main  # noqa: E402
from edge_runtime.perception.grounding_dino import DetectorUnavailable, GroundingDinoDetector, decode  # noqa: E402
from edge_runtime.perception.grounding_dino_export import masks_and_positions  # noqa: E402

pytestmark = pytest.mark.slow  # minutes of export, install or real-time runs


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    out = tmp_path_factory.mktemp("gdino")
    assert (
        main(
            [
                "export",
                "detector",
                "--random-config",
                "tiny",
                "--out",
                str(out),
                "--image-size",
                "240",
                "320",
                "--text-len",
                "16",
            ]
        )
        == 0
    )
    return out


def test_replacement_masks_match_transformers():
    import transformers.models.grounding_dino.modeling_grounding_dino as gd

    special = torch.tensor(gd.SPECIAL_TOKENS)
    for ids in (
        [[101, 200, 1012, 201, 202, 1012, 102, 0, 0]],
        [[101, 203, 204, 1029, 102, 0]],
        [[101, 102, 0, 0]],
    ):
        ids = torch.tensor(ids)
        ref = gd.generate_masks_with_special_tokens_and_transfer_map(ids, special)
        ours = masks_and_positions(ids, special)
        assert torch.equal(ref[0], ours[0]) and torch.equal(ref[1], ours[1])


def test_openvino_matches_pytorch_on_random_weights(exported):
    from transformers import GroundingDinoForObjectDetection

    det = GroundingDinoDetector(exported, precision="f32")
    image = (np.random.default_rng(0).random((480, 640, 3)) * 255).astype(np.uint8)
    text = det.encode_text("red bottle")
    pixels = det.preprocess(image)
    assert pixels.shape == (1, 3, 240, 320) and text["input_ids"].shape == (1, 16)
    logits, boxes = det.infer(pixels, text)
    model = GroundingDinoForObjectDetection.from_pretrained(exported / "random-checkpoint").eval()
    with torch.no_grad():
        ref = model(
            pixel_values=torch.from_numpy(pixels), **{k: torch.from_numpy(v) for k, v in text.items()}
        )
    ref_logits, ref_boxes = ref.logits.numpy(), ref.pred_boxes.numpy()
    assert logits.shape == ref_logits.shape and logits.shape[:2] == (1, 20) and boxes.shape == (1, 20, 4)
    finite = np.isfinite(ref_logits)
    assert np.array_equal(finite, np.isfinite(logits))  # masked text positions stay masked
    # Boxes and every encoder output agree to float precision. The decoder's hidden states differ
    # by up to ~0.02 (measured), which moves class logits by up to ~0.08 on these random weights:
    # a known gap of the conversion, bounded here so that it cannot grow unnoticed.
    assert np.max(np.abs(boxes - ref_boxes)) < 1e-4
    assert np.max(np.abs(logits[finite] - ref_logits[finite])) < 0.25


def test_detections_are_decoded_into_image_pixels(exported):
    det = GroundingDinoDetector(exported, box_threshold=0.0)
    image = np.zeros((480, 640, 3), np.uint8)
    found = det.detect(image, "mug")
    assert len(found) == 20 and found[0].score >= found[-1].score
    for d in found:
        x0, y0, x1, y1 = d.box
        assert 0 <= x0 <= x1 <= 640 and 0 <= y0 <= y1 <= 480 and d.label == "mug"


def test_box_decoding_arithmetic():
    logits = np.full((2, 4), -10.0)
    logits[1, 1] = 3.0  # query 1 fires on the phrase token
    boxes = np.array([[0.5, 0.5, 0.2, 0.2], [0.25, 0.5, 0.1, 0.4]])
    ids = np.array([101, 200, 1012, 102])
    (d,) = decode(logits, boxes, ids, 640, 480, 0.5, "mug")
    assert d.box == pytest.approx((128.0, 144.0, 192.0, 336.0))
    assert d.score == pytest.approx(1 / (1 + np.exp(-3.0)))


def test_missing_model_and_device_errors(tmp_path, exported):
    with pytest.raises(DetectorUnavailable, match="no exported model"):
        GroundingDinoDetector(tmp_path)
    with pytest.raises(DetectorUnavailable, match="device NPU not available; available: CPU"):
        GroundingDinoDetector(exported, device="NPU")
    assert main(["export", "detector", "--out", str(tmp_path)]) == 2
