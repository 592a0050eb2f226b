"""What the D455 backend says when pyrealsense2 cannot be imported: no camera, no SDK needed."""

from __future__ import annotations

import builtins

import pytest

from hardware.realsense.d455 import CameraUnavailable, D455Camera, D455Config

LIBUSB = "libusb-1.0.so.0: cannot open shared object file: No such file or directory"


@pytest.mark.parametrize(
    ("error", "says"),
    [
        (LIBUSB, r"installed but cannot load libusb-1\.0\.so\.0 .*apt-get install libusb-1\.0-0"),
        ("No module named 'pyrealsense2'", r"pyrealsense2 is not installed: pip install -e '\.\[robot\]'"),
    ],
)
def test_a_missing_library_is_named_and_so_is_a_missing_wheel(monkeypatch, tmp_path, error, says):
    real_import = builtins.__import__

    def failing(name, *args, **kwargs):
        if name == "pyrealsense2":
            raise ImportError(error)
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", failing)
    camera = D455Camera(D455Config(serial="123", extrinsics=tmp_path / "extrinsics.yaml"))
    with pytest.raises(CameraUnavailable, match=says):
        camera.connect()
