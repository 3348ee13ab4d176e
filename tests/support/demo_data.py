"""Tiny demonstration files for the data in/out tests (csp_core.formats, csp-data)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from csp_core.dataset import DatasetWriter

ENV_ARGS = {
    "env_name": "csp_sim/reach",
    "type": "csp_sim",
    "robot": "panda",
    "control_hz": 20,
    "env_kwargs": {"task": "reach", "cameras": ["agentview"], "image_size": 32},
    "action_layout": {"dims": ["vx", "vy", "vz", "wx", "wy", "wz", "gripper"]},
}


def smooth_frames(t: int, size: int = 32, phase: float = 0.0) -> np.ndarray:
    """Camera-like frames (smooth gradients that move), so codec loss is small and stable."""
    y, x = np.mgrid[0:size, 0:size].astype(np.float64)
    frames = [
        np.stack(
            [
                128 + 90 * np.sin(x / 6 + i / 4 + phase),
                128 + 90 * np.cos(y / 7 + i / 5),
                np.full_like(x, 60 + 4 * i % 120),
            ],
            axis=-1,
        )
        for i in range(t)
    ]
    return np.clip(np.stack(frames), 0, 255).astype(np.uint8)


def write_hdf5(
    path: str | Path,
    *,
    episodes: int = 3,
    t: int = 12,
    size: int = 32,
    cameras: tuple[str, ...] = ("agentview",),
    instruction: str = "move the gripper to the red marker",
    client_group: bool = False,
    seed: int = 0,
) -> Path:
    """A file in the layout ``csp-sim record`` writes (float64 actions and states, float32
    and float64 observations, images, per-demo seed and noise attrs)."""
    rng = np.random.default_rng(seed)
    with DatasetWriter(
        path,
        env_args=ENV_ARGS,
        problem_info={"language_instruction": instruction, "task": "reach"},
        attrs={"noise": "low", "seed": seed, "generator": "tests"},
    ) as w:
        for e in range(episodes):
            n = t + e
            obs = {
                "robot0_eef_pos": rng.normal(size=(n, 3)).astype(np.float32),
                "robot0_gripper_qpos": rng.normal(size=(n, 2)),
                "object": rng.normal(size=(n, 10)).astype(np.float32),
            }
            for c, cam in enumerate(cameras):
                obs[f"{cam}_image"] = smooth_frames(n, size, phase=e + 2 * c)
            groups = None
            if client_group:
                groups = {
                    "client": {
                        "planned": rng.normal(size=(n, 7)),
                        "starved": rng.integers(0, 2, n).astype(bool),
                        "chunk_actions": rng.normal(size=(3, 8, 7)).astype(np.float32),
                        "chunk_stage": np.array([1, 2, 2], np.int64),
                    }
                }
            w.add(
                actions=rng.normal(size=(n, 7)),
                states=rng.normal(size=(n, 20)),
                obs=obs,
                rewards=np.linspace(0, 1, n),
                dones=(np.arange(n) == n - 1).astype(np.int64),
                attrs={
                    "seed": seed + e,
                    "variant": "A",
                    "noise": json.dumps({"regime": "low", "stream_seed": 100 + e, "sigma": 0.01 * e}),
                    "precision_error": 0.001 * e,
                },
                groups=groups,
            )
        w.commit()
    return Path(path)
