"""Fixtures of the plugin's tests (run in the LeRobot environment): a tiny random checkpoint made by this
project's own writer and its `worlddit export-lerobot` folder. Nothing is downloaded."""

from __future__ import annotations

import os
import sys
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("SVT_LOG", "1")  # the AV1 encoder's banner: errors only

import pytest  # noqa: E402
from lerobot.utils.import_utils import register_third_party_plugins  # noqa: E402

REPO = Path(__file__).resolve().parents[3]
sys.path.insert(0, str(REPO / "tests"))  # the main tests' helpers: one tiny checkpoint for both suites

from test_lerobot_export import tiny_checkpoint  # noqa: E402

register_third_party_plugins()  # as LeRobot's commands do at start: the plugin is found by its distribution name


@pytest.fixture(scope="session")
def tiny_encoders(tmp_path_factory) -> dict:
    from pipeline.tiny_encoders import save_tiny_encoders

    return save_tiny_encoders(tmp_path_factory.mktemp("encoders"))


@pytest.fixture(scope="session")
def task():
    from simulator import list_tasks

    return list_tasks("libero_spatial")[0]


@pytest.fixture(scope="session")
def instruction() -> str:
    """The words the checkpoint was trained with for `task` (LIBERO's own wording differs, as for real data)."""
    return "pick the black bowl up and place it on the plate"


@pytest.fixture(scope="session")
def checkpoint(tiny_encoders, task, instruction, tmp_path_factory) -> Path:
    return tiny_checkpoint(tmp_path_factory.mktemp("ckpt") / "ckpt", tiny_encoders, {task.name: instruction})


@pytest.fixture(scope="session")
def exported(checkpoint, tmp_path_factory) -> Path:
    from evaluation.export_lerobot import ExportConfig, export_lerobot

    return export_lerobot(ExportConfig(checkpoint=checkpoint, out=tmp_path_factory.mktemp("export") / "policy"))
