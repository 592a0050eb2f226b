"""lerobot's ACT on OpenVINO: `export` (torch and lerobot, once) and `runtime` (OpenVINO only)."""
