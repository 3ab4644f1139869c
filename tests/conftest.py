"""Every test runs offline (no hub, no wandb), and MuJoCo renders headless; subprocesses inherit this."""

import os

os.environ["HF_HUB_OFFLINE"] = "1"
os.environ.setdefault("WANDB_MODE", "disabled")
os.environ.setdefault("MUJOCO_GL", "egl")
